"""The two-DOF fast path (squealjax.kernels.quartic) against the reference:
characteristic quartic, tolerance, tiered Hurwitz classification (random
points of every model, undamped Hoffmann, points next to von Wagner's
boundary), closed-form roots against scipy, critical parameters of
method="auto" against method="eigenvalues", onset frequency, batching."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import references as R
import squealjax as sj
from squealjax import compilation_cache
from squealjax.errors import ParameterError
from squealjax.kernels import quartic as Q
from squealjax.kernels import state

MODELS = ["vonwagner", "shin", "hoffmann", "popp", "popp-preload"]

# one compiled program each, shared by every model (matrices in, not
# parameters) and by every test (fixed batch sizes): compilation dominates
_N = 10000
_N_ROOTS = 2000
_indicator_jit = jax.jit(jax.vmap(Q.hurwitz_indicator_matrices))
_reference_jit = jax.jit(jax.vmap(lambda M, D, K: state.stability_margin(state.state_matrix(M, D, K))))
_tiers_jit = jax.jit(Q.tiers)
_roots_jit = jax.jit(Q.quartic_roots, static_argnums=3)


def _fixed(fn, size, *arrays):
    """``fn`` over ``arrays`` in pieces of exactly ``size`` (the last padded by repetition)."""
    n = arrays[0].shape[0]
    pieces = []
    for start in range(0, n, size):
        part = [x[start : start + size] for x in arrays]
        pad = size - part[0].shape[0]
        part = [np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]) if pad else x for x in part]
        pieces.append(np.asarray(fn(*part))[: size - pad])
    return np.concatenate(pieces)


def _indicator(M, D, K):
    return _fixed(_indicator_jit, _N, M, D, K)


def _reference(M, D, K):
    return _fixed(_reference_jit, _N, M, D, K)


def _tiers(M, D, K):
    return _fixed(_tiers_jit, _N, M, D, K)


def _roots(M, D, K, refine):
    return _fixed(lambda *x: _roots_jit(*x, refine), _N_ROOTS, M, D, K)


def _wide_params(name, rng, n):
    """Random points over wider ranges than references.RANGES (several
    parameters varied at once, zero damping included)."""
    u = lambda a, b: rng.uniform(a, b, n)  # noqa: E731
    lu = lambda a, b: np.exp(rng.uniform(np.log(a), np.log(b), n))  # noqa: E731
    if name == "vonwagner":
        return dict(k=lu(1e5, 1e8), d=u(0, 50), N0=lu(100, 3e4), mu=u(0, 1.2), r=u(0.05, 0.2),
                    Omega=lu(1e-1, 1e4), d_t=u(0, 1))
    if name == "shin":
        return dict(m1=lu(0.1, 5), m2=lu(0.1, 5), c1=u(0, 10), c2=u(0, 10), k1=lu(1e3, 1e6), k2=lu(1e3, 1e6),
                    N=u(0, 5000), alpha=u(-5e-3, 5e-3))
    if name == "hoffmann":
        return dict(m=lu(0.1, 10), k1=lu(1e3, 1e5), k2=lu(1e3, 1e5), k3=lu(1e3, 1e5),
                    alpha1=u(-np.pi, np.pi), alpha2=u(-np.pi, np.pi), mu=u(0, 1.5))
    p = dict(m=lu(0.1, 10), J=lu(1e-4, 1e-2), d1=u(0, 5) * (rng.random(n) < 0.8),
             d2=u(0, 5e-3) * (rng.random(n) < 0.8), c1=lu(1e4, 1e6), c2=lu(10, 1e3), c3=lu(1e4, 1e6),
             s=u(-0.03, 0.03), h=u(-0.05, 0.05), mu=u(0, 1.5))
    if name == "popp-preload":
        p["N0"] = u(0, 500)
    return p


def _matrices(name, params):
    """M, D, K of ``name`` at the points ``params`` (1-D arrays), by the package's model."""
    mdl = sj.model(name)
    values, shape = mdl.resolve(params)
    values = {k: jnp.asarray(np.broadcast_to(v, shape)) for k, v in values.items()}
    with jax.enable_x64(True):
        return tuple(np.asarray(X) for X in jax.vmap(mdl.build)(values))


