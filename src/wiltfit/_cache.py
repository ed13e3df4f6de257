"""The persistent cache that the command line and batch workers share.

Compiled solvers are kept on disk (``$WILTFIT_CACHE_DIR``, else ``$XDG_CACHE_HOME/wiltfit/jax``
or ``~/.cache/wiltfit/jax``), so a new process loads a size bucket's solver instead of compiling
it again; and so are the templates built from scans and presets (``wiltfit-templates/``, a
pickled :class:`wiltfit.LeafModel` per scan, scale, base and tip), so that the photos fitted
against one scan build its template once. Everything in the folder may be deleted at any time.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
from pathlib import Path

log = logging.getLogger("wiltfit")

__all__ = ["cache_dir", "enable_cache", "code_version", "cached_template"]


def cache_dir() -> str:
    """Folder of the persistent JAX compilation cache."""
    env = os.environ.get("WILTFIT_CACHE_DIR")
    if env:
        return env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "wiltfit", "jax")


def enable_cache() -> None:
    """Point JAX at :func:`cache_dir` and cache every compiled program there."""
    import jax

    path = cache_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:  # an unwritable cache only costs time
        log.debug("compilation cache disabled: %s", e)
        return
    jax.config.update("jax_compilation_cache_dir", path)
    # Cache every compile: the solver's are the slow ones, but even small ones add up.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _active_dir() -> str | None:
    """The cache folder when :func:`enable_cache` is in force (JAX's cache folder set), else None."""
    import sys

    jax = sys.modules.get("jax")
    if jax is None:
        return None
    return jax.config.jax_compilation_cache_dir or None


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Versions of JAX and the libraries the programs use, and a hash of wiltfit's own source:
    part of every key in the cache, so that changed code never loads what older code stored."""
    import equinox
    import jax
    import jaxlib
    import lineax
    import optimistix

    h = hashlib.sha256()
    for mod in (jax, jaxlib, equinox, lineax, optimistix):
        h.update(f"{mod.__name__}={getattr(mod, '__version__', '?')};".encode())
    root = Path(__file__).resolve().parent
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _image_digest(image) -> str:
    import numpy as np

    a = np.ascontiguousarray(image)
    h = hashlib.blake2b(f"{a.shape};{a.dtype};".encode(), digest_size=20)
    h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def cached_template(*, scan=None, px_per_cm=None, base=None, tip=None, preset=None, length_cm=None):
    """The template :meth:`LeafModel.from_scan` (``scan`` with ``px_per_cm``, ``base``, ``tip``)
    or :meth:`LeafModel.from_preset` (``preset`` with ``length_cm``) builds, from the cache when
    it is on and holds it (same pixels, scale, base and tip; same code), else built and stored.

    The cache is a speed-up only: a missing, damaged or unwritable entry means a build."""
    import pickle

    from .model import LeafModel

    if scan is not None:
        parts = ("scan", _image_digest(scan), float(px_per_cm),
                 None if base is None else tuple(map(float, base)), None if tip is None else tuple(map(float, tip)))

        def build():
            return LeafModel.from_scan(scan, px_per_cm=px_per_cm, base=base, tip=tip)
    else:
        parts = ("preset", str(preset), float(length_cm))

        def build():
            return LeafModel.from_preset(preset, length_cm=length_cm)

    folder = _active_dir()
    if folder is None:
        return build()
    key = hashlib.sha256(repr((parts, code_version())).encode()).hexdigest()[:40]
    path = Path(folder) / "wiltfit-templates" / f"{key}.pkl"
    try:
        model = pickle.loads(path.read_bytes())
        if isinstance(model, LeafModel):
            return model
        log.debug("template cache %s holds a %s; building again", path, type(model).__name__)
    except FileNotFoundError:
        pass
    except Exception as e:  # noqa: BLE001 -- a damaged entry: build again
        log.debug("template cache %s unreadable (%s); building again", path, e)
    model = build()
    try:
        data = pickle.dumps(model, protocol=pickle.HIGHEST_PROTOCOL)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except Exception as e:  # noqa: BLE001 -- an unwritable cache only costs time
        log.debug("cannot cache template in %s (%s)", path, e)
    return model
