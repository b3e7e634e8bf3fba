"""The pipelines: the method of ``gsff_plugin`` wired to the formats of ``gsff_plugin.adapters``.

- ``build``: ``build_map`` (COLMAP model + images + 3DGS -> map folder), ``map_from_selection``.
- ``localize``: ``localize_image`` (one query, pycolmap camera and PnP) and the batch ``localize``.
- ``demo``: the built-in synthetic demo (``gsff demo``).
- ``baselines``, ``sfm_map``: the baselines' map building (Gaussian selectors of ``gsff_plugin.baselines``; the
  classic SfM map).
- ``cambridge/pipeline.py``, ``sevenscenes/pipeline.py`` (sharing ``datasets``): the paper's two benchmarks end
  to end, like hloc's ``pipelines/Cambridge`` and ``pipelines/7Scenes`` (``gsff cambridge``, ``gsff 7scenes``).
"""
