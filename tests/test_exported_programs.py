"""Compiled programs kept on disk (``jax.export``): a new process loads them without tracing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wiltfit.fit._export import Persistent


@pytest.fixture
def cache_dir(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    yield tmp_path
    jax.config.update("jax_compilation_cache_dir", before)


def _counted():
    traces = []

    @jax.jit
    def f(x, d):
        traces.append(1)
        return {"y": x * d["a"] + 1.0, "n": jnp.sum(x)}

    return f, traces


def test_a_kept_program_is_loaded_without_tracing_and_gives_the_same_result(cache_dir):
    f, traces = _counted()
    x, d = jnp.arange(4.0), {"a": jnp.asarray(2.0)}
    first = Persistent(f, "test")(x, d)
    assert list((cache_dir / "wiltfit-export").glob("*.bin")), "nothing was written"
    n = len(traces)
    again = Persistent(f, "test")(x, d)  # as a new process: a fresh wrapper, the file on disk
    assert len(traces) == n, "the program was traced again"
    np.testing.assert_array_equal(again["y"], first["y"])
    np.testing.assert_array_equal(again["y"], np.arange(4.0) * 2 + 1)
    # other shapes are another program
    other = Persistent(f, "test")(jnp.arange(3.0), d)
    assert len(traces) == n + 1 and other["y"].shape == (3,)


def test_a_damaged_file_is_exported_again(cache_dir):
    f, _ = _counted()
    x, d = jnp.arange(4.0), {"a": jnp.asarray(3.0)}
    Persistent(f, "test")(x, d)
    (path,) = (cache_dir / "wiltfit-export").glob("*.bin")
    path.write_bytes(b"not an export")
    out = Persistent(f, "test")(x, d)
    np.testing.assert_array_equal(out["y"], np.arange(4.0) * 3 + 1)
    assert path.read_bytes() != b"not an export"


def test_without_a_cache_folder_it_is_the_plain_program(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        f, _ = _counted()
        out = Persistent(f, "test")(jnp.arange(2.0), {"a": jnp.asarray(1.0)})
        np.testing.assert_array_equal(out["y"], [1.0, 2.0])
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_prepare_loads_once_while_a_call_waits_for_it(cache_dir):
    import threading

    f, traces = _counted()
    x, d = jnp.arange(5.0), {"a": jnp.asarray(4.0)}
    p = Persistent(f, "test-prepare")
    th = threading.Thread(target=p.prepare, args=(x, d))
    th.start()
    out = p(x, d)  # while the thread exports and compiles: waits for it, loads nothing itself
    th.join()
    assert len(traces) == 1, "the program was traced (exported) twice"
    assert len(list((cache_dir / "wiltfit-export").glob("*.bin"))) == 1
    np.testing.assert_array_equal(out["y"], np.arange(5.0) * 4 + 1)
    p.prepare(x, d)  # prepared already: nothing more
    assert len(traces) == 1
