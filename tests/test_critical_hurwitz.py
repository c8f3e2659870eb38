"""The two-DOF fast paths of the public API against the reference.

* ``Model.entries`` equals ``Model.build`` for every model;
* ``is_stable`` (tier 1 alone, the tiered indicator on what it leaves open)
  classifies like the LAPACK rule on random and near-boundary points;
* the critical-speed kernel (scan + ITP on the shifted Hurwitz condition,
  :mod:`squealjax.kernels.critical_hurwitz`) matches the core search
  (``method="eigenvalues"``: LAPACK eigenvalues with condition numbers, an
  independent code path) in status and stability changes exactly and in value
  to 1e-9 relative, flags what it cannot vouch for, and compiles once per
  chunk shape.

Tolerances: both searches stop at a bracket of relative width ``rtol =
1e-12``, and the Hurwitz value's rounding noise puts its root within ~1e-11
of the exact crossing for von Wagner's model (measured worst 3e-11 on 2048
random points); 1e-9 is the issue's bound and leaves a 30x margin.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import references as R
from compile_count import counting_compiles
import squealjax as sj
from squealjax.kernels import batching, critical_hurwitz, quartic
from squealjax.models import model

MODELS = ["vonwagner", "shin", "hoffmann", "popp", "popp-preload"]


def _wide_vonwagner(rng, n):
    """Several parameters varied at once over wide ranges, zero damping included."""
    lu = lambda a, b: np.exp(rng.uniform(np.log(a), np.log(b), n))  # noqa: E731
    return dict(k=lu(1e5, 1e8), d=rng.uniform(0, 20, n), N0=lu(100, 3e4), mu=rng.uniform(0, 1.2, n),
                r=rng.uniform(0.05, 0.2, n), d_t=rng.uniform(0, 1, n))


@pytest.mark.parametrize("name", MODELS)
def test_entries_equal_the_stacked_matrices(name):
    mdl = model(name)
    rng = np.random.default_rng(1)
    p = R.random_params(name, rng, 16)
    values, _ = mdl.resolve(p)

    full = {k: jnp.asarray(v) for k, v in values.items()}
    built = mdl.build(full)
    entries = mdl.entries(full)
    for X, E in zip(built, entries):
        assert len(E) == 4
        for (i, j), e in zip([(0, 0), (0, 1), (1, 0), (1, 1)], E):
            np.testing.assert_array_equal(np.broadcast_to(np.asarray(e), X.shape[:-2]), np.asarray(X[..., i, j]))


def test_entries_of_a_builder_that_needs_stacked_matrices():
    # a user builder doing array arithmetic on matrix() results still works
    def build(p):
        M = sj.matrix([[p["m"], 0.0], [0.0, p["m"]]])
        return M, 0.01 * M, 2.0 * M + sj.matrix([[p["k"], 0.0], [0.0, p["k"]]])

    mdl = sj.Model(
        name="entries-user-test", title="t", reference="test", ndof=2,
        parameters=(sj.Parameter("m", "kg", 1.0, "mass", 0.0, lower_open=True),
                    sj.Parameter("k", "N/m", 100.0, "stiffness", 0.0)),
        matrices=build,
    )

    E = mdl.entries({"m": jnp.float64(2.0), "k": jnp.float64(10.0)})
    assert [float(x) for x in E[2]] == [14.0, 0.0, 0.0, 14.0]
    assert sj.is_stable(mdl, m=2.0, k=10.0)


@pytest.mark.parametrize("name", MODELS)
def test_is_stable_matches_the_lapack_rule(name):
    # 10^6 random points per model, every parameter varied at once
    rng = np.random.default_rng(2)
    n = 10**6
    p = R.random_params(name, rng, n)
    fast = sj.is_stable(name, **p)
    ref = sj.Options(method="eigenvalues").is_stable(name, **p)
    np.testing.assert_array_equal(fast, ref)
    assert 0 < fast.sum() < n or name == "hoffmann"


def test_is_stable_next_to_the_vonwagner_boundary():
    # points within 1e-6 relative of the flutter boundary on both sides
    rng = np.random.default_rng(3)
    p = R.random_params("vonwagner", rng, 256, exclude=("Omega",))
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    ok = res.status == sj.Status.CROSSING
    rows = {k: v[ok] for k, v in p.items()}
    c = res.value[ok]
    factors = np.array([1 - 1e-6, 1 - 1e-8, 1 + 1e-8, 1 + 1e-6])
    grid = {k: np.repeat(v, factors.size) for k, v in rows.items()}
    omega = (c[:, None] * factors[None, :]).reshape(-1)
    fast = sj.is_stable("vonwagner", Omega=omega, **grid)
    ref = sj.Options(method="eigenvalues").is_stable("vonwagner", Omega=omega, **grid)
    np.testing.assert_array_equal(fast, ref)
    # and the crossing is where the classification changes
    expect = np.tile(factors < 1, ok.sum())
    assert np.mean(fast == expect) > 0.99


def test_critical_matches_the_core_search_on_random_vonwagner_points():
    rng = np.random.default_rng(4)
    p = _wide_vonwagner(rng, 512)
    fast = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    ref = sj.Options(method="eigenvalues").critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.changes, ref.changes)
    crossing = fast.status == sj.Status.CROSSING
    assert crossing.sum() > 50 and (fast.changes > 1).any() and (fast.status == sj.Status.STABLE).any()
    np.testing.assert_allclose(fast.value[crossing], ref.value[crossing], rtol=1e-9)
    np.testing.assert_array_equal(np.isnan(fast.value), np.isnan(ref.value))


def _counting(handed):
    """A stand-in for ``batching.evaluate`` that adds to ``handed`` the points
    each kernel is handed with ``at`` (by name; -1 for a call on all points)."""
    evaluate = batching.evaluate

    def counting(point_fn, static, values, shape, chunk_size=batching.DEFAULT_CHUNK_SIZE, at=None, **kw):
        handed[point_fn.__name__] = handed.get(point_fn.__name__, 0) + (len(at) if at is not None else -1)
        return evaluate(point_fn, static, values, shape, chunk_size, at=at, **kw)

    return counting


def _static(name, over, lo, hi, p, search=sj.Search()):
    """``(static, values, shape)``: a critical kernel's arguments for
    ``batching.evaluate``, as the API builds them."""
    mdl = model(name)
    values, shape = mdl.resolve(p, exclude=(over,))
    scan = tuple(float(x) for x in search.scan(lo, hi))
    return (mdl, over, scan, search.is_log(lo, hi), search.rtol), values, shape


def _kernel(name, over, lo, hi, p, search=sj.Search(), kernel=critical_hurwitz.critical_point_hurwitz):
    static, values, shape = _static(name, over, lo, hi, p, search)
    return batching.evaluate(kernel, static, values, shape, 1024)


def _kappa_points(static, values, shape):
    """The flat indices of the points the first pass hands to the kappa pass."""
    first = np.asarray(batching.evaluate(critical_hurwitz.critical_point_hurwitz, static, values, shape)[3])
    return np.flatnonzero(first == critical_hurwitz.FALLBACK_KAPPA)


@pytest.mark.parametrize("kernel", [critical_hurwitz.critical_point_hurwitz, critical_hurwitz.critical_point_hurwitz_h3])
def test_kernel_alone_vouches_for_nearly_every_vonwagner_point(kernel):
    # the fast path is what runs: the fallback is for rounding bands and
    # ill-conditioned crossings, ~none of von Wagner's (and, for the H3
    # kernel, brackets around its estimate that fail their check: 6 of
    # 121550 random crossings)
    rng = np.random.default_rng(5)
    p = R.random_params("vonwagner", rng, 1024, exclude=("Omega",))
    value, status, changes, fallback = _kernel("vonwagner", "Omega", 1e-2, 1e4, p, kernel=kernel)
    assert (fallback != 0).mean() < 0.01 and (status == sj.Status.CROSSING).sum() > 100
    ref = sj.Options(method="eigenvalues").critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    keep = fallback == critical_hurwitz.FALLBACK_NONE
    np.testing.assert_array_equal(status[keep], ref.status[keep])
    np.testing.assert_array_equal(changes[keep], ref.changes[keep])
    np.testing.assert_allclose(value[keep], ref.value[keep], rtol=1e-9)


def test_slow_crossings_get_a_second_pass_with_more_steps(monkeypatch):
    # With 3 ITP steps most crossings do not converge: the general scan
    # kernel flags them FALLBACK_STEPS (not for the reference search). The
    # H3 kernel, which the API runs on von Wagner's crossings, closes a
    # bracket around an estimate instead of ITP's steps: with no Newton step
    # the estimate is rough and most brackets fail their check, flagged the
    # same. The API's second pass (LONG_ITP_STEPS of ITP, per-value scan)
    # gives what one pass of enough steps gives.
    rng = np.random.default_rng(9)
    p = R.random_params("vonwagner", rng, 512, exclude=("Omega",))
    normal = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    # points handed to each kernel by the API
    handed = {}
    evaluate = batching.evaluate

    monkeypatch.setattr(critical_hurwitz, "ITP_STEPS", 3)
    monkeypatch.setattr(critical_hurwitz, "ESTIMATE_NEWTON_STEPS", 0)
    batching.clear_caches()  # both are read when the kernels are traced
    try:
        for kernel in (critical_hurwitz.critical_point_hurwitz, critical_hurwitz.critical_point_hurwitz_h3):
            _, status, _, fallback = _kernel("vonwagner", "Omega", 1e-2, 1e4, p, kernel=kernel)
            crossing = status == sj.Status.CROSSING
            slow = int((fallback == critical_hurwitz.FALLBACK_STEPS).sum())
            assert slow > 0.5 * crossing.sum(), kernel.__name__
            assert not (fallback[~crossing] == critical_hurwitz.FALLBACK_STEPS).any()
        monkeypatch.setattr(batching, "evaluate", _counting(handed))
        two_pass = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    finally:
        # the constants back before the caches go: a kernel traced after this
        # (the long pass below) and kept for later tests has the real ones
        monkeypatch.undo()
        batching.clear_caches()
    # the slow points went to the long kernel, and on to the reference search
    # only what it flags (none of the slow crossings: they converge there)
    assert handed["critical_point_hurwitz_long"] == slow
    mdl = model("vonwagner")
    values, shape = mdl.resolve(p, exclude=("Omega",))
    search = sj.Search()
    static = (mdl, "Omega", tuple(float(x) for x in search.scan(1e-2, 1e4)), True, search.rtol)
    at = np.flatnonzero(fallback == critical_hurwitz.FALLBACK_STEPS)
    still = np.asarray(evaluate(critical_hurwitz.critical_point_hurwitz_long, static, values, shape, at=at)[3])
    assert (still[crossing[at]] != critical_hurwitz.FALLBACK_STEPS).all()
    assert handed.get("_critical_point", 0) == int((fallback == critical_hurwitz.FALLBACK_REFERENCE).sum()
                                                   + (still != critical_hurwitz.FALLBACK_NONE).sum())
    np.testing.assert_array_equal(two_pass.status, normal.status)
    np.testing.assert_array_equal(two_pass.changes, normal.changes)
    # (ITP's answers against the normal pass's brackets closed around H3's
    # estimate: each the unstable end of a bracket of width rtol = 1e-10, or
    # a point in the rounding noise, up to ~2e-10 from the root)
    np.testing.assert_allclose(two_pass.value, normal.value, rtol=5e-10)
    # and both against the independent LAPACK search (same bound as the one-pass tests)
    ref = sj.Options(method="eigenvalues").critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    np.testing.assert_array_equal(two_pass.status, ref.status)
    np.testing.assert_allclose(two_pass.value, ref.value, rtol=1e-9)


def test_a_crossing_next_to_a_scan_value_is_decided_by_the_second_pass(monkeypatch):
    # A crossing within ~1e-6 relative of a scan value puts that value in the
    # Laurent scan's rounding band. The first pass hands such a point to the
    # second (critical_point_hurwitz_long: the per-value scan, with a finer
    # bound), which decides it at 1e-6 and hands a crossing at 1e-8 on to
    # the reference search; the API's answers equal LAPACK's search.
    search = sj.Search()
    scan = tuple(float(x) for x in search.scan(1e-2, 1e4))
    x_j = scan[int(np.searchsorted(scan, 30.0))]
    fixed = dict(mu=0.6, N0=3000.0, d=2.0)
    ks = np.geomspace(1e6, 2e7, 512)
    c = sj.critical("vonwagner", "Omega", 1e-2, 1e4, k=ks, **fixed)
    finite = np.isfinite(c[:-1]) & np.isfinite(c[1:])
    i = np.flatnonzero(finite & (np.sign(c[:-1] - x_j) != np.sign(c[1:] - x_j)))[0]

    def k_for(targets):  # bisection in k for Omega_crit(k) = targets (construction only)
        # all targets in one call a step: the program the test's own call of
        # these 4 points compiles anyway (scalar calls would compile another)
        a, b = np.full(targets.shape, ks[i]), np.full(targets.shape, ks[i + 1])
        fa = sj.critical("vonwagner", "Omega", 1e-2, 1e4, k=a, **fixed) - targets
        for _ in range(50):
            m = np.sqrt(a * b)
            fm = sj.critical("vonwagner", "Omega", 1e-2, 1e4, k=m, **fixed) - targets
            same = np.sign(fm) == np.sign(fa)
            a, fa, b = np.where(same, m, a), np.where(same, fm, fa), np.where(same, b, m)
        return np.sqrt(a * b)

    deltas = np.array([1e-6, 2e-6, -1e-6, 1e-8])  # crossing at x_j (1 - delta)
    p = dict(k=k_for(x_j * (1 - deltas)), **fixed)
    mdl = model("vonwagner")
    values, shape = mdl.resolve(p, exclude=("Omega",))
    static = (mdl, "Omega", scan, search.is_log(1e-2, 1e4), search.rtol)
    for first in (critical_hurwitz.critical_point_hurwitz, critical_hurwitz.critical_point_hurwitz_h3):
        assert (np.asarray(batching.evaluate(first, static, values, shape, 8)[3])
                == critical_hurwitz.FALLBACK_STEPS).all()
    second = np.asarray(batching.evaluate(critical_hurwitz.critical_point_hurwitz_long, static, values, shape, 8)[3])
    np.testing.assert_array_equal(second, [critical_hurwitz.FALLBACK_NONE] * 3 + [critical_hurwitz.FALLBACK_REFERENCE])
    handed = {}
    monkeypatch.setattr(batching, "evaluate", _counting(handed))
    fast = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    monkeypatch.undo()
    assert handed["critical_point_hurwitz_long"] == 4 and handed["_critical_point"] == 1
    ref = sj.Options(method="eigenvalues").critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.changes, ref.changes)
    np.testing.assert_allclose(fast.value, ref.value, rtol=1e-9)
    np.testing.assert_allclose(fast.value, x_j * (1 - deltas), rtol=1e-9)


def test_a_bracket_closed_outside_its_scan_bracket_fails_the_check():
    # The H3 kernel closes a bracket around its estimate of the crossing
    # (_closed_bracket) and trusts it only if the value is ordered at both
    # ends *and* the bracket lies inside the scan bracket (a, b) the scan
    # found. The inside condition guards the first crossing: where the
    # value at its own base tolerance puts the crossing in another scan
    # bracket than the scan's one shift did, an earlier sign change may sit
    # in between. Here the scan bracket is moved off a known crossing x*
    # (LAPACK's search) by 1e-7 relative on either side: the estimate's last
    # Newton step still lands on x*, the value is ordered at both ends, and
    # only the inside condition flags the point for the second pass.
    fixed = dict(mu=0.6, N0=3000.0, d=2.0)
    search = sj.Search()
    scan = tuple(float(x) for x in search.scan(1e-2, 1e4))
    ref = sj.Options(method="eigenvalues").critical_result("vonwagner", "Omega", 1e-2, 1e4, **fixed)
    assert ref.status == sj.Status.CROSSING
    x_star = float(ref.value)
    mdl = model("vonwagner")
    values, _ = mdl.resolve(fixed, exclude=("Omega",))

    def closed(a, b, half_width):
        params = {k: jnp.asarray(v, jnp.float64).reshape(()) for k, v in values.items()}
        h3 = critical_hurwitz._hurwitz_classifier(mdl, "Omega", params, scan).h3
        lo, hi, ordered = critical_hurwitz._closed_bracket(mdl, "Omega", params, h3, a, b, half_width)
        (f_lo, noise_lo), (f_hi, noise_hi) = (critical_hurwitz._value(mdl, "Omega", params, x) for x in (lo, hi))
        return lo, hi, ordered, ((f_lo <= 0) | noise_lo) & ((f_hi > 0) | noise_hi)

    j = int(np.searchsorted(scan, x_star))
    half_width = 0.5 * search.rtol * scan[j - 1]
    with sj._precision.float64():
        run = jax.jit(closed)
        brackets = {"the scan's": (scan[j - 1], scan[j]), "below x*": (x_star * (1 - 1e-3), x_star * (1 - 1e-7)),
                    "above x*": (x_star * (1 + 1e-7), x_star * (1 + 1e-3))}
        got = {name: tuple(np.asarray(v) for v in run(a, b, half_width)) for name, (a, b) in brackets.items()}
    for name, (lo, hi, ordered, values_ordered) in got.items():
        # the closed bracket holds the crossing, and the value says so (both
        # ends within 1e-10 of LAPACK's x*: its search ends in a bracket of
        # rtol = 1e-12 too, but its growth rates' rounding near the crossing
        # moves that bracket by a few 1e-12, measured 2.7e-12 here)
        assert values_ordered, name
        np.testing.assert_allclose([lo, hi], x_star, rtol=1e-10, err_msg=name)
        assert bool(ordered) == (name == "the scan's"), name


def test_undamped_coalescence_goes_to_the_reference_search():
    # Hoffmann's flutter boundary is a coalescence (kappa -> infinity): the
    # kernel must not answer there itself, and the API's answer is the closed form
    rng = np.random.default_rng(6)
    stiff, mu_crit = R.random_hoffmann(rng, 64)
    value, status, _, fallback = _kernel("hoffmann", "mu", 0.0, 5.0, stiff)
    crossing = status == sj.Status.CROSSING
    assert crossing.any()
    assert (fallback[crossing] == critical_hurwitz.FALLBACK_REFERENCE).all()
    res = sj.critical_result("hoffmann", "mu", 0.0, 5.0, **stiff)
    np.testing.assert_allclose(res.value, mu_crit, rtol=1e-9)


@pytest.mark.parametrize("name, over, lo, hi", [("shin", "N", 0.0, 5000.0), ("popp-preload", "mu", 0.0, 2.0)])
def test_critical_of_other_models_matches_the_core_search(name, over, lo, hi):
    rng = np.random.default_rng(7)
    p = R.random_params(name, rng, 256, exclude=(over,))
    fast = sj.critical_result(name, over, lo, hi, **p)
    ref = sj.Options(method="eigenvalues").critical_result(name, over, lo, hi, **p)
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.changes, ref.changes)
    crossing = fast.status == sj.Status.CROSSING
    assert crossing.any()
    np.testing.assert_allclose(fast.value[crossing], ref.value[crossing], rtol=1e-9)


@pytest.mark.parametrize("name, over, lo, hi", [("shin", "N", 0.0, 5000.0), ("popp", "mu", 0.0, 2.0)])
def test_skewed_crossings_are_refined_at_the_references_boundary(monkeypatch, name, over, lo, hi):
    # A crossing pair that is not nearly normal (kappa_hat > 1 + KAPPA_SLACK:
    # about half of Shin's random crossings and all of Popp's) has the
    # reference's boundary at max Re(lambda) = base * kappa, up to (kappa - 1)
    # 1e-7 relative from the fast kernels' base. Such points take the kappa
    # pass (critical_point_hurwitz_kappa), not the reference search, and its
    # answers are LAPACK's search's.
    rng = np.random.default_rng(17)
    p = R.random_params(name, rng, 400, exclude=(over,))
    handed = {}
    monkeypatch.setattr(batching, "evaluate", _counting(handed))
    fast = sj.critical_result(name, over, lo, hi, **p)
    monkeypatch.undo()
    ref = sj.Options(method="eigenvalues").critical_result(name, over, lo, hi, **p)
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.changes, ref.changes)
    crossing = fast.status == sj.Status.CROSSING
    np.testing.assert_allclose(fast.value[crossing], ref.value[crossing], rtol=1e-9)
    # the pass ran on a good share of the crossings and vouched for nearly
    # all it got, the values its two-shift scan leaves undecided next to the
    # crossing included (critical_hurwitz.ZONE_MAX): measured on these 400
    # points, Shin 188 to the kappa pass and 0 to the reference search, Popp
    # 124 and 15 (15 and 51 before those values were decided)
    skewed = handed.get("critical_point_hurwitz_kappa", 0)
    assert skewed > crossing.sum() // 4
    assert handed.get("_critical_point", 0) < skewed // 6
    # and it is the shifted boundary that matches: the same points refined at
    # base itself (the long pass) are off by (kappa - 1) times the
    # tolerance's shift, far more than these answers (measured at the worst
    # point: Shin 2.3e-10 against 3.6e-12, Popp 5.4e-8 against 1.4e-12; a check of
    # the second refinement's shift)
    static, values, shape = _static(name, over, lo, hi, p)
    at = _kappa_points(static, values, shape)
    flags = np.asarray(batching.evaluate(critical_hurwitz.critical_point_hurwitz_kappa, static, values, shape,
                                         at=at)[3])
    # the pass vouches or hands on to the reference search, nothing else
    assert set(np.unique(flags)) <= {critical_hurwitz.FALLBACK_NONE, critical_hurwitz.FALLBACK_REFERENCE}
    at = at[flags == critical_hurwitz.FALLBACK_NONE]
    unshifted = np.asarray(batching.evaluate(critical_hurwitz.critical_point_hurwitz_long, static, values, shape,
                                             at=at)[0])
    off = np.max(np.abs(unshifted - ref.value[at]) / ref.value[at])
    assert np.max(np.abs(fast.value[at] - ref.value[at]) / ref.value[at]) < 0.1 * off


def test_lo_just_below_a_skewed_crossing_is_not_called_unstable_at_lo():
    # The scan decides lo at base, the reference at base * kappa: with lo
    # just below a crossing whose pair has kappa_hat ~1e2 (closer than the
    # shift from base to base * kappa moves it), lo is unstable at base but
    # not at the reference's tolerance. Such a point must not read
    # UNSTABLE_AT_LO (measured before the kernel checked kappa_hat at lo: 1e-12
    # to 1e-9 relative below this crossing read UNSTABLE_AT_LO, LAPACK's
    # search a crossing); the kappa pass decides lo by the reference's rule.
    from squealjax.benchmark import spread_points

    name, over = "popp", "mu"
    p = spread_points(name, over, 64, seed=4)  # defaults times factors in [1/2, 2]: the benchmark's Popp points
    ref = sj.Options(method="eigenvalues").critical_result(name, over, 0.0, 2.0, **p)
    i = int(np.flatnonzero(ref.status == sj.Status.CROSSING)[0])
    lo = float(ref.value[i]) * (1.0 - 1e-10)
    fast = sj.critical_result(name, over, lo, 2.0, **p)
    ref = sj.Options(method="eigenvalues").critical_result(name, over, lo, 2.0, **p)
    assert ref.status[i] == sj.Status.CROSSING
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.changes, ref.changes)
    crossing = fast.status == sj.Status.CROSSING
    np.testing.assert_allclose(fast.value[crossing], ref.value[crossing], rtol=1e-9)


def _resolved(first, changes, run, zone, size=10):
    """:func:`critical_hurwitz._resolved_zone` on one point's scan results, as ints."""
    scan = jnp.linspace(1.0, 2.0, size)
    with jax.enable_x64(True):
        out = critical_hurwitz._resolved_zone(None, "x", {}, scan, jnp.int32(first), jnp.int32(changes),
                                              jnp.array(False), jnp.int32(run), jnp.int32(zone))
    return tuple(int(v) for v in out)