def _general(rng, n, damping=1.0):
    """General 2 x 2 M (not symmetric), D, K over several decades."""
    M = np.eye(2) + 0.4 * rng.normal(size=(n, 2, 2))
    D = damping * rng.normal(size=(n, 2, 2))
    K = rng.normal(size=(n, 2, 2)) * 10 ** rng.uniform(-1, 3, size=(n, 1, 1))
    return M, D, K


# ---------------------------------------------------------------------------
# quartic and tolerance
# ---------------------------------------------------------------------------
def test_coefficients_are_the_determinant():
    rng = np.random.default_rng(1)
    M, D, K = _general(rng, 2000)
    a = np.stack([np.asarray(c) for c in Q.quartic_coefficients(M, D, K)], -1)  # a4 ... a0
    lam = rng.normal(size=2000) + 1j * rng.normal(size=2000) * 10 ** rng.uniform(-2, 2, 2000)
    Q_ = lam[:, None, None] ** 2 * M + lam[:, None, None] * D + K
    det = np.linalg.det(Q_)
    powers = lam[:, None] ** np.arange(4, -1, -1)
    poly = np.sum(a * powers, -1)
    scale = np.sum(np.abs(a) * np.abs(powers), -1)
    assert np.max(np.abs(poly - det) / scale) < 1e-13
    # leading and constant coefficients
    np.testing.assert_allclose(a[:, 0], np.linalg.det(M), rtol=1e-12)
    np.testing.assert_allclose(a[:, 4], np.linalg.det(K), rtol=1e-10, atol=1e-12 * np.abs(K).max())


@pytest.mark.parametrize("name", MODELS)
def test_coefficients_match_numpy_poly_of_eigenvalues(name):
    rng = np.random.default_rng(2)
    M, D, K = _matrices(name, R.random_params(name, rng, 300))
    a = np.stack([np.asarray(c) for c in Q.quartic_coefficients(M, D, K)], -1)
    lam = np.linalg.eigvals(R.state_matrix(M, D, K))
    ref = np.stack([np.poly(x) for x in lam]).real * a[:, :1]
    scale = np.abs(lam).max(-1, keepdims=True) ** np.arange(0, 5) * np.abs(a[:, :1])
    assert np.max(np.abs(a - ref) / scale) < 1e-12


def test_tolerance_follows_the_reference():
    """The elementwise base tolerance and balancing must equal
    state.stability_tolerance on the reference's own state matrix."""
    rng = np.random.default_rng(3)
    for M, D, K in [_general(rng, 500), _matrices("vonwagner", R.random_params("vonwagner", rng, 500))]:
        a4 = np.linalg.det(M)
        base, bal = (np.asarray(x) for x in Q._tolerances(M, D, K, jnp.asarray(a4)))
        A = state.state_matrix(jnp.asarray(M), jnp.asarray(D), jnp.asarray(K))
        np.testing.assert_allclose(base, np.asarray(state.stability_tolerance(A)), rtol=1e-13)
        n21 = np.max(np.sum(np.abs(np.asarray(A)[:, 2:, :2]), -1), -1)
        np.testing.assert_allclose(bal, np.sqrt(n21), rtol=1e-13)


def test_rsqrt_below_is_below_and_within_5e_6():
    """The multiplication-only 1/sqrt of the tier-1 tolerance bracket, against
    numpy's correctly rounded sqrt: never above the root (beyond the last
    bit's rounding) and below it by < 5e-6, over every binade's worth of
    exponents (the guess repeats every two binades: 2^20 mantissas of an
    even and of an odd one) and random values over the whole normal range."""
    rng = np.random.default_rng(31)
    mant = 1.0 + np.arange(1 << 20) / (1 << 20)
    x = np.concatenate([mant, 2.0 * mant, 2.0 ** rng.uniform(-1021, 1023, 1 << 16),
                        [Q._TINY, Q._MAX, 1.0, 4.0, 2.0]])
    with jax.enable_x64(True):
        y = np.asarray(jax.jit(Q._rsqrt_below)(jnp.asarray(x)))
    ratio = y * np.sqrt(x)  # 1/sqrt(x) * sqrt(x), up to 2 ulp of rounding
    assert ratio.max() <= 1.0 + 4 * Q._EPS
    assert ratio.min() > 1.0 - 5e-6


