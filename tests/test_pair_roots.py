"""The fast two-pair eigenvalue kernel (squealjax.kernels.pair_roots) against
LAPACK (scipy) and closed forms: random and wide-range points of every model,
general matrices, the approach to a coalescence, undamped points, and its
general fallback (which points take it, and that they get exactly it)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import references as R
import squealjax as sj
from squealjax.kernels import pair_roots as PR
from squealjax.kernels import quartic as Q
from test_quartic import MODELS, _fixed, _general, _matrices, _wide_params

#: One compiled size for every call (compilation dominates these tests).
_N = 2000
_eig_jit = jax.jit(jax.vmap(PR.eigenvalues_matrices))
_ok_jit = jax.jit(lambda M, D, K: PR.pair_roots(M, D, K)[2])
_general_jit = jax.jit(Q.quartic_roots, static_argnums=3)

#: LAPACK-level: the refined root's error is the rounding of det Q(lambda)
#: from the matrix entries over |det Q'(lambda)|, a few eps |lambda| for
#: roots that are not nearly double (LAPACK's own error is of the same
#: size); measured <= 6e-14 on the points below.
RTOL = 1e-13


def _eig(M, D, K):
    return _fixed(_eig_jit, _N, M, D, K)


def _ok(M, D, K):
    return _fixed(_ok_jit, _N, M, D, K).astype(bool)


def _sorted_like_the_reference(lam):
    assert np.all(np.diff(lam.real, axis=-1) <= 0)
    tie = np.diff(lam.real, axis=-1) == 0
    assert np.all(np.diff(lam.imag, axis=-1)[tie] >= 0)


@pytest.mark.parametrize("name", MODELS)
def test_matches_lapack_on_random_and_wide_points(name):
    rng = np.random.default_rng(70 + MODELS.index(name))
    typical = _matrices(name, R.random_params(name, rng, _N))
    wide = _matrices(name, _wide_params(name, rng, _N))
    for label, (M, D, K) in (("typical", typical), ("wide", wide)):
        ref = R.eigvals_scipy(R.state_matrix(M, D, K))
        lam = _eig(M, D, K)
        assert lam.dtype == np.complex128 and lam.shape == (_N, 4)
        err = R.match_distance(lam, ref) / np.abs(ref).max(-1)
        assert err.max() <= RTOL, f"{label}: worst {err.max():.2e}"
        _sorted_like_the_reference(lam)
        ok = _ok(M, D, K)
        if label == "typical":  # the fast path is the one brake points take
            assert ok.mean() >= 0.98, f"fast path on {ok.mean():.3f} only"
        # these wide ranges include overdamped and real-root points: some fall back
        if label == "wide" and name in ("hoffmann", "popp", "popp-preload"):
            assert (~ok).any()


def test_general_matrices_and_their_fallback():
    """Non-symmetric M, D, K over decades, damped to undamped: roots that are
    well separated are LAPACK-accurate whichever path took them, and the
    points the fast path declines get exactly the general factorisation."""
    rng = np.random.default_rng(71)
    for damping in (1.0, 1e-3, 0.0):
        M, D, K = _general(rng, _N, damping)
        ref = np.linalg.eigvals(R.state_matrix(M, D, K))
        lam = _eig(M, D, K)
        scale = np.abs(ref).max(-1)
        sep = np.min(np.abs(ref[:, :, None] - ref[:, None, :]) + 1e300 * np.eye(4), axis=(1, 2)) / scale
        err = R.match_distance(lam, ref) / scale
        assert np.all(np.isfinite(lam))
        assert err[sep > 1e-3].max() <= 1e-12
        assert err.max() <= 1e-6  # nearly double roots: ~sqrt(eps) at worst
        ok = _ok(M, D, K)
        assert ok.any() and (~ok).sum() > PR.FALLBACK_BUFFER  # several passes of the fallback loop
        general = _fixed(lambda *x: _general_jit(*x, True), _N, M, D, K)
        np.testing.assert_array_equal(lam[~ok], general[~ok])


def test_approach_to_coalescence():
    """Hoffmann around mu_crit: a nearly defective double pair. The error
    grows like eps / distance, up to ~sqrt(eps) at the double root (LAPACK's
    behaviour); the fast path declines the points where its Newton step is
    no longer in the quadratic regime (measured: none at 1e-4 from mu_crit,
    15% at 1e-6, 85% at 1e-8; where it accepts, its error is that of the
    general path on the declined points at the same distance)."""
    rng = np.random.default_rng(72)
    stiff, mu_crit = R.random_hoffmann(rng, _N // 2)
    for gap in (1e-2, 1e-4, 1e-8, 0.0):
        for side in (-1, 1):
            M, D, K = _matrices("hoffmann", dict(stiff, mu=mu_crit * (1 + side * gap)))
            ref = R.eigvals_scipy(R.state_matrix(M, D, K))
            lam = _fixed(_eig_jit, _N // 2, M, D, K)
            err = R.match_distance(lam, ref) / np.abs(ref).max(-1)
            assert err.max() <= (1e-9 if gap >= 1e-4 else 1e3 * np.sqrt(R.EPS)), (gap, side, err.max())
            ok = _fixed(_ok_jit, _N // 2, M, D, K).astype(bool)
            if gap == 1e-2:
                assert ok.all() and err.max() <= RTOL
            if gap == 0.0:  # (mu_crit rounded: separated by ~sqrt(eps)) declined almost everywhere
                assert ok.mean() <= 0.01


def test_undamped_roots_are_imaginary_at_the_closed_form_frequencies():
    """Hoffmann below mu_crit has no damping: lambda = +-i w exactly, w^2 the
    eigenvalues of M^-1 K (numpy, not the quartic)."""
    rng = np.random.default_rng(73)
    stiff, mu_crit = R.random_hoffmann(rng, _N)
    M, D, K = _matrices("hoffmann", dict(stiff, mu=0.5 * mu_crit))
    assert not D.any()
    lam = _eig(M, D, K)
    w = np.sqrt(np.sort(np.linalg.eigvals(np.linalg.solve(M, K)).real, axis=-1))  # (n, 2) ascending
    scale = w.max(-1)
    assert np.all(np.abs(lam.real) <= 4 * R.EPS * scale[:, None])
    # the reference order for equal real parts: -w2, -w1, w1, w2 (ties broken by imag)
    expected = np.stack([-w[:, 1], -w[:, 0], w[:, 0], w[:, 1]], axis=-1)
    close = np.abs(lam.real).max(-1) == 0  # exactly tied real parts: the full order is fixed
    assert np.all(np.abs(np.sort(lam.imag, -1) - expected) <= 1e-13 * scale[:, None])
    assert np.all(lam.imag[close] == np.sort(lam.imag[close], -1))
    assert _ok(M, D, K).all()


def test_conjugates_are_exact():
    rng = np.random.default_rng(74)
    M, D, K = _matrices("vonwagner", R.random_params("vonwagner", rng, _N))
    lam = _eig(M, D, K)
    ok = _ok(M, D, K)
    a, b = lam[ok][:, [0, 2]], lam[ok][:, [1, 3]]  # members of each pair, sorted imag-ascending
    np.testing.assert_array_equal(a, np.conj(b))


def test_per_point_nested_and_flat_batches_agree():
    """The per-point kernel (lax.cond between the paths), a nested vmap and
    the flat batch: the same roots on fast and on declined points."""
    rng = np.random.default_rng(75)
    M, D, K = _general(rng, 16, 1.0)
    ok = np.asarray(PR.pair_roots(jnp.asarray(M), jnp.asarray(D), jnp.asarray(K))[2])
    assert ok.any() and (~ok).any()
    flat = np.asarray(jax.jit(jax.vmap(PR.eigenvalues_matrices))(M, D, K))
    nested = np.asarray(jax.jit(jax.vmap(jax.vmap(PR.eigenvalues_matrices)))(
        *(X.reshape(4, 4, 2, 2) for X in (M, D, K)))).reshape(16, 4)
    np.testing.assert_array_equal(nested, flat)
    one = jax.jit(PR.eigenvalues_matrices)
    scale = np.abs(flat).max(-1, keepdims=True)
    for i in range(16):
        # one point compiles another program (unbatched, fused differently): a few ulp
        assert np.abs(np.asarray(one(M[i], D[i], K[i])) - flat[i]).max() <= 8 * R.EPS * scale[i, 0]


def test_api_uses_it_for_two_dof_and_handles_empty_input():
    rng = np.random.default_rng(76)
    p = R.random_params("vonwagner", rng, 300)
    lam = sj.eigenvalues("vonwagner", **p)
    M, D, K = _matrices("vonwagner", p)
    kernel = np.asarray(jax.jit(jax.vmap(PR.eigenvalues_matrices))(M, D, K))
    # the API builds the matrices inside the kernel (fused differently): a few ulp
    assert np.abs(lam - kernel).max(-1).max() <= 8 * R.EPS * np.abs(kernel).max()
    np.testing.assert_array_equal(lam[:, [0, 2]], np.conj(lam[:, [1, 3]]))  # this kernel's exact conjugates
    empty = sj.eigenvalues("vonwagner", k=np.array([]))
    assert empty.shape == (0, 4) and empty.dtype == np.complex128
    ls = sj.least_stable("vonwagner", k=np.zeros((0, 3)))
    assert ls.growth_rate.shape == (0, 3) and ls.growth_rate.dtype == np.float64
    assert sj.is_stable("vonwagner", k=np.zeros((2, 0))).shape == (2, 0)
    res = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, k=np.array([]))
    assert res.value.shape == res.status.shape == res.changes.shape == (0,)


def test_api_runs_the_general_path_only_on_declined_points(monkeypatch):
    """The API's two passes (analysis.Options._eigen_outputs): the fast pass
    everywhere, the general factorisation in a program of its own on the
    points it declines. Hoffmann's model at its closed-form mu_crit (every
    other point: coalesced, defective pairs) declines; the answers match
    LAPACK where the roots are simple and to the double root's sqrt(eps)
    where they coalesce, and a call that declines nothing never runs (so
    never compiles) the second kernel."""
    from squealjax.kernels import batching

    stiffness, mu_crit = R.random_hoffmann(np.random.default_rng(77), 300)
    p = {**stiffness, "mu": np.where(np.arange(300) % 2 == 0, mu_crit, 0.5 * mu_crit)}
    values, shape = sj.model("hoffmann").resolve(p)
    _, trusted = batching.evaluate(PR.fast_eigenvalues, (sj.model("hoffmann"),), values, shape, 256, looped=True)
    assert not trusted[::2].any() and trusted[1::2].all()  # the coalesced points, and only those, decline
    calls = []
    evaluate = batching.evaluate

    spread = {}

    def recording(point_fn, *args, **kwargs):
        at = kwargs.get("at")
        calls.append((point_fn.__name__, None if at is None else len(at)))
        spread[point_fn.__name__] = kwargs.get("spread", False)
        return evaluate(point_fn, *args, **kwargs)

    monkeypatch.setattr(batching, "evaluate", recording)
    lam = sj.eigenvalues("hoffmann", **{k: v.reshape(20, 15) for k, v in p.items()})
    assert calls == [("fast_eigenvalues_checked", None), ("general_eigenvalues", 150)]
    assert spread == {"fast_eigenvalues_checked": True, "general_eigenvalues": False}  # LAPACK: one device
    assert lam.shape == (20, 15, 4)
    lam = lam.reshape(300, 4)
    ref = np.stack([R.eigvals_scipy(R.state_matrix(*R.matrices("hoffmann", {k: v[i] for k, v in p.items()})))
                    for i in range(300)])
    scale = np.abs(ref).max(-1)
    dist = np.array([R.match_distance(lam[i], ref[i]) for i in range(300)]) / scale
    assert dist[1::2].max() <= 1e-12  # simple roots, the first pass's
    assert dist[::2].max() <= 1e-6  # a double root: ~sqrt(eps) for any method
    calls.clear()
    ls = sj.least_stable("hoffmann", **p)
    assert calls == [("fast_least_stable_checked", None), ("general_least_stable", 150)]
    # another program (the least-stable kernels), fused otherwise: an ulp or two of |lambda|
    assert np.all(np.abs(ls.growth_rate - lam.real.max(-1)) <= 4 * R.EPS * scale)
    calls.clear()
    sj.eigenvalues("hoffmann", **{k: v[1::2] for k, v in p.items()})  # none declines: no second kernel
    assert calls == [("fast_eigenvalues_checked", None)]


def _with_roots(rng, p, q):
    """M, D, K with det(lambda^2 M + lambda D + K) = det(T S) prod_i (lambda^2 + p_i lambda + q_i)."""
    n = p.shape[0]
    T, S = rng.normal(size=(n, 2, 2)), rng.normal(size=(n, 2, 2))
    diag = lambda v: np.einsum("ni,ij->nij", v, np.eye(2))  # noqa: E731
    return T @ S, T @ diag(p) @ S, T @ diag(q) @ S


def test_mirrored_pairs_where_odd_coefficients_are_rounding_noise():
    """Roots +-z, +-conj(z) (a3 = a1 = 0 up to rounding): the fast path
    declines them (two real-part signs), and the general factorisation must
    not prefer a wrong candidate because its residual is measured against
    noise-sized coefficients (it did: roots 16% off, found in review)."""
    rng = np.random.default_rng(77)
    z = rng.normal(size=_N) + 1j * rng.normal(size=_N)
    p = np.stack([-2 * z.real, 2 * z.real], 1)
    q = np.stack([np.abs(z) ** 2, np.abs(z) ** 2], 1)
    M, D, K = _with_roots(rng, p, q)
    lam = _eig(M, D, K)
    exact = np.stack([z, np.conj(z), -z, -np.conj(z)], -1)
    scale = np.abs(exact).max(-1)
    sep = np.min(np.abs(exact[:, :, None] - exact[:, None, :]) + 1e300 * np.eye(4), axis=(1, 2)) / scale
    # the built matrices round the roots by ~cond(T S) eps: 1e-8 is far below the defect's 1e-1
    err = R.match_distance(lam, exact) / scale
    assert err[sep > 1e-3].max() <= 1e-8, f"worst {err[sep > 1e-3].max():.2e}"


def test_empty_batch():
    empty = np.zeros((0, 2, 2))
    lam = jax.jit(jax.vmap(PR.eigenvalues_matrices))(empty, empty, empty)
    assert lam.shape == (0, 4) and lam.dtype == jnp.complex128


def test_widely_separated_modes_take_the_fast_path():
    """Frequencies apart by more than 3 + 2 sqrt(2): the best-isolated resolvent
    root is then the natural pairing's, the smallest is still the across one
    (the fast path used to decline these points, found in review)."""
    ratio = np.array([2.0, 5.0, 5.9, 10.0, 100.0, 1e4])
    n = ratio.size
    M = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    D = 0.01 * M
    K = np.einsum("ni,ij->nij", np.stack([np.ones(n), ratio**2], 1), np.eye(2))
    ok = np.asarray(jax.jit(lambda *x: PR.pair_roots(*x)[2])(M, D, K))
    assert ok.all()
    lam = np.asarray(jax.jit(jax.vmap(PR.eigenvalues_matrices))(M, D, K))
    ref = R.eigvals_scipy(R.state_matrix(M, D, K))
    assert (R.match_distance(lam, ref) / np.abs(ref).max(-1)).max() <= RTOL


def test_api_takes_lapacks_roots_where_the_general_path_has_not_converged():
    # a von Wagner point with its parameters 10^-4..10^4 times the defaults:
    # the fast path declines it, and the general factorisation's one Newton
    # step leaves two nearly equal-frequency pairs split 1.5e-9 of the largest
    # root off (where LAPACK, on the balanced state matrix, is within 4.5e-15)
    point = {"h": 6.806853669143144e-05, "r": 0.0009583732821826325, "Theta": 0.0001254682700675205,
             "k_t": 178531415043.41327, "d_t": 2.8862168333847433e-05, "k": 585795.4290320072,
             "d": 0.04788582287885208, "N0": 0.5555655481509487, "mu": 0.9262466700533488,
             "Omega": 0.005869371692210188}
    mdl = sj.model("vonwagner")
    full = mdl.complete({k: jnp.float64(v) for k, v in mdl.resolve(point)[0].items()})
    M, D, K = mdl.build(full)
    assert not bool(PR.pair_roots(M, D, K)[2])  # the general path's point
    # the independent reference: scipy's geev on the matrices built by hand (tests/references.py)
    ref = R.eigvals_scipy(R.state_matrix(*R.matrices("vonwagner", {**point, "Phi": 2 * point["Theta"]})))
    scale = np.abs(ref).max()
    unchecked = np.asarray(PR._general(M, D, K))
    assert R.match_distance(unchecked, ref) > 1e-10 * scale  # the case is real
    lam = sj.eigenvalues("vonwagner", **point)
    assert R.match_distance(lam, ref) <= 1e-13 * scale
    ls = sj.least_stable("vonwagner", **point)
    assert abs(ls.growth_rate - ref.real.max()) <= 1e-13 * scale
