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
a ``fori_loop`` over its values, :data:`SCAN_UNROLL` values a pass
(:data:`GENERAL_SCAN_UNROLL` for the general scan), each pass
one fused elementwise loop over the chunk's points (vmapping over the scan
instead materialises a dozen ``(points, scan)`` intermediates: 3x slower,
measured).

Laurent scan. Where the model's matrices are Laurent polynomials in
``over`` (:meth:`squealjax.models.Model.laurent_entries`: von Wagner's model
in ``Omega`` and most of its other parameters), the quartic shifted by one
constant ``s`` per point has Laurent coefficients, computed once per point
(:mod:`squealjax.kernels.quartic_laurent`), and a scan value costs a dot
product with its powers per coefficient instead of rebuilding the model
(~80 operations instead of ~260: 305 instead of 975 ns a point for the
128-value scan on one core, measured), and up to 16 consecutive values share
one rounding bound (half of those operations; see :func:`bound_group`). The
refinement below always evaluates the model itself. See
:func:`_laurent_classifier` for what the constant shift changes.

Refinement. In the first unstable bracket the crossing is the root of the
continuous value of the same test (``-min(c0/S0, c1/S1, c3/S3, H3/T)``,
computed with one division), i.e. where ``max Re(lambda) = base``. The
reference's boundary is where it equals ``base * kappa``; the difference
moves the crossing by ``(kappa - 1)`` times the tolerance's own shift of the
boundary (< 1e-7 relative), so ``kappa_hat``, the condition number evaluated
at the crossing pair ``base + i w`` (``w^2 = c1 / c3``, exact on the
boundary), is checked once at the end: up to ``1 + KAPPA_SLACK`` the answer
is within 1e-9 of the reference's. The root is found by ITP (Oliveira &
Takahashi 2021, ACM TOMS 47(1) 5: bisection's worst case plus one step,
superlinear on smooth functions) in ``over`` (final bracket ratio
``1 + rtol`` for log scans, width ``rtol`` times the scan bracket's upper
end for linear ones): with a light truncation (:data:`ITP_KAPPA1`) von
Wagner's crossings take at most 6 steps (all but 0-3 of 32768 random points;
many end at the noise stop below) instead of bisection's ~38;
:data:`ITP_STEPS` run for every point, and the slower ones get a second
pass with more. The ``H3`` scan (:func:`critical_point_hurwitz_h3`, half of
random von Wagner points) needs no steps: its point's ``H3`` is one Laurent
polynomial, whose root (Newton, then one step to the value's per-value base
tolerance) estimates the crossing to ~1e-11, so a bracket narrower than
``rtol`` around it is checked by two values and is the answer
(:func:`_closed_bracket`; where the check fails, the second pass).
The value reported is the unstable end of a bracket of relative width at
most ``rtol``, or the point where the value is within rounding noise of zero
(:data:`NOISE_LEVEL`; H3 is a small difference of large terms, so its sign
is noise within ~1e-11 relative of most of von Wagner's crossings, up to
~2e-10 where the growth rate crosses zero flatly: below that no
bracket means anything).

Fusion. XLA's CPU fusion copies an elementwise producer into each of its
consumers; a loop whose carried values all depend on the (~300-operation)
stability test then computes it once per carried value, and each division
is a fusion root fed its own copy of everything before it. The scan's state
is therefore one packed int64, ITP's brackets travel as complex numbers, the
value's minimum of four ratios is found by cross-multiplication with one
division, and ``kappa_hat`` (complex arithmetic, two more divisions) is left
out of the loop (measured together: 0.24 -> 1.2M points/s).

