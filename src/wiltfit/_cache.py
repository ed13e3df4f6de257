"""The persistent JAX compilation cache that the command line and batch workers share.

Compiled solvers are kept on disk (``$WILTFIT_CACHE_DIR``, else ``$XDG_CACHE_HOME/wiltfit/jax``
or ``~/.cache/wiltfit/jax``), so a new process loads a size bucket's solver instead of compiling
it again.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger("wiltfit")

__all__ = ["cache_dir", "enable_cache"]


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