def test_the_kappa_pass_moves_the_first_unstable_value_to_its_zone(monkeypatch):
    # The kappa pass's scan leaves the values between "stable at base" and
    # "unstable at base * KAPPA_CAP" undecided; the run of them just before
    # the first unstable value (the zone) is decided after the scan. Where
    # each zone value is proven unstable (stubbed here), the zone's first is
    # the first unstable value, and the stability change the scan counted
    # after the zone moves to its start: (first, changes, band) out.
    monkeypatch.setattr(critical_hurwitz, "_zone_unstable", lambda model, over, params, x: jnp.array(True))
    assert _resolved(5, 1, 0, 2) == (3, 1, 0)  # zone of 2 before value 5
    assert _resolved(2, 1, 0, 2) == (0, 0, 0)  # zone at the first value: unstable at lo, no change
    assert _resolved(2, 3, 0, 2) == (0, 2, 0)  # ... and the later changes stay
    assert _resolved(-1, 0, 3, 0) == (7, 1, 0)  # zone ending the scan: a crossing at its start
    assert _resolved(-1, 0, 6, 0, size=6) == (0, 0, 0)  # every value in the zone: unstable at lo
    assert _resolved(4, 1, 0, 0) == (4, 1, 0)  # no zone: as scanned
    assert _resolved(-1, 0, 0, 0) == (-1, 0, 0)
    zmax = critical_hurwitz.ZONE_MAX
    assert _resolved(zmax + 3, 1, 0, zmax + 1, size=zmax + 8) == (zmax + 3, 1, 1)  # too long a zone: reference
    # a zone value the test cannot prove unstable: the reference search decides
    monkeypatch.setattr(critical_hurwitz, "_zone_unstable", lambda model, over, params, x: x < 1.4)
    assert _resolved(5, 1, 0, 2) == (5, 1, 1)  # values 3, 4 are 1.33, 1.44
    assert _resolved(4, 1, 0, 2) == (2, 1, 0)  # values 2, 3 are 1.22, 1.33


