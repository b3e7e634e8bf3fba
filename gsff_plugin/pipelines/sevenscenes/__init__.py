"""7Scenes end to end with the pseudo ground truth, after hloc's ``pipelines/7Scenes`` (``pipeline.run``;
``gsff 7scenes``)."""
