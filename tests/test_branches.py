"""Root-locus branch tracking: exact assignment, continuous branches through
mode coupling (Hoffmann's coalescence, von Wagner's flutter), identities
independent of the step size, crossing lines kept straight, conjugate pairs
kept apart, zero eigenvalues harmless."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import squealjax as sj
from squealjax import rootlocus as sb

HOFFMANN_MU = np.linspace(0.0, 0.6, 61)
VONWAGNER_OMEGA = np.geomspace(5.0, 100.0, 60)


def _max_jump(lam: np.ndarray) -> float:
    return float(np.max(np.abs(np.diff(lam, axis=0))))


def _conjugate_partners(lam: np.ndarray) -> list[int]:
    """For each branch, the branch that is its conjugate at every step (asserts one exists)."""
    partners = []
    for j in range(lam.shape[1]):
        dist = [np.max(np.abs(lam[:, i] - np.conj(lam[:, j]))) for i in range(lam.shape[1])]
        i = int(np.argmin(dist))
        assert dist[i] <= 1e-9 * np.max(np.abs(lam))
        partners.append(i)
    return partners


# -- assignment ---------------------------------------------------------------
def test_assign_is_exact():
    rng = np.random.default_rng(1)
    for m in range(1, 7):
        perms = np.array(list(itertools.permutations(range(m))))
        for trial in range(20):
            cost = rng.random((m, m)) if trial % 2 else rng.integers(0, 3, (m, m)).astype(float)
            col = sb.assign(cost)
            assert sorted(col) == list(range(m))
            best = cost[np.arange(m), perms].sum(axis=1).min()
            assert cost[np.arange(m), col].sum() == pytest.approx(best, abs=1e-12)


def test_assign_breaks_ties_by_the_secondary_cost():
    cost = np.ones((3, 3))
    tiebreak = np.array([[3.0, 1, 2], [1, 2, 3], [2, 3, 1]])
    assert list(sb.assign(cost, tiebreak)) == [1, 0, 2]
    cost = np.array([[0.0, 1.0], [1.0, 0.0]])  # unique optimum: the tie-break is ignored
    assert list(sb.assign(cost, -np.eye(2) * 100 + 100)) == [0, 1]


# -- synthetic ----------------------------------------------------------------
@pytest.mark.parametrize("num", [21, 20])  # with and without a step exactly at the crossing
def test_crossing_real_lines_stay_straight(num):
    t = np.linspace(-1.0, 1.0, num)
    lam = np.stack([np.maximum(t, -t), np.minimum(t, -t)], axis=1).astype(complex)  # sorted, as eigvals
    tracked = np.take_along_axis(lam, sb.track(lam, t), axis=1)
    np.testing.assert_allclose(tracked[:, 0], -t, atol=1e-15)
    np.testing.assert_allclose(tracked[:, 1], t, atol=1e-15)


def test_crossing_frequencies_stay_straight_and_input_order_does_not_matter():
    """Campbell-diagram crossing: two conjugate pairs whose frequencies cross,
    real parts apart, each step's eigenvalues in random order."""
    t = np.linspace(0.0, 1.0, 41)
    a = -0.01 + 1j * (1.0 + t)
    b = -0.02 + 1j * (2.0 - t)
    truth = np.stack([a, np.conj(a), b, np.conj(b)], axis=1)
    rng = np.random.default_rng(2)
    shuffled = np.array([row[rng.permutation(4)] for row in truth])
    shuffled[0] = truth[0]
    tracked = np.take_along_axis(shuffled, sb.track(shuffled), axis=1)
    np.testing.assert_array_equal(tracked, truth)


def test_conjugate_pairs_stay_in_their_half_plane():
    """A pair close to the real axis (Im = +-0.1) moving erratically (steps ~1):
    the predictor is useless, but no branch may jump across the axis."""
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.normal(0.0, 1.0, 200))
    upper, lower = x + 0.1j, x - 0.1j
    lam = np.stack([upper, lower], axis=1)
    flip = rng.random(200) < 0.5
    lam[flip] = lam[flip][:, ::-1]
    lam[0] = [upper[0], lower[0]]
    tracked = np.take_along_axis(lam, sb.track(lam), axis=1)
    assert np.all(tracked[:, 0].imag > 0) and np.all(tracked[:, 1].imag < 0)


