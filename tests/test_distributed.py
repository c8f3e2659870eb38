"""Sweeps on a Dask cluster (``--scheduler`` / ``--workers``): a real LocalCluster
of two spawned worker processes on 127.0.0.1 gives result files identical,
point for point, to the in-process run, also when a worker or the launcher is
SIGKILLed mid-sweep; an unreachable scheduler is a clear error within seconds.

The cluster tests are skipped when dask[distributed] is not installed
(``pip install 'squealjax[distributed]'``); the install-hint test runs always.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from squealjax.cli import app
from squealjax.errors import SquealjaxError
from squealjax.io.hdf5 import load
from squealjax.sweep.run import run_sweep
from squealjax.sweep.spec import load_spec, parse_spec

HAVE_DASK = importlib.util.find_spec("distributed") is not None
needs_dask = pytest.mark.skipif(
    not HAVE_DASK, reason="dask[distributed] is not installed (pip install 'squealjax[distributed]')"
)

# 12 x 512 points in 96 chunks of 64 (about 25 ms each on one core), eigenvalue
# method, a derived parameter: long enough to kill something mid-sweep.
SPEC = """
model = "vonwagner"
method = "eigenvalues"
chunk_size = 64
outputs = ["critical", "growth_rate", "frequency"]
[axes]
mu = { start = 0.3, stop = 0.9, num = 12 }
k = { start = 2e6, stop = 2e7, num = 512, scale = "log" }
[derived]
N0 = "1800 / mu"
[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
scan_points = 48
"""
N_CHUNKS = 96
SMALL = SPEC.replace("num = 12", "num = 2")  # 16 chunks, the same compiled shape


def _datasets(path) -> dict[str, np.ndarray]:
    out = {}
    with h5py.File(path, "r", locking=False) as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[...]) if isinstance(obj, h5py.Dataset) else None)
    return out


def _assert_same_file(path, ref, *, attrs: bool = True) -> None:
    a, b = _datasets(path), _datasets(ref)
    assert sorted(a) == sorted(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    if attrs:
        with h5py.File(path, "r") as f, h5py.File(ref, "r") as g:
            assert dict(f.attrs) == dict(g.attrs)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    run_sweep(parse_spec(SPEC), path)
    return path


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Two spawned worker processes, one thread each, loopback only, sharing one
    persistent compilation cache; stopped at the end of the module."""
    if not HAVE_DASK:
        pytest.skip("dask[distributed] is not installed (pip install 'squealjax[distributed]')")
    import dask
    from distributed import Client, LocalCluster

    from squealjax.sweep.distributed import worker_env

    cache = tmp_path_factory.mktemp("jax-cache")
    assert dask.config.get("distributed.worker.multiprocessing-method") == "spawn"
    lc = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, scheduler_port=0, env=worker_env(str(cache)), silence_logs=50,
                      scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"})
    client = Client(lc, set_as_default=False, timeout=60)
    try:
        client.wait_for_workers(2, timeout=60)
        fresh = client.run(lambda: "jax" in sys.modules)  # spawned, not forked from this JAX process
        yield {"cluster": lc, "client": client, "address": lc.scheduler_address, "cache": cache,
               "fresh_workers_had_jax": fresh}
    finally:
        client.close(timeout=10)
        lc.close(timeout=10)


@needs_dask
def test_cluster_result_is_identical_to_in_process(cluster, reference, tmp_path):
    from squealjax.sweep.distributed import run_sweep_distributed

    assert "jax" in sys.modules and not any(cluster["fresh_workers_had_jax"].values())
    client = cluster["client"]
    assert cluster["address"].startswith("tcp://127.0.0.1:")
    seen = []

    def progress(p):  # the in-flight bound: the scheduler never holds the whole sweep
        if p.chunks_done % 8 == 1:
            seen.append(client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)))

    out = tmp_path / "dist.h5"
    run_sweep_distributed(parse_spec(SPEC), out, scheduler=cluster["address"], progress=progress)
    _assert_same_file(out, reference)
    res = load(out)
    assert res.complete and res.done.all()
    assert len(seen) == N_CHUNKS // 8 and max(seen) <= 2 * 4  # limit: 2 x 2 worker threads
    assert any(cluster["cache"].iterdir())  # workers share the persistent compilation cache
    import psutil

    for pid in [os.getpid(), *client.run(os.getpid).values()]:  # loopback only
        listening = [c.laddr.ip for c in psutil.Process(pid).net_connections("tcp") if c.status == "LISTEN"]
        assert listening and set(listening) == {"127.0.0.1"}, (pid, listening)


