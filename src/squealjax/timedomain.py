"""Time-domain check of the eigenvalue analysis: integrate, measure, compare.

The eigenvalue path (:func:`squealjax.eigenvalues`) predicts that a small
perturbation of the steady sliding state behaves like ``exp(Re(lambda) t)
cos(Im(lambda) t)`` for the least-stable eigenvalue ``lambda``. This module
checks that prediction independently: it integrates the linear equations of
motion ``x' = A x`` (``A`` the state matrix of
:func:`squealjax.kernels.pointwise.state_matrix`, float64) step by step with a
fixed-step Runge-Kutta method in a jitted ``jax.lax.scan`` (matrix-vector
products only: no matrix exponential, no eigen-decomposition), then measures
the envelope growth rate and the frequency of the simulated displacement
signal and compares them with the prediction.

    >>> import squealjax.timedomain as sv
    >>> r = sv.verify("vonwagner", over="Omega", at=40.0)   # doctest: +SKIP
    >>> r.growth_error, r.frequency_error                   # relative  # doctest: +SKIP

Choices, and why
----------------
**Integrator.** The default ``"gauss6"`` is the 3-stage Gauss-Legendre
implicit Runge-Kutta method (order 6). Its stability function is the (3, 3)
Pade approximant of ``exp``, so ``|R(i y)| = 1``: it adds no numerical damping
to a purely oscillatory mode, and its error in a growth rate ``a`` is
*relative* to ``a`` (about ``(h |lambda|)**6 / 10**5``: 1e-9 at 40 steps per
period). An explicit method cannot do that: classical RK4 damps an oscillation
of angular frequency ``w`` at about ``w (h w)**5 / 144`` 1/s, which for von
Wagner's 1.7 kHz mode at 40 steps per period is 0.007 1/s, a quarter of the
growth rate 0.027 1/s found 3 % away from the critical speed. ``"rk4"`` is
kept for comparison; :attr:`Simulation.integrator_bias` reports each method's
bias for the dominant eigenvalue. For a linear system the stages reduce to
one precomputed linear map: the stage equations ``k = A (x + h a k)`` are
solved once for the stage operator ``S`` (``k = S x``) and every step applies
``x <- x + h b^T S x``; this is the method itself, not an approximation of it.

**Step.** ``dt = 2 pi / (steps_per_period * max |lambda|)``: ``steps_per_period``
(default 40) steps per period of the fastest eigenvalue.

**Initial state.** By default (``x0=None``) the real part of the least-stable
eigenvector, scaled so that its largest displacement is 1e-6: only that mode
(and its conjugate) is excited, so the response is one exponentially growing
or decaying sinusoid from the first step, even when another mode has nearly
the same frequency (von Wagner's two modes at ~1723 and ~1737 Hz beat at
14 Hz) or nearly the same damping (Shin's defaults). Only the initial state
uses the eigenvector; the measured growth and frequency come from the
integration. ``x0="displacement"`` starts from 1e-6 in every displacement and
zero velocities (no eigenvector involved); the fit then starts after the
other modes have decayed by a factor 1e4 relative to the dominant one
(``ln(1e4) / gap``, ``gap`` the difference of the two largest distinct real
parts), at most half-way through the record. Any array of length ``2n`` is
accepted too (treated like ``"displacement"``).

**Duration.** Long enough that the envelope changes by a factor ``e**2``
(``t = 2 / |Re(lambda)|``), at least 200 periods of the dominant mode, at
most an envelope change of ``e**50``, plus the settling time above; and at
most ``max_steps`` (default 2e6) steps. Capped runs are flagged
(:attr:`Simulation.capped`); von Wagner's model 3 % from the critical speed is
capped (envelope change ~e**0.75, still enough for a 1e-4 relative growth
rate). A marginally stable (undamped) mode runs the full ``max_steps``.

**Measurement.** See :func:`measure`: the growth rate is the least-squares
slope of ``log`` of the parabola-interpolated peaks of the displacement
coordinate with the largest amplitude, the frequency the inverse of the
least-squares spacing of its upward zero crossings (linearly interpolated).
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from squealjax._precision import float64
from squealjax.errors import ParameterError
from squealjax.kernels.lapack_order import LAPACK_LOCK
from squealjax.models import Model
from squealjax.models import model as lookup_model

#: Steps per period of the fastest eigenvalue (``max |lambda|``).
STEPS_PER_PERIOD = 40
#: Largest number of integration steps of an automatically sized run.
MAX_STEPS = 2_000_000
#: Target change of ``log(envelope)`` over the record (``|Re(lambda)| t``).
ENVELOPE_CHANGE = 2.0
#: ... but at least this many periods of the dominant mode,
MIN_PERIODS = 200
#: ... and at most this change of ``log(envelope)`` (no under- or overflow).
MAX_ENVELOPE_CHANGE = 50.0
#: With a generic initial state, the fit starts once the other modes have
#: fallen to this fraction of the dominant one (relative to their start).
SETTLE_RATIO = 1e-4
#: Default initial amplitude of the displacements.
PERTURBATION = 1e-6
#: Fewer upward zero crossings than this in the fit window: non-oscillatory.
MIN_CROSSINGS = 8

_SQ15 = math.sqrt(15.0)
#: Butcher tableaux ``(a, b)`` of the available methods.
METHODS: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "gauss6": (
        np.array([
            [5 / 36, 2 / 9 - _SQ15 / 15, 5 / 36 - _SQ15 / 30],
            [5 / 36 + _SQ15 / 24, 2 / 9, 5 / 36 - _SQ15 / 24],
            [5 / 36 + _SQ15 / 30, 2 / 9 + _SQ15 / 15, 5 / 36],
        ]),
        np.array([5 / 18, 4 / 9, 5 / 18]),
    ),
    "rk4": (
        np.array([[0.0, 0, 0, 0], [0.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 1.0, 0]]),
        np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    ),
}


@dataclass(frozen=True)
class Integration:
    """Integration settings of :func:`simulate` (see the module docstring).

    Attributes:
        method: ``"gauss6"`` (default) or ``"rk4"``.
        steps_per_period: steps per period of the fastest eigenvalue, when
            ``dt`` is not given.
        max_steps: cap on the number of steps (automatic runs are cut to it;
            an explicit ``t_end / dt`` above it is an error). Memory: 8 bytes
            per step per degree of freedom (16 MB per DOF at 2e6 steps).
    """

    method: str = "gauss6"
    steps_per_period: float = STEPS_PER_PERIOD
    max_steps: int = MAX_STEPS

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ParameterError(f"unknown method {self.method!r}; valid: {', '.join(map(repr, METHODS))}")
        if not (math.isfinite(self.steps_per_period) and self.steps_per_period >= 4):
            raise ParameterError(f"steps_per_period must be a number >= 4, got {self.steps_per_period!r}")
        if not (isinstance(self.max_steps, int) and self.max_steps >= 16):
            raise ParameterError(f"max_steps must be an integer >= 16, got {self.max_steps!r}")


@dataclass(frozen=True, eq=False)
class Simulation:
    """A simulated free response ``x(t)`` from a small perturbation.

    Attributes:
        model: model name.
        params: the operating point (every parameter given or defaulted, floats).
        t: sample times, s, shape ``(n_steps + 1,)`` (every step, from 0).
        q: displacements ``q(t)``, shape ``(n_steps + 1, n)`` (SI units of the
            model's coordinates).
        x0, x_end: initial and final state ``(q, q')``, shape ``(2n,)``.
        dt: time step, s.
        method: integration method.
        initial: ``"mode"``, ``"displacement"`` or ``"custom"``.
        fit_from: the time (s) from which :func:`measure` fits by default.
        capped: True when the automatic duration was cut to ``max_steps``.
        eigenvalue: the least-stable eigenvalue (upper half-plane member), 1/s
            (the prediction; used to size the run and for the default ``x0``).
        eigenvalues: all eigenvalues, by decreasing real part, 1/s.
        integrator_bias: ``Re, Im`` error of the method's growth rate and
            angular frequency for ``eigenvalue`` at this ``dt``
            (``log R(h lambda) / h - lambda``), 1/s.
    """

    model: str
    params: dict[str, float]
    t: np.ndarray
    q: np.ndarray
    x0: np.ndarray
    x_end: np.ndarray
    dt: float
    method: str
    initial: str
    fit_from: float
    capped: bool
    eigenvalue: complex
    eigenvalues: np.ndarray
    integrator_bias: complex

    @property
    def t_end(self) -> float:
        return float(self.t[-1])

    @property
    def n_steps(self) -> int:
        return len(self.t) - 1


@dataclass(frozen=True)
class Measurement:
    """Growth rate and frequency measured from a simulated response.

    Attributes:
        growth_rate: envelope growth rate, 1/s (> 0: growing).
        frequency: dominant frequency, Hz (0 for a non-oscillatory response).
        coordinate: index of the displacement that was measured.
        amplitude: fitted envelope at ``t = 0`` (``envelope = amplitude *
            exp(growth_rate * t)``), unit of that coordinate.
        fit_from, fit_to: the fitted time window, s.
        peaks: number of peaks fitted (0: fitted ``log ||q||`` instead).
        crossings: number of upward zero crossings used for the frequency.
        residual: RMS residual of the ``log`` fit.
    """

    growth_rate: float
    frequency: float
    coordinate: int = 0
    amplitude: float = math.nan
    fit_from: float = 0.0
    fit_to: float = 0.0
    peaks: int = 0
    crossings: int = 0
    residual: float = math.nan

    @property
    def envelope_change(self) -> float:
        """``growth_rate * (fit_to - fit_from)``: change of ``log(envelope)`` over the fit."""
        return self.growth_rate * (self.fit_to - self.fit_from)


@dataclass(frozen=True, eq=False)
class VerifyResult:
    """Simulated against predicted growth rate and frequency.

    Attributes:
        simulated: the :class:`Measurement` of the simulation.
        predicted_growth_rate: ``Re(lambda)`` of the least-stable eigenvalue, 1/s.
        predicted_frequency: ``|Im(lambda)| / 2 pi``, Hz.
        eigenvalue: that eigenvalue, 1/s.
        growth_error: ``(simulated - predicted) / |predicted|`` growth rate
            (inf or NaN when the prediction is exactly 0).
        growth_error_scaled: ``(simulated - predicted) / |lambda|``: the
            growth-rate error relative to the eigenvalue's modulus, the
            meaningful measure for a marginally stable (undamped) mode.
        frequency_error: ``(simulated - predicted) / predicted`` frequency
            (NaN for a non-oscillatory prediction).
        simulation: the :class:`Simulation`.
    """

    simulated: Measurement
    predicted_growth_rate: float
    predicted_frequency: float
    eigenvalue: complex
    growth_error: float
    growth_error_scaled: float
    frequency_error: float
    simulation: Simulation

    def agrees(self, growth_rtol: float = 1e-2, frequency_rtol: float = 5e-3, scaled_atol: float = 1e-9) -> bool:
        """True when the growth rate agrees to ``growth_rtol`` relative (or to
        ``scaled_atol * |lambda|`` absolute, which only matters for marginal,
        undamped modes: von Wagner's growth rates near the critical speed are
        themselves only ~2.5e-6 |lambda|) and the frequency to
        ``frequency_rtol`` relative."""
        growth_ok = abs(self.growth_error) <= growth_rtol or abs(self.growth_error_scaled) <= scaled_atol
        if self.predicted_frequency > 0:
            freq_ok = abs(self.frequency_error) <= frequency_rtol
        else:
            freq_ok = self.simulated.frequency == 0.0
        return bool(growth_ok and freq_ok)


# -- integration --------------------------------------------------------------
def _stage_operator(A: np.ndarray, h: float, method: str):
    """``S`` with stage derivatives ``k = S x`` (shape ``(s*m, m)``) and the weights ``h b``."""
    import jax.numpy as jnp

    a, b = METHODS[method]
    s, m = len(b), A.shape[0]
    A = jnp.asarray(A)
    G = jnp.eye(s * m) - h * jnp.kron(jnp.asarray(a), A)
    rhs = jnp.kron(jnp.ones((s, 1)), A)
    with LAPACK_LOCK:  # no other LAPACK program meanwhile (squealjax.kernels.lapack_order)
        S = jnp.linalg.solve(G, rhs).block_until_ready()
    return S, jnp.asarray(h * b)


@functools.lru_cache(maxsize=1)
def _integrator():
    import jax

    @functools.partial(jax.jit, static_argnames=("n_steps",))
    def integrate(S, hb, x0, n_steps):
        s, m = hb.shape[0], x0.shape[0]
        n = m // 2

        def step(x, _):
            k = (S @ x).reshape(s, m)  # the s stage derivatives
            x = x + hb @ k
            return x, x[:n]

        return jax.lax.scan(step, x0, None, length=n_steps)

    return integrate


def _stability_function(z: complex, method: str) -> complex:
    a, b = METHODS[method]
    s = len(b)
    return complex(1.0 + z * (b @ np.linalg.solve(np.eye(s) - z * a, np.ones(s))))


def _point(mdl: Model, params: dict) -> tuple[dict[str, float], np.ndarray, np.ndarray]:
    """Validated single operating point: ``(params, A, eigenvalues)``."""
    import jax.numpy as jnp

    from squealjax import analysis
    from squealjax.kernels import pointwise

    lam = np.asarray(analysis.eigenvalues(mdl, **params))
    values, shape = mdl.resolve(params)
    if shape != ():
        raise ParameterError(
            f"simulate/verify take one operating point, but the parameters have shape {shape}; give scalars"
        )
    with float64():
        full = mdl.complete({k: jnp.asarray(v, dtype=jnp.float64) for k, v in values.items()})
        A = np.asarray(pointwise.state_matrix(mdl, full), dtype=np.float64)
    return {k: float(v) for k, v in full.items()}, A, lam


def _dominant(lam: np.ndarray) -> int:
    """Index of the least-stable eigenvalue, the upper-half-plane member of a pair."""
    upper = np.flatnonzero(lam.imag >= 0)
    return int(upper[np.argmax(lam.real[upper])])


def simulate(
    model: str | Model,
    /,
    t_end: float | None = None,
    dt: float | None = None,
    *,
    x0: str | np.ndarray | None = None,
    integration: Integration | None = None,
    **params,
) -> Simulation:
    """Integrate ``x' = A x`` from a small perturbation of the steady state.

    Args:
        model: a Model or registered name.
        t_end: duration, s; default: sized from the eigenvalues (module docstring).
        dt: time step, s; default ``2 pi / (steps_per_period max |lambda|)``.
        x0: ``None`` (the least-stable mode, scaled to a largest displacement
            of 1e-6), ``"displacement"`` (1e-6 in every displacement, zero
            velocities), or an array ``(q, q')`` of length ``2n``.
        integration: method, steps per period and step cap (:class:`Integration`).
        **params: scalar parameter values; others take their defaults. (The
            names ``t_end``, ``dt``, ``x0`` and ``integration`` are this
            function's own; a model parameter of the same name cannot be set here.)

    Returns:
        :class:`Simulation` with the displacement at every step.
    """
    import jax.numpy as jnp

    mdl = lookup_model(model)
    cfg = integration or Integration()
    point, A, lam = _point(mdl, params)
    n, m = mdl.ndof, 2 * mdl.ndof
    idx = _dominant(lam)
    top = complex(lam[idx])
    scale = float(np.max(np.abs(lam)))
    if not scale > 0:
        raise ParameterError(f"model {mdl.name!r}: every eigenvalue is 0 at this point; there is no motion to simulate")

    # initial state
    if x0 is None or (isinstance(x0, str) and x0 == "mode"):
        w, v = np.linalg.eig(A)
        vec = v[:, int(np.argmin(np.abs(w - top)))]
        j = int(np.argmax(np.abs(vec[:n])))
        start = np.real(vec / vec[j]) * PERTURBATION
        initial = "mode"
    elif isinstance(x0, str) and x0 == "displacement":
        start = np.concatenate([np.full(n, PERTURBATION), np.zeros(n)])
        initial = "displacement"
    elif isinstance(x0, str):
        raise ParameterError(f"x0 must be None, 'mode', 'displacement' or an array of length {m}, got {x0!r}")
    else:
        start = np.asarray(x0, dtype=np.float64)
        if start.shape != (m,) or not np.all(np.isfinite(start)) or not np.any(start):
            raise ParameterError(f"x0 must be a finite, non-zero array of shape ({m},) = (q, q'), got shape {start.shape}")
        initial = "custom"

    # step and duration
    if dt is None:
        dt = 2 * math.pi / (cfg.steps_per_period * scale)
    elif not (math.isfinite(dt) and dt > 0):
        raise ParameterError(f"dt must be a positive number of seconds, got {dt!r}")
    dt = float(dt)
    a = top.real
    omega = abs(top.imag)
    period = 2 * math.pi / (omega if omega > 1e-9 * scale else scale)
    others = [z.real for k, z in enumerate(lam) if abs(z - top) > 1e-9 * scale and abs(z - top.conjugate()) > 1e-9 * scale]
    gap = a - max(others) if others else math.inf
    settle = 0.0 if initial == "mode" else (math.log(1 / SETTLE_RATIO) / gap if gap > 0 else math.inf)
    capped = False
    if t_end is None:
        growth = abs(a) if a != 0 else 1e-300
        t_env = min(max(ENVELOPE_CHANGE / growth, MIN_PERIODS * period), MAX_ENVELOPE_CHANGE / growth)
        t_total = min((settle if math.isfinite(settle) else 0.0) + t_env, 2 * MAX_ENVELOPE_CHANGE / growth)
        n_steps = math.ceil(t_total / dt)
        if n_steps > cfg.max_steps:
            n_steps, capped = cfg.max_steps, True
    else:
        if not (math.isfinite(t_end) and t_end > 0):
            raise ParameterError(f"t_end must be a positive number of seconds, got {t_end!r}")
        n_steps = math.ceil(t_end / dt)
        if n_steps > cfg.max_steps:
            raise ParameterError(
                f"t_end / dt = {n_steps} steps exceeds max_steps = {cfg.max_steps}; "
                "shorten t_end, lengthen dt or raise Integration(max_steps=...)"
            )
    n_steps = max(n_steps, 16)
    fit_from = min(settle, 0.5 * n_steps * dt)

    with float64():
        S, hb = _stage_operator(A, dt, cfg.method)
        x_end, q = _integrator()(S, hb, jnp.asarray(start), n_steps=n_steps)
        q = np.concatenate([start[None, :n], np.asarray(q)], axis=0)
        x_end = np.asarray(x_end)
    z = dt * top
    bias = complex(np.log(_stability_function(z, cfg.method)) / dt - top)
    return Simulation(
        model=mdl.name, params=point, t=np.arange(n_steps + 1) * dt, q=q, x0=start, x_end=x_end, dt=dt,
        method=cfg.method, initial=initial, fit_from=float(fit_from), capped=capped, eigenvalue=top,
        eigenvalues=lam, integrator_bias=bias,
    )


# -- measurement --------------------------------------------------------------
def _line_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Least-squares ``y = c + g x``: ``(g, c, rms residual)``, centred for accuracy."""
    xm, ym = x.mean(), y.mean()
    dx = x - xm
    g = float(np.dot(dx, y - ym) / np.dot(dx, dx))
    c = float(ym - g * xm)
    return g, c, float(np.sqrt(np.mean((y - c - g * x) ** 2)))


def measure(sim: Simulation, *, fit_from: float | None = None) -> Measurement:
    """Envelope growth rate and frequency of a simulated response.

    On the window ``t >= fit_from`` (default ``sim.fit_from``), of the
    displacement coordinate with the largest amplitude there:

    - **frequency**: upward zero crossings, each located by linear
      interpolation between the two samples around it; the period is the
      least-squares slope of crossing time against crossing number (for
      ``exp(a t) cos(w t + phi)`` the crossings are exactly ``2 pi / w`` apart);
    - **growth rate**: the peaks (local maxima), each refined by a parabola
      through the three samples around it; the growth rate is the
      least-squares slope of ``log(peak)`` against peak time.

    With fewer than 8 crossings the response counts as non-oscillatory: the
    frequency is 0 and the growth rate the slope of ``log ||q(t)||``.
    """
    start = sim.fit_from if fit_from is None else float(fit_from)
    sel = sim.t >= start
    t, q = sim.t[sel], sim.q[sel]
    if len(t) < 16:
        raise ParameterError(f"fit window t >= {start:g} s holds {len(t)} samples; need at least 16")
    j = int(np.argmax(np.max(np.abs(q), axis=0)))
    s = q[:, j]
    dt = sim.dt
    up = np.flatnonzero((s[:-1] <= 0) & (s[1:] > 0))
    if len(up) >= MIN_CROSSINGS:
        tc = t[up] + dt * s[up] / (s[up] - s[up + 1])
        period, _, _ = _line_fit(np.arange(len(tc), dtype=np.float64), tc)
        frequency = 1.0 / period
        i = np.flatnonzero((s[1:-1] > s[:-2]) & (s[1:-1] >= s[2:]) & (s[1:-1] > 0)) + 1
        y0, y1, y2 = s[i - 1], s[i], s[i + 1]
        curv = y0 - 2 * y1 + y2
        p = np.where(curv < 0, 0.5 * (y0 - y2) / np.where(curv < 0, curv, -1.0), 0.0)
        peak = y1 - 0.25 * (y0 - y2) * p
        tp = t[i] + p * dt
        g, c, res = _line_fit(tp, np.log(peak))
        return Measurement(float(g), float(frequency), j, math.exp(c), float(t[0]), float(t[-1]), len(i), len(up), res)
    norm = np.linalg.norm(q, axis=1)
    ok = norm > 0
    g, c, res = _line_fit(t[ok], np.log(norm[ok]))
    return Measurement(float(g), 0.0, j, math.exp(c), float(t[0]), float(t[-1]), 0, len(up), res)


def compare(sim: Simulation, measurement: Measurement | None = None) -> VerifyResult:
    """:class:`VerifyResult` of ``sim`` against its least-stable eigenvalue."""
    meas = measurement or measure(sim)
    lam = sim.eigenvalue
    g_pred = float(lam.real)
    f_pred = abs(lam.imag) / (2 * math.pi)
    dg = meas.growth_rate - g_pred
    with np.errstate(divide="ignore", invalid="ignore"):
        g_err = float(np.float64(dg) / np.float64(abs(g_pred)))
        f_err = float(np.float64(meas.frequency - f_pred) / np.float64(f_pred)) if f_pred > 0 else math.nan
    return VerifyResult(meas, g_pred, f_pred, lam, g_err, float(dg / abs(lam)), f_err, sim)


def verify(
    model: str | Model,
    /,
    *,
    over: str | None = None,
    at: float | None = None,
    t_end: float | None = None,
    dt: float | None = None,
    x0: str | np.ndarray | None = None,
    integration: Integration | None = None,
    **params,
) -> VerifyResult:
    """Simulate one operating point and compare with the eigenvalue prediction.

    ``over``/``at`` set one parameter (``verify("vonwagner", over="Omega",
    at=40.0)`` is ``verify("vonwagner", Omega=40.0)``); the other keywords are
    those of :func:`simulate`.
    """
    mdl = lookup_model(model)
    if (over is None) != (at is None):
        raise ParameterError("give both over= and at=, or neither")
    if over is not None:
        mdl.parameter(over)
        if over in params:
            raise ParameterError(f"{over!r} is set by over=/at=, so it cannot also be given as a parameter; remove it")
        params[over] = at
    return compare(simulate(mdl, t_end, dt, x0=x0, integration=integration, **params))


# -- figure -------------------------------------------------------------------
def plot_response(sim: Simulation, out: str | os.PathLike, *, measurement: Measurement | None = None,
                  dpi: int = 130) -> Path:
    """PNG (or PDF/SVG by suffix) of the simulated response with its envelope.

    Top: the measured coordinate over the whole record (min/max per pixel
    column, since a record holds up to millions of oscillations) with the
    fitted envelope ``+-amplitude exp(g t)`` and the predicted one
    ``exp(Re(lambda) t)`` through the same start. Bottom: the first and the
    last few periods, every sample.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meas = measurement or measure(sim)
    j = meas.coordinate
    t, s = sim.t, sim.q[:, j]
    fig = plt.figure(figsize=(9.0, 6.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, height_ratios=(1.4, 1.0))
    ax = fig.add_subplot(gs[0, :])
    bins = min(len(t), 2000)
    edges = np.linspace(0, len(t), bins + 1).astype(int)
    lo = np.minimum.reduceat(s, edges[:-1])
    hi = np.maximum.reduceat(s, edges[:-1])
    tb = t[edges[:-1]]
    ax.fill_between(tb, lo, hi, color="C0", alpha=0.5, lw=0, label=f"q{j + 1}(t) (simulated, {sim.method})")
    env = meas.amplitude * np.exp(meas.growth_rate * t)
    ax.plot(t, env, "C3-", lw=1.2, label=f"fitted envelope, growth {meas.growth_rate:.6g} 1/s")
    ax.plot(t, -env, "C3-", lw=1.2)
    t0 = meas.fit_from
    pred = meas.amplitude * math.exp(meas.growth_rate * t0) * np.exp(sim.eigenvalue.real * (t - t0))
    ax.plot(t, pred, "k:", lw=1.2, label=f"predicted Re λ = {sim.eigenvalue.real:.6g} 1/s")
    ax.plot(t, -pred, "k:", lw=1.2)
    if meas.fit_from > 0:
        ax.axvline(meas.fit_from, color="0.5", lw=0.8, ls="--", label="fit starts")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"q{j + 1}")
    ax.set_title(f"{sim.model}: free response, f = {meas.frequency:.6g} Hz "
                 f"(predicted {abs(sim.eigenvalue.imag) / (2 * math.pi):.6g} Hz)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, alpha=0.3)
    period = 1.0 / meas.frequency if meas.frequency > 0 else (t[-1] / 20)
    width = max(int(round(5 * period / sim.dt)), 8)
    for col, sl, name in ((0, slice(0, width), "start"), (1, slice(max(len(t) - width, 0), None), "end")):
        axz = fig.add_subplot(gs[1, col])
        axz.plot(t[sl], s[sl], "C0.-", ms=2, lw=0.8)
        axz.plot(t[sl], env[sl], "C3-", lw=1.0)
        axz.plot(t[sl], -env[sl], "C3-", lw=1.0)
        axz.set_title(f"{name} of the record", fontsize=9)
        axz.set_xlabel("t (s)")
        axz.grid(True, alpha=0.3)
    out = Path(out)
    try:
        fig.savefig(out, dpi=dpi)
    finally:
        plt.close(fig)
    return out


__all__ = [
    "Integration",
    "METHODS",
    "Measurement",
    "Simulation",
    "VerifyResult",
    "compare",
    "measure",
    "plot_response",
    "simulate",
    "verify",
]
