"""Time-domain verification: integrating x' = A x reproduces the eigenvalue
prediction (growth rate and frequency of the least-stable mode) on both sides
of von Wagner's critical speed, for Shin's and Hoffmann's models, and the
integrator choice matters (RK4's numerical damping is a quarter of von Wagner's
growth rate near the critical speed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import squealjax as sj
from squealjax import timedomain as sv

GROWTH_RTOL = 1e-2
FREQUENCY_RTOL = 5e-3


@pytest.fixture(scope="module")
def omega_crit() -> float:
    return float(sj.critical("vonwagner", "Omega", 1e-2, 1e4))


@pytest.mark.parametrize("factor", [0.97, 1.03])
def test_vonwagner_decays_below_and_grows_above_the_critical_speed(omega_crit, factor):
    r = sv.verify("vonwagner", over="Omega", at=factor * omega_crit)
    sim, meas = r.simulation, r.simulated
    # the raw signal: last periods against the first ones
    n_per = int(round(1 / (meas.frequency * sim.dt)))
    first = np.max(np.abs(sim.q[: 5 * n_per, meas.coordinate]))
    last = np.max(np.abs(sim.q[-5 * n_per :, meas.coordinate]))
    if factor < 1:
        assert r.predicted_growth_rate < 0 and meas.growth_rate < 0 and last < 0.6 * first
    else:
        assert r.predicted_growth_rate > 0 and meas.growth_rate > 0 and last > 1.6 * first
    assert abs(r.growth_error) < GROWTH_RTOL
    assert abs(r.frequency_error) < FREQUENCY_RTOL
    assert r.agrees()
    # what the default integrator actually achieves (measured ~1e-9): pinned loosely
    assert abs(r.growth_error) < 1e-6 and abs(r.frequency_error) < 1e-8
    assert sim.capped and sim.n_steps == sv.MAX_STEPS
    assert sim.q.dtype == np.float64 and sim.x_end.dtype == np.float64


def test_generic_initial_state_settles_onto_the_least_stable_mode(omega_crit):
    """From 1e-6 in each displacement both modes (1723 and 1737 Hz) are excited and
    beat; the fit starts once the faster-decaying one has died out."""
    r = sv.verify("vonwagner", over="Omega", at=1.03 * omega_crit, x0="displacement")
    assert r.simulation.initial == "displacement"
    assert r.simulation.fit_from > 1.0
    assert abs(r.growth_error) < GROWTH_RTOL and abs(r.frequency_error) < FREQUENCY_RTOL


def test_rk4_numerical_damping_is_what_its_stability_function_says(omega_crit):
    r = sv.verify("vonwagner", over="Omega", at=1.03 * omega_crit, integration=sv.Integration(method="rk4"))
    bias = r.simulation.integrator_bias.real
    assert bias < -0.2 * r.predicted_growth_rate  # a quarter of the growth rate: unusable here
    assert r.growth_error < -0.2 and not r.agrees()
    expected = r.predicted_growth_rate + bias
    assert abs(r.simulated.growth_rate - expected) < 1e-3 * abs(expected)


@pytest.mark.parametrize("params", [{}, {"alpha": 0.0025}])
def test_shin(params):
    r = sv.verify("shin", **params)
    assert abs(r.growth_error) < GROWTH_RTOL and abs(r.frequency_error) < FREQUENCY_RTOL
    assert (r.simulated.growth_rate > 0) == (r.predicted_growth_rate > 0)


def test_hoffmann_marginal_and_unstable():
    """Undamped: the prediction is Re(lambda) = 0 up to rounding, so the growth rate
    is compared relative to |lambda|; above the coalescence it is a plain 1 % test."""
    r = sv.verify("hoffmann")
    assert abs(r.predicted_growth_rate) < 1e-12 * abs(r.eigenvalue)
    assert abs(r.growth_error_scaled) < 1e-9
    assert abs(r.frequency_error) < FREQUENCY_RTOL
    assert r.agrees()
    r = sv.verify("hoffmann", over="mu", at=0.35)
    assert r.predicted_growth_rate > 1
    assert abs(r.growth_error) < GROWTH_RTOL and abs(r.frequency_error) < FREQUENCY_RTOL


def _overdamped(p):
    return sj.matrix([[p["m"]]]), sj.matrix([[p["c"]]]), sj.matrix([[p["k"]]])


OVERDAMPED = sj.Model(
    name="test-overdamped", title="overdamped oscillator", reference="test", ndof=1, matrices=_overdamped,
    parameters=(sj.Parameter("m", "kg", 1.0, "mass", 0.0, lower_open=True),
                sj.Parameter("c", "N s/m", 30.0, "damping", 0.0),
                sj.Parameter("k", "N/m", 100.0, "stiffness", 0.0)),
)


def test_non_oscillatory_response():
    r = sv.verify(OVERDAMPED)  # lambda = -15 +- sqrt(125): slowest -3.82 1/s, real
    assert r.predicted_frequency == 0.0 and r.simulated.frequency == 0.0 and r.simulated.peaks == 0
    assert r.predicted_growth_rate == pytest.approx(-15 + math.sqrt(125), rel=1e-12)
    assert abs(r.growth_error) < GROWTH_RTOL
    assert r.agrees()


def test_explicit_duration_and_step():
    sim = sv.simulate("shin", 0.5, 1e-4)
    assert sim.n_steps == 5000 and sim.dt == 1e-4 and not sim.capped
    assert sim.t[-1] == pytest.approx(0.5)
    meas = sv.measure(sim)
    assert meas.growth_rate == pytest.approx(sim.eigenvalue.real, rel=1e-2)


def test_errors():
    with pytest.raises(sj.ParameterError, match="one operating point"):
        sv.simulate("shin", alpha=np.array([1e-3, 2e-3]))
    with pytest.raises(sj.ParameterError, match="shape"):
        sv.simulate("shin", x0=np.ones(3))
    with pytest.raises(sj.ParameterError, match="x0"):
        sv.simulate("shin", x0="everything")
    with pytest.raises(sj.ParameterError, match="max_steps"):
        sv.simulate("shin", 10.0, 1e-6)
    with pytest.raises(sj.ParameterError, match="over= and at="):
        sv.verify("shin", over="alpha")
    with pytest.raises(sj.ParameterError, match="cannot also be given"):
        sv.verify("shin", over="alpha", at=1e-3, alpha=2e-3)
    with pytest.raises(sj.ParameterError, match="no parameter"):
        sv.verify("shin", over="Omega", at=1.0)
    with pytest.raises(sj.ParameterError, match="outside"):
        sv.simulate("shin", m1=-1.0)
    with pytest.raises(sj.ParameterError, match="method"):
        sv.Integration(method="euler")


def test_plot_response(tmp_path):
    sim = sv.simulate("shin", x0="displacement")
    out = sv.plot_response(sim, tmp_path / "response.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_same_length_does_not_recompile():
    sv.simulate("shin", 0.05, 1e-4)
    size = sv._integrator()._cache_size()
    sim = sv.simulate("shin", 0.05, 1e-4, alpha=1.5e-3, x0="displacement")  # other values, same length
    assert sv._integrator()._cache_size() == size and sim.n_steps == 500


def test_unknown_parameter_raises():
    with pytest.raises(sj.ParameterError, match="no parameter 'bogus'"):
        sv.simulate("shin", bogus=1.0)