@needs_dask
def test_worker_killed_mid_sweep_costs_nothing(cluster, reference, tmp_path):
    from squealjax.sweep.distributed import run_sweep_distributed

    client = cluster["client"]
    pids = client.run(os.getpid)
    killed = {}

    def progress(p):
        # mid-sweep: kill a worker that is computing a chunk, at the first
        # progress report from the fifth chunk on that finds one busy (a
        # stalled launcher can see the chunks in flight at any one report done)
        if p.chunks_done >= 5 and not killed:
            busy = [w for w, keys in client.processing().items() if keys and w in pids]
            if busy:
                killed["pid"] = pids[busy[0]]
                os.kill(killed["pid"], signal.SIGKILL)

    out = tmp_path / "killed-worker.h5"
    run_sweep_distributed(parse_spec(SPEC), out, scheduler=cluster["address"], progress=progress)
    assert killed, "no progress report found a worker computing a chunk"
    _assert_same_file(out, reference)
    client.wait_for_workers(2, timeout=60)  # the nanny restarted it
    assert killed["pid"] not in client.run(os.getpid).values()


@needs_dask
def test_launcher_killed_then_resumed_against_the_same_cluster(cluster, reference, tmp_path):
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    out = tmp_path / "launcher.h5"
    cmd = [sys.executable, "-m", "squealjax.cli", "sweep", str(spec_path), "-o", str(out), "--quiet",
           "--scheduler", cluster["address"]]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # the launcher is stopped (SIGSTOP) while its file is read, and killed
        # from there: running, it could finish between the check and the kill
        t0 = time.monotonic()
        while True:
            if time.monotonic() - t0 > 240:
                pytest.fail("the sweep made no progress in 240 s")
            if proc.poll() is not None:
                pytest.fail(f"sweep ended before it could be killed (rc={proc.returncode}): {proc.stderr.read()}")
            if out.exists():
                os.kill(proc.pid, signal.SIGSTOP)
                try:
                    frac = load(out).done.mean()
                except Exception:  # being created, or stopped mid-write
                    frac = 0.0
                if 0.05 < frac < 1:
                    break
                os.kill(proc.pid, signal.SIGCONT)
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:  # a failure above: stopped or running, it goes
            proc.kill()
        proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    partial = load(out)
    assert not partial.complete and 0 < partial.done.mean() < 1
    done = partial.done
    ref = load(reference)
    np.testing.assert_array_equal(partial.maps["critical"][done], ref.maps["critical"][done])

    run_sweep(load_spec(spec_path), out, resume=True, scheduler=cluster["address"])  # what --resume runs
    assert load(out).complete
    _assert_same_file(out, reference, attrs=False)  # spec_source differs (a path, not "<string>")


@needs_dask
def test_unreachable_scheduler_is_a_clear_error_within_seconds(tmp_path, monkeypatch):
    import distributed

    from squealjax.sweep.distributed import DEFAULT_CONNECT_TIMEOUT

    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    out = tmp_path / "never.h5"
    timeouts = []  # what the client is asked to wait: the behaviour, not a wall-clock reading
    real_client = distributed.Client

    def client(*args, **kwargs):
        timeouts.append(kwargs.get("timeout"))
        return real_client(*args, **kwargs)

    monkeypatch.setattr(distributed, "Client", client)
    t0 = time.monotonic()
    res = CliRunner().invoke(app, ["sweep", str(spec_path), "-o", str(out), "--scheduler", "tcp://127.0.0.1:1"])
    elapsed = time.monotonic() - t0
    assert timeouts == [DEFAULT_CONNECT_TIMEOUT] == [5.0]
    assert res.exit_code == 1 and elapsed < 120  # a hang guard
    assert res.output.startswith("error: cannot reach the Dask scheduler at tcp://127.0.0.1:1 within 5 s")
    assert "Traceback" not in res.output
    assert not out.exists()  # nothing is created before the cluster answers


@needs_dask
def test_cli_workers_and_plan(cluster, reference, tmp_path):
    """``--workers 2`` starts (and stops) its own local cluster; ``plan`` reports the tasks."""
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    runner = CliRunner()
    res = runner.invoke(app, ["plan", str(spec_path), "--scheduler", cluster["address"], "--json"])
    assert res.exit_code == 0, res.output
    import json

    p = json.loads(res.output)
    assert p["tasks"] == N_CHUNKS and p["cluster"] == cluster["address"] and p["threads"] == 2
    assert p["calibrated_on"] == "a worker" and p["estimated_seconds"] > 0
    res = runner.invoke(app, ["plan", str(spec_path), "--no-calibrate"])
    assert res.exit_code == 0 and f"{N_CHUNKS} chunks, run in this process" in res.output

    small, ref = tmp_path / "small.toml", tmp_path / "small-ref.h5"
    small.write_text(SMALL)
    run_sweep(load_spec(small), ref)
    out = tmp_path / "local.h5"
    res = runner.invoke(app, ["sweep", str(small), "-o", str(out), "--workers", "2", "--quiet"])
    assert res.exit_code == 0, res.output
    _assert_same_file(out, ref)  # attributes too: same spec file
    res = runner.invoke(app, ["sweep", str(spec_path), "-o", str(out), "--workers", "2", "--scheduler", "x"])
    assert res.exit_code == 1 and "contradict" in res.output


