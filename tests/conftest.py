"""Test-session setup.

One JAX CPU device per test process. The suite runs in two processes
(``-n 2``) on two cores, so each gets one device (``SQUEALJAX_CPU_DEVICES=1``,
inherited by the subprocesses tests start, unless a test sets its own): with
squealjax's default of one device per core, every kernel of more than one
chunk would be compiled once more for the second device, more compiling for
the same answers (one and two devices give identical results bit for bit:
``tests/test_devices.py`` checks that, and everything else about several
devices, in processes of its own).

No persistent compilation cache. The command line switches JAX's on
(``squealjax.compilation_cache``); tests that call it in process must not
write to the user's ``~/.cache``, so the cache is off here unless a test
turns it on for a subprocess of its own (``tests/test_compilation_cache.py``).
(A cache shared by the whole session was tried: 41 minutes against 43 on a
slow 2-core machine, within its noise, as the cache saves XLA's compiling
but not JAX's tracing, and one worker crashed inside JAX's cache write.)

Where the suite's time goes (measured on a 2-vCPU Xeon @ 2.00GHz, where
the whole suite takes 29-38 minutes): compiling. In tests/test_eigenvalues.py
and tests/test_models.py, 99% of the time is JAX's compile events (XLA's
backend compile 76%, tracing 18%, lowering 5%); the arithmetic is ~1%. The
programs are nearly all distinct (with a persistent cache on, 4 of
tests/test_critical.py's 68 compilations and 15 of tests/test_laurent.py's
295 were hits), because a program is specific to the kernel, the model, the
set of parameters that vary and the chunk length. XLA flags were tried
(--xla_llvm_disable_expensive_passes, --xla_backend_optimization_level=1,
thunk runtime and fusion emitters off): within noise, except optimisation
level 0 (21 -> 13.5 s of backend compile in one trial), which changes
critical values by up to 5e-11 relative and so would not test the code
users run. A test is cheaper when it reuses the shapes and parameter sets
that other calls of the same test compile anyway.

A whole run, timed by JAX's compile events per test (32 minutes; 3826 s of
test time over the two workers): XLA's backend compile 2188 s (57%),
tracing 525 s (14%), lowering 155 s (4%), the rest 957 s (25%, most of it
subprocesses that compile afresh: test_devices, test_lapack_order,
test_distributed, test_kill_resume, test_compilation_cache, ~520 s). Of
the 1921 s that squealjax's 492 chunk programs took to compile, ~480 s were
programs that differ from another only in which parameters vary, ~340 s
only in the chunk length, and 194 s the same program compiled again by the
same worker after a cache clear. The costliest programs: the Hopf record
(~15 s each before it evaluated its indicator in one loop, ~8 s since), the
fast eigenvalues and least-stable kernels (~8 s, two thirds of it their
general fallback; since session 24 the API compiles that as a program of
its own, only for calls with points that need it: 3.7 s -> 1.0 s for a
40-point call in a process of its own), the reference critical search (~5 s, 64 of them; with
method "auto" it runs the tiered indicator, ~3-4 s a program alone against
~1-1.5 s for LAPACK's, and hands 26-90% of 200 random points of Shin's,
Popp's and Hoffmann's models to it, where it runs ~20x faster than LAPACK's).

Session 24, a 2-vCPU AMD EPYC, the same afternoon: 998 s for the whole suite
before the eigenvalue change, 875 s after (1968 -> 1698 s of test time);
the morning's run of the code before read 1332 s, so the machine's noise
is as large as the change.

Memory mappings. A test process compiles hundreds of XLA programs, each
holding a few hundred memory mappings while JAX caches it; at Linux's
limit (vm.max_map_count, 65530) XLA's compiler crashes the process (seen
as segfaults in ``backend_compile_and_load`` in full runs). After each test,
:func:`squealjax.memory_maps.relieve` clears the caches where the process
holds more than 70% of the limit, quietly (squealjax's own kernels check
before each new one, at :data:`squealjax.memory_maps.CLEAR_FRACTION` of the
limit and with a warning; the tests' own ``jax.jit`` programs do not pass
there, and no test compiles the ~30 programs it would take to reach the
limit from 70%). Each clear compiles the kernels still in use again, so
clearing rarely is faster.
"""

import os

os.environ.setdefault("SQUEALJAX_CPU_DEVICES", "1")  # before squealjax starts JAX's backends

from squealjax import memory_maps  # noqa: E402
from squealjax.compilation_cache import CACHE_ENV  # noqa: E402

os.environ[CACHE_ENV] = "off"


def pytest_runtest_teardown(item, nextitem):
    memory_maps.relieve(fraction=0.7, warn=False)
