"""Keep a long-lived process clear of Linux's memory-mapping limit.

Every program XLA compiles for the CPU keeps its machine code in memory
mappings of its own, a few hundred of them for a critical-speed kernel
(measured: 270 for von Wagner's 256-point chunk, jaxlib 0.10.2), for as long
as JAX caches the program. Linux allows a process ``vm.max_map_count``
mappings (65530 by default); at the limit XLA's compiler does not fail
cleanly, it crashes the process (a segmentation fault in
``backend_compile_and_load``; reproduced by lowering the limit). A sweep
compiles a handful of programs, but a process that compiles a few hundred
(a test suite, an optimisation over many designs, a notebook session) gets
there.

:func:`relieve` counts the process's mappings and, above
:data:`CLEAR_FRACTION` of the limit, clears JAX's compilation caches and
squealjax's (the programs' mappings are freed with them; later calls compile
again) with a warning that says so. :func:`squealjax.kernels.batching.compiled`
calls it before it makes a new kernel, i.e. before a compilation, whose
seconds dwarf the count's milliseconds.
"""

from __future__ import annotations

import warnings

#: Linux's default ``vm.max_map_count``: used where the limit cannot be read.
DEFAULT_LIMIT = 65530
#: Caches are cleared above this fraction of the limit, checked before each
#: new squealjax kernel: the largest single program here adds ~500 mappings,
#: so a quarter of the limit (16000) is ample headroom. Every clear makes
#: the programs still in use compile again (in a full test run, clearing at
#: 40-50% of the limit recompiled ~240 s worth of kernels).
CLEAR_FRACTION = 0.75

__all__ = ["CLEAR_FRACTION", "DEFAULT_LIMIT", "count", "limit", "relieve"]


def limit() -> int:
    """Linux's per-process mapping limit (``/proc/sys/vm/max_map_count``)."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return DEFAULT_LIMIT


def count() -> int | None:
    """Memory mappings this process holds now, or None where that cannot be read (not Linux)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b""))
    except OSError:
        return None


def relieve(fraction: float = CLEAR_FRACTION, warn: bool = True) -> bool:
    """Clear the compilation caches if this process holds more than
    ``fraction`` of its mapping limit; True if it did (with a
    ``RuntimeWarning`` unless ``warn`` is False)."""
    held = count()
    if held is None:
        return False
    cap = limit()
    if held <= fraction * cap:
        return False
    import jax

    from squealjax.kernels import batching

    batching.clear_caches()
    jax.clear_caches()
    if not warn:
        return True
    warnings.warn(
        f"squealjax: this process holds {held} memory mappings of the {cap} Linux allows "
        f"(vm.max_map_count), most of them compiled XLA programs; at the limit XLA's compiler "
        f"crashes the process. JAX's compilation caches were cleared to free them (later calls "
        f"compile again). To keep them, raise the limit: sysctl -w vm.max_map_count={4 * cap}",
        RuntimeWarning,
        stacklevel=2,
    )
    return True