def test_nearly_defective_crossings_go_from_the_kappa_pass_to_the_reference_search(monkeypatch):
    # Popp's preloaded model has crossings whose pair is close to another
    # eigenvalue: there kappa_hat (w^2 = c1/c3) reads 17-160 against
    # LAPACK's 3e4-9e4, so the crossing at base * kappa_hat is not the
    # reference's. The kappa pass sees it in how much kappa_hat moves with
    # the axis it is taken at (KAPPA_SENSITIVITY) and hands such points to
    # the reference search; what it keeps is LAPACK's crossing.
    name, over, lo, hi = "popp-preload", "mu", 0.0, 2.0
    p = R.random_params(name, np.random.default_rng(17), 400, exclude=(over,))
    static, values, shape = _static(name, over, lo, hi, p)
    at = _kappa_points(static, values, shape)
    ref = sj.Options(method="eigenvalues").critical_result(name, over, lo, hi, **p).value[at]

    def kappa_pass():
        value, _, _, flags = batching.evaluate(critical_hurwitz.critical_point_hurwitz_kappa, static, values,
                                               shape, at=at)
        return np.abs(np.asarray(value) - ref) / ref, np.asarray(flags) == critical_hurwitz.FALLBACK_NONE

    error, kept = kappa_pass()
    # (measured: 95 points to the pass, 57 kept, at most 1.8e-13 from LAPACK)
    assert kept.sum() > at.size // 3 and (~kept).any()
    assert error[kept].max() < 1e-11
    monkeypatch.setattr(critical_hurwitz, "KAPPA_SENSITIVITY", np.inf)  # read when the kernel is traced
    batching.clear_caches()
    try:
        unchecked_error, unchecked_kept = kappa_pass()
    finally:
        monkeypatch.undo()
        batching.clear_caches()
    # without the check the pass keeps more, and what it then keeps on top
    # is off by far more than the search's tolerance (measured 5.9e-10 and
    # 1.5e-9: the API's answer would miss the 1e-9)
    extra = unchecked_kept & ~kept
    assert not (kept & ~unchecked_kept).any()
    assert extra.any() and unchecked_error[extra].max() > 1e-10
    np.testing.assert_allclose(unchecked_error[kept], error[kept], rtol=0, atol=1e-13)  # flags, not values


