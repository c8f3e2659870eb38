"""Critical parameters against a slow independent reference (dense numpy scan +
bisection on numpy eigenvalues, tests/references.py), closed-form stability
boundaries (Hoffmann, Popp eq. (6), Shin's Routh-Hurwitz conditions), the
paper's claims for von Wagner's model (Figs. 9-12), status codes, the effect
of the stability tolerance, broadcasting and chunking."""

import functools

import numpy as np
import pytest

import references as R
import squealjax as sj

NPOINTS = 200
BIG = sj.Options(chunk_size=512)  # thousands of points in chunks of an already-compiled size
METHODS = ["auto", "eigenvalues"]

#: Agreement with the slow reference, relative. The package bisects to 1e-12
#: (Search default), the reference to 1e-14 on a 400-point scan (3x denser). Both
#: classify with the same documented rule (max_i Re(lambda_i) - 1000 kappa_i
#: eps ||B||), so they can only disagree where two different codes' eigenvalue
#: rounding (~kappa eps ||B||, a thousandth of the tolerance) puts a point on
#: opposite sides of the threshold: a shift of ~1e-3 of the tolerance's own
#: (<1e-7 relative, see test_tolerance_moves_boundary_as_designed) effect.
#: 1e-9 leaves a margin of 10-100 over both; measured: < 2e-11.
CRIT_RTOL = 1e-9

CASES = {
    "vonwagner-Omega": ("vonwagner", "Omega", 1e-2, 1e4),
    "hoffmann-mu": ("hoffmann", "mu", 0.0, 5.0),
    "popp-mu": ("popp", "mu", 0.0, 2.0),
    "popp-preload-mu": ("popp-preload", "mu", 0.0, 2.0),
    "shin-alpha": ("shin", "alpha", -5e-3, 2e-2),
    "shin-N": ("shin", "N", 0.0, 1e4),
}


def _opts(method):
    return sj.Options(method=method)


@functools.lru_cache(maxsize=None)
def _case(case):
    """Random points of a case and the slow reference on them (shared by both methods)."""
    name, over, lo, hi = CASES[case]
    rng = np.random.default_rng(list(CASES).index(case))
    params = R.random_params(name, rng, NPOINTS, exclude=(over,))
    defaults = sj.model(name).defaults
    value, status, _ = R.model_critical(name, over, lo, hi, params, defaults)
    search = sj.Search()
    _, _, changes = R.model_critical(
        name, over, lo, hi, params, defaults, scan_points=search.scan_points, log=search.is_log(lo, hi)
    )
    return params, value, status, changes


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("case", list(CASES))
def test_critical_matches_slow_reference(case, method):
    name, over, lo, hi = CASES[case]
    params, value, status, changes = _case(case)
    res = _opts(method).critical_result(name, over, lo, hi, **params)
    assert res.value.dtype == np.float64 and res.value.shape == (NPOINTS,)
    assert res.status.dtype == np.int8 and res.changes.dtype == np.int32
    assert (res.over, res.lo, res.hi) == (over, lo, hi)
    np.testing.assert_array_equal(res.status, status)
    crossing = status == sj.Status.CROSSING
    assert crossing.sum() >= NPOINTS // 10, "random points should mostly cross inside the range"
    rel = np.abs(res.value[crossing] - value[crossing]) / np.abs(value[crossing])
    assert np.all(rel <= CRIT_RTOL), f"worst relative difference {rel.max():.3g}"
    assert np.all(res.value[status == sj.Status.UNSTABLE_AT_LO] == lo)
    assert np.all(np.isnan(res.value[status == sj.Status.STABLE]))
    assert np.all((res.value[crossing] > lo) & (res.value[crossing] <= hi))
    # `changes` is counted on the package's own scan: the reference on the same scan agrees
    np.testing.assert_array_equal(res.changes, changes)
    assert np.all(res.changes[crossing] >= 1) and np.all(res.changes[status == sj.Status.STABLE] == 0)


