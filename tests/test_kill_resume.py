"""A real sweep process killed mid-run (SIGKILL, SIGINT) leaves a readable
file that --resume completes with results identical to an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from squealjax.io.hdf5 import load
from squealjax.sweep.run import run_sweep
from squealjax.sweep.spec import parse_spec

# Many small chunks, eigenvalue method: slow enough to be caught mid-run.
SPEC = """
model = "vonwagner"
method = "eigenvalues"
chunk_size = 32
outputs = ["critical", "growth_rate"]
[axes]
k = { start = 2e6, stop = 2e7, num = 2400, scale = "log" }
[critical]
over = "Omega"
lo = 1e-2
hi = 1e4
scan_points = 48
"""


def _cli(*args):
    return [sys.executable, "-m", "squealjax.cli", *args]


def _wait_for_partial(path, proc, timeout=240.0):
    """Poll the file until some, but not all, chunks are done."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            pytest.fail(f"sweep ended before it could be interrupted (rc={proc.returncode})")
        if path.exists():
            try:
                frac = load(path).done.mean()
            except Exception:  # the file is being created
                frac = 0.0
            if 0.05 < frac < 0.7:
                return frac
        time.sleep(0.05)
    pytest.fail("sweep made no progress")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    spec = parse_spec(SPEC)
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    run_sweep(spec, path)
    return load(path)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["kill-9", "ctrl-c"])
def test_interrupted_sweep_resumes_identically(tmp_path, reference, sig):
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    out = tmp_path / "out.h5"
    proc = subprocess.Popen(_cli("sweep", str(spec_path), "-o", str(out), "--quiet"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_partial(out, proc)
    os.kill(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    if sig == signal.SIGINT:
        assert proc.returncode == 130, err
        assert "--resume" in err
    else:
        assert proc.returncode == -signal.SIGKILL

    partial = load(out)  # opens, and says which points are done
    assert not partial.complete
    assert 0 < partial.done.mean() < 1
    done = partial.done
    np.testing.assert_array_equal(partial.maps["critical"][done], reference.maps["critical"][done])
    assert np.all(partial.maps["status"][~done] == -1)

    again = subprocess.run(_cli("sweep", str(spec_path), "-o", str(out)), capture_output=True, text=True)
    assert again.returncode == 1 and "already exists" in again.stderr  # never overwritten silently

    resumed = subprocess.run(_cli("sweep", str(spec_path), "-o", str(out), "--resume", "--quiet"),
                             capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    final = load(out)
    assert final.complete and final.done.all()
    for name in ("critical", "status", "changes", "growth_rate"):
        np.testing.assert_array_equal(final.maps[name], reference.maps[name])