def test_padding_and_chunking_give_identical_results():
    rng = np.random.default_rng(8)
    p = R.random_params("vonwagner", rng, 300, exclude=("Omega",))
    whole = sj.Options(chunk_size=512).critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    pieces = sj.Options(chunk_size=64).critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    for name in ("value", "status", "changes"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(pieces, name))
    # A scalar call is another program: one parameter varies and the others
    # are fixed, and XLA computes what depends on fixed parameters alone once,
    # in scalar code that rounds otherwise than the vector loop (as for
    # every kernel: 35 of 40 points' eigenvalues differ in their last bits).
    # The H3 scan's estimate of the crossing from H3's Laurent coefficients
    # (small differences of large terms) then moves by up to ~4e-12
    # relative, and with it the bracket around it: the same answer to well
    # within rtol = 1e-10, not bit for bit.
    one = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **{k: v[17] for k, v in p.items()})
    np.testing.assert_allclose(float(one.value), whole.value[17], rtol=1e-10)
    q = R.random_params("vonwagner", rng, 300)
    np.testing.assert_array_equal(sj.Options(chunk_size=512).is_stable("vonwagner", **q),
                                  sj.Options(chunk_size=64).is_stable("vonwagner", **q))


def test_no_recompilation_on_later_chunks():
    with counting_compiles() as compiles:
        opts = sj.Options(chunk_size=128, stability_chunk_size=128)
        # as many chunks as CPU devices (at least two): one chunk shape,
        # compiled once for each device the chunks are dealt out to
        warm = max(2, len(jax.devices()))
        # (pad stiffness and friction on a grid: no point the fast kernel
        # hands to another search, which would compile that search)
        def grid(n):
            return {"k": np.linspace(2e6, 8e6, n), "mu": np.linspace(0.3, 0.8, n)}

        opts.critical_result("vonwagner", "Omega", 0.5, 2e3, **grid(warm * 128))
        first = len(compiles)
        assert first >= 1
        opts.critical_result("vonwagner", "Omega", 0.5, 2e3, **grid((warm + 3) * 128 - 3))  # last padded
        assert len(compiles) == first
        # (slow speeds: every point decided by tier 1, so no data-dependent later stage)
        def slow(n):
            return {**grid(n), "Omega": np.linspace(1.0, 10.0, n)}

        opts.is_stable("vonwagner", **slow(warm * 128 - 1))
        after = len(compiles)
        opts.is_stable("vonwagner", **slow((warm + 2) * 128 - 5))
        assert len(compiles) == after


