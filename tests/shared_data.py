"""Paths of the project's shared test data (``$GSFF_DATA``, else ``../shared/data`` beside the checkout, as the
benchmarks' ``--data``) and skip markers for it."""

import os
from pathlib import Path

import pytest

DATA = Path(os.environ.get("GSFF_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")
REAL = DATA / "real"
LUND = REAL / "lund_door"
SNOWMIKU = REAL / "snowmiku"
SNOWMIKU_COLMAP = REAL / "snowmiku_colmap"
PGT_7SCENES = DATA / "pgt_7scenes"

needs_lund = pytest.mark.skipif(not LUND.is_dir(), reason=f"{LUND} is absent")
needs_snowmiku = pytest.mark.skipif(
    not (SNOWMIKU.is_dir() and SNOWMIKU_COLMAP.is_dir()), reason=f"{SNOWMIKU} or {SNOWMIKU_COLMAP} is absent"
)
needs_pgt = pytest.mark.skipif(not PGT_7SCENES.is_dir(), reason=f"{PGT_7SCENES} is absent")