def _bracket(M, D, K):
    with jax.enable_x64(True):
        a4 = jnp.asarray(np.linalg.det(M))
        lo, hi = (np.asarray(x) for x in jax.jit(Q._tolerance_bracket)(M, D, K, a4))
        base, _ = (np.asarray(x) for x in Q._tolerances(M, D, K, a4))
    return lo, hi, base


def test_tolerance_bracket_encloses_base_and_cap_tightly():
    """tier1_class's shifts: s_lo <= base and s_hi >= base * cap, within
    twice the slack, on general matrices, every model's random points, and
    the edges (no stiffness, so bal = 1; huge and tiny norms)."""
    rng = np.random.default_rng(32)
    cases = [_general(rng, 4000), _general(rng, 500, damping=0.0)]
    cases += [_matrices(name, R.random_params(name, rng, 2000)) for name in MODELS]
    M, D, K = _general(rng, 300)
    cases += [(M, D, 0.0 * K), (M, D, 1e300 * K), (M, 1e-150 * D, 1e-290 * K), (M, D, 1e-320 * K)]
    for M, D, K in cases:
        lo, hi, base = _bracket(M, D, K)
        cap = base * Q.KAPPA_CAP
        assert (lo <= base).all() and (hi >= cap).all()
        assert (lo >= base * (1 - 2 * Q.TOLERANCE_SLACK)).all()
        assert (hi <= cap * (1 + 2 * Q.TOLERANCE_SLACK)).all()


def test_tolerance_bracket_is_nan_where_the_norm_is_not_finite():
    # ||A21|| infinite (an overflowing M^-1 K, no NaN on the way) or NaN (an
    # infinite K of mixed signs): no bracket, so tier 1 leaves the point open
    M, D, K = _general(np.random.default_rng(33), 3)
    M[0], K[0] = 0.5 * np.eye(2), np.full((2, 2), 1e308)
    K[1:] = K[1:] * np.array([np.inf, np.nan])[:, None, None]
    with jax.enable_x64(True):
        k, _ = Q._minv_products(M, D, K, jnp.asarray(np.linalg.det(M)))
    assert np.isinf(np.asarray(k[0])[0])  # the overflow case is what it says
    lo, hi, _ = _bracket(M, D, K)
    assert np.isnan(lo).all() and np.isnan(hi).all()
    with jax.enable_x64(True):
        code = np.asarray(jax.jit(Q.tier1_class)(M, D, K))
    assert (code == Q.CLASS_OPEN).all()


# ---------------------------------------------------------------------------
# classification
# ---------------------------------------------------------------------------
def _agreement(M, D, K):
    return _indicator(M, D, K) > 0, _reference(M, D, K) > 0, _tiers(M, D, K)


@pytest.mark.parametrize("name", MODELS)
def test_classification_matches_reference(name):
    """10^4 random points per model (half from the shared sampling ranges, half
    over wider ranges with zero damping): identical classification."""
    rng = np.random.default_rng(10 + MODELS.index(name))
    params = [R.random_params(name, rng, 5000), _wide_params(name, rng, 5000)]
    mats = [_matrices(name, p) for p in params]
    M, D, K = (np.concatenate(x) for x in zip(*mats))
    fast, ref, tiers = _agreement(M, D, K)
    assert np.array_equal(fast, ref), f"{np.sum(fast != ref)} disagreements, tiers {tiers[fast != ref]}"
    assert 0.02 < ref.mean() < 0.98  # both classes present
    # the fast tier decides nearly everything; LAPACK is the rare exception
    assert np.mean(tiers == 1) > 0.9
    assert np.mean(tiers == 3) < 0.01


def test_undamped_hoffmann_stable_below_mu_crit_unstable_above():
    """Undamped (a3 = a1 = 0): marginally stable points come out stable, and the
    shift makes them decidable by the Hurwitz tier itself."""
    rng = np.random.default_rng(20)
    stiff, mu_crit = R.random_hoffmann(rng, 4000)
    below = mu_crit * rng.uniform(0.0, 0.98, mu_crit.size)
    above = mu_crit * rng.uniform(1.02, 2.0, mu_crit.size)
    for mu, unstable in ((below, False), (above, True)):
        M, D, K = _matrices("hoffmann", dict(stiff, mu=mu))
        assert np.all(D == 0)
        fast, ref, tiers = _agreement(M, D, K)
        assert np.all(fast == unstable) and np.all(ref == unstable)
        if not unstable:
            assert np.all(tiers == 1)
    # close to coalescence: the tiers hand over, classification stays exact
    gap = 10.0 ** rng.uniform(-8, -2, mu_crit.size)
    for mu, unstable in ((mu_crit * (1 - gap), False), (mu_crit * (1 + gap), True)):
        fast, ref, _ = _agreement(*_matrices("hoffmann", dict(stiff, mu=mu)))
        assert np.all(fast == unstable) and np.all(ref == unstable)


