"""The command line turns JAX's persistent compilation cache on: a second
process running the same command loads its kernels from the cache instead of
compiling them. Checked by counting JAX's own cache events (no timing)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from squealjax import compilation_cache

SCRIPT = r"""
import json, sys
import jax.monitoring
events = {"hits": 0, "misses": 0, "compiles": 0}
def listen(event, **kw):
    if event == "/jax/compilation_cache/cache_hits":
        events["hits"] += 1
    elif event == "/jax/compilation_cache/cache_misses":
        events["misses"] += 1
def compiled(event, duration, **kw):
    if event == "/jax/core/compile/backend_compile_duration":
        events["compiles"] += 1
jax.monitoring.register_event_listener(listen)
jax.monitoring.register_event_duration_secs_listener(compiled)
from squealjax.cli import app
try:
    app(sys.argv[1:], standalone_mode=False)
finally:
    print("EVENTS " + json.dumps(events))
"""


CRITICAL = ("critical", "vonwagner", "--over", "Omega", "--lo", "1", "--hi", "100")


def _run(env, *args):
    # JAX's own cache folder, where the environment sets one, would be kept
    # by compilation_cache.enable and could hold this program already
    env = {k: v for k, v in env.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", SCRIPT, *args], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    line = [x for x in out.stdout.splitlines() if x.startswith("EVENTS ")][-1]
    return json.loads(line[len("EVENTS "):]), out.stdout


def test_second_cli_run_hits_the_cache(tmp_path):
    env = {**os.environ, compilation_cache.CACHE_ENV: str(tmp_path / "cache")}
    first, text = _run(env, *CRITICAL)
    assert "29.77" in text  # the paper's critical speed, rad/s
    assert first["misses"] > 0 and any((tmp_path / "cache").iterdir())
    second, _ = _run(env, *CRITICAL)
    assert second["hits"] >= first["misses"] and second["misses"] == 0


def test_cache_off_and_default_folder(monkeypatch, tmp_path):
    monkeypatch.setenv(compilation_cache.CACHE_ENV, "off")
    assert compilation_cache.cache_dir() is None
    monkeypatch.setenv(compilation_cache.CACHE_ENV, str(tmp_path / "c"))
    assert compilation_cache.cache_dir() == str(tmp_path / "c")
    monkeypatch.delenv(compilation_cache.CACHE_ENV)
    assert compilation_cache.cache_dir().endswith(os.path.join(".cache", "squealjax", "jax"))
    env = {**os.environ, compilation_cache.CACHE_ENV: "off"}
    # (eig compiles one program, the critical search several: the check is
    # the same, that what is compiled never meets the cache)
    events, text = _run(env, "eig", "vonwagner")
    assert "f (Hz)" in text, text
    assert events["compiles"] > 0 and events["hits"] == 0 and events["misses"] == 0
