"""An extractor network exported to ONNX once, cached on disk, and run by ONNX Runtime on the CPU.

The export (``torch.onnx.export``, float32, opset ``OPSET``) is keyed by the weight file's SHA-256, the opset,
the input shape policy (``SHAPE_POLICY``), the graph's name, the source of the module that defines the exported
network and the versions of this package and of torch: a changed weight file, network code or package makes a
new file, an unchanged one is reused. Exports live in ``cache_folder()``
(``$GSFF_CACHE_DIR/onnx``, else the user's cache dir ``$XDG_CACHE_HOME/gsff-plugin/onnx``, else
``~/.cache/gsff-plugin/onnx``), written under a temporary name and renamed into place, so concurrent processes
and interrupted exports never leave half a file. Nothing is downloaded.

Sessions run with torch's current thread count (``torch.get_num_threads()``, which the CLI's thread policy
sets), one session per count, so that ONNX Runtime and torch's own kernels share the cores the same way;
their worker threads sleep between runs instead of spinning (``SPIN``), leaving the cores to torch's matching
and refinement.
"""

from __future__ import annotations

import hashlib
import inspect
import io
import json
import os
import threading
import uuid
from pathlib import Path

import numpy as np
import torch

from .. import __version__, logger
from ..errors import ExtractorError

OPSET = 17
"""ONNX opset of the exports."""
SHAPE_POLICY = "dynamic-hw"
"""Input shapes an export accepts: ``(1, 3, H, W)`` with any H and W (the extractor pads them as it needs)."""
CACHE_ENV = "GSFF_CACHE_DIR"
"""Environment variable naming the cache folder (the exports go to its ``onnx`` subfolder)."""
SPIN = False
"""Whether ONNX Runtime's worker threads busy-wait for work between runs."""
TELEMETRY_ENV = "ORT_DISABLE_TELEMETRY"
"""Set to "1" before ONNX Runtime's first import unless the user set it: its telemetry stays off (with it on, a
session file ``.ses`` is left in TMPDIR)."""

_MISSING: list[str] = []
"""The import error of ONNX Runtime or onnx, once looked for ("" when both import)."""
_LOCK = threading.Lock()


def onnxruntime_missing() -> bool:
    """True when ``onnxruntime`` or ``onnx`` (the exporter's) does not import; the first time, a warning says the
    network runs in torch instead and how to install them."""
    if not _MISSING:
        os.environ.setdefault(TELEMETRY_ENV, "1")
        try:
            import onnx  # noqa: F401
            import onnxruntime  # noqa: F401
            _MISSING.append("")
        except ImportError as error:
            _MISSING.append(str(error))
            logger.warning("feature backend onnxruntime is not installed (%s): the feature network runs in "
                           "torch; pip install onnxruntime onnx", error)
    return bool(_MISSING[0])


def cache_folder() -> Path:
    """Where the exports are kept (module docstring)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]) / "onnx"
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "gsff-plugin" / "onnx"


def export_key(weights: Path, graph: str, code: str = "") -> str:
    """Hex SHA-256 of what an export depends on: ``weights``' bytes, ``graph`` (the network's name), ``code``
    (the network's source), the opset, the shape policy and the package and torch versions."""
    parts = {"weights": hashlib.sha256(Path(weights).read_bytes()).hexdigest(), "graph": graph, "opset": OPSET,
             "shapes": SHAPE_POLICY, "package": __version__, "torch": torch.__version__,
             "code": hashlib.sha256(code.encode()).hexdigest()}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def cached_export(module: torch.nn.Module, example: torch.Tensor, graph: str, weights: Path,
                  outputs: tuple[str, ...], folder: Path | None = None) -> Path:
    """The ONNX file of float32 ``module`` (input ``image``: ``example``'s ``(1, 3, H, W)``, H and W dynamic;
    ``outputs`` named in order) under ``folder`` (default ``cache_folder()``), exported when its key
    (``export_key``, with the source of the module that defines ``module``'s class) has none yet. A folder that
    cannot be written is an ExtractorError naming ``CACHE_ENV``."""
    folder = cache_folder() if folder is None else Path(folder)
    code = inspect.getsource(inspect.getmodule(type(module)))
    path = folder / f"{graph}-{export_key(weights, graph, code)[:20]}.onnx"
    with _LOCK:
        if path.is_file():
            return path
        sizes = {2: "height", 3: "width"}
        buffer = io.BytesIO()
        torch.onnx.export(module, (example,), buffer, dynamo=False, opset_version=OPSET, input_names=["image"],
                          output_names=list(outputs), dynamic_axes={name: sizes for name in ("image", *outputs)})
        temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
        try:
            folder.mkdir(parents=True, exist_ok=True)
            try:
                temporary.write_bytes(buffer.getvalue())
                os.replace(temporary, path)
            finally:
                temporary.unlink(missing_ok=True)
        except OSError as error:
            raise ExtractorError(
                f"cannot write the ONNX export to {folder} ({error}); set {CACHE_ENV} to a writable folder, or use "
                "feature backend torch"
            ) from error
        logger.info("exported the %s network to %s", graph, path)
    return path


class OnnxNetwork:
    """An ONNX file run by ONNX Runtime on the CPU: ``network(batch)`` -> its outputs as float32 CPU tensors."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._sessions: dict[int, object] = {}

    def session(self, threads: int):
        """The ``onnxruntime.InferenceSession`` with ``threads`` intra-op threads (made once per count)."""
        import onnxruntime

        with _LOCK:
            if threads not in self._sessions:
                options = onnxruntime.SessionOptions()
                options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
                options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
                options.intra_op_num_threads = threads
                options.inter_op_num_threads = 1
                options.add_session_config_entry("session.intra_op.allow_spinning", "1" if SPIN else "0")
                self._sessions[threads] = onnxruntime.InferenceSession(
                    str(self.path), options, providers=["CPUExecutionProvider"])
            return self._sessions[threads]

    def __call__(self, batch: torch.Tensor) -> list[torch.Tensor]:
        inputs = np.ascontiguousarray(batch.detach().cpu().numpy(), dtype=np.float32)
        results = self.session(torch.get_num_threads()).run(None, {"image": inputs})
        return [torch.from_numpy(result) for result in results]
