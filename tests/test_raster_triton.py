"""The Triton backend gives the torch backend's hits: run on CPU through TRITON_INTERPRET=1 on tiny scenes.

TRITON_INTERPRET must be set before triton is imported, so the scenes run in a child process (this file run
as a script) and the parent compares; skipped where triton is not installed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gsff_plugin.errors import InvalidConfigError
from gsff_plugin.raster import view_max_weights
from gsff_plugin.raster.weights import resolve_backend

CASES = ("random", "surface", "surface_small_tau", "plateau")


def scenes():
    """name -> (gaussians, pose, tau), from the oracle tests' scene makers."""
    from test_raster import POSE, make, random_scene, surface_scene

    plateau = make([[0.0, 0.0, 3.0], [0.3, 0.2, 5.0]], np.log([[40.0] * 3, [0.5] * 3]), [[1.0, 0, 0, 0]] * 2,
                   [12.0, 2.0])
    return {
        "random": (random_scene(400, seed=21), POSE, 0.1),
        "surface": (surface_scene(25, seed=22, layers=2), POSE, 0.1),
        "surface_small_tau": (surface_scene(25, seed=23), POSE, 0.004),
        "plateau": (plateau, np.eye(4), 0.005),
    }


def child() -> None:
    from test_raster import HEIGHT, WIDTH, K

    out = {}
    for name, (gaussians, pose, tau) in scenes().items():
        hits = {}
        for backend in ("torch", "triton"):
            h = view_max_weights(gaussians, K, pose, WIDTH, HEIGHT, tau=tau, backend=backend)
            hits[backend] = {"ids": h.gaussian_ids.tolist(), "pixels": h.pixels.tolist(),
                             "weights": h.weights.tolist(), "backend": h.stats["backend"]}
        out[name] = hits
    print(json.dumps(out))


@pytest.fixture(scope="module")
def interpreted():
    pytest.importorskip("triton")
    tests = Path(__file__).resolve().parent
    env = {**os.environ, "TRITON_INTERPRET": "1", "PYTHONPATH": os.pathsep.join([str(tests), os.environ.get(
        "PYTHONPATH", "")])}
    run = subprocess.run([sys.executable, __file__], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("case", CASES)
def test_triton_matches_torch(interpreted, case):
    torch_hits, triton_hits = interpreted[case]["torch"], interpreted[case]["triton"]
    assert triton_hits["backend"] == "triton" and torch_hits["backend"] == "torch"
    assert len(torch_hits["ids"]) >= 2
    assert triton_hits["ids"] == torch_hits["ids"]
    assert triton_hits["pixels"] == torch_hits["pixels"]
    np.testing.assert_allclose(triton_hits["weights"], torch_hits["weights"], rtol=0, atol=1e-5)


def test_plateau_tie_goes_to_pixel_zero(interpreted):
    hits = interpreted["plateau"]["triton"]
    assert hits["ids"][0] == 0 and hits["pixels"][0] == 0 and hits["weights"][0] == pytest.approx(0.99)


def test_backend_selection(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    assert resolve_backend("auto", torch.device("cpu")) == "torch"
    assert resolve_backend("torch", torch.device("cuda")) == "torch"
    pytest.importorskip("triton")
    assert resolve_backend("auto", torch.device("cuda")) == "triton"
    with pytest.raises(InvalidConfigError, match="TRITON_INTERPRET"):
        view_max_weights(scenes()["random"][0], np.eye(3) + np.diag([39.0, 39.0, 0.0]), np.eye(4), 40, 30,
                         backend="triton")


if __name__ == "__main__":
    child()
