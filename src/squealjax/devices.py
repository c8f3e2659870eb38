"""One JAX CPU device per core, so that chunked kernels keep every core busy.

XLA's CPU backend runs the elementwise loops of one computation on about one
core (measured on 2 cores: 1.1-1.35x a single pinned core), while two
computations on two CPU devices run side by side. So importing squealjax
asks JAX for one CPU device per usable core (``jax_num_cpu_devices``; at
most :data:`MAX_DEFAULT_DEVICES`, and no more than a cgroup CPU quota
grants), and
:func:`squealjax.kernels.batching.evaluate` deals its chunks out to the
devices in turn, with a few in flight per device (critical speeds on 2
cores: 1.5-1.9x one core, measured by ``squealjax bench``). Every device
runs the same compiled code on the same CPU, so results do not depend on
which device a chunk ran on (a test compares 1 and 2 devices bit for bit).

The choice is the caller's where they made one: ``SQUEALJAX_CPU_DEVICES=n``
(``1``: a single device, as plain JAX), or JAX's own ``jax_num_cpu_devices``
/ ``XLA_FLAGS=--xla_force_host_platform_device_count=n`` set before
squealjax is imported. JAX reads the setting when its backends start, so it
cannot change once any JAX computation has run in the process: squealjax
then uses whatever devices exist.

Vector width. On AVX-512 CPUs squealjax compiles its kernels for 512-bit
vectors (:func:`compiler_options`, per compilation; LLVM's default there is
256): they compute 1.05-1.3x faster, with the same results bit for bit.
``XLA_FLAGS=--xla_cpu_prefer_vector_width=256`` keeps the default.
"""

from __future__ import annotations

import math
import os

import jax

from squealjax.errors import SquealjaxError

#: Environment variable: number of CPU devices to ask JAX for.
ENV = "SQUEALJAX_CPU_DEVICES"
#: Chunks in flight per device: one running and three queued behind it, so
#: that a device still has work while the calling thread, which shares the
#: cores with the devices' threads, waits for another device's chunk or is
#: descheduled. Measured on 2^20 von Wagner points, 2 cores, 2 and 4
#: alternating in one process (best / median of 36-72 calls): is_stable 11.7 /
#: 16.7 -> 10.0 / 15.8 ms, eigenvalues 66 / 90 -> 52 / 74 ms, critical 106 /
#: 127 -> 99 / 130 ms; the 10^6-point critical sweep with gzip (10 calls) 242 / 257 ->
#: 221 / 242 ms. Two were as fast when each chunk took longer (e5ec784).
#: Each chunk in flight holds its outputs (eigenvalues: 4 MB a 65536 points).
IN_FLIGHT_PER_DEVICE = 4

#: Environment variable: the threads of XLA's CPU thread pool in a process
#: where squealjax starts JAX's CPU backend itself (:func:`start_backend`;
#: Dask workers do, and :func:`squealjax.sweep.distributed.worker_env` sets 1
#: for single-threaded workers).
THREADS_ENV = "SQUEALJAX_XLA_THREADS"

__all__ = [
    "ENV", "IN_FLIGHT_PER_DEVICE", "MAX_DEFAULT_DEVICES", "POOL_THREAD_NAME", "THREADS_ENV", "VECTOR_WIDTH_OPTION", "WIDE_VECTOR_BITS",
    "compiler_options", "compute_devices", "configure", "requested_threads", "start_backend", "usable_cores",
]


#: Default device count at most: each device compiles every kernel it runs
#: once more (~1 s for the critical search), and on one device two chunks
#: in flight already run side by side (1.75x of one core for the critical
#: search on 2 cores), so more devices buy less than they cost to compile.
MAX_DEFAULT_DEVICES = 4


def _cgroup_cpus() -> int | None:
    """CPUs a cgroup-v2 quota grants (``cpu.max``, e.g. a container's ``--cpus``), or None."""
    try:
        quota, period = open("/sys/fs/cgroup/cpu.max").read().split()[:2]
    except (OSError, ValueError):
        return None
    if quota == "max":
        return None
    try:
        return max(1, math.ceil(int(quota) / int(period)))
    except (ValueError, ZeroDivisionError):
        return None


