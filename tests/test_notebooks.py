"""Every notebook in notebooks/ executes top to bottom without error."""

import os
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


def _kernel_cache(tmp_path):
    """A cache folder shared by all notebook kernels (of this run, its xdist workers, and later
    runs: JAX keys every entry by program, version and flags)."""
    import tempfile

    return Path(tempfile.gettempdir()) / "wiltfit-notebook-jax-cache"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(path, as_version=4)
    env_backup = dict(os.environ)
    os.environ["MPLBACKEND"] = "Agg"
    os.environ["WILTFIT_NOTEBOOK_OUT"] = str(tmp_path)
    # The notebook kernels share one persistent compilation cache, so a fit solver compiled by
    # one notebook is reused by the next (this process's own JAX is left alone).
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_kernel_cache(tmp_path))
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    try:
        client = nbclient.NotebookClient(
            nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
        )
        client.execute()
    finally:
        os.environ.clear()
        os.environ.update(env_backup)
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
        if o.get("output_type") == "error"
    ]
    assert not errors


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 5, [p.name for p in NOTEBOOKS]
