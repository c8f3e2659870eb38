"""No program squealjax compiles runs two LAPACK calls at once.

XLA's CPU runtime runs independent operations of one program side by side,
and two of jaxlib's batched LAPACK calls running at once on a 2-thread pool
can deadlock it (``squealjax.kernels.lapack_order``; seen as hangs of the
LAPACK reference search under ``pytest -n 2``). A hang shows up only now
and then, so the tests read the cause instead: the optimised HLO of every
program the public API compiles, checked by ``tests/lapack_calls.py`` (its
own HLO reader, which shares nothing with squealjax).
"""

from __future__ import annotations

import glob
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np

from lapack_calls import lapack_call_count, unordered_lapack_calls
from squealjax.kernels import state
from squealjax.kernels.lapack_order import after


def _optimised_hlo(fn, *args) -> str:
    return jax.jit(fn).lower(*args).compile().as_text()


def _matrices(rng, batch, n):
    M = rng.uniform(0.5, 2.0, (batch, n, n)) + 4 * np.eye(n)
    return M, rng.standard_normal((batch, n, n)), rng.standard_normal((batch, n, n))


def test_the_hlo_reader_finds_independent_lapack_calls_and_their_order():
    # two solves of one batch are two chains of LAPACK calls that nothing
    # orders (the state matrix before this was fixed); one solve of both
    # right-hand sides is one chain; `after` orders two eigenproblems
    M, K, D = _matrices(np.random.default_rng(1), 16, 2)
    two = _optimised_hlo(lambda M, K, D: (jnp.linalg.solve(M, K), jnp.linalg.solve(M, D)), M, K, D)
    assert lapack_call_count(two) >= 4
    assert unordered_lapack_calls(two)
    one = _optimised_hlo(lambda M, K, D: jnp.linalg.solve(M, jnp.concatenate([K, D], -1)), M, K, D)
    assert lapack_call_count(one) >= 2 and unordered_lapack_calls(one) == []

    def both(A, B, ordered):
        a = jnp.linalg.eigvals(A)
        return a, jnp.linalg.eigvals(after(B, a) if ordered else B)

    assert unordered_lapack_calls(_optimised_hlo(lambda A, B: both(A, B, False), K, D))
    assert unordered_lapack_calls(_optimised_hlo(lambda A, B: both(A, B, True), K, D)) == []
    # and inside a loop body, where XLA may hoist what does not change
    def looped(A, B):
        def body(i, carry):
            return carry + jnp.linalg.eigvals(A + i).real.sum() + jnp.linalg.eigvals(B * carry).real.sum()
        return jax.lax.fori_loop(0, 3, body, jnp.float64(1.0))

    assert unordered_lapack_calls(_optimised_hlo(looped, K, D))


def test_after_changes_no_value_and_no_dtype():
    v = jnp.array([0.0, -0.0, 1.5, -np.inf, np.inf, np.nan, 2.2250738585072014e-308, -1e308])
    for prerequisite in (jnp.array([np.nan]), jnp.array([-np.inf, 2.0]), jnp.array([3.0 + 4.0j]), jnp.zeros(())):
        out = jax.jit(after)(v, prerequisite)
        assert out.dtype == jnp.float64
        np.testing.assert_array_equal(np.signbit(np.asarray(out)), np.signbit(np.asarray(v)))
        np.testing.assert_array_equal(np.asarray(out), np.asarray(v))  # NaN == NaN for assert_array_equal
    # a subnormal becomes 0, as in any arithmetic of XLA's CPU code (it
    # treats subnormal inputs as 0: 5e-324 * 1e300 is 0 there, not 4.9e-24)
    assert float(jax.jit(after)(jnp.float64(5e-324), v)) == 0.0
    assert float(jax.jit(lambda x: x * 1e300)(jnp.float64(5e-324))) == 0.0
    tree = {"a": jnp.float64(-0.0), "b": jnp.arange(3.0)}
    out = after(tree, v, v)
    assert np.signbit(out["a"]) and out["b"].tolist() == [0.0, 1.0, 2.0]


def test_state_matrix_tangents_equal_forward_mode_through_the_solve():
    # the tangents from one solve (d(M^-1 B) = M^-1 dB - M^-1 dM M^-1 B)
    # against jax.jvp of state_matrix (autodiff through LAPACK's solve), and
    # the values against state_matrix, on random 3-DOF points, 2 directions
    rng = np.random.default_rng(7)
    for _ in range(20):
        M, D, K = (x[0] for x in _matrices(rng, 1, 3))
        dM, dD, dK = (rng.standard_normal((2, 3, 3)) for _ in range(3))
        A, dA = state.state_matrix_tangents(M, D, K, dM, dD, dK)
        np.testing.assert_allclose(A, state.state_matrix(M, D, K), rtol=1e-13, atol=1e-14)
        for i in range(2):
            _, ref = jax.jvp(state.state_matrix, (M, D, K), (dM[i], dD[i], dK[i]))
            # both are backward stable solves of a well-conditioned M (cond < 10):
            # a few eps of the largest entry
            np.testing.assert_allclose(dA[i], ref, rtol=0, atol=1e-13 * float(np.max(np.abs(ref))))
        assert np.all(dA[:, :3, :] == 0)  # d[0, I] = 0