def test_second_passes_on_few_points_share_one_compiled_shape():
    # evaluate(at=..., min_chunk=m) pads 3 and 17 points alike to m: one
    # compilation for both (without it, one per power of two), same answers
    mdl = model("vonwagner")
    rng = np.random.default_rng(9)
    p = R.random_params("vonwagner", rng, 100, exclude=("Omega",))
    values, shape = mdl.resolve(p, exclude=("Omega",))
    scan = tuple(float(x) for x in sj.Search(scan_points=16).scan(1e-2, 1e4))
    static = (mdl, "Omega", scan, True, 1e-12)
    kernel = critical_hurwitz.critical_point_hurwitz_long
    whole = batching.evaluate(kernel, static, values, shape, 128)
    with counting_compiles() as compiles:
        for at in (np.arange(3), np.arange(40, 57)):
            part = batching.evaluate(kernel, static, values, shape, 128, at=at, min_chunk=64)
            for a, b in zip(part, whole):
                np.testing.assert_array_equal(a, b[at])
        assert len(compiles) == 1
        batching.evaluate(kernel, static, values, shape, 128, at=np.arange(5), min_chunk=64)
        assert len(compiles) == 1


def test_tier_1b_decides_the_lightly_unstable_points():
    # growth rates between the base tolerance and its kappa cap (2.8% of these
    # points) are decided by tier 1 with the estimated kappa: ~none stay open
    rng = np.random.default_rng(10)
    p = R.random_params("vonwagner", rng, 1 << 16)
    mdl = model("vonwagner")
    values, shape = mdl.resolve(p)
    code = batching.evaluate(quartic.hurwitz_class, (mdl,), values, shape)
    open_ = np.flatnonzero(code == quartic.CLASS_OPEN)
    assert open_.size > 0.01 * code.size  # tier 1 alone leaves them open
    code[open_] = batching.evaluate(quartic.hurwitz_class_1b, (mdl,), values, shape, at=open_)
    assert np.mean(code == quartic.CLASS_OPEN) < 1e-3
    growth = sj.least_stable("vonwagner", **p).growth_rate
    light = (growth > 1e-6) & (growth < 0.1)
    assert light.sum() > 100 and np.all(code[light] == quartic.CLASS_UNSTABLE)