def test_classification_next_to_the_vonwagner_boundary():
    """Points within 1e-6 (and 1e-9) relative of the reference's critical speed
    of random parameter sets: identical classification, and both sides present."""
    rng = np.random.default_rng(21)
    p = R.random_params("vonwagner", rng, 128, exclude=("Omega",))
    res = sj.Options(method="eigenvalues").critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    ok = res.status == sj.Status.CROSSING
    assert ok.sum() > 30
    crit = res.value[ok]
    rows = {k: np.repeat(v[ok], 50) for k, v in p.items()}
    for width in (1e-6, 1e-9):
        omega = np.repeat(crit, 50) * (1 + width * rng.uniform(-1, 1, crit.size * 50))
        fast, ref, tiers = _agreement(*_matrices("vonwagner", dict(rows, Omega=omega)))
        assert np.array_equal(fast, ref), f"{np.sum(fast != ref)} disagreements at {width}"
        assert 0.3 < ref.mean() < 0.7
        assert np.any(tiers == 2)  # the boundary is tier 2's job
    # through the public API as well
    omega = np.repeat(crit, 50) * (1 + 1e-6 * rng.uniform(-1, 1, crit.size * 50))
    np.testing.assert_array_equal(
        sj.is_stable("vonwagner", Omega=omega, **rows),
        sj.Options(method="eigenvalues").is_stable("vonwagner", Omega=omega, **rows),
    )


def test_tier2_hands_on_a_margin_within_its_rounding():
    """A von Wagner point 1.3e-12 relative above its critical speed (from the
    near-boundary test's draw): the top pair's growth rate equals its
    tolerance to 5.6e-14 1/s by tier 2 and is 3.9e-13 below it by LAPACK,
    both within tier 2's error bound of 3e-11 (LAPACK on an AMD EPYC gave
    the stable sign, tier 2 had decided unstable). Tier 2 must not decide
    a sign it does not know: the point goes to tier 3, and the indicator
    then agrees with the reference wherever it runs."""
    p = dict(h=0.018385091991818474, r=0.14746901822672187, Theta=0.1346085955857811,
             Phi=0.22528091549180207, k_t=36513778.623782404, d_t=0.03472973434968177, k=8749652.303986046,
             d=3.016476424327028, N0=850.144821827073, mu=0.18672779026902273, Omega=129.29072818371395)
    M, D, K = _matrices("vonwagner", {k: np.array([v]) for k, v in p.items()})
    value, reliable = Q.root_margin(M[0], D[0], K[0])
    assert abs(float(value)) < 1e-3 and not bool(reliable)
    assert int(Q.tiers(M[0], D[0], K[0])) == 3
    fast, ref, _ = _agreement(M, D, K)
    assert np.array_equal(fast, ref)


def test_indicator_per_point_and_nested_vmap_agree():
    rng = np.random.default_rng(22)
    M, D, K = _matrices("vonwagner", R.random_params("vonwagner", rng, 64))
    flat = _indicator(M, D, K)[:64]
    nested = np.asarray(
        jax.jit(jax.vmap(jax.vmap(Q.hurwitz_indicator_matrices)))(
            M.reshape(8, 8, 2, 2), D.reshape(8, 8, 2, 2), K.reshape(8, 8, 2, 2)
        )
    ).reshape(-1)
    single = jax.jit(Q.hurwitz_indicator_matrices)
    one = np.array([float(single(M[i], D[i], K[i])) for i in range(8)])
    np.testing.assert_array_equal(flat, nested)
    np.testing.assert_array_equal(np.sign(flat[:8]), np.sign(one))
    np.testing.assert_allclose(flat[:8], one, rtol=1e-12)