def test_critical_value_is_a_tight_bracket():
    """Documented contract: value c is unstable and c*(1 - rtol) is stable.

    Checked here with separate is_stable calls, i.e. a differently compiled
    program whose state matrix differs in the last bits, so its margin
    max_i(Re lambda_i - tol_i) carries different rounding noise (~eps ||B||).
    A crossing is resolvable to ~noise / slope; the check uses 1e-9 relative
    on the crossings where the margin changes by > 10 eps ||B|| over 1e-9 in
    Omega (at the defaults: 40 times that). Grazing crossings (max Re(lambda)
    barely reaching the tolerance, where the scan re-stabilises) are
    ill-conditioned and excluded; they must be a minority."""
    rng = np.random.default_rng(21)
    params = R.random_params("vonwagner", rng, NPOINTS, exclude=("Omega",))
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **params)
    ok = res.status == sj.Status.CROSSING
    p = {k: v[ok] for k, v in params.items()}
    c = res.value[ok]

    def state(x):
        return R.state_matrix(*R.matrices("vonwagner", dict(p, Omega=x)))

    change = (R.margin(state(c * (1 + 1e-6))) - R.margin(state(c * (1 - 1e-6)))) / 2e-6 * 1e-9
    resolvable = change > 10 * R.EPS * R.balanced(state(c))[1]
    assert resolvable.mean() > 0.8
    q = {k: v[resolvable] for k, v in p.items()}
    assert not np.any(sj.is_stable("vonwagner", Omega=c[resolvable] * (1 + 1e-9), **q))
    assert np.all(sj.is_stable("vonwagner", Omega=c[resolvable] * (1 - 1e-9), **q))
    # the bisection really goes to rtol: a coarse search gives a coarse (upper) bracket end
    coarse = sj.Options(search=sj.Search(rtol=1e-4)).critical("vonwagner", "Omega", 1e-2, 1e4, **p)
    assert np.all(coarse[resolvable] >= c[resolvable] * (1 - 1e-9))
    assert np.all(coarse[resolvable] <= c[resolvable] * (1 + 1e-4 + 1e-9))
    assert np.any(coarse > c * (1 + 1e-6))


# ---------------------------------------------------------------------------
# status codes
# ---------------------------------------------------------------------------
def test_status_codes_vonwagner():
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4)
    assert res.status == sj.Status.CROSSING and res.changes == 1
    # soft pads (k = 2e6 N/m) never squeal up to 1e4 rad/s; with the default k the
    # point is already unstable at 100 rad/s. (Six points: Fig. 10's compiled size.)
    k = np.array([6e6, 2e6, 6e6, 2e6, 6e6, 2e6])
    assert not sj.is_stable("vonwagner", Omega=100.0)
    res = sj.critical_result("vonwagner", "Omega", 100.0, 1e4, k=k)
    np.testing.assert_array_equal(res.status, [1, 2] * 3)
    np.testing.assert_array_equal(res.value[::2], 100.0)
    assert np.all(np.isnan(res.value[1::2])) and np.all(res.changes[1::2] == 0)
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, k=k)
    np.testing.assert_array_equal(res.status, [0, 2] * 3)
    assert np.all(np.isnan(sj.critical("vonwagner", "Omega", 1e-2, 1e4, k=k)[1::2]))
    ref, st, _ = R.model_critical("vonwagner", "Omega", 1e-2, 1e4, {"k": 2e6}, sj.model("vonwagner").defaults)
    assert st[0] == 2 and np.isnan(ref[0])
    assert [int(s) for s in sj.Status][:3] == [0, 1, 2]


def test_status_codes_in_one_array():
    res = sj.critical_result("shin", "N", 0.0, 1e4, alpha=np.array([-1e-3, 1e-3, 5e-3]), c1=np.array([2.0, 2.0, 0.0]))
    # alpha < 0: friction adds damping (D positive definite for every N): never unstable
    assert res.status[0] == sj.Status.STABLE and np.isnan(res.value[0])
    assert res.status[1] == sj.Status.CROSSING
    # c1 = 0: at N = 0 the pad mode is undamped (marginally stable, so stable), and any
    # N*alpha > 0 gives it negative damping: the onset is just above N = 0
    assert res.status[2] == sj.Status.CROSSING and 0 < res.value[2] < 1e-3
    assert res.changes[0] == 0 and res.changes[1] >= 1


