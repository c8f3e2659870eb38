"""A real sweep process killed mid-run (SIGKILL, SIGINT, SIGTERM) leaves a readable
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


#: Runs the command line as a terminal's foreground process has Ctrl-C:
#: SIGINT neither blocked nor ignored, then exec (same pid). Both are
#: inherited through fork and exec, and a test process can have them from
#: something else the suite ran (the ctrl-c case failed twice in full runs,
#: never alone, with the sweep running to its end: rc 0); Python turns
#: SIGINT into KeyboardInterrupt only where it starts with the default.
_AS_IN_A_TERMINAL = (
    "import os, signal, sys; signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT}); "
    "signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.executable, [sys.executable, '-m', 'squealjax.cli', *sys.argv[1:]])"
)


def _foreground_cli(*args):
    return [sys.executable, "-c", _AS_IN_A_TERMINAL, *args]


def _signal_state(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            return " ".join(line.strip() for line in f if line.startswith(("SigBlk", "SigIgn", "SigCgt")))
    except OSError:
        return "?"


def _stop_when_partial(path, proc, timeout=240.0):
    """Poll the file until some, but not all, chunks are done, and return with
    the sweep stopped (SIGSTOP) there: after compiling, the whole sweep takes
    about as long as reading the file, so a running sweep could finish between
    the check and the signal. Returns the fraction done and the child's signal
    masks (for the message should the Ctrl-C go unheard)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            pytest.fail(f"sweep ended before it could be interrupted (rc={proc.returncode})")
        if path.exists():
            os.kill(proc.pid, signal.SIGSTOP)
            try:
                frac = load(path).done.mean()
            except Exception:  # the file is being created
                frac = 0.0
            if 0.05 < frac < 0.7:
                return frac, _signal_state(proc.pid)
            os.kill(proc.pid, signal.SIGCONT)
        time.sleep(0.05)
    pytest.fail("sweep made no progress")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    spec = parse_spec(SPEC)
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    run_sweep(spec, path)
    return load(path)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT, signal.SIGTERM], ids=["kill-9", "ctrl-c", "sigterm"])
def test_interrupted_sweep_resumes_identically(tmp_path, reference, sig):
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    out = tmp_path / "out.h5"
    proc = subprocess.Popen(_foreground_cli("sweep", str(spec_path), "-o", str(out), "--quiet"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    frac, state = _stop_when_partial(out, proc)
    os.kill(proc.pid, sig)  # delivered (SIGINT: handled) once it runs again
    os.kill(proc.pid, signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    if sig in (signal.SIGINT, signal.SIGTERM):  # SIGTERM: a batch scheduler's or timeout's stop, the same message
        assert proc.returncode == 128 + sig, (err, f"stopped at {frac:.0%} done; child's signals: {state}")
        assert "interrupted:" in err and "--resume" in err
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