def test_zero_eigenvalues():
    t = np.linspace(0.0, 1.0, 30)
    w = 1.0 + t
    truth = np.stack([np.zeros_like(t), 1j * w, np.zeros_like(t), -1j * w], axis=1)
    lam = truth[:, [1, 3, 0, 2]]
    lam[:, [2, 3]] += np.array([1e-17, -1e-17])  # rounding noise on a double zero
    perm = sb.track(lam)
    tracked = np.take_along_axis(lam, perm, axis=1)
    assert _max_jump(tracked) <= np.max(np.diff(w)) * (1 + 1e-12)
    assert np.all(np.abs(tracked[:, 2:]) < 1e-16)
    zeros = np.zeros((5, 4), dtype=complex)  # all zero: nothing breaks
    np.testing.assert_array_equal(sb.track(zeros), np.tile(np.arange(4), (5, 1)))


def _free_free(p):
    k, m = p["k"], p["m"]
    zero = 0.0 * k
    M = sj.matrix([[m, 0.0], [0.0, m]])
    D = sj.matrix([[zero, zero], [zero, zero]])
    K = sj.matrix([[k, -k], [-k, k]])
    return M, D, K


FREE = sj.Model(
    name="test-free-free", title="two free masses and a spring (rigid-body mode)", reference="test", ndof=2,
    matrices=_free_free,
    parameters=(sj.Parameter("m", "kg", 1.0, "mass", 0.0, lower_open=True),
                sj.Parameter("k", "N/m", 1.0, "stiffness", 0.0)),
)


def test_rigid_body_mode_model():
    k = np.linspace(0.5, 4.0, 30)
    b = sb.branches(FREE, "k", k)
    lam = b.eigenvalues
    w = np.sqrt(2 * k)
    nonzero = np.abs(lam[0]) > 0.5
    assert nonzero.sum() == 2
    np.testing.assert_allclose(np.sort(np.abs(lam[:, nonzero].imag), axis=1), np.stack([w, w], 1), rtol=1e-12)
    assert np.all(np.abs(lam[:, ~nonzero]) < 1e-6)
    assert _max_jump(lam[:, nonzero]) <= np.max(np.diff(w)) * (1 + 1e-9)
    assert b.crossing == []
    assert np.all(np.isfinite(b.frequency)) and np.all(np.isfinite(b.growth))


# -- the models ---------------------------------------------------------------
@pytest.fixture(scope="module")
def hoffmann() -> sb.Branches:
    return sb.branches("hoffmann", "mu", HOFFMANN_MU)


def test_hoffmann_branches_are_continuous_through_the_coalescence(hoffmann):
    lam = hoffmann.eigenvalues
    spread = np.ptp(lam.imag)
    raw = sj.Options(method="eigenvalues").eigenvalues("hoffmann", mu=HOFFMANN_MU)  # what branches() uses
    assert _max_jump(lam) < 0.02 * spread  # the largest step is the square-root start of the coalescence
    assert _max_jump(raw) > 5 * _max_jump(lam)  # untracked (sorted by real part) order jumps
    partners = _conjugate_partners(lam)
    assert sorted(partners) == [0, 1, 2, 3] and all(partners[partners[j]] == j for j in range(4))
    # one upper branch goes unstable at the coalescence, its partner stable
    assert len(hoffmann.onsets) == 1 and hoffmann.crossing == hoffmann.onsets
    j, value = hoffmann.onsets[0]
    assert hoffmann.upper[j]
    mu_crit = float(sj.critical("hoffmann", "mu", 0.0, 1.0))
    assert mu_crit == pytest.approx(0.2887, abs=1e-4)
    assert value == pytest.approx(mu_crit, rel=1e-3)
    after = HOFFMANN_MU > mu_crit
    assert np.all(hoffmann.growth[after, j] > 0)
    upper = [i for i in range(4) if hoffmann.upper[i]]
    assert len(upper) == 2
    other = next(i for i in upper if i != j)
    assert np.all(hoffmann.growth[after, other] < 0)
    assert np.all(hoffmann.frequency[~after, j] > hoffmann.frequency[~after, other])  # tie rule: the higher goes


