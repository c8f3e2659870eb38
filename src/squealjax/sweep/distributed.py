"""Run a sweep on a Dask cluster: chunks are tasks, this process is the only writer.

``squealjax sweep SPEC -o OUT.h5 --scheduler tcp://HOST:8786`` sends the chunks
to an existing Dask cluster; ``--workers N`` starts a local cluster of N worker
processes (loopback only) for the duration of the sweep. Without either flag the
sweep runs in process (:func:`squealjax.sweep.run.run_sweep`) and Dask is never
imported.

What crosses the wire is plain data only. A task is
``compute_task(spec_text, source, digest, chunk_index)``: the worker parses the
sweep file's TOML text itself (:func:`~squealjax.sweep.spec.parse_spec`,
cached per worker), checks that it gets the launcher's digest (same squealjax,
same model definitions), builds the chunk's points
(:func:`~squealjax.sweep.grid.chunk_points` of
:func:`~squealjax.sweep.grid.chunk_at`) and runs
:func:`~squealjax.sweep.run.compute_chunk` on them, exactly as the in-process
run does; it returns ``(chunk_index, {dataset path: numpy array})``. No jitted
function, Model object or HDF5 handle is pickled; the function itself travels
by reference (workers import ``squealjax``).

The launcher keeps at most ``max_in_flight`` tasks submitted (default twice the
cluster's worker threads), takes their results in whatever order they finish
and writes each one with the same :class:`~squealjax.io.hdf5.ResultWriter` as
the in-process run (data flushed before its ``chunk_done`` flag), so the file
layout, the completion bookkeeping and ``--resume`` are the same, and the
launcher's memory is bounded by ``max_in_flight`` chunks whatever the sweep's
size. A worker that dies mid-task costs nothing: the scheduler runs its tasks
again elsewhere (a task that kills ``distributed.scheduler.allowed-failures``
workers, default 3, is given up as a likely out-of-memory crash), and every
chunk is a pure function of the spec, so the file is identical.

Workers are processes started with ``spawn`` (never forked from a process that
has imported JAX), one thread each, with XLA's CPU thread pool limited to one
thread (:func:`worker_env` asks for it, the worker's first task starts JAX's
backend so: :func:`squealjax.devices.start_backend`), and they share JAX's persistent compilation
cache (``$SQUEALJAX_COMPILATION_CACHE``, default ``~/.cache/squealjax/jax``),
so each kernel shape compiles once per cache, not once per worker.

See docs/distributed.md for starting schedulers and workers by hand, on
SLURM/PBS and on Kubernetes.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from squealjax import compilation_cache, devices
from squealjax.errors import ResultFileError, SquealjaxError, UnknownModelError
from squealjax.io.hdf5 import ResultWriter
from squealjax.sweep import grid
from squealjax.sweep.spec import SweepSpec

INSTALL_HINT = "pip install 'squealjax[distributed]'"
DEFAULT_CONNECT_TIMEOUT = 5.0  # seconds to reach a scheduler before giving up
CACHE_ENV = compilation_cache.CACHE_ENV  # "off" disables the persistent cache on workers


def _import_distributed():
    """``distributed``, or a SquealjaxError that says how to install it."""
    try:
        import distributed
    except ImportError as exc:
        raise SquealjaxError(
            f"--scheduler and --workers run the sweep on a Dask cluster, which needs dask[distributed] "
            f"({exc}); install it with {INSTALL_HINT}"
        ) from None
    return distributed


# ---------------------------------------------------------------------------
# worker side: plain data in, plain numpy arrays out


def worker_env(cache_dir: str | None = None, *, single_thread: bool = True) -> dict[str, str]:
    """Environment for squealjax worker processes (``LocalCluster(env=...)``).

    Unless ``single_thread`` is False, ``SQUEALJAX_XLA_THREADS=1`` limits
    XLA's CPU thread pool to one thread (one worker = one core: the worker's
    first task starts JAX's backend so, :func:`squealjax.devices.start_backend`)
    and ``OMP/OPENBLAS/MKL_NUM_THREADS=1`` the BLAS libraries';
    ``SQUEALJAX_CPU_DEVICES=1`` gives each worker one CPU device (Dask's
    workers and threads already use the cores; see :mod:`squealjax.devices`);
    ``SQUEALJAX_COMPILATION_CACHE`` points every worker at the same
    persistent compilation cache.
    """
    env: dict[str, str] = {}
    cache = cache_dir if cache_dir is not None else compilation_cache.cache_dir()
    env[CACHE_ENV] = cache if cache is not None else "off"
    env[devices.ENV] = "1"
    if single_thread:
        env[devices.THREADS_ENV] = "1"
        for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[name] = "1"
    return env


_SETUP_DONE = False
_SETUP_LOCK = threading.Lock()  # a worker of several threads starts tasks at once


def _worker_setup() -> None:
    """Once per worker process, before anything runs: start JAX's CPU
    backend with the thread pool ``SQUEALJAX_XLA_THREADS`` asks for (where
    set: :func:`worker_env`), and point JAX at the shared persistent
    compilation cache (unless the worker was configured otherwise)."""
    global _SETUP_DONE
    with _SETUP_LOCK:
        if _SETUP_DONE:
            return
        threads = devices.requested_threads()
        if threads is not None and not devices.start_backend(threads):
            logging.getLogger(__name__).warning(
                "%s=%d has no effect on this worker (pid %d): JAX's CPU backend was already running (started "
                "by a preload module?), it has more CPU devices than that (set %s=1), or this platform has no "
                "CPU affinity; XLA's thread pool keeps its size", devices.THREADS_ENV, threads, os.getpid(),
                devices.ENV)
        compilation_cache.enable()
        _SETUP_DONE = True


def _model_missing(spec_text: str) -> bool:
    import tomllib

    from squealjax.models import model

    try:
        name = tomllib.loads(spec_text).get("model")
        model(name)
    except UnknownModelError:
        return True
    except Exception:
        return False
    return False


@functools.lru_cache(maxsize=8)
def _worker_spec(spec_text: str, source: str, digest: str):
    """The parsed spec and its Options, once per worker and sweep."""
    from squealjax.sweep.run import options_for
    from squealjax.sweep.spec import parse_spec

    try:
        spec = parse_spec(spec_text, source=source)
    except SquealjaxError as exc:
        if _model_missing(spec_text):
            raise SquealjaxError(
                f"on Dask worker (pid {os.getpid()}): {exc}. A model registered with squealjax.register in the "
                "launcher must be registered on every worker too: put it in a module and start the workers with "
                "`dask worker ... --preload that_module` (docs/distributed.md)"
            ) from None
        raise
    if spec.digest != digest:
        raise SquealjaxError(
            f"on Dask worker (pid {os.getpid()}): {source} parses to digest {spec.digest[:12]}..., the launcher's "
            f"is {digest[:12]}...: the worker runs another squealjax version or other model definitions; "
            "install the same squealjax (and preload the same model modules) on every worker"
        )
    return spec, options_for(spec)


def compute_task(spec_text: str, source: str, digest: str, index: int) -> tuple[int, dict[str, np.ndarray]]:
    """One chunk on a worker: ``(index, {dataset path: array of the chunk's shape})``.

    Takes plain data only (the sweep file's text, its source name and digest,
    the chunk's index) and returns plain numpy arrays.
    """
    from squealjax.sweep.run import compute_chunk

    _worker_setup()
    spec, opts = _worker_spec(spec_text, source, digest)
    chunk = grid.chunk_at(spec.shape, spec.chunk_size, int(index))
    arrays = compute_chunk(spec, opts, grid.chunk_points(spec, chunk), chunk.shape)
    return int(index), {name: np.ascontiguousarray(a) for name, a in arrays.items()}


def calibrate_task(spec_text: str, source: str, digest: str) -> tuple[float, float]:
    """``plan`` on a worker: ``(compile_seconds, seconds_per_point)`` of the first chunk."""
    from squealjax.sweep.run import compute_chunk

    _worker_setup()
    spec, opts = _worker_spec(spec_text, source, digest)
    chunk = grid.chunk_at(spec.shape, spec.chunk_size, 0)
    values = grid.chunk_points(spec, chunk)
    t0 = time.perf_counter()
    compute_chunk(spec, opts, values, chunk.shape)
    t1 = time.perf_counter()
    compute_chunk(spec, opts, values, chunk.shape)
    t2 = time.perf_counter()
    return max(0.0, (t1 - t0) - (t2 - t1)), (t2 - t1) / opts.chunk_size


# ---------------------------------------------------------------------------
# launcher side


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _check_cluster_args(scheduler: str | None, workers: int | None) -> None:
    if scheduler is not None and workers is not None:
        raise SquealjaxError(
            "--scheduler (an existing Dask cluster) and --workers (a local one started for this sweep) "
            "contradict each other: give one of them"
        )
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise SquealjaxError(f"--workers must be an integer >= 1, got {workers!r}")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise SquealjaxError(f"--scheduler must be an address such as tcp://HOST:8786, got {scheduler!r}")


@contextlib.contextmanager
def cluster_client(
    scheduler: str | None = None,
    workers: int | None = None,
    *,
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
    threads_per_worker: int = 1,
    preload: Sequence[str] = (),
) -> Iterator[object]:
    """A ``distributed.Client`` of the cluster at ``scheduler``, or of a local
    cluster of ``workers`` processes (127.0.0.1 only, no dashboard) that is
    shut down on exit. ``preload``: modules the local workers import when they
    start (e.g. one that registers a user-defined model); the workers of an
    existing cluster get theirs from ``dask worker --preload``.

    Raises:
        SquealjaxError: dask missing, both or neither given, the scheduler not
            reachable within ``connect_timeout`` seconds, local workers that
            cannot start.
    """
    _check_cluster_args(scheduler, workers)
    if scheduler is None and workers is None:
        raise SquealjaxError("a distributed sweep needs --scheduler ADDRESS or --workers N")
    distributed = _import_distributed()
    import dask

    cluster = None
    if workers is not None:
        if dask.config.get("distributed.worker.multiprocessing-method") == "fork":
            # never fork a process that has imported JAX
            dask.config.set({"distributed.worker.multiprocessing-method": "spawn"})
        try:
            cluster = distributed.LocalCluster(
                n_workers=workers, threads_per_worker=threads_per_worker, processes=True,
                host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                # no dashboard, and its HTTP endpoint on a random loopback port (not 8787)
                scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                silence_logs=logging.ERROR, env=worker_env(single_thread=threads_per_worker == 1),
                preload=list(preload) or None,
            )
            client = distributed.Client(cluster, set_as_default=False, timeout=max(connect_timeout, 30.0))
        except Exception as exc:
            if cluster is not None:
                cluster.close()
            raise SquealjaxError(
                f"could not start {workers} local Dask worker processes: {type(exc).__name__}: {_one_line(exc)}. "
                "(From a Python script, call run_sweep(..., workers=N) under `if __name__ == \"__main__\":`, "
                "since the workers are spawned processes that import the main module.)"
            ) from None
    else:
        address = scheduler.strip()
        try:
            client = distributed.Client(address, timeout=connect_timeout, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SquealjaxError(
                f"cannot reach the Dask scheduler at {address} within {connect_timeout:g} s ({_one_line(exc)}); "
                "check the address (tcp://HOST:8786) or start one with `dask scheduler` (docs/distributed.md)"
            ) from None
    try:
        yield client
    finally:
        with contextlib.suppress(Exception):
            client.close(timeout=10)
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close(timeout=10)


def _threads(client) -> int:
    try:
        return int(sum(client.nthreads().values()))
    except Exception:  # a scheduler that went away shows up as a failed task
        return 0


def run_sweep_distributed(
    spec: SweepSpec,
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    progress: Callable[[object], None] | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
    max_in_flight: int | None = None,
    preload: Sequence[str] = (),
    client=None,
) -> Path:
    """:func:`~squealjax.sweep.run.run_sweep` with the chunks computed on a Dask cluster.

    Args:
        spec: a parsed sweep; its TOML text (``spec.text``) is what the workers get.
        out, resume, force, progress: as for ``run_sweep`` (same file, same bookkeeping).
        scheduler: address of an existing scheduler, e.g. ``tcp://10.0.0.5:8786``.
        workers: start a local cluster of this many worker processes instead.
        connect_timeout: seconds to reach ``scheduler`` before a clear error.
        max_in_flight: most tasks submitted at once (default: twice the
            cluster's worker threads, at least 2); bounds the launcher's memory
            to that many chunks.
        preload: modules a local cluster's workers import at start (a module
            that registers a user-defined model).
        client: an existing ``distributed.Client`` to use instead of
            ``scheduler``/``workers`` (not closed here).

    Raises:
        as ``run_sweep``, and SquealjaxError for a cluster that cannot be
        reached or a chunk that failed (the file keeps what was written).
    """
    from squealjax.sweep.run import _branch_order, layout_for

    out = Path(out)
    if resume and force:
        raise SquealjaxError("--resume and --force contradict each other: choose one")
    if client is None:
        _check_cluster_args(scheduler, workers)
        _import_distributed()
    if not spec.text.strip():
        raise SquealjaxError(
            "a distributed sweep sends the sweep file's TOML text to the workers, and this spec has none; "
            "make it with squealjax.sweep.load_spec or parse_spec"
        )
    if max_in_flight is not None and (isinstance(max_in_flight, bool) or int(max_in_flight) < 1):
        raise SquealjaxError(f"max_in_flight must be an integer >= 1, got {max_in_flight!r}")
    writer: ResultWriter | None = None
    if resume:
        writer = ResultWriter.resume(out, spec.digest)  # a missing file or another spec fails here
    else:
        grid.check_grid(spec)  # a derived value out of range fails before any cluster or file
        if out.exists() and not force:
            raise ResultFileError(
                f"{out} already exists; pass --resume to finish it, --force to replace it, or choose another -o"
            )
    try:
        needed = writer is None or not writer.chunk_done.all()
        with contextlib.ExitStack() as stack:
            if needed and client is None:
                client = stack.enter_context(cluster_client(scheduler, workers, connect_timeout=connect_timeout,
                                                                    preload=preload))
            if writer is None:
                writer = ResultWriter.create(out, layout_for(spec), force=force)
            if needed:
                _drive(client, spec, writer, out, progress, max_in_flight)
        if writer.chunk_done.all() and "eigenvalues" in spec.outputs and len(spec.axes) == 1:
            writer.write_whole("branch_order", _branch_order(writer, spec))
        writer.finish()
    finally:
        if writer is not None:
            writer.close()
    return out


def _drive(client, spec: SweepSpec, writer: ResultWriter, out: Path, progress, max_in_flight) -> None:
    """Submit the chunks not yet done, at most ``limit`` at a time; write each result as it arrives."""
    from squealjax.sweep.run import Progress, SweepInterrupted

    distributed = _import_distributed()
    n_chunks = writer.n_chunks
    sizes = [c.size for c in grid.iter_chunks(spec.shape, spec.chunk_size)]
    todo = iter([i for i in range(n_chunks) if not writer.chunk_done[i]])
    done_points = sum(s for s, d in zip(sizes, writer.chunk_done) if d)
    done_chunks = int(writer.chunk_done.sum())
    token = uuid.uuid4().hex[:8]
    args = (spec.text, str(spec.source), spec.digest)

    def limit() -> int:
        return int(max_in_flight) if max_in_flight is not None else max(2, 2 * _threads(client))

    current_limit = limit()
    checked = time.monotonic()
    pending = distributed.as_completed(loop=client.loop, with_results=True)
    in_flight = 0

    def submit_more() -> None:
        nonlocal in_flight
        while in_flight < current_limit:
            index = next(todo, None)
            if index is None:
                return
            pending.add(client.submit(compute_task, *args, index, key=f"squealjax-chunk-{index}-{token}", pure=False))
            in_flight += 1

    try:
        submit_more()
        for future, result in pending:
            if isinstance(result, BaseException):  # cancelled (lost scheduler): as_completed yields, not raises
                raise result
            index, arrays = result
            in_flight -= 1
            writer.write(index, arrays)
            del arrays, result, future
            done_points += sizes[index]
            done_chunks += 1
            if progress:
                progress(Progress(done_points, spec.size, done_chunks, n_chunks))
            if max_in_flight is None and time.monotonic() - checked > 5.0:  # workers may come and go
                current_limit, checked = limit(), time.monotonic()
            submit_more()
    except KeyboardInterrupt:
        raise SweepInterrupted(
            f"interrupted: {done_chunks} of {n_chunks} chunks are in {out}; "
            "finish it with the same command and --resume"
        ) from None
    except distributed.KilledWorker as exc:
        raise SquealjaxError(
            f"a chunk was given up after it killed several Dask workers ({_one_line(exc)}); the workers probably ran out of "
            f"memory: lower chunk_size or give workers more memory; {done_chunks} of {n_chunks} chunks are in "
            f"{out}, finish it with --resume"
        ) from None
    except (distributed.client.FutureCancelledError, OSError, TimeoutError) as exc:
        if isinstance(exc, ResultFileError):
            raise
        raise SquealjaxError(
            f"lost the Dask cluster ({type(exc).__name__}: {_one_line(exc)}); {done_chunks} of {n_chunks} chunks are in "
            f"{out}, finish it with --resume"
        ) from None
    finally:
        with contextlib.suppress(Exception):
            futures = list(pending.futures)
            if futures:
                client.cancel(futures)


# ---------------------------------------------------------------------------
# plan


@dataclass(frozen=True)
class ClusterPlan:
    """``plan`` for a sweep on a cluster: the in-process :class:`~squealjax.sweep.run.Plan`
    sizes, the tasks, the cluster, and a time estimate for its worker threads."""

    plan: object  # squealjax.sweep.run.Plan (its timing fields: one worker thread)
    tasks: int
    cluster: str | None  # None: in process
    workers: int
    threads: int
    calibrated_on: str  # "this process", "a worker", or "" (no calibration)

    @property
    def parallel(self) -> int:
        return max(1, self.threads)

    @property
    def estimated_seconds(self) -> float | None:
        t = self.plan.estimated_seconds
        return None if t is None else t / self.parallel

    def as_dict(self) -> dict[str, object]:
        return {**self.plan.as_dict(), "tasks": self.tasks, "cluster": self.cluster, "workers": self.workers,
                "threads": self.threads, "calibrated_on": self.calibrated_on,
                "estimated_seconds": self.estimated_seconds}


def plan_distributed(
    spec: SweepSpec,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    calibrate: bool = True,
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
) -> ClusterPlan:
    """Size a sweep for a cluster. With ``scheduler``, connects (a clear error
    within ``connect_timeout`` if it cannot), counts its workers and threads and
    calibrates on a worker; with ``workers``, no cluster is started: the time
    is this process's calibration spread over ``min(workers, cores)`` workers."""
    from squealjax.sweep.run import Plan, plan

    _check_cluster_args(scheduler, workers)
    _import_distributed()
    if workers is not None:
        p = plan(spec, calibrate=calibrate)
        cores = os.cpu_count() or 1
        return ClusterPlan(p, p.chunks, f"local: {workers} worker processes x 1 thread (started by `sweep`)",
                           workers, min(workers, cores), "this process" if calibrate else "")
    base = plan(spec, calibrate=False)
    with cluster_client(scheduler, connect_timeout=connect_timeout) as client:
        nthreads = client.nthreads()
        n_workers, threads = len(nthreads), int(sum(nthreads.values()))
        calibrated_on = ""
        if calibrate and n_workers:
            fut = client.submit(calibrate_task, spec.text, str(spec.source), spec.digest, pure=False)
            compile_s, per_point = fut.result(timeout=600)
            base = Plan(base.points, base.chunks, base.chunk_size, base.bytes_uncompressed, compile_s, per_point)
            calibrated_on = "a worker"
    return ClusterPlan(base, base.chunks, scheduler.strip(), n_workers, threads, calibrated_on)


def describe_tasks(p: ClusterPlan) -> str:
    """One line for ``plan``: the tasks and the cluster."""
    if p.cluster is None:
        return f"{p.tasks:,} chunks in this process (no cluster)"
    where = p.cluster if p.cluster.startswith("local") else f"{p.cluster} ({p.workers} workers, {p.threads} threads)"
    return f"{p.tasks:,} Dask tasks (one per chunk) on {where}"


__all__ = [
    "CACHE_ENV",
    "ClusterPlan",
    "DEFAULT_CONNECT_TIMEOUT",
    "calibrate_task",
    "cluster_client",
    "compute_task",
    "describe_tasks",
    "plan_distributed",
    "run_sweep_distributed",
    "worker_env",
]