# ---------------------------------------------------------------------------
# closed forms
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_hoffmann_closed_form(method):
    """mu_crit = ((k11 - k22)^2 / (4 k21) + k12) / k3 for k21 > 0, to 1e-9 relative.

    The boundary is a coalescence of two imaginary pairs (defective double
    eigenvalue): the eigenvalues' condition number grows like 1/sqrt(mu_crit - mu)
    and so do the spurious real parts of the computed eigenvalues. A tolerance
    1000 eps ||B|| without the condition number would call points unstable up to
    ~2e-7 (relative) below mu_crit; with it the error is < 1e-10 (measured), and
    only on the upper side."""
    rng = np.random.default_rng(31)
    stiff, mu_crit = R.random_hoffmann(rng, 500)
    res = _opts(method).critical_result("hoffmann", "mu", 0.0, 5.0, **stiff)
    assert np.all(res.status == sj.Status.CROSSING)
    rel = (res.value - mu_crit) / mu_crit
    assert np.all(np.abs(rel) <= 1e-9), f"worst {rel[np.argmax(np.abs(rel))]:.3g}"
    # below mu_crit every point is (marginally) stable: the bracket's unstable end is not below it
    assert np.all(rel > -1e-12)


def test_hoffmann_divergence_for_negative_k21():
    """k21 < 0: the discriminant (k11-k22)^2 + 4 k21 (k12 - mu k3) grows with mu, so
    no flutter; instead det K = k11 k22 - k21 (k12 - mu k3) falls through zero at
    mu_div = (k11 k22 - k12 k21) / (-k3 k21): divergence (a real positive eigenvalue)."""
    rng = np.random.default_rng(33)
    n = 500
    p = dict(
        m=rng.uniform(0.5, 2, n), k1=rng.uniform(0.5e4, 1.5e4, n), k2=rng.uniform(2e4, 4e4, n),
        k3=rng.uniform(1e4, 3e4, n), alpha1=rng.uniform(0.2, 0.5, n), alpha2=rng.uniform(2.0, 2.5, n),
    )
    k11, k12, k21, k22 = R.hoffmann_entries(**{k: p[k] for k in ("k1", "k2", "k3", "alpha1", "alpha2")})
    assert np.all(k21 < 0)
    mu_div = (k11 * k22 - k12 * k21) / (-p["k3"] * k21)
    crit = sj.critical("hoffmann", "mu", 0.0, 5.0, **p)
    inside = mu_div < 5.0
    assert inside.sum() > n // 2
    np.testing.assert_allclose(crit[inside], mu_div[inside], rtol=1e-9)
    assert np.all(np.isnan(crit[mu_div > 5.0 * (1 + 1e-9)]))
    q = {k: v[inside] for k, v in p.items()}
    ls = sj.least_stable("hoffmann", mu=crit[inside] * 1.001, **q)
    assert np.all(ls.growth_rate > 0) and np.all(ls.frequency == 0)  # real eigenvalue


