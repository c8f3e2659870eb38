"""JAX's persistent compilation cache, as squealjax uses it.

Compiling a chunk kernel takes 0.5-5 s (the critical-speed search most);
with the cache on, a later process loads the compiled program from disk
instead (measured: first call 5.3 s cold, 1.5 s warm). The command line and
Dask workers switch it on before anything compiles; library users call
:func:`enable` themselves (importing squealjax never writes to disk).

Where: ``$SQUEALJAX_COMPILATION_CACHE`` if set (``off`` disables the cache),
else ``~/.cache/squealjax/jax``. A cache another tool already configured
(``jax_compilation_cache_dir``) is left as it is.
"""

from __future__ import annotations

import os

#: Environment variable naming the cache folder; "off" (or 0/none/false) disables it.
CACHE_ENV = "SQUEALJAX_COMPILATION_CACHE"


def cache_dir() -> str | None:
    """The cache folder from ``$SQUEALJAX_COMPILATION_CACHE`` or the default; None if off."""
    path = os.environ.get(CACHE_ENV, "").strip()
    if path.lower() in ("off", "0", "none", "false"):
        return None
    return path or os.path.join(os.path.expanduser("~"), ".cache", "squealjax", "jax")


def enable(path: str | None = None) -> str | None:
    """Switch the persistent cache on (every compiled program is cached, however
    fast it compiled); returns the folder in use, or None where it is off.

    Args:
        path: the folder; default :func:`cache_dir`. An explicit path always
            wins; otherwise a folder already configured in JAX is kept.
    """
    import jax

    if path is None:
        if jax.config.jax_compilation_cache_dir:
            return jax.config.jax_compilation_cache_dir
        path = cache_dir()
        if path is None:
            return None
    path = os.path.abspath(os.path.expanduser(path))
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:  # read-only home, say: compile every time rather than fail
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
