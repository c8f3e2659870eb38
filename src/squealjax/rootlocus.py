"""Root-locus branches: eigenvalues along a parameter with stable mode identities.

:func:`squealjax.eigenvalues` returns each point's eigenvalues sorted by
decreasing real part, so "column j" is a different mode at different points
whenever two real parts cross, and for an undamped model (real parts all
rounding noise) it is arbitrary. :func:`track` reorders every step so that
column ``j`` follows one continuous branch; :func:`branches` does that for a
model over a parameter and adds frequency, damping ratio and the points where a
branch crosses into the right half-plane; :func:`plot_branches` draws the root
locus and a Campbell-style diagram.

Tracking
--------
Step ``k`` is matched to the branches of step ``k - 1`` by a minimum-cost
assignment (:func:`assign`, the O(m^3) Hungarian algorithm) of the cost
``|p_j - lambda_i|^2``, where ``p_j`` is branch ``j`` extrapolated linearly
from steps ``k - 2`` and ``k - 1`` (in the parameter ``values`` when given, so
uneven steps are fine). The predictor keeps identities through crossings: two
lines crossing at an angle continue straight instead of bouncing off each
other. Further rules:

- **Conjugate pairs.** A branch off the real axis never jumps to the other
  half-plane (that assignment costs 1e3 scale^2); eigenvalues move between
  half-planes only through the real axis (``|Im| <= 1e-9 scale``).
- **Ties.** At an exact coalescence of an undamped pair (Hoffmann's model:
  two imaginary eigenvalues meet and split into ``+-a + i w``) both
  assignments cost the same, up to rounding. Among assignments within
  ``1e-10`` relative (plus ``1e-14 scale^2``) of the minimum, the one pairing
  the branch that arrived with the larger ``|Im|`` with the larger real part is
  taken: a fixed convention, so coarse and fine steps agree.
- **Zero eigenvalues** (rigid-body modes) need nothing special: costs are
  absolute distances scaled by ``scale = max |lambda|`` of the step (1 when
  every eigenvalue is 0), never relative ones.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from squealjax.errors import ParameterError
from squealjax.models import Model
from squealjax.models import model as lookup_model

#: ``|Im(lambda)| <= AXIS_TOL * scale`` counts as on the real axis.
AXIS_TOL = 1e-9
#: Cost (in units of scale^2) of a branch jumping across the real axis.
HALF_PLANE_PENALTY = 1e3
#: Assignments within ``TIE_RTOL * best + TIE_ATOL`` (units of scale^2) of the best are ties.
TIE_RTOL = 1e-10
TIE_ATOL = 1e-14
#: ``Re(lambda) > ZERO_TOL * max |lambda|`` counts as unstable in :func:`crossings`.
ZERO_TOL = 1e-9


# -- assignment -----------------------------------------------------------------
def _hungarian(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimum-cost perfect assignment of a square matrix (shortest augmenting paths).

    Returns ``(col, u, v)``: row ``i`` is assigned column ``col[i]``; ``u``, ``v``
    are optimal dual potentials (``cost[i, j] - u[i] - v[j] >= 0``, with equality
    on the assignment), so ``sum(cost[i, col[i]]) = sum(u) + sum(v)``.
    """
    n = cost.shape[0]
    u = np.zeros(n + 1)
    v = np.zeros(n + 1)
    p = np.zeros(n + 1, dtype=np.int64)  # p[j]: row (1-based) matched to column j; column 0 is a sentinel
    way = np.zeros(n + 1, dtype=np.int64)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(n + 1, np.inf)
        used = np.zeros(n + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            free = ~used[1:]
            cur = cost[i0 - 1] - u[i0] - v[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            way[1:][better] = j0
            cand = np.where(free, minv[1:], np.inf)
            j1 = int(np.argmin(cand)) + 1
            delta = cand[j1 - 1]
            u[p[used]] += delta
            v[used] -= delta
            minv[~used] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    col = np.empty(n, dtype=np.int64)
    col[p[1:] - 1] = np.arange(n)
    return col, u[1:], v[1:]


def assign(cost: np.ndarray, tiebreak: np.ndarray | None = None, *, rtol: float = TIE_RTOL,
           atol: float = TIE_ATOL) -> np.ndarray:
    """Minimum-cost assignment: ``col`` with ``sum(cost[i, col[i]])`` minimal.

    Args:
        cost: finite square matrix ``(m, m)``.
        tiebreak: optional ``(m, m)`` secondary cost: among assignments whose
            cost is within ``rtol * best + atol`` of the best (every edge of
            them has reduced cost within that), the one of least total
            ``tiebreak`` is returned.

    Returns:
        int array ``(m,)``: the column assigned to each row (a permutation).
    """
    cost = np.asarray(cost, dtype=np.float64)
    if cost.ndim != 2 or cost.shape[0] != cost.shape[1]:
        raise ValueError(f"assign needs a square cost matrix, got shape {cost.shape}")
    if cost.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    col, u, v = _hungarian(cost)
    if tiebreak is None:
        return col
    best = float(cost[np.arange(len(col)), col].sum())
    reduced = cost - u[:, None] - v[None, :]
    tight = reduced <= rtol * abs(best) + atol
    if tight.sum() == len(col):  # only the optimal edges are tight: unique optimum
        return col
    big = 1.0 + 2.0 * len(col) * float(np.max(np.abs(tiebreak)))
    col2, _, _ = _hungarian(np.where(tight, tiebreak, big + np.abs(tiebreak)))
    if np.all(tight[np.arange(len(col2)), col2]):
        return col2
    return col


# -- tracking -------------------------------------------------------------------
def track(lam: np.ndarray, values: np.ndarray | None = None) -> np.ndarray:
    """Permutations that turn eigenvalues along a parameter into continuous branches.

    Args:
        lam: complex array ``(n_steps, m)``: the eigenvalues at each step, in
            any order.
        values: optional parameter values ``(n_steps,)`` (monotonic); the
            predictor extrapolates in them. Default: equal steps.

    Returns:
        int array ``(n_steps, m)``: ``np.take_along_axis(lam, perm, 1)[:, j]``
        is branch ``j``. Step 0 keeps its order (``perm[0] = arange(m)``).
    """
    lam = np.asarray(lam)
    if lam.ndim != 2:
        raise ValueError(f"track needs eigenvalues of shape (n_steps, m), got {lam.shape}")
    lam = lam.astype(np.complex128)
    if not np.all(np.isfinite(lam)):
        raise ValueError("track: eigenvalues must be finite")
    n_steps, m = lam.shape
    if values is None:
        x = np.arange(n_steps, dtype=np.float64)
    else:
        x = np.asarray(values, dtype=np.float64).reshape(-1)
        if x.shape != (n_steps,):
            raise ValueError(f"track: values must have shape ({n_steps},), got {x.shape}")
    perm = np.empty((n_steps, m), dtype=np.int64)
    if n_steps == 0:
        return perm
    perm[0] = np.arange(m)
    out = np.empty_like(lam)
    out[0] = lam[0]
    for k in range(1, n_steps):
        prev = out[k - 1]
        if k >= 2:
            h_prev = x[k - 1] - x[k - 2]
            ratio = (x[k] - x[k - 1]) / h_prev if h_prev != 0 else 0.0
            pred = prev + (prev - out[k - 2]) * ratio
        else:
            pred = prev
        cand = lam[k]
        scale = float(max(np.max(np.abs(cand)), np.max(np.abs(prev)), 0.0)) or 1.0
        cost = np.abs(pred[:, None] - cand[None, :]) ** 2 / scale**2
        axis = AXIS_TOL * scale
        flip = ((prev.imag[:, None] > axis) & (cand.imag[None, :] < -axis)) | (
            (prev.imag[:, None] < -axis) & (cand.imag[None, :] > axis)
        )
        cost = cost + HALF_PLANE_PENALTY * flip
        tiebreak = -np.abs(prev.imag)[:, None] * cand.real[None, :] / scale**2
        col = assign(cost, tiebreak)
        perm[k] = col
        out[k] = cand[col]
    return perm


# -- branches of a model --------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Branches:
    """Tracked eigenvalue branches of a model over one parameter.

    Attributes:
        model: model name.
        over: the parameter varied.
        values: its values, shape ``(n_steps,)``.
        eigenvalues: complex ``(n_steps, m)``; column ``j`` is branch ``j``, 1/s.
        perm: the permutations of :func:`track` applied to
            :func:`squealjax.eigenvalues`' (decreasing real part) order.
        growth: ``Re(lambda)``, 1/s.
        frequency: ``|Im(lambda)| / 2 pi``, Hz.
        damping_ratio: ``-Re(lambda) / |lambda|`` (NaN where ``lambda = 0``).
        upper: bool ``(m,)``: the branch lies (mostly) in the closed upper
            half-plane; the others are conjugate duplicates.
        crossing: ``(branch, value)`` for each upper branch whose real part
            changes sign, at the linearly interpolated ``value`` (both
            directions; see :attr:`onsets` for stable-to-unstable only).
        onsets: the subset of ``crossing`` that goes from stable to unstable
            as the parameter increases along ``values``.
    """

    model: str
    over: str
    values: np.ndarray
    eigenvalues: np.ndarray
    perm: np.ndarray
    growth: np.ndarray
    frequency: np.ndarray
    damping_ratio: np.ndarray
    upper: np.ndarray
    crossing: list[tuple[int, float]] = field(default_factory=list)
    onsets: list[tuple[int, float]] = field(default_factory=list)


def _coalescence(values: np.ndarray, re: np.ndarray, k: int, unstable: np.ndarray, tol: float, v: float) -> float:
    """Refine a crossing between steps ``k`` and ``k + 1`` where the stable side is
    marginal (``|Re| <= tol``, an undamped coalescence): there ``Re**2`` grows
    linearly with the parameter, so the two unstable steps beyond the marginal
    one are extrapolated in ``Re**2`` (clipped to the step)."""
    s, u = (k, k + 1) if unstable[k + 1] else (k + 1, k)  # stable and unstable side
    w = u + (u - s)  # the next step on the unstable side
    if abs(re[s]) > tol or not (0 <= w < len(re)) or not unstable[w]:
        return v
    a1, a2 = re[u] ** 2, re[w] ** 2
    if not a2 > a1:
        return v
    vc = values[u] - a1 * (values[w] - values[u]) / (a2 - a1)
    lo, hi = sorted((values[s], values[u]))
    return float(np.clip(vc, lo, hi))


def crossings(values: np.ndarray, lam: np.ndarray, *, zero_tol: float = ZERO_TOL) -> tuple[list, list]:
    """Sign changes of the real part of tracked branches ``lam`` ``(n_steps, m)``.

    A step is unstable on a branch where ``Re > zero_tol * max |lambda|`` (so
    the rounding noise of marginally stable points is not a crossing); each
    change of that flag between steps ``k`` and ``k + 1`` gives the zero of the
    straight line through ``(values[k], Re_k)`` and ``(values[k + 1], Re_{k+1})``,
    clipped to the step. Where the stable side is marginal (an undamped
    coalescence, ``Re`` rising like a square root) ``Re**2`` is extrapolated
    instead (:func:`_coalescence`). Returns ``(all changes, stable-to-unstable ones)``, each
    a list of ``(branch, value)`` sorted by value.
    """
    values = np.asarray(values, dtype=np.float64)
    re = lam.real
    tol = zero_tol * float(np.max(np.abs(lam))) if lam.size else 0.0
    unstable = re > tol
    allc, onset = [], []
    for j in range(lam.shape[1]):
        for k in np.flatnonzero(unstable[:-1, j] != unstable[1:, j]):
            r0, r1 = re[k, j], re[k + 1, j]
            frac = float(np.clip(-r0 / (r1 - r0), 0.0, 1.0)) if r1 != r0 else 0.5
            v = float(values[k] + frac * (values[k + 1] - values[k]))
            v = _coalescence(values, re[:, j], k, unstable[:, j], tol, v)
            allc.append((int(j), v))
            if unstable[k + 1, j] and (values[k + 1] > values[k]) or unstable[k, j] and (values[k + 1] < values[k]):
                onset.append((int(j), v))
    return sorted(allc, key=lambda c: c[1]), sorted(onset, key=lambda c: c[1])


def branches(model: str | Model, over: str, values, /, **params) -> Branches:
    """Eigenvalue branches of ``model`` as ``over`` runs through ``values``.

    Args:
        model: a Model or registered name.
        over: the parameter to vary (e.g. ``"Omega"``).
        values: 1-D array of its values, monotonic (the order of the branches).
        **params: the other parameters, scalars; defaults otherwise.

    Returns:
        :class:`Branches`.
    """
    from squealjax import analysis

    mdl = lookup_model(model)
    mdl.parameter(over)
    if over in params:
        raise ParameterError(f"{over!r} is varied (over={over!r}), so it cannot also be given as a parameter; remove it")
    try:
        x = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError(f"values of {over!r} must be a 1-D array of numbers, got {values!r}") from None
    if x.ndim != 1 or x.size < 1:
        raise ParameterError(f"values of {over!r} must be a non-empty 1-D array, got shape {x.shape}")
    d = np.diff(x)
    if x.size > 1 and not (np.all(d > 0) or np.all(d < 0)):
        raise ParameterError(f"values of {over!r} must be strictly increasing or strictly decreasing")
    for name, val in params.items():
        if np.ndim(val) != 0:
            raise ParameterError(f"parameter {name!r} must be a scalar here (branches vary only {over!r}), "
                                 f"got shape {np.shape(val)}")
    # LAPACK, not the two-DOF closed form: a root locus is a few hundred points,
    # and LAPACK keeps exactly singular blocks (rigid-body modes: a double root
    # at 0) at rounding level, where a quartic root solver leaves ~sqrt(eps)
    # real parts that would read as spurious crossings.
    reference = analysis.Options(method="eigenvalues")
    lam = np.asarray(reference.eigenvalues(mdl, **params, **{over: x}))
    return from_eigenvalues(lam, x, model=mdl.name, over=over)


def from_eigenvalues(lam, values, /, *, model: str = "", over: str = "") -> Branches:
    """:class:`Branches` from eigenvalues computed elsewhere (e.g. a sweep file's
    ``eigenvalues`` output over one axis: ``from_eigenvalues(res.maps["eigenvalues"],
    res.axes[name], model=res.model, over=name)``; drop points not done first).

    Args:
        lam: complex ``(n_steps, m)``, any order within a step.
        values: the parameter values ``(n_steps,)``, monotonic.
        model, over: names for labels.
    """
    lam = np.asarray(lam).astype(np.complex128)
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if lam.ndim != 2 or lam.shape[0] != x.size:
        raise ParameterError(f"eigenvalues must have shape ({x.size}, m) for {x.size} values, got {lam.shape}")
    perm = track(lam, x)
    tracked = np.take_along_axis(lam, perm, axis=1)
    modulus = np.abs(tracked)
    with np.errstate(invalid="ignore", divide="ignore"):
        zeta = np.where(modulus > 0, -tracked.real / np.where(modulus > 0, modulus, 1.0), np.nan)
    scale = float(np.max(modulus)) if modulus.size else 0.0
    upper = np.mean(tracked.imag, axis=0) >= -AXIS_TOL * scale
    allc, onset = crossings(x, tracked)
    allc = [c for c in allc if upper[c[0]]]
    onset = [c for c in onset if upper[c[0]]]
    return Branches(
        model=model, over=over, values=x, eigenvalues=tracked, perm=perm, growth=tracked.real,
        frequency=np.abs(tracked.imag) / (2 * math.pi), damping_ratio=zeta, upper=upper,
        crossing=allc, onsets=onset,
    )


# -- figure ---------------------------------------------------------------------
def _is_geometric(x: np.ndarray) -> bool:
    if x.size < 3 or np.any(x <= 0) or x.max() / x.min() < 20:
        return False
    steps = np.diff(np.log(x))
    return bool(np.allclose(steps, steps[0], rtol=1e-6))


def plot_branches(b: Branches, out: str | os.PathLike, *, dpi: int = 130) -> Path:
    """Root locus and Campbell diagram of :class:`Branches` into ``out`` (PNG/PDF/SVG by suffix).

    Left: the upper-half-plane branches in the complex plane, one colour per
    branch, the direction of increasing ``over`` arrowed, crossing branches
    drawn thicker with a star where they cross the imaginary axis. Right: the
    frequency (Hz, top) and damping ratio (bottom) of each branch against
    ``over``, crossings marked.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x, lam = b.values, b.eigenvalues
    shown = [j for j in range(lam.shape[1]) if b.upper[j]]
    crossing_branches = {j for j, _ in b.crossing}
    fig = plt.figure(figsize=(11.0, 5.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, width_ratios=(1.15, 1.0))
    ax = fig.add_subplot(gs[:, 0])
    axf = fig.add_subplot(gs[0, 1])
    axz = fig.add_subplot(gs[1, 1], sharex=axf)
    colors = plt.get_cmap("tab10")
    try:
        for n, j in enumerate(shown):
            c = colors(n % 10)
            lw = 2.6 if j in crossing_branches else 1.3
            label = f"branch {j}" + (" (crosses)" if j in crossing_branches else "")
            ax.plot(lam[:, j].real, lam[:, j].imag, "-", color=c, lw=lw, label=label)
            ax.plot(lam[0, j].real, lam[0, j].imag, "o", color=c, ms=4)
            if len(x) > 1:
                mid = len(x) // 2
                k1 = min(mid + 1, len(x) - 1)
                ax.annotate("", xy=(lam[k1, j].real, lam[k1, j].imag), xytext=(lam[mid, j].real, lam[mid, j].imag),
                            arrowprops=dict(arrowstyle="->", color=c, lw=1.2))
            axf.plot(x, b.frequency[:, j], "-", color=c, lw=lw)
            axz.plot(x, b.damping_ratio[:, j], "-", color=c, lw=lw)
        for j, v in b.crossing:
            c = colors(shown.index(j) % 10)
            f = float(np.interp(v, x, b.frequency[:, j])) if x[0] < x[-1] else float(
                np.interp(v, x[::-1], b.frequency[::-1, j]))
            ax.plot(0.0, 2 * math.pi * f, "*", color="r", ms=14, mec="k", zorder=5)
            axf.plot(v, f, "*", color="r", ms=12, mec="k", zorder=5)
            axz.plot(v, 0.0, "*", color="r", ms=12, mec="k", zorder=5)
            axz.annotate(f"{b.over} = {v:.4g}", (v, 0.0), textcoords="offset points", xytext=(6, 8), fontsize=8)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_xlabel("Re λ (1/s)")
        ax.set_ylabel("Im λ (1/s)")
        ax.set_title(f"{b.model}: root locus over {b.over} (o: {b.over} = {x[0]:.4g})", fontsize=10)
        ax.grid(True, alpha=0.3)
        if shown:
            ax.legend(loc="best", fontsize=8)
        axz.axhline(0.0, color="k", lw=0.8)
        axf.set_ylabel("frequency (Hz)")
        axz.set_ylabel("damping ratio ζ")
        axz.set_xlabel(b.over)
        axf.set_title("Campbell diagram", fontsize=10)
        for a in (axf, axz):
            a.grid(True, which="both", alpha=0.3)
        if _is_geometric(np.sort(x)):
            axf.set_xscale("log")
        out = Path(out)
        fig.savefig(out, dpi=dpi)
    finally:
        plt.close(fig)
    return out


__all__ = ["Branches", "assign", "branches", "crossings", "from_eigenvalues", "plot_branches", "track"]