def test_hurwitz_method_is_for_two_dof_only():
    three = sj.Model(
        name="three-masses",
        title="three unit masses on springs",
        reference="test",
        ndof=3,
        parameters=(sj.Parameter("k", "N/m", 1.0, "stiffness", 0.0),),
        matrices=lambda p: (sj.matrix([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]) + 0 * p["k"],
                            sj.matrix([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]) + 0 * p["k"],
                            sj.matrix([[2 * p["k"], -p["k"], 0], [-p["k"], 2 * p["k"], -p["k"]],
                                       [0, -p["k"], 2 * p["k"]]])),
    )
    with pytest.raises(ParameterError, match="two-DOF"):
        sj.Options(method="hurwitz").is_stable(three)
    assert bool(sj.is_stable(three))  # "auto" falls back to the eigenvalue indicator


# ---------------------------------------------------------------------------
# roots
# ---------------------------------------------------------------------------
EIG_RTOL = 1e-10


@pytest.mark.parametrize("name", MODELS)
def test_roots_match_scipy(name):
    rng = np.random.default_rng(30 + MODELS.index(name))
    params = R.random_params(name, rng, 1000)
    wide = _wide_params(name, rng, 1000)
    M, D, K = (np.concatenate(x) for x in zip(_matrices(name, params), _matrices(name, wide)))
    ref = R.eigvals_scipy(R.state_matrix(M, D, K))
    scale = np.abs(ref).max(-1)
    for refine in (False, True):
        lam = _roots(M, D, K, refine)
        assert lam.dtype == np.complex128 and lam.shape == (M.shape[0], 4)
        err = R.match_distance(lam, ref) / scale
        assert err.max() <= EIG_RTOL, f"refine={refine}: worst {err.max():.2e}"
        # order of state.eigenvalues: decreasing real part, ties by increasing imag
        assert np.all(np.diff(lam.real, axis=-1) <= 0)
        tie = np.diff(lam.real, axis=-1) == 0
        assert np.all(np.diff(lam.imag, axis=-1)[tie] >= 0)
    assert err.max() <= 1e-13  # refined: LAPACK-level


def test_roots_of_general_matrices():
    rng = np.random.default_rng(31)
    for damping in (1.0, 1e-3, 0.0):
        M, D, K = _general(rng, 4000, damping)
        ref = np.linalg.eigvals(R.state_matrix(M, D, K))
        lam = _roots(M, D, K, True)
        scale = np.abs(ref).max(-1)
        sep = np.min(np.abs(ref[:, :, None] - ref[:, None, :]) + 1e300 * np.eye(4), axis=(1, 2)) / scale
        err = R.match_distance(lam, ref) / scale
        assert np.all(np.isfinite(lam))
        assert err[sep > 1e-3].max() <= EIG_RTOL
        assert err.max() <= 1e-6


def test_roots_near_coalescence_lose_half_the_digits_only():
    """Hoffmann just around mu_crit: a nearly defective double pair. Errors grow
    like eps / distance up to ~sqrt(eps) at the double root, like LAPACK's."""
    rng = np.random.default_rng(32)
    stiff, mu_crit = R.random_hoffmann(rng, 500)
    for gap in (1e-4, 1e-8, 0.0):
        for side in (-1, 1):
            M, D, K = _matrices("hoffmann", dict(stiff, mu=mu_crit * (1 + side * gap)))
            ref = R.eigvals_scipy(R.state_matrix(M, D, K))
            lam = _roots(M, D, K, True)
            err = R.match_distance(lam, ref) / np.abs(ref).max(-1)
            assert err.max() <= (1e-9 if gap >= 1e-4 else 1e3 * np.sqrt(R.EPS))


def test_api_eigenvalues_use_the_fast_path_for_two_dof():
    rng = np.random.default_rng(33)
    p = R.random_params("popp", rng, 100)
    fast = sj.eigenvalues("popp", **p)
    slow = sj.Options(method="eigenvalues").eigenvalues("popp", **p)
    assert R.match_distance(fast, slow).max() <= 1e-13 * np.abs(slow).max()
    ls = sj.least_stable("popp", **p)
    np.testing.assert_allclose(ls.growth_rate, fast.real.max(-1), rtol=0, atol=1e-13 * np.abs(slow).max())