def test_hoffmann_identities_match_a_ten_times_finer_tracking(hoffmann):
    fine = sb.branches("hoffmann", "mu", np.linspace(0.0, 0.6, 601))
    np.testing.assert_allclose(fine.values[::10], hoffmann.values, rtol=0, atol=1e-15)
    scale = np.max(np.abs(hoffmann.eigenvalues))
    np.testing.assert_allclose(fine.eigenvalues[::10], hoffmann.eigenvalues, rtol=0, atol=1e-9 * scale)


def test_vonwagner_branches_over_speed():
    b = sb.branches("vonwagner", "Omega", VONWAGNER_OMEGA)
    lam = b.eigenvalues
    raw = sj.eigenvalues("vonwagner", Omega=VONWAGNER_OMEGA)
    assert _max_jump(lam) < 0.05 * np.ptp(lam.imag[:, b.upper])
    assert _max_jump(raw) > 5 * _max_jump(lam)
    assert sorted(_conjugate_partners(lam)) == [0, 1, 2, 3]
    assert len(b.onsets) == 1 and b.crossing == b.onsets
    j, value = b.onsets[0]
    omega_crit = float(sj.critical("vonwagner", "Omega", 1e-2, 1e4))
    assert value == pytest.approx(omega_crit, rel=1e-3)
    assert np.all(np.diff(np.sign(b.growth[:, j])) >= 0)
    fine = sb.branches("vonwagner", "Omega", np.geomspace(5.0, 100.0, 591))
    scale = np.max(np.abs(lam))
    np.testing.assert_allclose(fine.eigenvalues[::10], lam, rtol=0, atol=1e-9 * scale)
    # the same branches walked backwards
    back = sb.branches("vonwagner", "Omega", VONWAGNER_OMEGA[::-1])
    assert back.onsets and back.onsets[0][1] == pytest.approx(value, rel=1e-12)
    for i in range(4):
        assert np.min([np.max(np.abs(back.eigenvalues[::-1, i] - lam[:, q])) for q in range(4)]) < 1e-9 * scale


def test_branch_fields(hoffmann):
    lam = hoffmann.eigenvalues
    np.testing.assert_array_equal(hoffmann.growth, lam.real)
    np.testing.assert_allclose(hoffmann.frequency, np.abs(lam.imag) / (2 * np.pi))
    np.testing.assert_allclose(hoffmann.damping_ratio, -lam.real / np.abs(lam))
    raw = sj.Options(method="eigenvalues").eigenvalues("hoffmann", mu=HOFFMANN_MU)  # what branches() uses
    np.testing.assert_array_equal(np.take_along_axis(raw, hoffmann.perm, axis=1), lam)
    again = sb.from_eigenvalues(raw, HOFFMANN_MU, model="hoffmann", over="mu")  # e.g. a sweep file's output
    np.testing.assert_array_equal(again.eigenvalues, lam)
    assert again.crossing == hoffmann.crossing


def test_errors():
    with pytest.raises(sj.ParameterError, match="cannot also be given"):
        sb.branches("hoffmann", "mu", [0.1, 0.2], mu=0.3)
    with pytest.raises(sj.ParameterError, match="1-D"):
        sb.branches("hoffmann", "mu", [[0.1, 0.2]])
    with pytest.raises(sj.ParameterError, match="increasing"):
        sb.branches("hoffmann", "mu", [0.1, 0.3, 0.2])
    with pytest.raises(sj.ParameterError, match="scalar"):
        sb.branches("hoffmann", "mu", [0.1, 0.2], m=[1.0, 2.0])
    with pytest.raises(sj.ParameterError, match="no parameter"):
        sb.branches("hoffmann", "Omega", [1.0, 2.0])
    with pytest.raises(ValueError):
        sb.track(np.zeros(4, dtype=complex))


def test_plot_branches(tmp_path, hoffmann):
    out = sb.plot_branches(hoffmann, tmp_path / "branches.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    b = sb.branches("vonwagner", "Omega", VONWAGNER_OMEGA[:20])  # no crossing on this range
    assert b.crossing == []
    sb.plot_branches(b, tmp_path / "no_crossing.svg")
