"""Shared test configuration: x64 on, strict dtype promotion, shared fixtures."""

import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

import pytest

REPO = Path(__file__).resolve().parent.parent
PHOTOS = REPO / "tests" / "data" / "photos"


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(1234)
