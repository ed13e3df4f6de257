"""Shared test configuration: x64 on, strict dtype promotion, shared fixtures."""

import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

# One persistent compilation cache for the whole run: pytest-xdist workers and the notebook
# kernels (which inherit the environment) then compile each fit solver once between them.
_CACHE = Path(os.environ.get("WILTFIT_TEST_JAX_CACHE", Path(__file__).resolve().parent.parent / ".jax-test-cache"))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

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
