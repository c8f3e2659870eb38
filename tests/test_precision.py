"""float64 everywhere: results stay float64/complex128 when the caller switched
JAX's x64 mode off, and float32 really would be wrong (von Wagner's state
matrix has norm ~1e8 while the real parts that decide stability are ~1e-2)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import references as R
import squealjax as sj


@pytest.fixture
def x64_disabled():
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", before)
    assert jax.config.jax_enable_x64 == before


def _all_results():
    mu = np.array([0.3, 0.6, 0.9])
    return dict(
        eig=sj.eigenvalues("vonwagner", mu=mu),
        ls=sj.least_stable("vonwagner", mu=mu),
        stable=sj.is_stable("vonwagner", mu=mu, Omega=40.0),
        crit=sj.critical_result("vonwagner", "Omega", 1e-2, 1e4, mu=mu),
        crit_scalar=sj.critical("vonwagner", "Omega", 1e-2, 1e4),
    )


def test_importing_squealjax_enables_x64():
    assert jax.config.jax_enable_x64
    assert jnp.asarray(1.0).dtype == jnp.float64


def test_results_are_float64_even_with_x64_disabled(x64_disabled):
    assert not jax.config.jax_enable_x64
    assert jnp.asarray(1.0).dtype == jnp.float32  # the caller's setting really is in force
    r = _all_results()
    assert not jax.config.jax_enable_x64  # and is left as the caller set it
    assert r["eig"].dtype == np.complex128
    for a in (r["ls"].growth_rate, r["ls"].frequency, r["ls"].damping_ratio, r["crit"].value, r["crit_scalar"]):
        assert np.asarray(a).dtype == np.float64
    assert r["stable"].dtype == np.bool_
    assert r["crit"].status.dtype == np.int8


def test_results_with_x64_disabled_equal_x64_results():
    with_x64 = _all_results()
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        without = _all_results()
    finally:
        jax.config.update("jax_enable_x64", before)
    np.testing.assert_array_equal(without["eig"], with_x64["eig"])
    np.testing.assert_array_equal(without["ls"].growth_rate, with_x64["ls"].growth_rate)
    np.testing.assert_array_equal(without["stable"], with_x64["stable"])
    np.testing.assert_array_equal(without["crit"].value, with_x64["crit"].value)
    np.testing.assert_array_equal(without["crit"].status, with_x64["crit"].status)
    assert without["crit_scalar"] == with_x64["crit_scalar"]
    # and against the float64 reference
    ref, _, _ = R.model_critical("vonwagner", "Omega", 1e-2, 1e4, {}, R.PAPER_DEFAULTS)
    np.testing.assert_allclose(without["crit_scalar"], ref[0], rtol=1e-9)


def _near_boundary(n=500, width=1e-5, seed=0):
    """Points of the default von Wagner model within +-width (relative) of Omega_crit,
    and their float64 classification."""
    c = float(sj.critical("vonwagner", "Omega", 1e-2, 1e4))
    omega = c * (1 + np.random.default_rng(seed).uniform(-width, width, n))
    unstable64 = ~sj.is_stable("vonwagner", Omega=omega)
    return omega, unstable64


def test_float32_misclassifies_near_the_vonwagner_boundary_numpy():
    omega, unstable64 = _near_boundary()
    M, D, K = R.matrices("vonwagner", {"Omega": omega}, R.PAPER_DEFAULTS)
    A64 = R.state_matrix(M, D, K)
    # the premise: ||A|| ~ 1e8, while max Re(lambda) is at most ~1e-2 1/s here
    assert np.all(np.abs(A64).sum(-1).max(-1) > 1e8)
    assert np.all(np.abs(R.max_real(A64)) < 1e-2)
    assert 0.3 < unstable64.mean() < 0.7
    # float64 reference agrees with the package
    np.testing.assert_array_equal(R.unstable(A64), unstable64)
    A32 = R.state_matrix(M.astype(np.float32), D.astype(np.float32), K.astype(np.float32), dtype=np.float32)
    lam32 = np.linalg.eigvals(A32)
    assert lam32.dtype == np.complex64
    wrong_sign = (lam32.real.max(-1) > 0) != unstable64
    assert wrong_sign.sum() >= 10, "float32 (bare sign of max Re) should misclassify points here"
    # with a float32 rounding tolerance it cannot resolve them at all
    wrong_tol = R.unstable(A32) != unstable64
    assert wrong_tol.mean() > 0.25


def test_float32_misclassifies_near_the_vonwagner_boundary_jax():
    """The same query in JAX with x64 off (float32 state matrix and eigenvalues)."""
    omega, unstable64 = _near_boundary(seed=1)
    M, D, K = R.matrices("vonwagner", {"Omega": omega}, R.PAPER_DEFAULTS)
    with jax.enable_x64(False):
        shape = np.broadcast_shapes(M.shape, D.shape, K.shape)
        M32, D32, K32 = (jnp.broadcast_to(jnp.asarray(X, dtype=jnp.float32), shape) for X in (M, D, K))
        A32 = jnp.concatenate(
            [
                jnp.concatenate([jnp.zeros_like(M32), jnp.broadcast_to(jnp.eye(2, dtype=jnp.float32), M32.shape)], -1),
                jnp.concatenate([-jnp.linalg.solve(M32, K32), -jnp.linalg.solve(M32, D32)], -1),
            ],
            -2,
        )
        assert A32.dtype == jnp.float32
        g32 = np.asarray(jnp.max(jnp.linalg.eigvals(A32).real, axis=-1))
    assert g32.dtype == np.float32
    wrong = (g32 > 0) != unstable64
    assert wrong.sum() >= 10
