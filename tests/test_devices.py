"""One CPU device per core (squealjax.devices) and chunks dealt out to them.

JAX fixes its device count when its backends start, once per process, so the
device counts are compared in subprocesses."""

import json
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import references as R
import squealjax as sj
from squealjax import devices
from squealjax.devices import ENV
from squealjax.sweep import run as sweep_run

# Writes results of several chunks (chunk_size 512 -> 6 chunks) and the
# devices each chunk ran on to an npz file.
SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np, jax
    import squealjax as sj
    from squealjax.kernels import batching
    seen, kernel = {}, [None]
    dispatch = batching.dispatch_chunk
    def recording(fn, batch, n, fixed, device=None):
        n, out = dispatch(fn, batch, n, fixed, device)
        seen.setdefault(kernel[-1], set()).add(next(iter(jax.tree_util.tree_leaves(out))).devices().pop().id)
        return n, out
    def naming(run):  # which kernel each chunk belongs to (a refined call's: its first kernel)
        def named(point_fn, *args, **kwargs):
            kernel.append(point_fn.__name__)
            try:
                return run(point_fn, *args, **kwargs)
            finally:
                kernel.pop()
        return named
    batching.dispatch_chunk = recording
    batching.evaluate, batching.evaluate_refined = naming(batching.evaluate), naming(batching.evaluate_refined)
    rng = np.random.default_rng(7)
    n = 3000
    p = dict(k=rng.uniform(1e6, 1e7, n), mu=rng.uniform(0.2, 0.8, n), N0=rng.uniform(1e3, 5e3, n))
    opts = sj.Options(chunk_size=512, stability_chunk_size=512)
    res = opts.critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    lam = opts.eigenvalues("vonwagner", Omega=rng.uniform(1.0, 100.0, n), **p)
    stable = opts.is_stable("vonwagner", Omega=rng.uniform(1.0, 100.0, n), **p)
    # LAPACK kernels stay on one device (two at once can deadlock jaxlib's thread pool)
    lapack = sj.Options(chunk_size=512, method="eigenvalues").is_stable("vonwagner", Omega=50.0, **p)
    assert (lapack == opts.is_stable("vonwagner", Omega=50.0, **p)).all()
    np.savez(sys.argv[1], value=res.value, status=res.status, changes=res.changes, lam=lam, stable=stable,
             devices=np.array(sorted((k, sorted(v)) for k, v in seen.items()), dtype=object),
             count=jax.device_count())
    """
)


def _run(env_value, tmp_path, name, extra=(), env_extra=None):
    out = tmp_path / f"{name}.npz"
    env = {**os.environ, ENV: env_value, **(env_extra or {})}
    # a timeout, so that a deadlock (see batching.evaluate's ``spread``) fails instead of hanging
    proc = subprocess.run([*extra, sys.executable, "-c", SCRIPT, str(out)], env=env, capture_output=True,
                          text=True, check=False, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = dict(np.load(out, allow_pickle=True))
    data["devices"] = {k: set(v) for k, v in data["devices"]}
    return data


def test_results_are_identical_on_one_and_two_devices(tmp_path):
    one = _run("1", tmp_path, "one")
    two = _run("2", tmp_path, "two")
    assert int(one["count"]) == 1 and int(two["count"]) == 2
    assert all(d == {0} for d in one["devices"].values())
    # chunks of every LAPACK-free kernel dealt out to both devices in turn ...
    for name in ("critical_point_hurwitz_h3", "fast_eigenvalues_checked", "hurwitz_class_refined"):
        assert two["devices"][name] == {0, 1}, name
    # ... and the LAPACK reference kernel kept on one
    assert two["devices"]["eigenvalue_indicator"] == {0}
    for key in ("value", "status", "changes", "lam", "stable"):
        np.testing.assert_array_equal(one[key], two[key], err_msg=key)  # bit for bit: same code, same CPU
    if devices._has_avx512() and devices._jaxlib_version() >= devices.VECTOR_WIDTH_SINCE:
        # LLVM's own vector width (256 bits) instead of squealjax's 512: how many
        # points one instruction holds changes no point's arithmetic. (One
        # device, against `one`: two would compile every spread kernel twice
        # more for a comparison that two == one above already extends.)
        narrow = _run("1", tmp_path, "narrow", env_extra={"XLA_FLAGS": f"--{devices.VECTOR_WIDTH_OPTION}=256"})
        for key in ("value", "status", "changes", "lam", "stable"):
            np.testing.assert_array_equal(narrow[key], one[key], err_msg=key)
    assert np.isfinite(one["value"]).sum() > 100  # the comparison covers real crossings


def test_single_chunk_stays_on_the_first_device(monkeypatch):
    used = []
    from squealjax.kernels import batching

    dispatch = batching.dispatch_chunk

    def recording(fn, batch, n, fixed, device=None):
        used.append(device)
        return dispatch(fn, batch, n, fixed, device)

    monkeypatch.setattr(batching, "dispatch_chunk", recording)
    sj.is_stable("vonwagner", k=np.linspace(1e6, 1e7, 100))
    # one chunk: no second device, so no second compilation; committed to the
    # first device, as the first of several chunks is (one compilation for both)
    assert used == [jax.devices()[0]]


SHARED_OUT = textwrap.dedent(
    """
    import json, numpy as np, jax
    import squealjax as sj
    from squealjax.devices import compute_devices
    from squealjax.kernels import batching
    used, dispatch = [], batching.dispatch_chunk
    def recording(fn, batch, n, fixed, device=None):
        used.append((str(device), n))
        return dispatch(fn, batch, n, fixed, device)
    batching.dispatch_chunk = recording
    n = batching.SPLIT_MIN + 100  # fits one stability chunk (65536 points)
    k = np.linspace(1e6, 1e7, n)
    stable = sj.is_stable("vonwagner", k=k)
    batching.dispatch_chunk = dispatch
    same = bool((stable == sj.Options(method="eigenvalues").is_stable("vonwagner", k=k)).all())
    print(json.dumps({"devices": [str(d) for d in compute_devices()], "used": used, "n": n, "same": same}))
    """
)


def test_a_call_is_split_over_the_devices_only_into_a_few_chunks(monkeypatch):
    from squealjax.kernels import batching

    monkeypatch.setattr(batching, "compute_devices", lambda: ["cpu:0", "cpu:1"])
    growth, cap = batching.CHEAP_SIZE_GROWTH, batching.MAX_SPLIT_CHUNKS_PER_DEVICE
    stability, critical = batching.CLASSIFICATION_CHUNK_SIZE, batching.DEFAULT_CHUNK_SIZE
    for total, chunk_size, expected in [
        (batching.SPLIT_MIN - 1, stability, 65536),  # below SPLIT_MIN: one chunk
        (12000, stability, 4096), (16384, stability, 4096),  # 3 and 4 chunks: split
        (16385, stability, 65536), (65536, stability, 65536),  # 5 and 16 chunks: one instead
        (16384, critical, 16384), (10000, critical, 16384),  # 16 and 10 chunks of 1024: one instead
        (10 * stability + 1, stability, stability),  # more than one chunk: untouched
    ]:
        size = batching._chunk_length(total, chunk_size, 1, growth, True)
        assert size == expected, (total, chunk_size, size)
        assert -(-total // size) == 1 or -(-total // size) <= 2 * cap or total > chunk_size
        # one device, or a kernel that is not spread: never split
        assert batching._chunk_length(total, chunk_size, 1, growth, False) == min(
            batching.padded_size(total, chunk_size, growth), chunk_size)


def test_one_chunk_of_many_points_is_shared_out():
    # in a process of two devices (the tests' own processes have one each, see conftest.py)
    proc = subprocess.run([sys.executable, "-c", SHARED_OUT], env={**os.environ, ENV: "2"}, capture_output=True,
                          text=True, check=False, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(out["devices"]) == 2
    assert {d for d, _ in out["used"]} == set(out["devices"]) and sum(m for _, m in out["used"]) == out["n"]
    assert out["same"]


def test_every_device_jits_the_same_function():
    # JAX's trace cache is keyed on the Python function: one function for all
    # devices is one trace of a kernel (the critical search's is seconds), not one per device
    from squealjax.kernels import batching, quartic

    mdl = sj.model("vonwagner")
    names, fixed = ("k", "mu"), ("d",)
    pinned = batching.compiled(quartic.hurwitz_class, mdl, names=names, fixed_names=fixed, device=jax.devices()[0])
    free = batching.compiled(quartic.hurwitz_class, mdl, names=names, fixed_names=fixed)
    assert pinned is not free and pinned.__wrapped__ is free.__wrapped__
    other = batching.compiled(quartic.hurwitz_class, mdl, names=("k",), fixed_names=fixed)
    assert other.__wrapped__ is not free.__wrapped__


def test_pinned_to_one_core_gives_one_device(tmp_path):
    if shutil.which("taskset") is None:
        pytest.skip("taskset (util-linux) not installed")
    code = "import json, jax, squealjax; print(json.dumps(jax.device_count()))"
    env = {k: v for k, v in os.environ.items() if k not in (ENV, "JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    proc = subprocess.run(["taskset", "-c", "0", sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, check=False, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == 1


def test_wide_vectors_are_asked_for_unless_the_caller_chose():
    # per compilation of squealjax's kernels, never in the environment (which
    # the user's own JAX code and child processes would inherit)
    code = ("import json, os, numpy as np, squealjax as sj; from squealjax import devices; "
            "sj.is_stable('vonwagner', k=np.linspace(1e6, 1e7, 64)); "
            "print(json.dumps([devices.compiler_options(), os.environ.get('XLA_FLAGS', '')]))")
    clean = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    wide = devices._has_avx512() and devices._jaxlib_version() >= devices.VECTOR_WIDTH_SINCE
    narrow = f"--{devices.VECTOR_WIDTH_OPTION}=256"
    for env, expected in (
        (clean, [{devices.VECTOR_WIDTH_OPTION: devices.WIDE_VECTOR_BITS} if wide else {}, ""]),
        ({**clean, "XLA_FLAGS": narrow}, [{}, narrow]),
    ):
        proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False,
                              timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert json.loads(proc.stdout.strip().splitlines()[-1]) == expected


def test_callers_choice_is_kept():
    code = ("import jax; jax.config.update('jax_num_cpu_devices', 3); import squealjax; "
            "print(jax.device_count())")
    env = {k: v for k, v in os.environ.items() if k not in (ENV, "JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "3"


@pytest.mark.parametrize("bad", ["0", "-2", "two", "1.5"])
def test_bad_device_count_is_a_clear_error(bad):
    env = {**os.environ, ENV: bad}
    proc = subprocess.run([sys.executable, "-c", "import squealjax"], env=env, capture_output=True, text=True,
                          check=False, timeout=300)
    assert proc.returncode != 0
    assert f"{ENV}={bad!r} is not a positive integer" in proc.stderr
    assert "unset it for one per core" in proc.stderr


def test_requested_devices_parses(monkeypatch):
    monkeypatch.setenv(ENV, " 4 ")
    assert devices.requested_devices() == 4
    monkeypatch.delenv(ENV)
    assert devices.requested_devices() is None
    assert devices.usable_cores() >= 1


def test_sweep_chunks_are_split_over_the_devices(monkeypatch):
    monkeypatch.setattr(sweep_run, "compute_devices", lambda: ["cpu:0", "cpu:1"])
    assert sweep_run.kernel_chunk_size(65536) == 32768
    assert sweep_run.kernel_chunk_size(4001) == 2001  # every point in one of the two parts
    assert sweep_run.kernel_chunk_size(1500) == 1500  # parts under MIN_DEVICE_CHUNK: not split
    assert sweep_run.kernel_chunk_size(262144) == sweep_run.MAX_KERNEL_CHUNK  # several calls a chunk
    monkeypatch.setattr(sweep_run, "compute_devices", lambda: ["cpu:0"])
    assert sweep_run.kernel_chunk_size(4001) == 4001
    assert sweep_run.kernel_chunk_size(65536) == sweep_run.MAX_KERNEL_CHUNK


@pytest.mark.parametrize("name", ["chunk_size", "stability_chunk_size"])
@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "64"])
def test_chunk_sizes_are_checked(name, bad):
    with pytest.raises(sj.ParameterError, match=f"{name} must be a positive integer"):
        sj.Options(**{name: bad})


def test_dask_workers_get_one_device_each():
    from squealjax.sweep.distributed import worker_env

    assert worker_env("off")[ENV] == "1"  # the workers use the cores, each with one device
    assert worker_env("off", single_thread=False)[ENV] == "1"
    # and single-threaded ones one thread in XLA's CPU thread pool
    assert worker_env("off")[devices.THREADS_ENV] == "1"
    assert devices.THREADS_ENV not in worker_env("off", single_thread=False)


# A Dask worker's setup (squealjax.sweep.distributed._worker_setup), then a
# computation; prints the threads of XLA's CPU pool (named tf_XLAEigen), whether
# every thread may run on the cores the process started with, and what a second
# start_backend says.
POOL_SCRIPT = textwrap.dedent(
    """
    import json, os
    cores = sorted(os.sched_getaffinity(0))
    from squealjax.sweep.distributed import _worker_setup
    from squealjax import devices
    _worker_setup()
    import jax, jax.numpy as jnp
    jax.block_until_ready(jnp.ones(1 << 16) * 2.0)
    tasks = os.listdir("/proc/self/task")
    names = [open(f"/proc/self/task/{t}/comm").read().strip() for t in tasks]
    print(json.dumps({"pool": names.count(devices.POOL_THREAD_NAME), "devices": jax.device_count(),
                      "cores": len(cores), "again": devices.start_backend(1),
                      "every_core": all(sorted(os.sched_getaffinity(int(t))) == cores for t in tasks)}))
    """
)


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs 2 cores or more (Linux CPU affinity)")
def test_worker_setup_starts_xla_with_the_thread_pool_asked_for():
    # XLA_FLAGS=--xla_cpu_multi_thread_eigen=false does not shrink jaxlib 0.10's pool;
    # starting the backend with the affinity narrowed does, and gives it back after
    def run(extra):
        env = {k: v for k, v in os.environ.items() if k != devices.THREADS_ENV}
        env.update({ENV: "1", "SQUEALJAX_COMPILATION_CACHE": "off", **extra})
        proc = subprocess.run([sys.executable, "-c", POOL_SCRIPT], env=env, capture_output=True, text=True,
                              check=False, timeout=300)
        assert proc.returncode == 0, proc.stderr
        return {**json.loads(proc.stdout.strip().splitlines()[-1]), "stderr": proc.stderr}

    default = run({})
    assert default["pool"] == default["cores"] >= 2  # what JAX starts with: a pool thread a core
    one = run({devices.THREADS_ENV: "1"})
    assert one["pool"] == 1 and one["devices"] == 1 and "has no effect" not in one["stderr"]
    assert one["every_core"] and default["every_core"]  # no thread is left pinned
    assert not one["again"]  # the backend runs: nothing more to do
    # XLA gives each CPU device a pool thread whatever the affinity: the worker says so
    two = run({devices.THREADS_ENV: "1", ENV: "2"})
    assert two["pool"] == two["devices"] == 2 and two["every_core"]
    assert "SQUEALJAX_XLA_THREADS=1 has no effect" in two["stderr"] and "SQUEALJAX_CPU_DEVICES=1" in two["stderr"]
    bad = subprocess.run([sys.executable, "-c", POOL_SCRIPT], env={**os.environ, devices.THREADS_ENV: "two"},
                         capture_output=True, text=True, check=False, timeout=300)
    assert bad.returncode != 0 and "SQUEALJAX_XLA_THREADS='two' is not a positive integer" in bad.stderr


def test_start_backend_does_nothing_without_a_thread_count(monkeypatch):
    # in this process JAX's backend already runs (or the count is unset): False, nothing changed
    monkeypatch.delenv(devices.THREADS_ENV, raising=False)
    assert devices.requested_threads() is None and devices.start_backend() is False
    jax.devices()
    assert devices.start_backend(1) is False


# jaxlib primitives that run LAPACK (batched over XLA's intra-op thread pool)
LAPACK_PRIMITIVES = {"eig", "eigh", "lu", "lu_pivots_to_permutation", "qr", "householder_product", "svd",
                     "schur", "hessenberg", "tridiagonal", "tridiagonal_solve", "cholesky", "triangular_solve"}


def _primitives(jaxpr, found=None):
    """Names of every primitive in ``jaxpr`` and the jaxprs nested in its equations."""
    import jax
    import jax.extend.core

    found = set() if found is None else found
    for eqn in jaxpr.eqns:
        found.add(eqn.primitive.name)
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    _primitives(sub.jaxpr, found)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    _primitives(sub, found)
    return found


def _kernel_primitives(point_fn, static, model, exclude=()):
    import jax
    import jax.extend.core

    from squealjax.kernels import batching

    values, _ = model.resolve({}, exclude=exclude)
    name = next(iter(values))  # any parameter, varied over a batch of four (only traced)
    fixed = {k: v for k, v in values.items() if k != name}
    varying = {name: np.full(4, float(values[name]))}
    with jax.enable_x64(True):
        # traced as the top-level jit it is (make_jaxpr would nest it, and a
        # jit with compiler_options must be top-level)
        return _primitives(batching.compiled(point_fn, *static).trace(varying, fixed).jaxpr.jaxpr)


@pytest.mark.parametrize("name", ["vonwagner", "popp", "shin", "hoffmann"])
def test_spread_kernels_call_no_lapack(name):
    from squealjax.kernels import critical_hurwitz, pair_roots, pointwise, quartic

    mdl = sj.model(name)
    # the walk finds LAPACK where it is: the reference kernel
    assert "eig" in _kernel_primitives(pointwise.eigenvalues, (mdl,), mdl)
    for fn in (quartic.hurwitz_class, quartic.hurwitz_class_checked, quartic.hurwitz_class_1b,
               quartic.hurwitz_class_refined, pair_roots.eigenvalues,
               pair_roots.least_stable, pair_roots.fast_eigenvalues, pair_roots.fast_least_stable):
        assert not LAPACK_PRIMITIVES & _kernel_primitives(fn, (mdl,), mdl), fn.__name__
    # the eigenvalues' second pass takes LAPACK's roots where its own have not
    # converged, so the API runs it unspread (test_pair_roots checks the call)
    for fn in (pair_roots.general_eigenvalues, pair_roots.general_least_stable):
        assert "eig" in _kernel_primitives(fn, (mdl,), mdl), fn.__name__
    over = next(p for p in ("Omega", "mu", "alpha") if p in mdl.parameter_names)
    scan = tuple(float(x) for x in sj.Options().search.scan(1e-2, 1e4))
    for fn in (critical_hurwitz.critical_point_hurwitz, critical_hurwitz.critical_point_hurwitz_h3,
               critical_hurwitz.critical_point_hurwitz_long, critical_hurwitz.critical_point_hurwitz_kappa,
               critical_hurwitz.constant_sign):
        static = (mdl, over, scan) if fn is critical_hurwitz.constant_sign else (mdl, over, scan, True, 1e-10)
        prims = _kernel_primitives(fn, static, mdl, exclude=(over,))
        assert not LAPACK_PRIMITIVES & prims, fn.__name__


def test_chunks_are_handed_to_jax_as_aligned_windows_or_padded_copies():
    # JAX takes a 64-byte aligned host array without copying (it aliases it);
    # an unaligned one it copies slowly. So a chunk's parameter is a window of
    # the caller's array starting on a 64-byte boundary at most HEAD - 1 points
    # before the chunk, or, where none fits, a padded copy in an aligned
    # buffer that is reused only once its chunk is done
    from squealjax.kernels import batching

    head = batching.HEAD
    raw = np.arange(2001, dtype=np.float64)
    for shift in range(1, head + 1):  # a view whose first point is not on a boundary
        if raw[shift:].ctypes.data % batching.ALIGNMENT:
            break
    misaligned = raw[shift : shift + 600]
    strided = raw[::3][:600]  # not contiguous: always copied
    size = width = 128
    inputs = batching._Inputs([misaligned, strided], size, width)

    def check(start, n, arrays, offsets):
        for a, o, src in zip(arrays, offsets, (misaligned, strided)):
            assert a.shape == (width + head,) and a.ctypes.data % batching.ALIGNMENT == 0
            assert 0 <= o < head
            np.testing.assert_array_equal(a[o : o + n], src[start : start + n])

    # first chunk: the misaligned array's first boundary is after its first point, so it is copied
    arrays, offsets, n, buf = inputs.fill(0)
    assert n == size and buf is not None and buf.shape == (2, width + head)
    check(0, n, arrays, offsets)
    assert not np.shares_memory(arrays[0], misaligned) and tuple(offsets) == (0, 0)
    # a middle chunk: a window of the caller's own memory at a nonzero offset, the strided one copied
    arrays, offsets, n, mid = inputs.fill(256)
    check(256, n, arrays, offsets)
    assert np.shares_memory(arrays[0], misaligned) and offsets[0] > 0
    assert not np.shares_memory(arrays[1], strided) and offsets[1] == 0
    # the last chunk: no room for a window, so both are padded copies
    arrays, offsets, n, last = inputs.fill(512)
    assert n == 88 and last is not buf and last is not mid
    check(512, n, arrays, offsets)
    assert np.all(arrays[0][n:] == misaligned[-1]) and np.all(arrays[1][n:] == strided[-1])  # padding
    inputs.release(buf)
    inputs.release(None)  # an all-window chunk has no buffer
    again = inputs.fill(128)[3]
    assert again is buf
    with jax.enable_x64(True):
        on_device = jax.device_put(again, jax.devices()[0])
    again[0, 0] = -1.0
    assert float(on_device[0, 0]) == -1.0  # aliased, not copied: why a buffer waits for its chunk


def test_windows_and_copies_give_the_same_results():
    # the same points handed over as windows at every offset, as copies, and
    # in one chunk: bit for bit the same classification and eigenvalues
    from squealjax.kernels import batching

    rng = np.random.default_rng(3)
    p = R.random_params("vonwagner", rng, 5000)
    whole = sj.Options(stability_chunk_size=8192, chunk_size=8192)
    chunked = sj.Options(stability_chunk_size=256, chunk_size=256)
    stable, lam = whole.is_stable("vonwagner", **p), whole.eigenvalues("vonwagner", **p)
    for shift in range(batching.HEAD):  # each array starting at another offset from a boundary
        q = {}
        for i, (k, v) in enumerate(p.items()):
            raw = np.empty(v.size + 2 * batching.HEAD)
            base = (-raw.ctypes.data % batching.ALIGNMENT) // 8
            q[k] = raw[base + (shift + i) % batching.HEAD :][: v.size]
            q[k][:] = v
        np.testing.assert_array_equal(chunked.is_stable("vonwagner", **q), stable)
        np.testing.assert_array_equal(chunked.eigenvalues("vonwagner", **q), lam)


@pytest.mark.parametrize("name", ["vonwagner", "hoffmann"])
def test_looped_chunks_compute_what_plain_ones_do(name):
    # evaluate(looped=True) compiles a chunk as the body of a one-pass loop
    # (faster code for the cheap kernels): the same values up to rounding,
    # the same classification codes, and what the public API returns: its
    # looped first pass where that is trusted (every von Wagner point), its
    # second pass (never looped) on the rest (Hoffmann's points at their
    # closed-form mu_crit, every other one: coalesced, defective pairs)
    from squealjax.kernels import batching, pair_roots, quartic

    mdl = sj.model(name)
    params = R.random_params(name, np.random.default_rng(11), 700)
    if name == "hoffmann":
        stiffness, mu_crit = R.random_hoffmann(np.random.default_rng(11), 700)
        params = {**stiffness, "mu": np.where(np.arange(700) % 2 == 0, mu_crit, params["mu"])}
    values, shape = mdl.resolve(params)
    first = {lp: batching.evaluate(pair_roots.fast_eigenvalues, (mdl,), values, shape, 256, looped=lp)
             for lp in (False, True)}
    lam = {lp: first[lp][0] for lp in first}
    trusted = first[True][1]
    np.testing.assert_array_equal(first[False][1], trusted)
    scale = np.abs(lam[False]).max(axis=-1, keepdims=True)
    # different contraction of multiply-adds: a few ulp of the largest root at most
    assert np.max(np.abs(lam[True] - lam[False])[trusted] / scale[trusted]) < 1e-14
    api = sj.Options(chunk_size=256).eigenvalues(name, **{k: v for k, v in values.items() if v.ndim})
    np.testing.assert_array_equal(api[trusted], lam[True][trusted])
    declined = np.flatnonzero(~trusted)
    assert (declined.size > 0) == (name == "hoffmann"), declined.size
    if declined.size:
        np.testing.assert_array_equal(api[declined], batching.evaluate(
            pair_roots.general_eigenvalues, (mdl,), values, shape, 256, at=declined))
        # and the one-program kernel (both paths in one loop body, no LAPACK)
        # agrees to rounding, except where the second pass found its Newton
        # step unconverged and took LAPACK's roots: the defective pairs, where
        # either is only known to a double root's sqrt(eps)
        whole = batching.evaluate(pair_roots.eigenvalues, (mdl,), values, shape, 256, looped=True)
        replaced = np.max(np.abs(whole - api), axis=-1) / scale[:, 0] >= 1e-14
        assert not replaced[trusted].any()
        ref = sj.Options(method="eigenvalues").eigenvalues(name, **{k: v for k, v in values.items() if v.ndim})
        dist = np.array([R.match_distance(api[i], ref[i]) for i in np.flatnonzero(replaced)]) / scale[replaced, 0]
        assert dist.size == 0 or dist.max() <= 1e-6
    codes = {lp: batching.evaluate(quartic.hurwitz_class_checked, (mdl,), values, shape, 256, looped=lp)
             for lp in (False, True)}
    np.testing.assert_array_equal(codes[True], codes[False])


def test_scalar_parameters_over_many_points_fill_every_point():
    # every parameter a scalar but several points asked for (shape or at=):
    # every point gets the value, none is left uninitialised (found in review)
    from squealjax.kernels import batching

    def kernel(scale, params):
        return scale * (params["x"] + params["y"])

    values = {"x": np.array(1.5), "y": np.array(2.0)}
    np.testing.assert_array_equal(batching.evaluate(kernel, (1.0,), values, (5,)), np.full(5, 3.5))
    np.testing.assert_array_equal(batching.evaluate(kernel, (1.0,), values, (), at=np.array([0, 0, 0])),
                                  np.full(3, 3.5))


def test_points_at_indices_are_gathered_chunk_by_chunk():
    # evaluate(at=...) takes its points chunk by chunk into aligned buffers
    # (not all of them up front): the same results as evaluating every point
    # and indexing, for unsorted, repeated and negative indices over several
    # chunks, a broadcast parameter, and a clear error out of range
    from squealjax.kernels import batching

    def kernel(scale, params):
        return scale * params["x"] + params["y"] * params["z"]

    rng = np.random.default_rng(12)
    values = {"x": rng.normal(size=(40, 25)), "y": rng.normal(size=(40, 1)), "z": np.array(0.5)}
    whole = np.asarray(batching.evaluate(kernel, (2.0,), values, (40, 25), 64)).reshape(-1)
    at = np.concatenate([rng.permutation(1000)[:300], [7, 7, -1, -1000]])
    part = batching.evaluate(kernel, (2.0,), values, (40, 25), 64, at=at)
    np.testing.assert_array_equal(part, whole[at])
    inputs = batching._Inputs([values["x"].reshape(-1)], 64, 64, at=at % 1000)  # as _Layout hands them over
    arrays, offsets, n, buf = inputs.fill(256)
    assert n == 48 and buf is not None and arrays[0].ctypes.data % batching.ALIGNMENT == 0 and offsets[0] == 0
    np.testing.assert_array_equal(arrays[0][:n], values["x"].reshape(-1)[at[256:]])
    assert np.all(arrays[0][n:] == arrays[0][n - 1])  # padded by the last point
    with pytest.raises(IndexError, match="out of range for 1000 points"):
        batching.evaluate(kernel, (2.0,), values, (40, 25), 64, at=np.array([3, 1000]))
    # into=: each chunk written into the caller's full array at its points,
    # every other point left as it was
    full = np.full(1000, -7.0)
    assert batching.evaluate(kernel, (2.0,), values, (40, 25), 64, at=at, into=full) is full
    np.testing.assert_array_equal(full[at], whole[at])
    untouched = np.ones(1000, bool)
    untouched[at] = False
    assert untouched.sum() == 1000 - np.unique(at % 1000).size and np.all(full[untouched] == -7.0)
    with pytest.raises(ValueError, match="needs at="):
        batching.evaluate(kernel, (2.0,), values, (40, 25), 64, into=full)
    # a callable into=: called once, when the first chunk is done (so after
    # the first chunks were started), and what it returns is written and returned
    started, calls = [], []
    dispatch = batching.dispatch_chunk

    def counting_dispatch(*a, **kw):
        started.append(1)
        return dispatch(*a, **kw)

    def make():
        calls.append(len(started))
        return np.full(1000, -7.0)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(batching, "dispatch_chunk", counting_dispatch)
        made = batching.evaluate(kernel, (2.0,), values, (40, 25), 64, at=at, into=make)
    assert len(calls) == 1 and calls[0] >= 1
    np.testing.assert_array_equal(made, full)


def test_default_device_count_is_capped_by_cores_quota_and_maximum(monkeypatch):
    monkeypatch.setattr(devices.os, "sched_getaffinity", lambda pid: set(range(64)), raising=False)
    monkeypatch.setattr(devices, "_cgroup_cpus", lambda: None)
    assert devices.usable_cores() == 64
    monkeypatch.setattr(devices, "_cgroup_cpus", lambda: 3)  # e.g. docker --cpus 2.5
    assert devices.usable_cores() == 3
