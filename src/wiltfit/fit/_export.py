"""Compiled programs that a new process loads instead of tracing (``jax.export``).

JAX's persistent compilation cache keeps the compiled code, but finding it there means tracing
and lowering the Python program first: for the fit's solver that is most of a new process's
start (17 s of 24 s measured here). An :class:`Exported` program carries its lowered form, so a
process that finds one on disk only deserialises it and takes the compiled code from the cache.

The exports live beside the persistent cache (``<cache>/wiltfit-export/``) and are used only
when that cache is on (``jax_compilation_cache_dir`` set, as ``wiltfit fit`` and ``wiltfit
batch`` do). They are keyed by the program's name, the arguments' structure, shapes and dtypes,
and the versions of JAX and its libraries and a hash of wiltfit's own source, so a changed
program is exported again rather than loaded stale. Anything that fails (no ``flatbuffers``, an
unwritable folder, a damaged file) falls back to the plain compiled function.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
from pathlib import Path

import jax
import jax.numpy as jnp

log = logging.getLogger("wiltfit")

__all__ = ["Persistent"]


@functools.lru_cache(maxsize=1)
def _code_version() -> str:
    """Versions of JAX and the libraries the programs use, and a hash of wiltfit's source."""
    import equinox
    import jaxlib
    import lineax
    import optimistix

    h = hashlib.sha256()
    for mod in (jax, jaxlib, equinox, lineax, optimistix):
        h.update(f"{mod.__name__}={getattr(mod, '__version__', '?')};".encode())
    root = Path(__file__).resolve().parent.parent
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()


class Persistent:
    """``fn`` (a jitted function of pytrees of arrays), exported to disk on first use and loaded
    from there by later processes. Calls with the same structure and shapes share one program."""

    def __init__(self, fn, name: str):
        self.fn = fn
        self.name = name
        self._loaded: dict = {}

    def __call__(self, *args):
        folder = jax.config.jax_compilation_cache_dir
        if not folder:
            return self.fn(*args)
        leaves, treedef = jax.tree_util.tree_flatten(args)
        leaves = [jnp.asarray(x) for x in leaves]
        shapes = tuple((x.shape, str(x.dtype)) for x in leaves)
        call = self._loaded.get((folder, treedef, shapes))
        if call is None:  # the file's name (a hash) only on a process's first call of a kind
            sig = repr((self.name, str(treedef), shapes, _code_version()))
            key = hashlib.sha256(sig.encode()).hexdigest()[:40]
            call = self._load(Path(folder) / "wiltfit-export" / f"{key}.bin", treedef, leaves)
            self._loaded[(folder, treedef, shapes)] = call
        return call(*leaves)

    def _load(self, path: Path, treedef, leaves):
        from jax import export

        try:
            return jax.jit(export.deserialize(bytearray(path.read_bytes())).call)
        except FileNotFoundError:
            pass
        except Exception as e:  # a damaged or foreign file: export again
            log.debug("export %s unreadable (%s); exporting again", path, e)
        fn = self.fn

        def flat(*xs):
            return fn(*jax.tree_util.tree_unflatten(treedef, list(xs)))

        try:
            exp = export.export(jax.jit(flat))(*leaves)
            data = exp.serialize()
        except Exception as e:  # e.g. flatbuffers missing: the plain program
            log.debug("cannot export %s (%s)", self.name, e)
            return flat
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}")
            tmp.write_bytes(data)
            os.replace(tmp, path)
        except OSError as e:  # an unwritable cache only costs time
            log.debug("cannot write %s (%s)", path, e)
        return jax.jit(exp.call)
