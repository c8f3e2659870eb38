"""The Hopf record: onset frequency, crossing slope, every stability change,
mechanism tag; checked against numpy eigenvalues and finite differences."""

from __future__ import annotations

import numpy as np
import pytest

import squealjax as sj
from squealjax.kernels.onset import Mechanism
from squealjax.onset import hopf

CASES = [
    ("vonwagner", "Omega", 1e-2, 1e4, {}),
    ("vonwagner", "Omega", 1e-2, 1e4, {"k": 8e6, "mu": 0.5}),
    ("shin", "alpha", 0.0, 1.0, {}),
    ("popp", "mu", 0.0, 2.0, {}),
    ("popp-preload", "mu", 0.0, 2.0, {}),
]


def numpy_state_matrix(model, **params):
    """State matrix from the model's M, D, K, assembled and solved in numpy."""
    mdl = sj.model(model)
    values, _ = mdl.resolve(params)
    M, D, K = (np.asarray(X) for X in mdl.build(values))
    n = M.shape[-1]
    return np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(M, K), -np.linalg.solve(M, D)]])


def top_eigenvalue(model, **params):
    lam = np.linalg.eigvals(numpy_state_matrix(model, **params))
    lam = lam[lam.imag >= 0]
    return lam[np.argmax(lam.real)]


@pytest.mark.parametrize("model, over, lo, hi, params", CASES)
def test_onset_frequency_and_slope_match_numpy_and_finite_differences(model, over, lo, hi, params):
    rec = hopf(model, over, lo, hi, **params)
    assert rec.status == sj.Status.CROSSING
    c = float(rec.critical)
    # the record's critical value is the critical search's, to its resolution
    # (two-DOF critical_result ends where the Hurwitz value is rounding noise,
    # ~1e-11 relative; the record bisects on the tiered indicator)
    np.testing.assert_allclose(c, float(sj.critical(model, over, lo, hi, **params)), rtol=1e-10)
    lam = top_eigenvalue(model, **params, **{over: c})
    # eigenvalue condition ~1: numpy and the kernel agree to rounding of |lambda|
    np.testing.assert_allclose(float(rec.onset_frequency), lam.imag / (2 * np.pi), rtol=1e-9)
    h = 1e-6 * c
    g = [top_eigenvalue(model, **params, **{over: c + s * h}).real for s in (-1, 1)]
    fd = (g[1] - g[0]) / (2 * h)
    # central difference: truncation O(h^2) and rounding ~eps|lambda|/h, both < 1e-5 relative here
    np.testing.assert_allclose(float(rec.crossing_slope), fd, rtol=1e-5)
    hi_lam = top_eigenvalue(model, **params, **{over: hi})
    np.testing.assert_allclose(float(rec.growth_at_hi), hi_lam.real, rtol=1e-8, atol=1e-9 * abs(hi_lam))
    np.testing.assert_allclose(float(rec.frequency_at_hi), abs(hi_lam.imag) / (2 * np.pi), rtol=1e-9, atol=1e-9)


def _restabilising_model():
    # One mass whose damping (p - 1)(p - 2) is negative only for 1 < p < 2:
    # it loses stability at p = 1 and regains it at p = 2, exactly.
    def matrices(p):
        c = (p["p"] - 1.0) * (p["p"] - 2.0)
        return sj.matrix([[1.0]]), sj.matrix([[c]]), sj.matrix([[p["k"]]])

    return sj.Model(
        name="test-restabilising", title="window of negative damping", reference="test", ndof=1,
        parameters=(sj.Parameter("p", "-", 0.0, "control parameter"),
                    sj.Parameter("k", "N/m", 100.0, "stiffness", 0.0)),
        matrices=matrices,
    )


def test_restabilisation_reports_both_crossings():
    mdl = _restabilising_model()
    rec = hopf(mdl, "p", 0.0, 3.0)
    assert int(rec.changes) == 2
    np.testing.assert_allclose(rec.change_values[:2], [1.0, 2.0], rtol=1e-9)
    assert list(rec.change_directions) == [1, -1, 0, 0]
    assert np.isnan(rec.change_values[2:]).all()
    assert float(rec.critical) == pytest.approx(1.0, rel=1e-9)
    assert float(rec.growth_at_hi) < 0  # stable again at hi
    np.testing.assert_allclose(float(rec.crossing_slope), 0.5, rtol=1e-6)  # Re lambda = -c/2, dc/dp = -1 at p=1
    assert rec.mechanism == Mechanism.NEGATIVE_DAMPING


