"""Scoring against ground truth (``gsff_plugin.eval``), the way hloc's Cambridge / 7Scenes pipelines score.

- ``readers``: results files and ground truth (COLMAP model, 7Scenes pGT, Cambridge ``dataset_*.txt``), all as
  ``{image name: (4,4) cam_from_world}``; ``read_gt(path, "auto")`` recognises the kind; query lists as names;
  result names matched to the ground-truth names they end (hloc's base names).
- ``metrics``: per-query errors (``compute_errors``), medians and recall (``summarize``), scene averages.
- ``report``: JSON, per-query CSV and markdown tables in the paper's format.
- ``plots``: trajectory from above coloured by error, cumulative error curves (PNG).
- ``noise``: how much of the errors is the ground truth's own (the three-cornered hat over two localizations),
  and what a query-by-query comparison of them can decide.

The paper's two benchmarks end to end are pipelines: ``gsff_plugin.pipelines.cambridge`` and
``gsff_plugin.pipelines.sevenscenes``.
"""