Constant sign. :func:`constant_sign` proves, from the same Laurent
coefficients and ``H3`` expanded into one Laurent polynomial (Descartes'
rule of signs), that a point's test has one answer at every scan value:
such points (about half of random von Wagner points over 1e-2..1e4, at
~1/12 of this kernel's cost) need no scan; :meth:`squealjax.Options.critical_result`
runs it first and this kernel on the rest. Where it proves the signs of
``c4, c3, c1, c0`` but ``H3``'s coefficients change sign
(:data:`SIGN_CHANGES`: the other half of von Wagner's points), the scan
needs ``H3`` alone, from that same expansion (:func:`_hurwitz_classifier`,
:func:`critical_point_hurwitz_h3`): a dot product of 8 coefficients a value
instead of the five coefficients and three sign conditions, the same
answers at ~0.78 of the cost.

Fallback. A point is flagged (``fallback != 0``) where this answer cannot be
trusted to follow the reference: a scan value inside the test's rounding band,
a crossing with ``kappa_hat > 1 + KAPPA_SLACK`` (e.g. every undamped
coalescence, where kappa is unbounded) or an ``UNSTABLE_AT_LO`` with it
there (``lo`` decided at ``base``, the reference's tolerance being ``base *
kappa``), a bracket whose ends do not have
opposite signs, or ITP not converging in :data:`ITP_STEPS` steps. A
crossing vouched for in every way but ``kappa_hat``, up to
:data:`KAPPA_SHIFT_LIMIT`, is refined again at the reference's own boundary
``base * kappa_hat`` (:func:`critical_point_hurwitz_kappa`, flag
:data:`FALLBACK_KAPPA`; about half of Shin's random crossings and all of
Popp's, which the reference search took before; the scan values next to
such a crossing whose growth rate lies between ``base`` and ``base *
KAPPA_CAP`` are decided with their own ``kappa_hat``, see :data:`ZONE_MAX`). Slow
crossings and, after a Laurent scan, crossings next to a scan value (the
value in the band, or a bracket end on which the one shift and the
refinement's per-value base disagree) are first rerun by
:func:`critical_point_hurwitz_long`: :data:`LONG_ITP_STEPS` steps and the
per-value scan, whose band is narrower (measured: it decides crossings
within 1e-6 relative of a scan value, not within 1e-7; 8 of the 10 that 2^20
random von Wagner points flag, in two samples).
:meth:`squealjax.Options.critical_result` runs the kappa pass after it,
and reruns what is still flagged with the reference search on the tiered
indicator (~5 ms for a few points, a step costing ~30 us however few). The kernel itself never raises.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from squealjax.kernels import quartic, quartic_laurent
from squealjax.kernels.critical import MAX_SCAN_POINTS, Status

#: The search solves ``max Re(lambda) = base``; the reference's boundary is at
#: ``base * kappa``. The difference moves a crossing by ``(kappa - 1)`` times
#: the tolerance's own shift of the boundary (< 1e-7 relative, see
#: :data:`squealjax.kernels.state.STABILITY_TOLERANCE_FACTOR`), so crossings
#: with ``kappa_hat <= 1 + KAPPA_SLACK`` are within 1e-9 of the reference
#: (von Wagner's have ``kappa`` < 1.003); the others, up to
#: :data:`KAPPA_SHIFT_LIMIT`, take the kappa pass, which solves ``max
#: Re(lambda) = base * kappa_hat`` (:func:`critical_point_hurwitz_kappa`).
KAPPA_SLACK = 1e-2
#: Crossings with ``1 + KAPPA_SLACK < kappa_hat <= KAPPA_SHIFT_LIMIT`` are
#: refined again at the reference's own boundary, ``max Re(lambda) = base *
#: kappa_hat`` (:func:`critical_point_hurwitz_kappa`, flagged
#: :data:`FALLBACK_KAPPA`) instead of by the reference search: on random
#: points of Shin's and Popp's models about half and all of the crossings
#: have ``kappa_hat > 1 + KAPPA_SLACK`` (Popp's median ~27). Beyond the limit
#: (nearly defective pairs, e.g. undamped coalescences, where kappa is
#: unbounded and LAPACK's eigenvalues carry errors ~ sqrt(eps)) the reference
#: search decides. (1e3 until session 28; 1e4 hands the kappa pass the
#: crossings of 1e3 to 1e4, which it vouches for where its
#: :data:`KAPPA_SENSITIVITY` check holds: on 3000-point samples of Popp's
#: and Shin's models, with and without preload, the reference search's
#: points went 91, 123, 2, 79 -> 31, 77, 2, 26, every answer LAPACK's, as
#: with limits up to 1e6, where they read 25, 75, 1, 23.)
KAPPA_SHIFT_LIMIT = 1e4
#: ... and only where ``kappa_hat`` at its crossing hardly depends on which
#: shifted axis it is taken at (``base`` or ``base * kappa_hat``): within this
#: relative amount (see :func:`critical_point_hurwitz`'s ``kappa_shift``).
KAPPA_SENSITIVITY = 1e-3
#: The refinement stops where the value (``H3 / T``, or ``c_i`` over its
#: bound, near the root) is this many eps from zero: about its rounding noise
#: for von Wagner's model (measured 1e-16 to 1e-15), so the answer is as good
#: as the data allows. Only speed depends on it where the noise is larger
#: (ITP's steps then become bisection's). Deciding "noise" from the
#: first-order rounding bound instead was 3.5x slower per step (the bound and
#: the value in one loop defeat XLA's fusion) and, the bound being worst-case
#: (~300x the noise), stopped up to 1.3e-9 relative early.
NOISE_LEVEL = 4.0
#: ITP's ``n0`` (extra steps allowed over bisection's count) and ``kappa2``.
ITP_SLACK = 1
ITP_POWER = 2.0
#: ITP's ``kappa1`` times the first bracket's width: the truncation pulls
#: each regula falsi estimate toward the midpoint by ``kappa1 (b - a)^2``.
#: Crossings are smooth, so a light pull lets the steps converge like the
#: secant method's: measured, points of 32768 not converged after 5, 6, 7
#: steps (von Wagner, rtol 1e-10): 14990, 13388, 2283 with 0.2; 14577, 4954,
#: 0 with 0.1; 11037, 0, 0 with 0.05 (0-3 of 32768 after 6 for rtol 1e-8 to
#: 1e-12 and four seeds; Popp's model 0). Shin's slow crossings
#: converge slower with a lighter pull (443 instead of 399 after 6-7 steps);
#: they take the second pass.
ITP_KAPPA1 = 0.05
#: Why a point is flagged (the kernel's fourth output, int8): not at all;
#: for the reference search (rounding band, ill-conditioned crossing, bad
#: bracket); ITP not converged in the steps given (rerun with more).
FALLBACK_NONE, FALLBACK_REFERENCE, FALLBACK_STEPS = 0, 1, 2
#: ... and a crossing vouched for in every way but ``kappa_hat > 1 +
#: KAPPA_SLACK`` (rerun with :func:`critical_point_hurwitz_kappa`).
FALLBACK_KAPPA = 3
#: ITP steps per point in the first pass: vmapped, every point runs all of
#: them (~15 ns each per point), so the count is what von Wagner's crossings
#: need: 6 with :data:`ITP_KAPPA1` = 0.05 (see there; 8 with 0.2). The rare
#: point not converged by then (and 1.4% of Shin's) takes the second pass.
ITP_STEPS = 6
#: Steps of the second pass (:func:`critical_point_hurwitz_long`), which
#: :meth:`squealjax.Options.critical_result` runs on the points the first
#: one flags: more than bisection needs for a 128-point scan bracket to
#: 1e-12 (~37), so only the flags with other reasons remain.
LONG_ITP_STEPS = 48

#: Scan values per pass of the scan's loop. One value per pass streams every
#: point's loop-invariant inputs (~20-30 arrays) from memory for ~75-260
#: operations: memory-bound. Several per pass read them once for all of
#: them (von Wagner, 65536 points, one core, whole kernel: Laurent scan
#: 1180 -> 625 ns a point with 16, 32 no faster). The general scan rebuilds
#: the model at every value, and XLA's fusion then copies the model into
#: each unrolled value's consumers: 1254 ns with 1, 859 with 4, 808 with 8,
#: 3944 with 16; 4 leaves a margin for builders longer than von Wagner's.
SCAN_UNROLL = 16
GENERAL_SCAN_UNROLL = 4
#: The Laurent scan's values share one rounding bound per group of at most
#: this many (:func:`bound_group`), as long as that loosens no value's bound
#: term by more than :data:`BOUND_LOOSENESS`: measured on 65536 random von
#: Wagner points (Omega over 1e-2..1e4, 128 values) reference fallbacks went
#: 88, 89, 90, 91 for 1, 4, 8, 16 values a bound (looseness 1, 2, 4.6, 26)
#: and 2489 for 32 (840): that scan gets 16.
BOUND_GROUP_MAX = 16
BOUND_LOOSENESS = 32.0

__all__ = [
    "FALLBACK_KAPPA", "FALLBACK_NONE", "FALLBACK_REFERENCE", "FALLBACK_STEPS", "ITP_KAPPA1", "ITP_POWER", "ITP_SLACK",
    "ITP_STEPS", "BOUND_GROUP_MAX", "BOUND_LOOSENESS", "KAPPA_SENSITIVITY", "KAPPA_SHIFT_LIMIT", "KAPPA_SLACK",
    "LATER_PASSES", "LONG_ITP_STEPS", "NOISE_LEVEL", "ZONE_MAX",
    "SCAN_KERNELS", "SIGN_CHANGES", "SIGN_STABLE", "SIGN_UNKNOWN", "SIGN_UNSTABLE",
    "bound_group", "constant_sign", "critical_point_hurwitz", "critical_point_hurwitz_h3",
    "critical_point_hurwitz_kappa", "critical_point_hurwitz_long",
]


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


def _classify_two_shifts(model, over, params, x):
    """``(stable, unstable)`` by the reference's rule itself, whatever the
    eigenvalues' condition numbers: stable where the shifted test proves
    ``max Re(lambda) < base`` (so below ``base * kappa_i`` for every
    eigenvalue), unstable where it proves ``max Re(lambda) > base *
    KAPPA_CAP`` (above every capped tolerance); neither in between: growth
    rates from ``base`` to ``base * KAPPA_CAP`` (a factor 6.7e7; 1e-9 to 0.2
    1/s for von Wagner's model), tier 1's two shifts at ``base`` itself. A
    point with a scan value there goes to the reference search."""
    _, a, sums, base, _ = _node(model, over, params, x)
    _, stable, _ = quartic._shifted_hurwitz(a, sums, base)
    _, _, unstable = quartic._shifted_hurwitz(a, sums, base * quartic.KAPPA_CAP)
    return stable, unstable


def _value(model, over, params, x, factor=1.0):
    """``(value, noise)``: the shifted test's continuous value at ``s = base
    * factor`` (> 0: unstable); ``noise`` where it is within
    :data:`NOISE_LEVEL` eps of zero (no sign is meaningful there)."""
    _, a, sums, base, _ = _node(model, over, params, x)
    value, _, _ = quartic._shifted_hurwitz(a, sums, base * factor, one_division=True)
    return value, jnp.abs(value) <= NOISE_LEVEL * quartic._EPS


def _kappa_hat(model, over, params, x, factor=1.0):
    """Condition number of the crossing pair, estimated at ``s + i w``, ``s =
    base * factor``, ``w^2 = c1 / c3`` of the quartic shifted by ``s`` (exact
    where the pair sits on that shifted axis, as it does at a crossing of
    ``max Re(lambda) = s``); at ``s`` itself where a real root crosses (``c0
    <= 0``). Non-finite: the cap."""
    return _node_kappa_hat(_node(model, over, params, x), factor)


def _node_kappa_hat(node, factor=1.0):
    """:func:`_kappa_hat` of a :func:`_node` (one model evaluation for several factors)."""
    (M, D, K), a, sums, base, bal = node
    shift = base * factor
    c0 = quartic._taylor_shift(a, shift)[4]
    kappa = quartic.pair_condition_number(M, D, K, a, shift, bal, pair=c0 > 0)
    return jnp.clip(jnp.where(jnp.isfinite(kappa), kappa, quartic.KAPPA_CAP), 1.0, quartic.KAPPA_CAP)


def bound_group(abs_powers: dict[int, np.ndarray]) -> int:
    """Scan values that share one rounding bound in the Laurent scan: the
    largest ``G`` in ``BOUND_GROUP_MAX, .../2, ..., 1`` for which replacing
    each value's ``|x|^k`` by its group's largest, for every power ``k``,
    loosens no value's term by more than :data:`BOUND_LOOSENESS` (a zero
    ``|x|^k``, or one below 1e-12 of the largest, counts as the smallest
    non-zero one of the scan: at ``x = 0`` itself a term is loosened from 0).
    Only speed depends on the choice: every group's bound is rigorous.

    ``abs_powers``: ``{k: |x|^k over the scan values}``. 128 log-spaced
    values over 1e-2..1e4 and powers -1..2 (von Wagner's ``Omega``): 16
    (a group spans a factor 5.1 in ``x``: 26x for ``x^2``); 32 values over
    the same range: 4."""
    size = len(next(iter(abs_powers.values()))) if abs_powers else 1
    terms = []  # each power's |x|^k with its zeros replaced as described
    for v in abs_powers.values():
        # a rounded zero (linspace's 5.6e-17 for 0) counts as zero
        v = np.where(v > 1e-12 * v.max(initial=0.0), v, 0.0)
        positive = v[v > 0]
        if positive.size:  # else the power vanishes on the whole scan
            terms.append(np.where(v > 0, v, positive.min()))
    group = BOUND_GROUP_MAX
    while group > 1:
        worst = 1.0
        for v in terms:
            for start in range(0, size, group):
                part = v[start : start + group]
                worst = max(worst, float(part.max() / part.min()))
        if worst <= BOUND_LOOSENESS:
            break
        group //= 2
    return group


def _scan_tables(powers, values):
    """``(table, abs_table, size, group_table)`` of a Laurent scan over the
    scan ``values`` (numpy float64) for the integer ``powers``: ``{k: x^k}``
    and ``{k: |x|^k}`` over the values (as :func:`quartic_laurent.power_values`
    rounds them), the values a rounding bound is shared by
    (:func:`bound_group`), and each power's largest ``|x|^k`` over each group
    of ``size`` values (the last group may be shorter); JAX arrays."""
    table = quartic_laurent.powers_table(powers, values)
    abs_powers = {k: np.abs(v) for k, v in table.items()}
    size = bound_group(abs_powers)
    group_table = {k: jnp.asarray(np.array([v[g : g + size].max() for g in range(0, len(values), size)]))
                   for k, v in abs_powers.items()}
    return ({k: jnp.asarray(v) for k, v in table.items()}, {k: jnp.asarray(v) for k, v in abs_powers.items()},
            size, group_table)


def _laurent_shifted(model, over, params, scan):
    """``(lq, shifted, values)``: the model's quartic in ``over`` as Laurent
    polynomials, its coefficients shifted by the point's one constant ``s =
    max(base(lo), base(hi))`` (see :func:`_laurent_classifier`), and the scan
    as a float64 numpy array; None where the model is not Laurent in
    ``over``, the scan is not concrete, or a negative power meets a scan
    value ``<= 0``."""
    if isinstance(scan, jax.core.Tracer):
        return None
    values = np.asarray(scan, dtype=np.float64)
    lq = quartic_laurent.laurent_quartic(model, over, params)
    if lq is None or (min(lq.all_powers) < 0 and values.min() <= 0):
        return None
    lo, hi = float(values[0]), float(values[-1])

    def base_at(x):
        M, D, K = lq.entries_at(x)
        return quartic._tolerances(M, D, K, lq.coefficients_at(x)[0])[0]

    return lq, lq.shifted(jnp.maximum(base_at(lo), base_at(hi))), values


def _laurent_classifier(model, over, params, scan):
    """``classify(i) -> (stable, unstable)`` at scan value ``i``, from the
    quartic's Laurent coefficients in ``over``
    (:mod:`squealjax.kernels.quartic_laurent`), or None where the model is
    not Laurent in ``over``, the scan is not concrete, or a negative power
    meets a scan value ``<= 0``.

    ``classify.group(g, count=classify.size)`` is the same test on the
    ``count`` values from ``g * classify.size`` on, with one rounding bound
    for all of them (:func:`bound_group`): each abs-sum ``S_i`` is
    ``sum_k |c_ik| |x|^k``, a sum of non-negative terms, so evaluating it
    with each power's largest ``|x|^k`` over the group bounds every value's
    ``S_i`` from above, and the test stays rigorous; it only decides fewer
    values (the band is up to :data:`BOUND_LOOSENESS` times wider, still
    ~1e-12 relative). Half of a value's operations were its bound: 16
    values a bound make the whole critical kernel 23% faster (von Wagner,
    one core: 2.71 -> 3.35M points/s) for 3 more reference fallbacks in
    65536 random points (88 -> 91; 32 values a bound: 2489).

    The shift is one constant per point, ``s = max(base(lo), base(hi))``,
    not each scan value's own ``base`` (which would need the state matrix's
    norm at every value): the scan then classifies as the per-value test
    except where a scan value's ``max Re(lambda)`` lies between ``base(x)``
    and ``s``, a window of the tolerance's own size (~1e-9 1/s for von
    Wagner's model, whose ``base`` changes monotonically and by a factor of
    ~3 over 1e-2..1e4; a model whose norm peaks inside the scan has a wider
    one). The first bracket's ends are re-evaluated with ``base(x)`` by the
    refinement, which flags a bracket whose ends disagree; a window inside
    the scan elsewhere goes unseen, and can change the stability-change
    count, or the status where it is the point's only unstable stretch.
    """
    shifted = _laurent_shifted(model, over, params, scan)
    if shifted is None:
        return None
    lq, shifted, values = shifted
    rounding = lq.rounding()
    table, abs_table, size, group_table = _scan_tables(lq.powers, values)

    def at(c, which, powers):
        terms = [t[which] * powers[k] for k, t in c.items()]
        return sum(terms[1:], terms[0]) if terms else jnp.float64(0.0)

    def decide(i, sums):
        c = tuple(at(ci, 0, {k: v[i] for k, v in table.items()}) for ci in shifted)
        return quartic._hurwitz_decided_by_sums(c, sums, rounding)

    def classify(i):
        return decide(i, tuple(at(ci, 1, {k: v[i] for k, v in abs_table.items()}) for ci in shifted))

    def group(g, count=size):
        sums = tuple(at(ci, 1, {k: v[g] for k, v in group_table.items()}) for ci in shifted)
        return [decide(g * size + t, sums) for t in range(count)]

    classify.group, classify.size = group, size
    return classify


def _signed(lq, shifted):
    """``(signed, certified)``: the shifted Laurent coefficients times the sign
    of ``c4``'s first term (``{power: (value, abs_sum)}`` each, ``c4``
    first), and whether ``c4``, ``c3``, ``c1`` and ``c0`` provably keep that
    sign at every ``x > 0``: each of their Laurent terms is above
    ``BAND_FACTOR`` times its rounding bound or exactly zero (all its product
    terms zero), and one of them is above it, so ``c_i(x) > BAND_FACTOR *
    e_i(x)`` (the scan's own rounding bound, :meth:`LaurentQuartic.rounding`)
    at every ``x > 0``."""
    eps, band = quartic._EPS, quartic.BAND_FACTOR
    rounding = lq.rounding()
    sign = jnp.where(next(iter(shifted[0].values()))[0] < 0, -1.0, 1.0)
    signed = tuple({k: (sign * v, b) for k, (v, b) in c.items()} for c in shifted)

    def positive(c):  # every term above its band or exactly zero, one above
        above = [v > band * rounding * eps * b for v, b in c.values()]
        exact = [a | (b == 0) for a, (_, b) in zip(above, c.values())]
        return jnp.all(jnp.stack(exact)) & jnp.any(jnp.stack(above))

    certified = positive(signed[0]) & positive(signed[1]) & positive(signed[3]) & positive(signed[4])
    return signed, certified


def _hurwitz_classifier(model, over, params, scan):
    """:func:`_laurent_classifier`'s ``classify`` for points whose ``c4, c3,
    c1, c0`` keep their signs at every ``x > 0`` (:func:`_signed`'s
    ``certified``; :data:`SIGN_CHANGES` of :func:`constant_sign`): there the
    test says stable exactly where ``H3(x) > 0``, and a scan value needs
    ``H3`` alone, from its expansion into one Laurent polynomial
    (:class:`quartic_laurent.LaurentHurwitz`, computed once per point): a dot
    product of its 8 coefficients with the value's powers for von Wagner's
    ``Omega``, instead of the five coefficients, their product terms and
    three sign conditions (~25 operations a value instead of ~65).

    The values decided agree with :func:`_laurent_classifier`'s wherever
    both decide (both tests are rigorous for the same shifted quartic); the
    bands differ (this one's bound, ``evaluation_rounding * eps * sum_k T_k
    |x|^k``, is the other's ``T_S`` bound expanded, with ~20% more
    roundings), and a value in either band flags the point for the
    reference search. At a point that is not certified every value is in the
    band (the bound is infinite), so the kernel stays correct, if slow,
    wherever it is called. None where :func:`_laurent_classifier` is None or
    :func:`_certifiable` fails."""
    shifted = _laurent_shifted(model, over, params, scan)
    if shifted is None or not _certifiable(shifted[1], shifted[2]):
        return None
    lq, shifted, values = shifted
    signed, certified = _signed(lq, shifted)
    hl = quartic_laurent.LaurentHurwitz(signed, lq.rounding())
    table, abs_table, size, group_table = _scan_tables(hl.powers, values)
    limit = quartic.BAND_FACTOR * hl.evaluation_rounding * quartic._EPS

    def dot(coefficients, powers):
        terms = [coefficients[k] * powers[k] for k in hl.powers]
        return sum(terms[1:], terms[0])

    def decide(i, bound):
        h3 = dot(hl.values, {k: v[i] for k, v in table.items()})
        return h3 > bound, h3 < -bound

    def bound_at(g):
        return jnp.where(certified, limit * dot(hl.sums, {k: v[g] for k, v in group_table.items()}), jnp.inf)

    def classify(i):
        return decide(i, jnp.where(certified, limit * dot(hl.sums, {k: v[i] for k, v in abs_table.items()}),
                                   jnp.inf))

    def group(g, count=size):
        bound = bound_at(g)
        return [decide(g * size + t, bound) for t in range(count)]

    classify.group, classify.size = group, size
    classify.h3 = hl.values
    return classify


def _laurent_sum(h3, x):
    """``(h3(x), x h3'(x))`` of the Laurent polynomial ``h3`` (``{k: h_k}``)."""
    p = quartic_laurent.power_values(x, tuple(h3))
    terms = [h3[k] * p[k] for k in h3]
    slopes = [k * t for k, t in zip(h3, terms) if k != 0]
    return sum(terms[1:], terms[0]), sum(slopes[1:], slopes[0]) if slopes else jnp.zeros_like(x)


def _estimated_crossing(model, over, params, h3, a, b):
    """Estimate of the crossing in the scan bracket ``[a, b]`` (``0 < a <
    b``) from ``H3``'s Laurent polynomial ``h3`` at the point's one shift
    ``s`` (signed: ``h3(a) > 0 > h3(b)``, as the scan found): its root by
    regula falsi from the ends and :data:`ESTIMATE_NEWTON_STEPS` Newton
    steps (kept in ``[a, b]``), then one Newton step on ``H3`` at the value's
    own base tolerance (``_value``'s, from the model itself) with the
    Laurent slope. The shift moves the root by up to ~6e-6 relative (median
    5e-9; random von Wagner points over 1e-2..1e4); after the step the
    estimate is within ~1e-11 of the refinement's root (median 7e-13 from
    the ITP answer, whose own bracket is 1e-10 wide; measured on 121550
    crossings). Only speed depends on it: the caller checks the bracket it
    builds around the estimate with the value itself."""
    ha, _ = _laurent_sum(h3, a)
    hb, _ = _laurent_sum(h3, b)
    x = jnp.clip((hb * a - ha * b) / jnp.where(hb != ha, hb - ha, 1.0), a, b)
    for _ in range(ESTIMATE_NEWTON_STEPS):
        h, g = _laurent_sum(h3, x)
        x = jnp.clip(x - x * h / jnp.where(g != 0, g, 1.0), a, b)
    _, g = _laurent_sum(h3, x)
    _, coefficients, _, base, _ = _node(model, over, params, x)
    c4, c3, c2, c1, c0 = quartic._positive_leading(quartic._taylor_shift(coefficients, base))
    return x - x * (c3 * c2 * c1 - c4 * c1 * c1 - c3 * c3 * c0) / jnp.where(g != 0, g, 1.0)


#: Newton steps on the Laurent ``H3`` after its regula falsi start in
#: :func:`_estimated_crossing`: closed brackets that failed their check in
#: 121550 random von Wagner crossings: 24085, 21, 9, 6 with 1, 2, 3, 4.
ESTIMATE_NEWTON_STEPS = 4
#: Half-width of the bracket closed around the estimated crossing, in units
#: of the final half-width ``rtol`` asks for (so the bracket is that much
#: narrower than ``rtol``).
CLOSE_FRACTION = 0.9


def _itp(model, over, params, a, b, half_width, crossing, steps, factor=1.0):
    """``(a, b, ordered, converged)``: ITP on the value (see the module
    docstring; at ``s = base * factor``) from the scan bracket ``[a, b]``
    for ``steps`` steps to a bracket of width ``2 * half_width``;
    ``ordered``: the value is ``<= 0`` at ``a`` and ``> 0`` at ``b``, each at
    its own base tolerance (else the bracket is left as it is)."""
    fa, _ = _value(model, over, params, a, factor)
    fb, _ = _value(model, over, params, b, factor)
    ordered = (fa <= 0) & (fb > 0)
    steps_half = jnp.ceil(jnp.log2(jnp.maximum((b - a) / (2.0 * half_width), 1.0)))
    kappa1 = ITP_KAPPA1 / (b - a)

    def itp_step(_, st):
        # (a, b) and (fa, fb) travel as complex numbers: two carries that
        # depend on the new value instead of four (XLA fuses the value into
        # each dependent carry's update and computes it once per carry)
        ab, fab, radius = st  # radius = half_width * 2 ** (n_max - k)
        a, b, fa, fb = ab.real, ab.imag, fab.real, fab.imag
        running = b - a > 2.0 * half_width
        mid = 0.5 * (a + b)
        r = radius - 0.5 * (b - a)
        delta = kappa1 * (b - a) ** ITP_POWER
        xf = (fb * a - fa * b) / jnp.where(running, fb - fa, 1.0)  # fa <= 0 < fb while running
        sigma = jnp.sign(mid - xf)
        xt = jnp.where(delta <= jnp.abs(mid - xf), xf + sigma * delta, mid)
        x = jnp.where(jnp.abs(xt - mid) <= r, xt, mid - sigma * r)
        x = jnp.clip(x, a, b)
        fx, noise = _value(model, over, params, x, factor)
        # within rounding noise of the root (~1e-11 relative for von Wagner's
        # model): no sign below this is meaningful, so the search ends at x
        up = (fx > 0) | noise
        new_ab = jax.lax.complex(jnp.where(up & ~noise, a, x), jnp.where(up, x, b))
        new_fab = jax.lax.complex(jnp.where(up, fa, fx), jnp.where(up, fx, fb))
        return (jnp.where(running, new_ab, ab), jnp.where(running, new_fab, fab),
                jnp.where(running, 0.5 * radius, radius))

    # A fixed number of steps (vmapped, a while_loop until the chunk's
    # slowest point converges measured slower); converged points stay put;
    # points not converged by then are flagged for the fallback. Points
    # without a valid bracket start converged.
    start_b = jnp.where(ordered & crossing, b, a)
    init = (jax.lax.complex(a, start_b), jax.lax.complex(fa, fb), half_width * 2.0 ** (steps_half + ITP_SLACK))
    ab, _, _ = jax.lax.fori_loop(0, steps, itp_step, init)
    a, b = ab.real, ab.imag
    return a, b, ordered, b - a <= 2.0 * half_width * (1.0 + 1e-12)


def _closed_bracket(model, over, params, h3, a, b, half_width):
    """``(lo, hi, ordered)``: the H3 scan's refinement. A bracket of width
    ``2 * CLOSE_FRACTION * half_width`` (within ``rtol``) around
    :func:`_estimated_crossing`'s estimate, checked by the value at both
    ends, each at its own base tolerance: ``ordered`` where it is ``<= 0``
    at ``lo`` and ``> 0`` at ``hi`` or within rounding noise of zero at
    either (as an ITP step stops at a value in the noise) and the bracket
    lies inside the scan bracket ``(a, b)``. Two evaluations of the value
    instead of ITP's two ends and :data:`ITP_STEPS` steps (the H3 kernel on
    random von Wagner points 272 -> 206 ns a point on 2 devices, measured);
    6 of 121550 crossings fail the check and take the second pass.

    Outside ``(a, b)`` is a crossing that the value at its own base
    tolerance puts in another scan bracket than the scan's one shift did
    (the shift moves crossings by up to ~6e-6 relative, see
    :func:`_laurent_shifted`), which ITP saw as its bracket's ends' signs:
    those points take the second pass too, whose scan is per value."""
    x = _estimated_crossing(model, over, params, h3, a, b)
    lo, hi = x - CLOSE_FRACTION * half_width, x + CLOSE_FRACTION * half_width
    flo, noise_lo = _value(model, over, params, lo)
    fhi, noise_hi = _value(model, over, params, hi)
    ordered = ((flo <= 0) | noise_lo) & ((fhi > 0) | noise_hi) & (lo > a) & (hi < b)
    return lo, hi, ordered


#: The kappa pass's scan (:func:`_classify_two_shifts`) leaves undecided
#: the values whose growth rate lies between ``base`` and ``base *
#: KAPPA_CAP`` (a factor 6.7e7). At a crossing that is one to a few values
#: (the "zone") between the last stable value and the first one proven
#: unstable; they were what sent the pass's points to the reference search
#: (2344 of the 2348 it declined of 16384 random Popp points, all 1636 of
#: Shin's). A zone of at most ZONE_MAX values is decided after the scan,
#: each value by the reference's rule (:func:`_zone_unstable`); a longer
#: zone, or a zone value not proven unstable, still goes to the reference.
ZONE_MAX = 8
#: Bits of the scan state's zone fields (run lengths saturate at 2^RUN_BITS - 1 > ZONE_MAX).
RUN_BITS = 4


def _zone_unstable(model, over, params, x):
    """Whether the reference calls scan value ``x`` unstable, proven: the
    shifted test finds ``max Re(lambda) > base * kappa_hat * (1 +
    KAPPA_MARGIN)``, with ``kappa_hat`` the top pair's condition number
    estimated on the axis ``base * kappa_hat`` itself (exact for a pair on
    it), trusted where it differs from the estimate on the axis ``base`` by
    at most :data:`KAPPA_SENSITIVITY` (as the kappa pass trusts its
    crossing's) and is at most :data:`KAPPA_SHIFT_LIMIT`. The top pair's
    real part then exceeds ``base * kappa`` of its own condition number,
    the reference's tolerance. Never proves "stable": a value the test
    cannot call unstable so stays with the reference search."""
    node = _node(model, over, params, x)
    kappa_base = _node_kappa_hat(node)
    kappa = _node_kappa_hat(node, kappa_base)
    _, a, sums, base, _ = node
    _, _, unstable = quartic._shifted_hurwitz(a, sums, base * kappa * (1.0 + quartic.KAPPA_MARGIN))
    trusted = (jnp.abs(kappa - kappa_base) <= KAPPA_SENSITIVITY * kappa_base) & (kappa <= KAPPA_SHIFT_LIMIT)
    return unstable & trusted


def _resolved_zone(model, over, params, scan, first, changes, band, run, zone):
    """The kappa pass's scan results with its zone decided (see
    :data:`ZONE_MAX`): ``(first, changes, band)``. The zone is the run of
    undecided values just before the first unstable one (``zone`` values),
    or, where no value was proven unstable, the run at the scan's end
    (``run``); the value before it, if any, is proven stable (``max
    Re(lambda) < base``, below every eigenvalue's tolerance). Where every
    zone value is proven unstable, the first unstable value is the zone's
    first and the scan's band flag stands for the values outside it only;
    the change the scan counted at the first unstable value moves to the
    zone's start (none where that is the scan's first value; one more where
    the zone ended the scan). Anywhere else the band flag is raised, for the
    reference search."""
    size = scan.shape[0]
    hit = first >= 0
    zone = jnp.where(hit, zone, run)
    start = jnp.where(hit, first, size) - zone

    def check(t, proven):
        x = scan[jnp.clip(start + t, 0, size - 1)]
        return proven & ((t >= zone) | _zone_unstable(model, over, params, x))

    # a loop, not ZONE_MAX copies of the test: the same work, half the kappa pass's compile
    proven = jax.lax.fori_loop(0, ZONE_MAX, check, jnp.array(True))
    resolved = (zone > 0) & (zone <= ZONE_MAX) & proven
    first = jnp.where(resolved, start, first)
    # the scan counted a change at the first unstable value, after the zone; the
    # reference counts it at the zone's start, not at all if that is the first value
    moved_change = (resolved & ~hit & (start > 0)).astype(changes.dtype) - (resolved & hit & (start == 0)).astype(
        changes.dtype)
    return first, changes + moved_change, band | ((zone > 0) & ~resolved)


def critical_point_hurwitz(model, over, scan, log_spacing, rtol, params, steps=None, hurwitz_scan=False,
                           general_scan=False, kappa_shift=False):
    """Critical value of ``over`` at one point of a two-DOF model.

    Args:
        model: a Model with ``ndof == 2``.
        over: name of the parameter searched over; not in ``params``.
        scan: the scan values (a tuple or array of float64, increasing), as
            :meth:`squealjax.Search.scan` makes them.
        log_spacing: final bracket ``b / a <= 1 + rtol`` (True) or
            ``b - a <= rtol * |x_j|`` (False), ``x_j`` the scan value
            that ends the first unstable scan bracket.
        rtol: relative width of the final bracket.
        params: the point's other parameters, scalars.
        steps: ITP steps (None: :data:`ITP_STEPS`); a point not converged
            after them is flagged. Unused by the ``H3`` scan, which closes a
            bracket around an estimate instead (:func:`_closed_bracket`).
        hurwitz_scan: scan with ``H3`` alone (:func:`_hurwitz_classifier`),
            for points where :func:`constant_sign` gives
            :data:`SIGN_CHANGES`; elsewhere every scan value is in its band,
            so the point is flagged for the reference search. The crossing
            is then refined from ``H3``'s Laurent polynomial
            (:func:`_closed_bracket`), not by ITP. Ignored where the model
            is not Laurent in ``over``.
        general_scan: classify each scan value from the model itself at its
            own base tolerance, with the test's first-order rounding bound
            (as the refinement evaluates it), not from the Laurent
            coefficients with one shift a point (~3x the scan's cost): the
            second pass's scan (:func:`critical_point_hurwitz_long`).
        kappa_shift: the scan by :func:`_classify_two_shifts` (the
            reference's rule whatever ``kappa``), and the crossing refined
            a second time at ``base * kappa_hat`` (see
            :func:`critical_point_hurwitz_kappa`); implies ``general_scan``.

    Returns:
        ``(value, status, changes, fallback)``: as
        :func:`squealjax.kernels.critical.critical_point` (float64, int8,
        int32), plus int8 ``fallback``: :data:`FALLBACK_NONE` (trusted),
        :data:`FALLBACK_REFERENCE` (rerun with the reference search, see the
        module docstring), :data:`FALLBACK_STEPS` (rerun with
        :func:`critical_point_hurwitz_long`: ITP did not converge in
        ``steps``, or, after a Laurent scan, a crossing next to a scan value,
        see the code) or :data:`FALLBACK_KAPPA` (rerun with
        :func:`critical_point_hurwitz_kappa`); with ``kappa_shift`` only
        the first two.
    """
    scan_values = scan
    scan = jnp.asarray(scan, dtype=jnp.float64)
    size = scan.shape[0]
    x0 = scan[0]

    # The scan's state is packed into one int64 per point (first unstable
    # index + 1, stability changes, previous flag, band flag): with several
    # carries XLA fuses the whole test into each carry's update and computes
    # it once per carry (4x the work, measured); one carry, one evaluation.
    bits = MAX_SCAN_POINTS.bit_length()  # scan index + 1 and change count fit

    general_scan = general_scan or kappa_shift
    classify = None
    if not general_scan:
        classify = (_hurwitz_classifier if hurwitz_scan else _laurent_classifier)(model, over, params, scan_values)
        if classify is None and hurwitz_scan:
            classify = _laurent_classifier(model, over, params, scan_values)
    one_shift = classify is not None  # a Laurent scan: one shift a point (see _laurent_classifier)
    unroll = SCAN_UNROLL
    if classify is None:
        unroll = GENERAL_SCAN_UNROLL

        def classify(i):
            return (_classify_two_shifts if kappa_shift else _classify)(model, over, params, scan[i])

    # With kappa_shift, two more fields of RUN_BITS each: the length of the
    # run of band values that ends at the current value, and that run's
    # length where the first unstable value came (the transition zone
    # resolved after the scan, see _zone_unstable); the band flag then marks
    # only band values outside that zone.
    run_at, zone_at = 2 * bits + 2, 2 * bits + 2 + RUN_BITS
    run_mask = (1 << RUN_BITS) - 1

    def unpack(state):  # (first unstable index + 1, changes, previous flag, band flag[, run, zone])
        fields = (state & ((1 << bits) - 1), (state >> bits) & ((1 << bits) - 1),
                  ((state >> (2 * bits)) & 1) == 1, ((state >> (2 * bits + 1)) & 1) == 1)
        if kappa_shift:
            fields += ((state >> run_at) & run_mask, (state >> zone_at) & run_mask)
        return fields

    def pack(first1, changes, previous, band, *zone_fields):
        state = first1 | (changes << bits) | (previous.astype(jnp.int64) << (2 * bits)) | (
            band.astype(jnp.int64) << (2 * bits + 1))
        if kappa_shift:
            run, zone = zone_fields
            state = state | (run << run_at) | (zone << zone_at)
        return state

    def update(i, fields, stable, unstable):
        first1, changes, previous, band = fields[:4]
        before = first1 == 0
        first1 = jnp.where(before & unstable, i + 1, first1)
        changes = changes + ((i > 0) & (unstable != previous)).astype(jnp.int64)
        undecided = ~(stable | unstable)
        if not kappa_shift:
            return first1, changes, unstable, band | undecided
        run, zone = fields[4:]
        zone = jnp.where(before & unstable, run, zone)
        # band values after the first unstable one, or a run of them that a
        # stable value ends: outside the zone
        band = band | (undecided & ~before) | (before & stable & (run > 0))
        run = jnp.where(undecided, jnp.minimum(run + 1, run_mask), 0)
        return first1, changes, unstable, band, run, zone

    def advance(i, state, stable, unstable):
        return pack(*update(i, unpack(state), stable, unstable))

    group = getattr(classify, "group", None)
    if group is None:  # the general scan: one value a step
        def scan_step(i, state):
            return advance(i, state, *classify(i))

        state = jax.lax.fori_loop(0, size, scan_step, jnp.int64(0), unroll=unroll)
    else:  # the Laurent scan: a group of values sharing one bound a step
        g_size = classify.size
        full = size // g_size

        def group_step(g, state, count=g_size):
            # unpacked once a group, not once a value: the group's values are
            # one straight line of code (critical kernel 652-667 -> 606-627 ns
            # a point, von Wagner on one core, the same results bit for bit)
            fields = unpack(state)
            for t, decided in enumerate(group(g, count)):
                fields = update(g * g_size + t, fields, *decided)
            return pack(*fields)

        state = jax.lax.fori_loop(0, full, group_step, jnp.int64(0), unroll=max(1, unroll // g_size))
        if size > full * g_size:  # the last, shorter group
            state = group_step(full, state, size - full * g_size)
    first = (state & ((1 << bits) - 1)).astype(jnp.int32) - 1
    changes = ((state >> bits) & ((1 << bits) - 1)).astype(jnp.int32)
    band = ((state >> (2 * bits + 1)) & 1) == 1
    if kappa_shift:
        first, changes, band = _resolved_zone(model, over, params, scan, first, changes, band,
                                              ((state >> run_at) & run_mask).astype(jnp.int32),
                                              ((state >> zone_at) & run_mask).astype(jnp.int32))
    status = jnp.where(first == 0, Status.UNSTABLE_AT_LO, jnp.where(first > 0, Status.CROSSING, Status.STABLE))
    status = status.astype(jnp.int8)
    crossing = status == Status.CROSSING

    # The bracket is refined in x itself, also for log scans: a scan bracket
    # is narrow (a ratio of 1.115 for 128 points over 1e-2..1e4), where log
    # and linear interpolation differ little, and exp(u) in every step cost
    # 20% of a step (measured). For log spacing the final width is rtol times
    # the bracket's lower end (b / a <= 1 + rtol, as for the core kernel). A
    # point without a crossing refines a dummy bracket (its result is
    # discarded) so every point runs the same code.
    j = jnp.clip(first, 1, size - 1)
    a, b = scan_a, scan_b = scan[j - 1], scan[j]
    half_width = 0.5 * rtol * (a if log_spacing else jnp.abs(b))
    h3 = getattr(classify, "h3", None)
    if h3 is not None:
        a, b, ordered = _closed_bracket(model, over, params, h3, a, b, half_width)
        converged = jnp.array(True)  # a JAX bool: ~converged must be False, not Python's ~True == -2
    else:
        a, b, ordered, converged = _itp(model, over, params, a, b, half_width, crossing,
                                        ITP_STEPS if steps is None else steps)
    # Unstable at lo: the scan decided it at base, the reference decides at
    # base * kappa; with kappa_hat > 1 + KAPPA_SLACK at lo (lo just below a
    # skewed crossing, within what the shift moves it) the two may differ, so
    # such a point takes the kappa pass, whose two-shift scan decides lo by
    # the reference's rule. Its kappa_hat is taken at lo instead of at the
    # dummy bracket a point without a crossing refines: no more work.
    at_lo = status == Status.UNSTABLE_AT_LO
    kappa = _kappa_hat(model, over, params, b if kappa_shift else jnp.where(at_lo, x0, b))
    if kappa_shift:
        # the reference's boundary max Re(lambda) = base * kappa, with kappa
        # that of the crossing pair where max Re(lambda) = base. Raising the
        # shift from base to base * kappa moved the crossing from x_base to
        # b, so kappa_hat at b (the pair on the axis shifted by base * kappa)
        # differing by d would move it by ~ d |b - x_base| / (kappa - 1) more
        # (the boundary is linear in the shift over so short a step): trusted
        # where that is below half the final bracket's width. (An absolute
        # bound on d, from the tolerance's shift < 1e-7 relative of von
        # Wagner's model, let Popp's preloaded model's slower crossings be off
        # by 1.7e-9, measured.)
        trusted = (kappa <= KAPPA_SHIFT_LIMIT) & ordered & converged
        factor = jnp.clip(kappa, 1.0, KAPPA_SHIFT_LIMIT)
        x_base = b
        a, b, ordered, converged = _itp(model, over, params, scan_a, scan_b, half_width, crossing, LONG_ITP_STEPS,
                                        factor=factor)
        moved = jnp.abs(_kappa_hat(model, over, params, b, factor) - kappa) * jnp.abs(b - x_base)
        # The estimate is exact for the pair on the axis it is taken at, and
        # off by O(distance from it / distance to the next eigenvalue): where
        # the same point's estimate on the axis of base differs by more than
        # KAPPA_SENSITIVITY, the pair is too close to another eigenvalue for
        # it (Popp's preloaded model: LAPACK's kappa 3e4-9e4 where kappa_hat
        # read 17-160, and crossings 2e-10 to 1.7e-9 off, all caught so).
        sensitive = jnp.abs(_kappa_hat(model, over, params, b) - kappa) > KAPPA_SENSITIVITY * kappa
        ordered = ordered & trusted & ~sensitive & (moved <= 0.5 * half_width * (factor - 1.0))
    value = jnp.where(crossing, b, jnp.where(status == Status.UNSTABLE_AT_LO, x0, jnp.nan))
    if kappa_shift:
        vouched = ~band & (~crossing | (ordered & converged & jnp.isfinite(value)))
        fallback = jnp.where(vouched, FALLBACK_NONE, FALLBACK_REFERENCE)
        return value, status, changes, fallback.astype(jnp.int8)
    nearly_normal = kappa <= 1.0 + KAPPA_SLACK
    vouched = ~band & ((~crossing & (~at_lo | nearly_normal)) | (ordered & nearly_normal & jnp.isfinite(value)))
    # a crossing vouched for but for kappa_hat, or unstable at lo with it:
    # refined again at base * kappa_hat, or lo decided, by the kappa pass
    kappa_only = ~band & (at_lo | (crossing & ordered & jnp.isfinite(value))) & (kappa <= KAPPA_SHIFT_LIMIT) & ~vouched
    # A crossing next to a scan value: the value in the scan's rounding band
    # (the Laurent scans' bound is up to BAND_FACTOR * 32 times the rounding,
    # ~1e-11 to 1e-9 of H3's terms, so a crossing within ~1e-6 relative of a
    # scan value: ~1e-5 of random von Wagner points), or a bracket end where
    # the one shift a point and the refinement's per-value base disagree. The
    # second pass's per-value scan, with the finer first-order bound, decides
    # most of them (8 of 10 in 2^20 random points, twice) for a fraction of
    # the reference search's cost; it hands on the rest.
    retry = one_shift & crossing & (band | ~ordered)
    fallback = jnp.where(retry | (vouched & crossing & ~converged), FALLBACK_STEPS,
                         jnp.where(vouched, FALLBACK_NONE, jnp.where(kappa_only, FALLBACK_KAPPA, FALLBACK_REFERENCE)))
    return value, status, changes, fallback.astype(jnp.int8)


def critical_point_hurwitz_long(model, over, scan, log_spacing, rtol, params):
    """:func:`critical_point_hurwitz` with :data:`LONG_ITP_STEPS` steps and
    the per-value scan (``general_scan=True``): the second pass on the points
    the first one flags :data:`FALLBACK_STEPS`. Slow crossings converge here,
    and crossings next to a scan value are decided by the per-value test,
    whose band is narrower; a skewed crossing is flagged
    :data:`FALLBACK_KAPPA` (for :func:`critical_point_hurwitz_kappa`), one
    still not converged :data:`FALLBACK_STEPS`, and what it cannot vouch for
    otherwise :data:`FALLBACK_REFERENCE` (the caller sends both of the last
    to the reference search)."""
    return critical_point_hurwitz(model, over, scan, log_spacing, rtol, params, steps=LONG_ITP_STEPS,
                                  general_scan=True)


def critical_point_hurwitz_kappa(model, over, scan, log_spacing, rtol, params):
    """:func:`critical_point_hurwitz` for crossings whose pair is not
    nearly normal (the points flagged :data:`FALLBACK_KAPPA`: ``1 +
    KAPPA_SLACK < kappa_hat <= KAPPA_SHIFT_LIMIT``), where the reference's
    boundary ``max Re(lambda) = base * kappa`` is too far from the fast
    kernels' ``max Re(lambda) = base`` (up to ``(kappa - 1)`` times 1e-7
    relative). Its scan decides each value by the reference's rule for any
    ``kappa`` (:func:`_classify_two_shifts`), and the few values next to the
    crossing that this leaves undecided by the same rule with the value's
    own ``kappa_hat`` (:data:`ZONE_MAX`, :func:`_zone_unstable`); its refinement finds the
    crossing at ``base`` (ITP, :data:`LONG_ITP_STEPS`), takes ``kappa_hat``
    there and finds the crossing again at ``base * kappa_hat`` from the
    same scan bracket, vouched for where ``kappa_hat`` at the new crossing
    (estimated on the axis shifted by ``base * kappa_hat``) agrees closely
    enough that the difference moves the crossing by less than half the
    final bracket (the move per unit of kappa is the one from ``base`` to
    ``base * kappa_hat`` over ``kappa_hat - 1``), and where the estimate
    hardly depends on the axis it is taken at (:data:`KAPPA_SENSITIVITY`:
    else the pair is too close to another eigenvalue for it). What it
    cannot vouch for is flagged :data:`FALLBACK_REFERENCE`; it returns no
    other flag. Three times the
    long pass's refinement, on a few points: far less than the reference
    search it replaces.

    Assumed, as by the first pass's own ``kappa_hat`` check: one pair
    crosses at a time. The shifted test compares ``max Re(lambda)`` with one
    tolerance, the reference each eigenvalue with its own ``base *
    kappa_i``; a second pair reaching its own tolerance between the two
    crossings (within ``(kappa - 1)`` times < 1e-7 relative of the first: a
    double Hopf point) would be missed."""
    return critical_point_hurwitz(model, over, scan, log_spacing, rtol, params, steps=LONG_ITP_STEPS,
                                  kappa_shift=True)


def critical_point_hurwitz_h3(model, over, scan, log_spacing, rtol, params):
    """:func:`critical_point_hurwitz` with the ``H3``-only scan
    (``hurwitz_scan=True``), for the points :func:`constant_sign` gives
    :data:`SIGN_CHANGES`: the same statuses and stability changes as the
    general scan (bit for bit on 2^18 random von Wagner points; only the
    bands of the two scans differ, see :func:`_hurwitz_classifier`) at
    ~0.78 of its cost (485 against 623 ns a point on one core, measured,
    with ITP as the refinement), and the same crossings up to the final
    bracket (within 2.6e-10 relative on 121525 random von Wagner crossings),
    as the refinement closes a bracket around an estimate from ``H3``
    (:func:`_closed_bracket`: 272 -> 206 ns a point on 2 devices) instead
    of ITP's steps."""
    return critical_point_hurwitz(model, over, scan, log_spacing, rtol, params, hurwitz_scan=True)


#: Codes of :func:`constant_sign`: the scan must decide; stable at every
#: value ``> 0``; unstable at every value ``> 0``; ``c4, c3, c1, c0`` keep
#: their signs at every value ``> 0`` and only ``H3``'s may change, so the
#: scan needs ``H3`` alone (:func:`critical_point_hurwitz_h3`).
SIGN_UNKNOWN, SIGN_STABLE, SIGN_UNSTABLE, SIGN_CHANGES = 0, 1, 2, 3


def _certifiable(shifted, values) -> bool:
    """Whether :func:`constant_sign`'s proof can hold on these scan values
    for shifted coefficients of this structure: every value ``> 0``
    (Descartes counts positive roots) and ``c4``, ``c3``, ``c1``, ``c0`` not
    structurally zero."""
    return float(np.min(values)) > 0 and all(shifted[i] for i in (0, 1, 3, 4))


def _constant_sign_inputs(model, over, params, scan):
    """``(lq, shifted)`` of :func:`_laurent_shifted`, or None where it is None
    or not :func:`_certifiable`."""
    shifted = _laurent_shifted(model, over, params, scan)
    if shifted is None or not _certifiable(shifted[1], shifted[2]):
        return None
    return shifted[:2]


@functools.lru_cache(maxsize=256)
def constant_sign_applies(model, over: str, scan: tuple[float, ...]) -> bool:
    """Whether :func:`constant_sign` can decide anything for ``model`` over
    ``over`` on ``scan`` (a tuple): the model is Laurent in ``over``, every
    scan value is ``> 0`` and ``c4, c3, c1, c0`` are not structurally zero.
    The structure only (read at the model's defaults, in Python: cached, as
    the API asks at every call)."""
    lq = quartic_laurent.laurent_quartic(model, over, model.resolve({}, exclude=(over,))[0])
    return lq is not None and _certifiable(lq.shifted(1.0), scan)


def constant_sign(model, over, scan, params):
    """Per-point kernel: int8 :data:`SIGN_STABLE` / :data:`SIGN_UNSTABLE`
    where the Laurent scan's test (the quartic shifted by the point's one
    constant ``s``, see :func:`_laurent_classifier`) provably gives the same
    answer at every ``x > 0``, so the scan and its refinement can be skipped;
    :data:`SIGN_CHANGES` where ``c4, c3, c1, c0`` provably keep their signs
    at every ``x > 0`` but ``H3``'s coefficients do not share one (the scan
    then needs only ``H3``: :func:`critical_point_hurwitz_h3`; every other
    random von Wagner point); :data:`SIGN_UNKNOWN` elsewhere.

    Proof, where it decides. ``c4`` has one sign and ``c0, c1, c3`` (times
    it) only positive Laurent coefficients, each beyond ``BAND_FACTOR``
    times its rounding bound (:meth:`quartic_laurent.LaurentQuartic.rounding`):
    every ``c_i(x) > 0`` for ``x > 0``, so the test says stable exactly where
    ``H3(x) > 0``. ``H3``, expanded into one Laurent polynomial
    (:class:`quartic_laurent.LaurentHurwitz`), has every coefficient of one
    sign beyond ``BAND_FACTOR`` times its bound (or exactly zero, all its
    terms zero): no sign change, so by Descartes' rule no root with ``x >
    0``, and ``H3`` has that sign everywhere. Random von Wagner points over
    ``Omega`` in 1e-2..1e4: about half (all stable ones; the rest have 2
    sign changes and an unstable window), at ~1/12 of the scan kernel's
    cost a point (11 against 138 ms for 262144 points on 2 devices).
    """
    inputs = _constant_sign_inputs(model, over, params, scan)
    if inputs is None:
        return jnp.int8(SIGN_UNKNOWN)
    lq, shifted = inputs
    signed, certified = _signed(lq, shifted)
    hl = quartic_laurent.LaurentHurwitz(signed, lq.rounding())
    limit = quartic.BAND_FACTOR * hl.coefficient_rounding * quartic._EPS
    plus = [hl.values[k] > limit * hl.sums[k] for k in hl.powers]
    minus = [hl.values[k] < -limit * hl.sums[k] for k in hl.powers]
    zero = [hl.sums[k] == 0 for k in hl.powers]
    all_plus = jnp.all(jnp.stack([p | z for p, z in zip(plus, zero)])) & jnp.any(jnp.stack(plus))
    all_minus = jnp.all(jnp.stack([m | z for m, z in zip(minus, zero)])) & jnp.any(jnp.stack(minus))
    code = jnp.where(certified & all_plus, SIGN_STABLE, jnp.where(certified & all_minus, SIGN_UNSTABLE,
                                                                   jnp.where(certified, SIGN_CHANGES, SIGN_UNKNOWN)))
    return code.astype(jnp.int8)


#: The scan kernel for each :func:`constant_sign` code that needs a scan.
SCAN_KERNELS = {SIGN_UNKNOWN: critical_point_hurwitz, SIGN_CHANGES: critical_point_hurwitz_h3}
#: The later passes, in the order they run: each on the points still
#: flagged with its flag (the long pass may flag a crossing for the kappa
#: pass); what is flagged after them goes to the reference search.
LATER_PASSES = ((FALLBACK_STEPS, critical_point_hurwitz_long), (FALLBACK_KAPPA, critical_point_hurwitz_kappa))
