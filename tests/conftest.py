"""Shared test configuration: x64 on, strict dtype promotion, shared fixtures."""

import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import contextlib
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

#: One persistent compilation cache for the whole suite: every xdist worker, the command-line
#: runs inside the tests (``WILTFIT_CACHE_DIR``) and the notebook kernels. A fit solver compiled
#: by one of them is loaded by the others (JAX keys each entry by program, version and flags, so
#: entries of other code versions are never used).
JAX_CACHE = Path(tempfile.gettempdir()) / "wiltfit-test-jax-cache"
os.environ["WILTFIT_CACHE_DIR"] = str(JAX_CACHE)
jax.config.update("jax_compilation_cache_dir", str(JAX_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import pytest

REPO = Path(__file__).resolve().parent.parent
PHOTOS = REPO / "tests" / "data" / "photos"


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(1234)


def gltf_frame(vertices_cm):
    """wiltfit's (cm, +Z up) points where glTF (metres, +Y up) has them: x, z, -y over 100."""
    import numpy as np

    v = np.asarray(vertices_cm, dtype=float)
    return np.column_stack([v[:, 0], v[:, 2], -v[:, 1]]) / 100.0


@contextlib.contextmanager
def capturing_fits():
    """A context in which ``wiltfit.fit.fit_photo`` keeps every ``(template, result)`` it returns
    in the list it yields (the command line looks ``fit_photo`` up when it runs)."""
    import wiltfit.fit

    real = wiltfit.fit.fit_photo
    seen = []

    def fit_photo(photo, *, template, **kw):
        res = real(photo, template=template, **kw)
        seen.append((template, res))
        return res

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(wiltfit.fit, "fit_photo", fit_photo)
        yield seen