@pytest.mark.parametrize("name, chunk, refine", [("vonwagner", 16384, 64), ("vonwagner", 700, 100),
                                                 ("popp", 1 << 16, 16)])
def test_refined_classification_equals_two_passes(monkeypatch, name, chunk, refine):
    # evaluate_refined starts tier 1b on each tier-1 chunk's open points as it
    # finishes: the same codes, bit for bit, as tier 1 everywhere and then tier 1b
    # on what it left open, whatever the chunks (one or several first-stage
    # chunks; second-stage batches full and last, padded; Popp's points: some
    # left open by tier 1b too)
    monkeypatch.setattr(batching, "REFINE_CHUNK", refine)
    p = R.random_params(name, np.random.default_rng(10), 20000)
    mdl = model(name)
    values, shape = mdl.resolve(p)
    code = batching.evaluate(quartic.hurwitz_class, (mdl,), values, shape, chunk)
    open_ = np.flatnonzero(code == quartic.CLASS_OPEN)
    code[open_] = batching.evaluate(quartic.hurwitz_class_1b, (mdl,), values, shape, chunk, at=open_)
    refined, still_open, first_open, above = batching.evaluate_refined(
        quartic.hurwitz_class, quartic.hurwitz_class_1b, (mdl,), values, shape, chunk, quartic.CLASS_OPEN)
    assert first_open == open_.size > 2 * refine  # several second-stage batches
    np.testing.assert_array_equal(above, np.zeros(0, np.int64))  # tier 1 unchecked: no codes above open
    np.testing.assert_array_equal(refined, code)
    np.testing.assert_array_equal(still_open, np.flatnonzero(code == quartic.CLASS_OPEN))
    assert name != "popp" or still_open.size > 10


