"""The pipelines: the method of ``gsff_plugin`` wired to the formats of ``gsff_plugin.adapters``.

- ``build``: ``build_map`` (COLMAP model + images + 3DGS -> map folder), ``map_from_selection``.
- ``localize_image``: ``localize_image`` (one query, pycolmap camera and PnP); ``localize``: the batch ``localize``
  and its hloc-style ``main``.
- ``mapreduce``: a build's per-view stages over chunks of views; ``ray_backend``: ``make_executor`` and Ray.
- ``demo``: the built-in synthetic demo (``gsff demo``).
- ``sfm_map``: the classic SfM map (the Gaussian baselines are ``build_map(selector=...)``).
- ``cambridge/pipeline.py``, ``sevenscenes/pipeline.py`` (sharing ``datasets``): the paper's two benchmarks end
  to end, like hloc's ``pipelines/Cambridge`` and ``pipelines/7Scenes`` (``gsff cambridge``, ``gsff 7scenes``).
"""
