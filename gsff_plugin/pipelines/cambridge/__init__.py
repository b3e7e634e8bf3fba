"""Cambridge Landmarks end to end, after hloc's ``pipelines/Cambridge`` (``pipeline.run``; ``gsff cambridge``)."""