@pytest.mark.parametrize("chunk, refine", [(4096, 64), (1 << 16, 4096)])
def test_refined_classification_marks_the_codes_above_open(monkeypatch, chunk, refine):
    # with the in-program tier 1b (Popp's points: some CLASS_OPEN_1B) and
    # unchecked values out of bounds (CLASS_INVALID), evaluate_refined's
    # chunk-by-chunk marks are the codes above CLASS_OPEN, and its codes and
    # still-open points those of one program then tier 1b where it left open
    monkeypatch.setattr(batching, "REFINE_CHUNK", refine)
    mdl = model("popp")
    p = R.random_params("popp", np.random.default_rng(11), 30000)
    p["mu"] = np.where(np.arange(30000) % 997 == 5, -1.0, p["mu"])  # out of bounds
    values, shape = mdl.resolve(p, check=False)
    code = batching.evaluate(quartic.hurwitz_class_refined, (mdl,), values, shape, chunk, looped=True)
    open_ = np.flatnonzero(code == quartic.CLASS_OPEN)
    code[open_] = batching.evaluate(quartic.hurwitz_class_1b, (mdl,), values, shape, chunk, at=open_)
    refined, still_open, first_open, above = batching.evaluate_refined(
        quartic.hurwitz_class_refined, quartic.hurwitz_class_1b, (mdl,), values, shape, chunk,
        quartic.CLASS_OPEN, looped=True)
    assert first_open == open_.size > 0
    np.testing.assert_array_equal(refined, code)
    np.testing.assert_array_equal(still_open, np.flatnonzero(code == quartic.CLASS_OPEN))
    np.testing.assert_array_equal(above, np.flatnonzero(code > quartic.CLASS_OPEN))
    assert set(np.unique(code[above])) == {quartic.CLASS_INVALID, quartic.CLASS_OPEN_1B}