def test_popp_eq6_undamped_instability_condition():
    """Eq. (6): without damping, popp (eq. 4) can only be unstable where s != 0
    and mu > s/h > 0. On thousands of random points every unstable point satisfies it."""
    rng = np.random.default_rng(41)
    n = 4000
    p = R.random_params("popp", rng, n, exclude=("d1", "d2"))
    p["s"][: n // 10] = 0.0  # include s = 0 exactly
    p["h"] = p["h"] * np.where(rng.uniform(size=n) < 0.2, -1.0, 1.0)  # and some negative h
    p["d1"] = np.zeros(n)
    p["d2"] = np.zeros(n)
    stable = BIG.is_stable("popp", **p)
    unstable = ~stable
    cond = (p["s"] != 0) & (p["s"] / p["h"] > 0) & (p["mu"] > p["s"] / p["h"])
    assert unstable.sum() > n // 10, "the random points should include many unstable ones"
    assert np.all(cond[unstable]), f"{np.sum(unstable & ~cond)} unstable points violate eq. (6)"
    # and the reference classifies every point alike
    A = R.state_matrix(*R.matrices("popp", p))
    np.testing.assert_array_equal(unstable, R.unstable(A))


def _shin_hurwitz(m1, m2, c1, c2, k1, k2, N, alpha):
    """Coefficients of det(lambda^2 M + lambda D + K) for Shin's model, written
    out by hand, and the Hurwitz determinants (each with a scale for 'how far from 0')."""
    d11, d12, d21, d22 = c1 - N * alpha, N * alpha, N * alpha, c2 - N * alpha
    # (m1 l^2 + d11 l + k1)(m2 l^2 + d22 l + k2) - (d12 l)(d21 l)
    a4 = m1 * m2
    a3 = m1 * d22 + m2 * d11
    a2 = m1 * k2 + m2 * k1 + d11 * d22 - d12 * d21
    a1 = d11 * k2 + d22 * k1
    a0 = k1 * k2
    h2 = a3 * a2 - a4 * a1
    h3 = a3 * a2 * a1 - a4 * a1**2 - a3**2 * a0
    stable = (a4 > 0) & (a3 > 0) & (a2 > 0) & (a1 > 0) & (a0 > 0) & (h2 > 0) & (h3 > 0)
    # relative distance from the boundary of each condition
    rel = np.stack(
        [
            np.abs(a3) / (m1 * np.abs(d22) + m2 * np.abs(d11)),
            np.abs(a2) / (m1 * k2 + m2 * k1 + np.abs(d11 * d22) + np.abs(d12 * d21)),
            np.abs(a1) / (np.abs(d11) * k2 + np.abs(d22) * k1),
            np.abs(h2) / (np.abs(a3 * a2) + np.abs(a4 * a1)),
            np.abs(h3) / (np.abs(a3 * a2 * a1) + a4 * a1**2 + a3**2 * a0),
        ]
    )
    return stable, rel.min(axis=0)


def test_shin_routh_hurwitz():
    rng = np.random.default_rng(51)
    n = 4000
    p = R.random_params("shin", rng, n)
    hurwitz, distance = _shin_hurwitz(**p)
    away = distance > 1e-6
    assert away.sum() > 0.9 * n
    assert 0.2 < hurwitz.mean() < 0.8, "the random points should straddle the boundary"
    stable = BIG.is_stable("shin", **p)
    np.testing.assert_array_equal(stable[away], hurwitz[away])


def test_shin_damping_balance():
    """A closed form for Shin's model: with m1 = m2 = 1, k1 = k2 = k and c1 = c2 = c,
    M^-1 K = k I commutes with D = [[c - x, x], [x, c - x]] (x = N alpha), so the
    modes decouple along D's eigenvectors with dampings c and c - 2x: unstable
    exactly for x > c/2, i.e. N > c / (2 alpha)."""
    c, alpha = 3.0, 1e-3
    res = sj.critical("shin", "N", 1.0, 1e4, m1=1.0, m2=1.0, c1=c, c2=c, k1=1e4, k2=1e4, alpha=alpha)
    np.testing.assert_allclose(res, c / (2 * alpha), rtol=1e-9)


# ---------------------------------------------------------------------------
# the stability tolerance and the damped boundary
# ---------------------------------------------------------------------------
def test_tolerance_moves_vonwagner_boundary_by_less_than_1e_8():
    """At the paper's defaults the critical speed found with the tolerance is within
    1e-8 relative of a reference bisection on the bare sign of max Re(lambda)."""
    crit = sj.critical("vonwagner", "Omega", 1e-2, 1e4)
    bare, status, _ = R.model_critical("vonwagner", "Omega", 1e-2, 1e4, {}, R.PAPER_DEFAULTS, factor=0.0)
    assert status[0] == 0
    assert crit >= bare[0]  # the tolerance can only delay the onset
    assert abs(crit - bare[0]) / bare[0] < 1e-8


def test_tolerance_moves_boundary_as_designed():
    """On random damped points the tolerance shifts the boundary by exactly
    tol / slope (slope = d max Re(lambda) / d Omega), and by < 1e-7 relative."""
    rng = np.random.default_rng(61)
    params = R.random_params("vonwagner", rng, NPOINTS, exclude=("Omega",))
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **params)
    bare, status, _ = R.model_critical("vonwagner", "Omega", 1e-2, 1e4, params, R.PAPER_DEFAULTS, factor=0.0)
    ok = (status == 0) & (res.status == 0)
    assert ok.sum() > NPOINTS // 4
    p = {k: v[ok] for k, v in params.items()}
    b = bare[ok]

    def state(x):
        return R.state_matrix(*R.matrices("vonwagner", dict(p, Omega=x)))

    h = 1e-6 * b
    slope = (R.max_real(state(b + h)) - R.max_real(state(b - h))) / (2 * h)
    B, norm = R.balanced(state(b))
    lam, kappa = R.condition_numbers(B)
    top = np.argmax(lam.real, axis=-1)
    tol = 1000 * R.EPS * norm * np.take_along_axis(kappa, top[:, None], axis=-1)[:, 0]
    predicted = tol / slope
    shift = res.value[ok] - b
    err = np.abs(shift - predicted)
    assert np.all(err <= 0.02 * np.abs(predicted) + 4e-12 * b), np.max(err / (np.abs(predicted) + 4e-12 * b))
    assert np.all(np.abs(shift) / b < 1e-7)


