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

import hashlib
import logging
import os
import threading
from pathlib import Path

import jax

from .._cache import code_version

log = logging.getLogger("wiltfit")

__all__ = ["Persistent"]


class Persistent:
    """``fn`` (a jitted function of pytrees of arrays), exported to disk on first use and loaded
    from there by later processes. Calls with the same structure and shapes share one program."""

    def __init__(self, fn, name: str):
        self.fn = fn
        self.name = name
        self._loaded: dict = {}
        # one load (and compile) per kind of call, also when prepare() runs in another thread
        self._lock = threading.Lock()

    def __call__(self, *args):
        call, leaves, flat = self._program(args, compile=False)
        return call(*leaves) if flat else call(*args)

    def prepare(self, *args) -> None:
        """Load (or export) and compile the program for calls like ``self(*args)`` without
        running it, e.g. in a thread while the photo is segmented; a call that comes meanwhile
        waits for it instead of loading it twice."""
        self._program(args, compile=True)

    def _program(self, args, *, compile: bool):
        """``(call, leaves, flat)``: the callable for ``args``' kind, ``args`` as its flat
        arrays, and whether it takes those (an exported program) or ``args`` (``fn`` itself,
        without a cache folder)."""
        folder = jax.config.jax_compilation_cache_dir
        leaves, treedef = jax.tree_util.tree_flatten(args)
        # device_put, not jnp.asarray: the same arrays, without a small program per shape
        leaves = [jax.device_put(x) for x in leaves]
        shapes = tuple((x.shape, str(x.dtype)) for x in leaves)
        kind = (folder, treedef, shapes)
        with self._lock:
            entry = self._loaded.get(kind)
            if entry is None:
                if not folder:
                    entry = [self.fn, False, False]
                else:  # the file's name (a hash) only on a process's first call of a kind
                    sig = repr((self.name, str(treedef), shapes, code_version()))
                    key = hashlib.sha256(sig.encode()).hexdigest()[:40]
                    entry = [self._load(Path(folder) / "wiltfit-export" / f"{key}.bin", treedef, leaves), False, True]
                self._loaded[kind] = entry
            call, compiled, flat = entry
            if compile and not compiled and hasattr(call, "lower"):
                call.lower(*(leaves if flat else args)).compile()  # JAX keeps it for the calls to come
                entry[1] = True
        return call, leaves, flat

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