# ---------------------------------------------------------------------------
# critical parameters and onset frequency
# ---------------------------------------------------------------------------
CRITICAL_CASES = [
    ("vonwagner", "Omega", 1e-2, 1e4),
    ("hoffmann", "mu", 0.0, 5.0),
    ("popp", "mu", 0.0, 2.0),
]


@pytest.mark.parametrize("name, over, lo, hi", CRITICAL_CASES)
def test_critical_auto_equals_eigenvalues(name, over, lo, hi):
    rng = np.random.default_rng(40)
    if name == "hoffmann":
        p, _ = R.random_hoffmann(rng, 128)
    else:
        p = R.random_params(name, rng, 128, exclude=(over,))
    fast = sj.Options(method="auto").critical_result(name, over, lo, hi, **p)
    ref = sj.Options(method="eigenvalues").critical_result(name, over, lo, hi, **p)
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.changes, ref.changes)
    assert np.any(fast.status == sj.Status.CROSSING)
    # Each search stops where its own indicator is within rounding noise of
    # zero (the fast one at critical_hurwitz.NOISE_LEVEL, LAPACK's margin
    # jitters by ~1e-12 1/s), a band ~1e-11 wide in the speed that widens to
    # ~2e-10 where the growth rate crosses zero flatly (measured in review:
    # worst 1.7e-10 of 9260 crossings), and which point of the band
    # is reported depends on the search's path; the boundaries themselves
    # differ by up to (kappa - 1) times the tolerance's shift (KAPPA_SLACK):
    # the documented agreement is 1e-9. (1e-10 held here until the ITP steps
    # changed: then one of these 128 von Wagner points differed by 1.04e-10.)
    np.testing.assert_allclose(fast.value, ref.value, rtol=1e-9)


def test_onset_frequency_at_the_boundary():
    rng = np.random.default_rng(41)
    p = R.random_params("vonwagner", rng, 128, exclude=("Omega",))  # 128: compiled already
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, **p)
    ok = res.status == sj.Status.CROSSING
    rows = {k: v[ok] for k, v in p.items()}
    M, D, K = _matrices("vonwagner", dict(rows, Omega=res.value[ok]))
    f = np.asarray(Q.onset_frequency(M, D, K))
    lam = np.linalg.eigvals(R.state_matrix(M, D, K))
    top = lam[np.arange(len(lam)), np.argmax(lam.real + 1e-300 * lam.imag, -1)]
    np.testing.assert_allclose(f, np.abs(top.imag) / (2 * np.pi), rtol=1e-7)
    # undamped Hoffmann at coalescence: the double frequency sqrt(a2 / (2 a4))
    stiff, mu_crit = R.random_hoffmann(rng, 64)
    M, D, K = _matrices("hoffmann", dict(stiff, mu=mu_crit))
    a4, _, a2, _, _ = (np.asarray(c) for c in Q.quartic_coefficients(M, D, K))
    np.testing.assert_allclose(np.asarray(Q.onset_frequency(M, D, K)), np.sqrt(a2 / (2 * a4)) / (2 * np.pi),
                               rtol=1e-12)


def test_compilation_cache_helper(tmp_path):
    old = jax.config.jax_compilation_cache_dir
    try:
        path = compilation_cache.enable(str(tmp_path / "cache"))
        assert jax.config.jax_compilation_cache_dir == path
    finally:
        jax.config.update("jax_compilation_cache_dir", old)


@pytest.mark.parametrize("name", ["vonwagner", "popp", "shin", "hoffmann"])
def test_classification_tier_decides_a_subset_of_the_indicator_tier(name):
    # tier1_class uses the coarse H3 bound: where it decides, tier 1 with the
    # full bound (hurwitz_test) decides the same, and it decides almost as much
    M, D, K = _matrices(name, R.random_params(name, np.random.default_rng(21), 4096))
    with jax.enable_x64(True):
        code = np.asarray(jax.jit(Q.tier1_class)(M, D, K))
        value, decided = (np.asarray(x) for x in jax.jit(Q.hurwitz_test)(M, D, K))
    stable, unstable = code == Q.CLASS_STABLE, code == Q.CLASS_UNSTABLE
    assert (decided[stable] & (value[stable] <= 0)).all()
    assert (decided[unstable] & (value[unstable] > 0)).all()
    assert (stable | unstable).mean() >= 0.99 * decided.mean()