def test_mechanism_tags():
    assert hopf("hoffmann", "mu", 0.0, 2.0).mechanism == Mechanism.MODE_COUPLING
    assert hopf("shin", "alpha", 0.0, 1.0).mechanism == Mechanism.NEGATIVE_DAMPING
    assert hopf("shin", "N", 0.0, 1e5).mechanism == Mechanism.NEGATIVE_DAMPING
    stable = hopf("vonwagner", "Omega", 1e-2, 1e4, k=1e5)
    assert stable.status == sj.Status.STABLE and stable.mechanism == Mechanism.NONE
    assert np.isnan(stable.onset_frequency) and np.isnan(stable.critical)


def test_vectorised_record_matches_scalar_calls():
    k = np.array([3e6, 6e6, 1.2e7])
    rec = hopf("vonwagner", "Omega", 1e-2, 1e4, k=k)
    assert rec.change_values.shape == (3, 4)
    for i, ki in enumerate(k):
        one = hopf("vonwagner", "Omega", 1e-2, 1e4, k=ki)
        assert float(one.critical) == rec.critical[i]
        np.testing.assert_allclose(one.onset_frequency, rec.onset_frequency[i], rtol=1e-12)


def test_hopf_input_errors():
    with pytest.raises(sj.ParameterError, match="cannot also be given"):
        hopf("vonwagner", "Omega", 1e-2, 1e4, Omega=3.0)
    with pytest.raises(sj.ParameterError, match="lo must be less than hi"):
        hopf("vonwagner", "Omega", 10.0, 1.0)


@pytest.mark.parametrize("size, max_changes, steps, log", [
    (128, 4, 40, True),  # the record's shape: whole passes
    (37, 4, 30, False),  # a scan that is not a whole number of passes (padded)
    (9, 2, 0, False),  # no bisection step: the scan's own brackets
    (5, 3, 12, True),  # a scan shorter than one bisection's batch
])
def test_scan_and_refine_finds_the_changes_of_a_known_indicator(size, max_changes, steps, log):
    # unstable on (1.3, 2.9) and (5.1, 7.4) and beyond 9.7 (five changes,
    # more than some cases keep): the refined values are these ends to the
    # bracket the bisection leaves, the directions their signs, every change counted
    import jax
    import jax.numpy as jnp

    from squealjax.kernels.onset import _scan_and_refine

    ends = np.array([1.3, 2.9, 5.1, 7.4, 9.7])

    def unstable(x):
        return jnp.sum(x > jnp.asarray(ends)) % 2 == 1

    scan = np.geomspace(0.5, 12.0, size) if log else np.linspace(0.5, 12.0, size)
    flags, values, directions, changes = jax.jit(
        lambda s: _scan_and_refine(unstable, s, log, steps, max_changes))(jnp.asarray(scan))
    expect_flags = (np.sum(scan[:, None] > ends, axis=1) % 2) == 1
    np.testing.assert_array_equal(flags, expect_flags)
    flips = np.flatnonzero(expect_flags[1:] != expect_flags[:-1])
    assert int(changes) == flips.size
    kept = flips[:max_changes]
    for j, i in enumerate(kept):
        a, b = scan[i], scan[i + 1]
        inside = ends[(ends > a) & (ends <= b)]
        assert inside.size == 1  # the cases' scans put one change in each bracket that flips
        true = inside[0]
        width = (b / a) ** (2.0 ** -steps) if log else (b - a) * 2.0 ** -steps
        # the unstable end of the final bracket: within one final width of the change, on its unstable side
        assert directions[j] == (1 if expect_flags[i + 1] else -1)
        if expect_flags[i + 1]:  # loses stability: the value is just above the change
            assert true <= values[j] <= (true * width * (1 + 1e-12) if log else true + width * (1 + 1e-12))
        else:  # regains: just below
            assert (true / width / (1 + 1e-12) if log else true - width * (1 + 1e-12)) <= values[j] < true
