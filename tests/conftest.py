"""Shared test fixtures."""
from __future__ import annotations

import ast
import base64
import io
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every random test is reproducible."""
    return np.random.default_rng(20021209)


@pytest.fixture
def shared_data() -> Path:
    """../shared/data; the test is skipped (never failed) when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not present at {SHARED_DATA}")
    return SHARED_DATA


class FigueroaInputs(NamedTuple):
    """mrcal's optimization inputs for its Figueroa overpass solution (opencv8).

    observations    (186, 10, 10, 3) corner x, y (px) and weight (<= 0: missing)
    calobject_warp  (2,) mrcal's board deflection (m)
    spacing         board spacing (m)
    imagersize      (width, height) px
    intrinsics      (12,) mrcal's solution's opencv8 intrinsics
    """

    observations: np.ndarray
    calobject_warp: np.ndarray
    spacing: float
    imagersize: tuple[int, int]
    intrinsics: np.ndarray


@pytest.fixture
def figueroa(shared_data) -> FigueroaInputs:
    """The Figueroa corners and mrcal's solution, read from its .cameramodel."""
    path = (shared_data / "mrcal-figueroa-overpass" / "figueroa-overpass-looking-S"
            / "opencv8-0.cameramodel")
    text = path.read_text()
    document = ast.literal_eval(text[text.index("{"):])
    blob = base64.b85decode(document["optimization_inputs"])
    with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
        return FigueroaInputs(npz["observations_board"], npz["calobject_warp"],
                              float(npz["calibration_object_spacing"]),
                              tuple(int(v) for v in document["imagersize"]),
                              np.asarray(document["intrinsics"], float))