def test_without_dask_the_flags_say_how_to_install_it(tmp_path, monkeypatch):
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    runner = CliRunner()
    for args in (["sweep", str(spec_path), "-o", str(tmp_path / "x.h5"), "--workers", "2"],
                 ["sweep", str(spec_path), "-o", str(tmp_path / "x.h5"), "--scheduler", "tcp://127.0.0.1:8786"],
                 ["plan", str(spec_path), "--workers", "2"]):
        res = runner.invoke(app, args)
        assert res.exit_code == 1, res.output
        assert "pip install 'squealjax[distributed]'" in res.output and "Traceback" not in res.output
    with pytest.raises(SquealjaxError, match="squealjax\\[distributed\\]"):
        run_sweep(parse_spec(SPEC), tmp_path / "y.h5", workers=2)
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "y.h5").exists()


TINY = """
model = "hoffmann"
method = "eigenvalues"
outputs = ["growth_rate"]
[axes]
mu = { start = 0.0, stop = 1.0, num = 8 }
"""


def test_in_process_run_never_imports_dask(tmp_path):
    code = ("import sys; from squealjax.sweep.run import run_sweep; from squealjax.sweep.spec import parse_spec; "
            "import squealjax.cli; "
            f"run_sweep(parse_spec({TINY!r}), {str(tmp_path / 'a.h5')!r}); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


@needs_dask
def test_a_model_registered_only_in_the_launcher_says_to_preload_it(cluster, tmp_path):
    import squealjax as sj
    from squealjax.sweep.distributed import run_sweep_distributed

    def matrices(p):
        m, k, mu = p["m"], p["k"], p["mu"]
        M = sj.matrix([[m, 0], [0, m]])
        D = sj.matrix([[0.1, 0], [0, 0.1]])
        K = sj.matrix([[2 * k, -k + mu * k], [-k, 2 * k]])
        return M, D, K

    sj.register(sj.Model(name="launcher-only", title="t", reference="r", ndof=2, matrices=matrices,
                         parameters=(sj.Parameter("m", "kg", 1.0, "mass", 0.0, lower_open=True),
                                     sj.Parameter("k", "N/m", 1e4, "stiffness", 0.0),
                                     sj.Parameter("mu", "-", 0.1, "friction", 0.0))))
    try:
        spec = parse_spec('model = "launcher-only"\noutputs = ["growth_rate"]\n[axes]\nmu = { start = 0, stop = 1, num = 4 }\n')
        with pytest.raises(SquealjaxError, match="unknown model 'launcher-only'.*--preload"):
            run_sweep_distributed(spec, tmp_path / "u.h5", scheduler=cluster["address"])
        assert not load(tmp_path / "u.h5").done.any()
    finally:
        sj.unregister("launcher-only")


@pytest.mark.parametrize("text", [SPEC, TINY, SPEC.replace("chunk_size = 64", "chunk_size = 4000")], ids=["64", "tiny", "4000"])
def test_no_storage_chunk_straddles_two_computation_chunks(tmp_path, text):
    """Each compressed HDF5 chunk is written once, whole: a killed launcher (or
    in-process writer) cannot leave one that fails to decode (rewriting shared
    storage chunks did, in most of 30 kills)."""
    from squealjax.io.hdf5 import ResultWriter
    from squealjax.sweep import grid
    from squealjax.sweep.run import layout_for

    spec = parse_spec(text)
    ResultWriter.create(tmp_path / "l.h5", layout_for(spec)).close()
    block = grid.chunk_at(spec.shape, spec.chunk_size, 0).shape
    with h5py.File(tmp_path / "l.h5", "r") as f:
        maps = [obj for obj in f.values() if isinstance(obj, h5py.Dataset) and obj.chunks]
        assert maps
        for ds in maps:
            for n, b, c in zip(spec.shape, block, ds.chunks):
                assert b == n or b % c == 0, (ds.name, block, ds.chunks)