# ---------------------------------------------------------------------------
# the paper's claims (von Wagner et al. 2007, Section 4)
# ---------------------------------------------------------------------------
def test_fig9_critical_speed_at_defaults():
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4)
    assert res.status == sj.Status.CROSSING
    c = float(res.value)
    assert 10.0 < c < 100.0  # ~29.8 rad/s (~4.7 rev/s)
    assert sj.is_stable("vonwagner", Omega=c * (1 - 1e-6))
    assert not sj.is_stable("vonwagner", Omega=c * (1 + 1e-6))
    assert sj.least_stable("vonwagner", Omega=c * (1 + 1e-3)).growth_rate > 0
    assert sj.least_stable("vonwagner", Omega=c * (1 - 1e-3)).growth_rate < 0
    # root locus: the eigenvalue that crosses stays in the upper half-plane (a flutter
    # pair, not divergence), at a frequency near the disk's tilt natural frequency
    lam = sj.eigenvalues("vonwagner", Omega=c * (1 + 1e-3))
    assert abs(lam[0].imag) > 1e3
    # above Omega_crit the default point stays unstable up to high speeds
    omegas = np.geomspace(c * 1.001, 1e4, 64)
    assert not np.any(sj.is_stable("vonwagner", Omega=omegas))
    assert np.all(sj.is_stable("vonwagner", Omega=np.geomspace(1e-2, c * 0.999, 64)))


def test_fig10_critical_speed_rises_as_pad_stiffness_falls():
    k = np.array([3e6, 4e6, 6e6, 8e6, 1e7, 2e7])
    crit = sj.critical("vonwagner", "Omega", 1e-2, 1e4, k=k)
    assert np.all(np.isfinite(crit))
    assert np.all(np.diff(crit) < 0), crit
    # soft enough pads: no squeal at all up to 1e4 rad/s
    assert np.isnan(sj.critical("vonwagner", "Omega", 1e-2, 1e4, k=2e6))


def test_fig11_same_torque_lower_mu_is_quieter():
    mu = np.linspace(0.3, 0.9, 13)
    crit = sj.critical("vonwagner", "Omega", 1e-2, 1e4, mu=mu, N0=1800.0 / mu)  # mu*N0 = 1800 N
    assert np.all(np.isfinite(crit))
    assert np.all(np.diff(crit) < 0), crit  # lower mu (higher N0): higher Omega_crit


