"""Critical parameter of a two-DOF model without eigenvalues.

The same question as :func:`squealjax.kernels.critical.critical_point` (the
smallest value of one parameter in ``[lo, hi]`` at which a point is unstable,
on the same scan, with the same status codes and stability-change counts),
answered from the characteristic quartic's coefficients only.

Scan. Each scan value is classified by the shifted Lienard-Chipart test of
:mod:`squealjax.kernels.quartic` at the reference's base tolerance
``s = base`` (unstable iff ``max Re(lambda) > base``, decided up to the
test's rounding bound). The reference rule's tolerance is ``base * kappa``
(``kappa >= 1``, the eigenvalue's condition number, ~1.0 for von Wagner's
model), so the two classifications differ only where a scan value's growth
rate lies in ``(base, base * kappa]``: for ``kappa = 1.0024`` (the largest
measured on random von Wagner points) an interval ~1e-11 1/s wide. The scan is
a ``fori_loop`` over its values, each pass one fused elementwise loop over the
chunk's points (vmapping over the scan instead materialises a dozen
``(points, scan)`` intermediates: 3x slower, measured).

Refinement. In the first unstable bracket the crossing is the root of the
continuous value of the shifted test (``-min(c0/S0, c1/S1, c3/S3, H3/T)``)
with the shift ``s = base * kappa_hat``, ``kappa_hat`` the condition number
evaluated at the crossing pair's estimate ``s + i w``, ``w^2 = c1 / c3``
(exact on the boundary, where the pair is at ``s +- i w``): the reference
rule at the crossing. The root is found by ITP (Oliveira & Takahashi 2021,
ACM TOMS 47(1) 5: bisection's worst case plus one step, superlinear on
smooth functions; typically 5-7 evaluations instead of bisection's ~35) in
``log(over)`` for log scans. The value reported is the unstable end of a
bracket of relative width at most ``rtol``.

Fallback. A point is flagged (``fallback = True``) where this answer cannot be
trusted to follow the reference: a scan value inside the test's rounding band,
a crossing with ``kappa_hat > KAPPA_LIMIT`` (near-defective eigenvalues, e.g.
an undamped coalescence, where the tolerance varies fast along the bracket),
a bracket whose ends do not have opposite signs, or ITP not converging.
:meth:`squealjax.Options.critical_result` reruns flagged points with the
reference search on the tiered indicator. The kernel itself never raises.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from squealjax.kernels import quartic
from squealjax.kernels.critical import Status

#: Crossings whose condition-number estimate exceeds this go to the reference
#: search: below it the tolerance ``base * kappa`` is a smooth function along
#: the bracket (von Wagner's crossings have ``kappa`` < 1.003).
KAPPA_LIMIT = 10.0
#: The refinement stops where the value is within this fraction of its
#: first-order rounding bound: the bound is worst-case, the actual noise of von
#: Wagner's value measured ~300x smaller (a stop at the full bound left
#: crossings off by up to 1.3e-9 relative; at 1/256 of it, 3e-11). Only speed
#: depends on it: where the noise is larger, ITP's steps become bisection's.
NOISE_FRACTION = 1.0 / 256.0
#: ITP's ``n0`` (extra steps allowed over bisection's count) and ``kappa2``.
ITP_SLACK = 1
ITP_POWER = 2.0

__all__ = ["ITP_POWER", "ITP_SLACK", "KAPPA_LIMIT", "NOISE_FRACTION", "critical_point_hurwitz"]


def _node(model, over, params, x):
    M, D, K = model.entries({**params, over: x})
    a, sums = quartic._coefficients_and_sums(M, D, K)
    base, bal = quartic._tolerances(M, D, K, a[0])
    return (M, D, K), a, sums, base, bal


def _classify(model, over, params, x):
    """``(stable, unstable)`` of the shifted test at ``s = base``."""
    _, a, sums, base, _ = _node(model, over, params, x)
    _, stable, unstable = quartic._shifted_hurwitz(a, sums, base)
    return stable, unstable


def _value(model, over, params, x):
    """``(value, kappa_hat, noise)``: the shifted test's continuous value (> 0:
    unstable) at ``s = base * kappa_hat``; ``noise`` where it is within
    :data:`NOISE_FRACTION` of its first-order rounding bound (about the
    actual rounding noise: no sign is meaningful there)."""
    (M, D, K), a, sums, base, bal = _node(model, over, params, x)
    _, c3, _, c1, c0 = quartic._taylor_shift(a, base)
    hopf = c0 > 0  # else a real root crosses: the pair estimate is the real s
    w2 = jnp.where(hopf, jnp.maximum(quartic._div(c1, c3), 0.0), 0.0)
    kappa = quartic._condition_number((base, jnp.sqrt(w2)), M, D, K, bal)
    kappa = jnp.clip(jnp.where(jnp.isfinite(kappa), kappa, quartic.KAPPA_CAP), 1.0, quartic.KAPPA_CAP)
    value, stable, unstable = quartic._shifted_hurwitz(a, sums, base * kappa, band_factor=NOISE_FRACTION)
    return value, kappa, ~(stable | unstable)


def critical_point_hurwitz(model, over, scan, log_spacing, rtol, params):
    """Critical value of ``over`` at one point of a two-DOF model.

    Args:
        model: a Model with ``ndof == 2``.
        over: name of the parameter searched over; not in ``params``.
        scan: the scan values (a tuple or array of float64, increasing), as
            :meth:`squealjax.Search.scan` makes them.
        log_spacing: refine in ``log(over)`` (True) or in ``over``.
        rtol: relative width of the final bracket.
        params: the point's other parameters, scalars.

    Returns:
        ``(value, status, changes, fallback)``: as
        :func:`squealjax.kernels.critical.critical_point` (float64, int8,
        int32), plus bool ``fallback``: rerun this point with the reference
        search (see the module docstring).
    """
    scan = jnp.asarray(scan, dtype=jnp.float64)
    size = scan.shape[0]
    x0 = scan[0]

    def scan_step(i, carry):
        first, previous, changes, band = carry
        stable, unstable = _classify(model, over, params, scan[i])
        first = jnp.where((first < 0) & unstable, i, first)
        changes = changes + ((i > 0) & (unstable != previous)).astype(jnp.int32)
        return first, unstable, changes, band | ~(stable | unstable)

    init = (jnp.int32(-1), jnp.zeros((), bool), jnp.int32(0), jnp.zeros((), bool))
    first, _, changes, band = jax.lax.fori_loop(0, size, scan_step, init)
    status = jnp.where(first == 0, Status.UNSTABLE_AT_LO, jnp.where(first > 0, Status.CROSSING, Status.STABLE))
    status = status.astype(jnp.int8)
    crossing = status == Status.CROSSING

    # bracket in u = log(x) (or x); a point without a crossing refines a dummy
    # bracket (its result is discarded) so every point runs the same code
    j = jnp.clip(first, 1, size - 1)
    to_u = jnp.log if log_spacing else (lambda x: x)
    from_u = jnp.exp if log_spacing else (lambda u: u)
    a, b = to_u(scan[j - 1]), to_u(scan[j])
    half_width = 0.5 * (math.log1p(rtol) if log_spacing else rtol * jnp.abs(scan[j]))
    fa, _, _ = _value(model, over, params, from_u(a))
    fb, _, _ = _value(model, over, params, from_u(b))
    ordered = (fa <= 0) & (fb > 0)
    steps_half = jnp.ceil(jnp.log2(jnp.maximum((b - a) / (2.0 * half_width), 1.0)))
    n_max = steps_half + ITP_SLACK
    kappa1 = 0.2 / (b - a)

    def itp_running(st):
        a, b, _, _, k = st
        return (b - a > 2.0 * half_width) & (k < n_max + 1)

    def itp_step(st):
        a, b, fa, fb, k = st
        mid = 0.5 * (a + b)
        r = half_width * 2.0 ** (n_max - k) - 0.5 * (b - a)
        delta = kappa1 * (b - a) ** ITP_POWER
        xf = (fb * a - fa * b) / (fb - fa)  # fa <= 0 < fb: no division by zero
        sigma = jnp.sign(mid - xf)
        xt = jnp.where(delta <= jnp.abs(mid - xf), xf + sigma * delta, mid)
        x = jnp.where(jnp.abs(xt - mid) <= r, xt, mid - sigma * r)
        x = jnp.clip(x, a, b)
        fx, _, noise = _value(model, over, params, from_u(x))
        # within rounding noise of the root (~1e-11 relative for von Wagner's
        # model): no sign below this is meaningful, so the search ends at x
        up = (fx > 0) | noise
        a = jnp.where(noise, x, jnp.where(up, a, x))
        return a, jnp.where(up, x, b), jnp.where(up, fa, fx), jnp.where(up, fx, fb), k + 1

    # vmapped, the loop runs until every point of the chunk has converged;
    # points without a valid bracket are marked done from the start
    start_b = jnp.where(ordered & crossing, b, a)
    a, b, _, _, _ = jax.lax.while_loop(itp_running, itp_step, (a, start_b, fa, fb, jnp.float64(0.0)))
    converged = b - a <= 2.0 * half_width * (1.0 + 1e-12)
    _, kappa, _ = _value(model, over, params, from_u(b))
    value = jnp.where(crossing, from_u(b), jnp.where(status == Status.UNSTABLE_AT_LO, x0, jnp.nan))
    trusted = ~band & (~crossing | (ordered & converged & (kappa <= KAPPA_LIMIT) & jnp.isfinite(value)))
    return value, status, changes, ~trusted