def usable_cores() -> int:
    """Cores this process may run on: its CPU affinity (e.g. under ``taskset``),
    at most what a cgroup CPU quota grants."""
    try:
        cores = max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        cores = max(1, os.cpu_count() or 1)
    quota = _cgroup_cpus()
    return min(cores, quota) if quota else cores


def _positive_count(name: str, what: str) -> int | None:
    """The positive integer in environment variable ``name``, None if it is
    unset; a SquealjaxError saying what to set (``what``: its meaning) if it
    is anything else."""
    raw = os.environ.get(name, "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise SquealjaxError(f"{name}={raw!r} is not a positive integer; set it to {what}")
    return n


def requested_devices() -> int | None:
    """The device count asked for by :data:`ENV`, or None if it is unset."""
    return _positive_count(ENV, f"the number of CPU devices (e.g. {ENV}=1 for a single device), "
                                "or unset it for one per core")


def requested_threads() -> int | None:
    """The thread count asked for by :data:`THREADS_ENV`, or None if it is unset."""
    return _positive_count(THREADS_ENV, f"the threads of XLA's CPU thread pool (e.g. {THREADS_ENV}=1 for a "
                                        "worker process that is to use one core), or unset it")


#: The name XLA's CPU thread pool gives its threads (``/proc/self/task/*/comm``).
POOL_THREAD_NAME = "tf_XLAEigen"


def _pool_threads() -> int | None:
    """The threads of XLA's CPU pool in this process, by name; None where
    threads cannot be listed (not Linux)."""
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return None
    count = 0
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                count += f.read().strip() == POOL_THREAD_NAME
        except OSError:  # a thread that has ended since
            pass
    return count


def _backend_running() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # noqa: BLE001  (a JAX without it: its pool's threads tell)
        return bool(_pool_threads())


def _new_threads_back(before: set[str], cores: list[int]) -> None:
    """Give every thread not in ``before`` the affinity ``cores``, until no
    new one turns up (a narrowed thread may have started another meanwhile)."""
    done: set[str] = set()
    while True:
        try:
            new = set(os.listdir("/proc/self/task")) - before - done
        except OSError:
            return
        if not new:
            return
        for tid in new:
            try:
                os.sched_setaffinity(int(tid), cores)
            except OSError:  # a thread that has ended since
                pass
        done |= new


def start_backend(threads: int | None = None) -> bool:
    """Start JAX's CPU backend now, with ``threads`` threads in XLA's CPU
    thread pool (default: :func:`requested_threads`; None there too: as
    JAX would start it).

    XLA sizes that pool, and the number of parallel tasks it splits each
    compiled loop into, by the CPU affinity of the thread that starts the
    backend, but gives the pool at least a thread per CPU device (measured:
    with the affinity narrowed to one core, 1, 2, 3 and 4 devices got 1, 2,
    3 and 4 pool threads); its own flags for it
    (``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false
    intra_op_parallelism_threads=1``) change neither in jaxlib 0.10 (checked:
    2 pool threads and loops split in two on 2 cores either way). So the
    calling thread's affinity is narrowed to ``threads`` of its cores while
    the backend starts, and then given back, to it and to every thread
    started meanwhile (the pool's among them): the process may still run on
    every core. Measured on 2 cores, two single-device processes side by
    side (Dask workers): critical speeds 80.5 -> 74.0 ms, eigenvalues 42.0
    -> 38.7 ms a call of 2^20 points each, as fast as two processes pinned
    to a core each (73.9 / 38.8 ms).

    Returns True where the backend was started so and its pool has
    ``threads`` threads, or all the cores there are where ``threads`` is
    more; False where it was not started so (no thread count asked for, the
    backend already running, e.g. after some JAX computation, no CPU
    affinity to narrow: not Linux) or the pool came out larger (more CPU
    devices than ``threads``: ``SQUEALJAX_CPU_DEVICES``).
    """
    if threads is None:
        threads = requested_threads()
    if threads is None or _backend_running():
        return False
    try:
        cores = sorted(os.sched_getaffinity(0))
        before = set(os.listdir("/proc/self/task"))
    except (AttributeError, OSError):  # not Linux
        return False
    narrowed = cores[: min(threads, len(cores))]
    if len(narrowed) < len(cores):
        os.sched_setaffinity(0, narrowed)
    try:
        jax.devices()
    finally:
        if len(narrowed) < len(cores):
            try:
                os.sched_setaffinity(0, cores)
            finally:
                # threads started meanwhile (XLA's pool, JAX's) inherited the narrowed affinity
                _new_threads_back(before, cores)
    pool = _pool_threads()
    return pool is None or pool <= len(narrowed)


def configure() -> int | None:
    """Ask JAX for one CPU device per usable core, unless the caller chose.

    Returns the count set, or None where nothing was changed (the caller's
    own setting, or JAX's backends already running)."""
    n = requested_devices()
    if n is None:
        if getattr(jax.config, "jax_num_cpu_devices", -1) != -1:
            return None
        if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
            return None
        n = min(usable_cores(), MAX_DEFAULT_DEVICES)
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # backends already started: keep what exists
        return None
    except AttributeError:  # a JAX without the option: one device
        return None
    return n


#: XLA's CPU compiler option for the vector width it prefers, in bits (the
#: flag ``--xla_cpu_prefer_vector_width`` in ``XLA_FLAGS``).
VECTOR_WIDTH_OPTION = "xla_cpu_prefer_vector_width"
#: What :func:`compiler_options` asks for on AVX-512 CPUs. LLVM's default
#: for these CPUs is 256 bits (four doubles, to spare the clock that 512-bit
#: instructions may cost), and the kernels here are long arithmetic loops
#: that gain from eight: measured on one pinned core of the project's 2-core
#: Xeon, tier-1 classification 7.7e7 -> 1.0e8 points/s, critical speeds
#: 497 -> 391 ns a point, eigenvalues 8.7e6 -> 9.2e6 points/s, every result
#: bit for bit the same (each point's arithmetic does not depend on how many
#: points one instruction holds; ``tests/test_devices.py`` checks it).
WIDE_VECTOR_BITS = 512
#: The first jaxlib known to take :data:`VECTOR_WIDTH_OPTION` (checked on
#: 0.10.2); older ones get no option.
VECTOR_WIDTH_SINCE = (0, 10)


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return " avx512f" in line
    except OSError:
        pass
    return False


def _jaxlib_version() -> tuple[int, ...]:
    try:
        import jaxlib

        return tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    except (ImportError, AttributeError, ValueError):
        return (0,)


_OPTIONS: dict | None = None


def compiler_options() -> dict:
    """XLA compile options for squealjax's kernels
    (:func:`squealjax.kernels.batching.compiled` passes them to ``jax.jit``):
    512-bit vectors on AVX-512 CPUs (see :data:`WIDE_VECTOR_BITS`) with a
    jaxlib of at least :data:`VECTOR_WIDTH_SINCE`, unless ``XLA_FLAGS``
    sets a width (``XLA_FLAGS=--xla_cpu_prefer_vector_width=256`` keeps
    LLVM's default). Per compilation, not process-wide: the user's own JAX
    code, and processes started from this one, compile as they would
    without squealjax."""
    global _OPTIONS
    if _OPTIONS is None:
        wide = (_has_avx512() and _jaxlib_version() >= VECTOR_WIDTH_SINCE
                and VECTOR_WIDTH_OPTION not in os.environ.get("XLA_FLAGS", ""))
        _OPTIONS = {VECTOR_WIDTH_OPTION: WIDE_VECTOR_BITS} if wide else {}
    return dict(_OPTIONS)


def compute_devices() -> list:
    """The devices chunks are dealt out to: the default backend's local devices."""
    return jax.local_devices()