def test_fig12_interior_minimum_over_r_at_constant_r_N0():
    r = np.linspace(0.05, 0.3, 26)
    crit = sj.critical("vonwagner", "Omega", 1e-2, 1e4, r=r, N0=0.13 * 3000.0 / r)
    assert np.all(np.isfinite(crit))
    i = int(np.argmin(crit))
    assert 0 < i < r.size - 1, crit
    assert crit[0] > 1.5 * crit[i] and crit[-1] > 1.5 * crit[i]
    assert 0.08 < r[i] < 0.15  # the unfavourable combination: r ~ 0.1 m, N0 ~ 3.9 kN
    # decreasing before the minimum, increasing after it
    assert np.all(np.diff(crit[: i + 1]) < 0) and np.all(np.diff(crit[i:]) > 0)


# ---------------------------------------------------------------------------
# broadcasting and chunking
# ---------------------------------------------------------------------------
def test_critical_broadcasting_matches_pointwise():
    mu = np.array([[0.3], [0.6], [0.9]])
    N0 = np.array([[1000.0, 2000.0, 3000.0, 5000.0]])
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, mu=mu, N0=N0)
    assert res.value.shape == res.status.shape == res.changes.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            one = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, mu=float(mu[i, 0]), N0=float(N0[0, j]))
            assert res.status[i, j] == one.status and res.changes[i, j] == one.changes
            # a scalar call is a differently compiled program: equal to the search's
            # resolution, not bitwise (the two-DOF search ends where the Hurwitz
            # value is rounding noise, ~1e-11 relative for von Wagner's model)
            np.testing.assert_allclose(res.value[i, j], one.value, rtol=1e-10)


def test_critical_chunking_is_identical():
    rng = np.random.default_rng(71)
    params = R.random_params("vonwagner", rng, NPOINTS, exclude=("Omega",))
    a = sj.Options(chunk_size=7).critical_result("vonwagner", "Omega", 1e-2, 1e4, **params)
    b = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **params)
    np.testing.assert_array_equal(a.value, b.value)
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_array_equal(a.changes, b.changes)


def _search(model, indicator, over, scan, log, steps, params, one_loop):
    import jax.numpy as jnp

    from squealjax.kernels.critical import critical_point

    return critical_point(model, indicator, over, jnp.asarray(scan), log, steps, params, one_loop=one_loop)


_search_one_loop = functools.partial(_search, one_loop=True)
_search_two_phases = functools.partial(_search, one_loop=False)


@pytest.mark.parametrize("case,method,steps", [("vonwagner-Omega", "auto", None), ("vonwagner-Omega", "eigenvalues", None),
                                               ("shin-alpha", "eigenvalues", None), ("shin-alpha", "eigenvalues", 0)])
def test_one_loop_search_equals_the_two_phase_search_bit_for_bit(case, method, steps):
    # critical_point(one_loop=True) evaluates the scan one value at a time in
    # the bisection's loop (the indicator compiled once): the same flags and
    # the same bisection arithmetic, so the same bits, for the tiered
    # indicator (auto: its batching rule sees other batches) and LAPACK's,
    # geometric (von Wagner) and linear (Shin's alpha, from below zero) scans,
    # and with no bisection step (the scan's bracket itself)
    from squealjax.kernels import batching

    name, over, lo, hi = CASES[case]
    params = _case(case)[0]
    mdl, opts = sj.model(name), _opts(method)
    values, shape = mdl.resolve(params, exclude=(over,))
    search = opts.search
    static = (mdl, opts.indicator(mdl), over, tuple(float(x) for x in search.scan(lo, hi)),
              search.is_log(lo, hi), search.bisection_steps(lo, hi) if steps is None else steps)
    one = batching.evaluate(_search_one_loop, static, values, shape)
    two = batching.evaluate(_search_two_phases, static, values, shape)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)
    assert set(np.unique(one[1])) >= {int(sj.Status.CROSSING)}  # crossings were bisected