def _two_pass_codes(mdl, values, shape):
    """Tier 1 (checked) everywhere, then tier 1b on what it leaves open: separate programs."""
    code = batching.evaluate(quartic.hurwitz_class_checked, (mdl,), values, shape)
    open_ = np.flatnonzero(code == quartic.CLASS_OPEN)
    later = batching.evaluate(quartic.hurwitz_class_1b, (mdl,), values, shape, at=open_)
    return code, open_, later


@pytest.mark.parametrize("name, n", [("vonwagner", 1 << 16), ("vonwagner", 1000), ("popp", 20000),
                                     ("shin", 20000)])
def test_refined_program_decides_what_tier_1_then_tier_1b_decide(name, n):
    # tier 1b inside the chunk's program, on at most REFINE_PICKS open points a
    # group of REFINE_GROUP: every point it ran on gets tier 1b's own code, the
    # others keep tier 1's; chunks of 16384 (and 1000 points: groups padded)
    p = R.random_params(name, np.random.default_rng(12), n)
    if name == "vonwagner":
        p = dict(p, d=np.where(np.arange(n) % 7 == 0, 0.0, 1.0) * p.get("d", 1.0))  # undamped points too
    mdl = model(name)
    values, shape = mdl.resolve(p)
    code, open_, later = _two_pass_codes(mdl, values, shape)
    refined = batching.evaluate(quartic.hurwitz_class_refined, (mdl,), values, shape, 16384, looped=True)
    ran = np.isin(refined, (quartic.CLASS_OPEN_1B, quartic.CLASS_UNSTABLE)) & (code == quartic.CLASS_OPEN)
    closed = code != quartic.CLASS_OPEN
    np.testing.assert_array_equal(refined[closed], code[closed])
    expected = np.where(later == quartic.CLASS_OPEN, quartic.CLASS_OPEN_1B, later)
    at = np.flatnonzero(ran[open_])
    np.testing.assert_array_equal(refined[open_[at]], expected[at])
    # what tier 1b did not run on: tier 1's open points past the first
    # REFINE_PICKS of a group, no others
    skipped = np.flatnonzero(refined == quartic.CLASS_OPEN)
    assert np.all(code[skipped] == quartic.CLASS_OPEN)
    group = np.arange(n) // quartic.REFINE_GROUP
    rank = np.zeros(n, int)
    for g in np.unique(group[open_]):
        members = open_[group[open_] == g]
        rank[members] = np.arange(members.size)
    np.testing.assert_array_equal(np.sort(skipped), open_[rank[open_] >= quartic.REFINE_PICKS])
    assert open_.size > 0 and (name != "vonwagner" or n < 5000 or skipped.size > 0)


def test_refined_kernel_per_point_and_in_odd_batches():
    # alone (no vmap) a point gets tier 1b wherever tier 1 leaves it open; a
    # batch of 45 (not a multiple of the group) and one of every parameter
    # scalar give the codes of the same points in a chunk
    mdl = model("vonwagner")
    p = R.random_params("vonwagner", np.random.default_rng(13), 4096)
    values, shape = mdl.resolve(p)
    code, open_, later = _two_pass_codes(mdl, values, shape)
    i = int(open_[0])
    point = {k: (v[i] if v.ndim else v) for k, v in values.items()}
    with sj._precision.float64():
        alone = int(quartic.hurwitz_class_refined(mdl, point))
        want = quartic.CLASS_OPEN_1B if later[0] == quartic.CLASS_OPEN else int(later[0])
        assert alone == want
        sl = slice(i, i + 45)
        batch = {k: (v[sl] if v.ndim else v) for k, v in values.items()}
        in_axes = ({k: (0 if v.ndim else None) for k, v in batch.items()},)
        odd = np.asarray(jax.jit(jax.vmap(lambda q: quartic.hurwitz_class_refined(mdl, q), in_axes=in_axes))(batch))
        repeated = np.asarray(jax.vmap(lambda _: quartic.hurwitz_class_refined(mdl, point))(np.arange(3)))
    assert odd[0] == want and np.array_equal(repeated, [want] * 3)
    closed = code[sl] != quartic.CLASS_OPEN
    np.testing.assert_array_equal(odd[closed], code[sl][closed])


def test_codes_of_the_classification_kernel():
    assert {quartic.CLASS_STABLE, quartic.CLASS_UNSTABLE, quartic.CLASS_OPEN} == {0, 1, 2}
    # Options.stability_codes finds both by one comparison: the only codes above CLASS_OPEN
    assert {quartic.CLASS_INVALID, quartic.CLASS_OPEN_1B} == {3, 4}
    M, D, K = R.matrices("vonwagner", {}, R.PAPER_DEFAULTS)
    assert int(quartic.tier1_class(M, D, K)) == quartic.CLASS_STABLE  # 5 pi rad/s < 29.8
    M, D, K = R.matrices("vonwagner", {"Omega": 100.0}, R.PAPER_DEFAULTS)
    assert int(quartic.tier1_class(M, D, K)) == quartic.CLASS_UNSTABLE


def test_keyword_order_shares_the_compilation():
    # the same parameters given in another order are the same kernel call
    omega = np.linspace(5.0, 60.0, 33)
    first = sj.is_stable("vonwagner", Omega=omega, mu=0.31, k=1.1e6, d=np.full(33, 4.0))
    with counting_compiles() as compiles:
        again = sj.is_stable("vonwagner", d=np.full(33, 4.0), k=1.1e6, mu=0.31, Omega=omega)
    assert compiles == []
    np.testing.assert_array_equal(first, again)