SCRIPT = textwrap.dedent("""
    import numpy as np
    import squealjax as sj
    from squealjax.derivatives import sensitivity_with
    from squealjax.onset import hopf_with
    rng = np.random.default_rng(0)
    eig = sj.Options(method="eigenvalues")
    sj.register(sj.Model(
        name="chain3", title="three masses", reference="test", ndof=3,
        parameters=tuple(sj.Parameter(k, "-", v, k, 0.0, lower_open=k in ("m1", "m2", "m3"))
                         for k, v in dict(m1=1.0, m2=1.0, m3=1.0, k1=1e4, k2=1e4, kc=2e4, c=0.5, mu=0.3).items()),
        matrices=lambda p: (
            sj.matrix([[p["m1"], 0, 0], [0, p["m2"], 0], [0, 0, p["m3"]]]),
            sj.matrix([[p["c"], 0, 0], [0, p["c"], 0], [0, 0, p["c"]]]),
            sj.matrix([[p["k1"] + p["k2"], -p["k2"], 0], [-p["k2"], p["k2"] + p["kc"], -p["kc"] - p["mu"] * p["kc"]],
                       [0, -p["kc"], 2 * p["kc"]]]))))
    k = rng.uniform(1e5, 1e7, 24)
    for name, params in [("vonwagner", dict(k=k)), ("popp", dict(mu=rng.uniform(0, 2, 24))),
                         ("chain3", dict(k1=k / 100))]:
        sj.eigenvalues(name, **params); eig.eigenvalues(name, **params); sj.least_stable(name, **params)
        eig.is_stable(name, **params); sj.is_stable(name, **params)
    for name, over, lo, hi, params in [("vonwagner", "Omega", 1e-2, 1e4, dict(k=k)),
                                       ("chain3", "mu", 0.0, 3.0, dict(k1=k / 100))]:
        sj.critical_result(name, over, lo, hi, **params); eig.critical_result(name, over, lo, hi, **params)
        sj.hopf(name, over, lo, hi, **params)
        sj.sensitivity(name, over, lo, hi, wrt=(next(iter(params)),), **params)
        hopf_with(eig, name, over, lo, hi, params)
        sensitivity_with(eig, name, over, lo, hi, (next(iter(params)),), params)
    sj.branches("vonwagner", "Omega", np.linspace(1.0, 100.0, 8))
    sj.verify("vonwagner", over="Omega", at=30.0)
""")


def test_no_program_of_the_api_has_two_lapack_calls_that_may_run_at_once(tmp_path):
    # every program compiled by the public API's LAPACK paths (eigenvalues,
    # classification, the reference critical search, Hopf records and
    # sensitivities with either indicator, root loci, time-domain checks;
    # 2- and 3-DOF models),
    # dumped by XLA itself after optimisation
    env = dict(os.environ, XLA_FLAGS=f"--xla_dump_to={tmp_path} --xla_dump_hlo_as_text",
               SQUEALJAX_CPU_DEVICES="1")
    run = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    modules = [open(f).read() for f in sorted(glob.glob(str(tmp_path / "*after_optimizations.txt")))]
    with_lapack = [m for m in modules if lapack_call_count(m)]
    assert len(with_lapack) >= 10, f"only {len(with_lapack)} of {len(modules)} programs call LAPACK"
    assert sum(lapack_call_count(m) for m in with_lapack) >= 50
    bad = {f"program {i} ({lapack_call_count(m)} LAPACK calls)": unordered_lapack_calls(m)[:3]
           for i, m in enumerate(with_lapack) if unordered_lapack_calls(m)}
    assert not bad, f"programs with LAPACK calls that may run at once: {bad}"


def test_two_threads_running_lapack_searches_at_once_both_finish():
    # Two programs that call LAPACK, started by two threads of the caller,
    # deadlocked the intra-op pool (without LAPACK_LOCK: 5 of 5 runs hung in
    # their first calls on 2 cores). The threads are daemons, joined with a
    # deadline, so a regression fails here instead of hanging the run.
    import threading

    import squealjax as sj

    rng = np.random.default_rng(3)
    points = {"mu": rng.uniform(0.2, 0.8, 64), "N0": rng.uniform(1000.0, 5000.0, 64)}
    opts = sj.Options(method="eigenvalues")
    expected = opts.critical_result("vonwagner", "Omega", 1e-2, 1e4, **points)
    done, results = [0, 0], [None, None]

    def work(i):
        for _ in range(6):
            results[i] = opts.critical_result("vonwagner", "Omega", 1e-2, 1e4, **points)
            done[i] += 1

    threads = [threading.Thread(target=work, args=(i,), daemon=True) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert done == [6, 6], f"LAPACK searches in two threads hung: {done} of 6 calls done in each"
    for r in results:
        np.testing.assert_array_equal(r.value, expected.value)
        np.testing.assert_array_equal(r.status, expected.status)
