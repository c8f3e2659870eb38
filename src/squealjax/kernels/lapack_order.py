"""LAPACK calls of one program, one after another.

On the CPU, jaxlib's batched LAPACK kernels (``getrf``, ``trsm``, ``geev``,
...) split their batch over XLA's intra-op thread pool and *block* the pool
thread they run on until every part is done (``ParallelBatchMap``). XLA's
CPU runtime runs the operations of one program that do not depend on each
other at the same time, each on a pool thread. So two independent LAPACK
calls in one program may both start, each holding a thread while it waits
for the other threads; with as many of them waiting as the pool has threads
(two on a 2-core machine) none of their parts ever runs, and the program
never finishes. Observed in squealjax 0.1 on 2 cores: the state matrix's
two solves (``M^-1 K`` and ``M^-1 D``, two independent chains of
triangular solves) hung the LAPACK reference search now and then, both pool
threads asleep in ``lapack_dtrsm_ffi``'s wait.

So every kernel that calls LAPACK keeps its calls in a chain: each depends
on the one before. Where the data do not already order them, :func:`after`
adds the dependency. ``tests/test_lapack_order.py`` reads the optimised HLO
of every program the public API compiles and checks that no two LAPACK
calls in it are unordered.

Two programs that call LAPACK, running at once, deadlock the same way: on
two CPU devices, or on one, started by two threads of the caller (measured
on 2 cores: two threads each running the LAPACK critical search on 64
points hung in 5 of 5 runs, within their first two calls). So
:func:`squealjax.kernels.batching.evaluate` runs such kernels one chunk at a
time, and holds :data:`LAPACK_LOCK` (a process-wide lock) while it does, as
does every other caller of a LAPACK program (:mod:`squealjax.timedomain`'s
solve).
"""

from __future__ import annotations

import threading

import jax
import jax.numpy as jnp

#: Held while a program that may call LAPACK runs (see the module
#: docstring): one such program at a time in the process, whichever thread
#: starts it. Re-entrant, so a caller that holds it may call the API.
LAPACK_LOCK = threading.RLock()


def after(value, *prerequisites):
    """``value`` (a float array, or a pytree of them), unchanged, but
    computed from every array in ``prerequisites``: a LAPACK call on it
    then waits for the LAPACK calls that produce them.

    The dependency is arithmetic: ``value + (-0.0)`` where the ``-0.0`` is
    computed from one element of each prerequisite (``-(|x| * 0)``, with a
    non-finite ``x`` taken as 0). ``v + (-0.0)`` is ``v`` bit for bit
    (signed zeros, infinities and NaN included) but for subnormals, which
    become 0, as they do in any arithmetic of XLA's CPU code (it treats
    subnormal inputs as 0). XLA cannot fold the sum away, as it must not
    assume ``x * 0 == 0`` for floats. ``jax.lax.optimization_barrier``
    would say the same more plainly, but XLA's CPU compiler removes it
    before scheduling, dependency and all (checked on jaxlib 0.10.2).
    """
    zero = jnp.float64(-0.0)
    for leaf in jax.tree_util.tree_leaves(prerequisites):
        x = jnp.abs(jnp.ravel(jnp.asarray(leaf))[0])
        zero = zero - jnp.where(jnp.isfinite(x), x, 0.0) * 0.0
    return jax.tree_util.tree_map(lambda v: v + zero.astype(v.dtype), value)
