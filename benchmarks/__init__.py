"""The project's benchmark scripts, each run as ``python -m benchmarks.<script>`` from the checkout's root;
``python -m benchmarks`` lists them. What two scripts share is in ``benchmarks/common.py``."""
