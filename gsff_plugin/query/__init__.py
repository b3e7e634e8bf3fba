"""A query's stages on tensors, in the order they run: ``match`` (query keypoints to map descriptors), then the
pose (pycolmap, in the pipelines), ``refine`` (map points found in the query's dense descriptors), ``gate`` (the
confidence gate on the pose's numbers); ``result``: the outcome they fill in (``LocalizationResult``)."""
