"""Eigenvalue-free fast path for two-degree-of-freedom models.

Everything here starts from the characteristic quartic of ``M q'' + D q' + K q = 0``
with ``n = 2``::

    det(lambda^2 M + lambda D + K) = a4 lambda^4 + a3 lambda^3 + a2 lambda^2 + a1 lambda + a0

whose roots are the eigenvalues of the state matrix (``det(lambda I - A) =
det(lambda^2 M + lambda D + K) / det M``). It provides

* :func:`quartic_coefficients`, :func:`quartic_roots` (the four eigenvalues in
  real arithmetic, no LAPACK) and :func:`onset_frequency`;
* :func:`hurwitz_indicator`, a stability indicator (``> 0`` iff unstable)
  that classifies like the reference
  :func:`squealjax.kernels.pointwise.eigenvalue_indicator`, in three tiers.

The reference rule. :func:`squealjax.kernels.state.stability_margin` calls a
point unstable when ``max_i (Re(lambda_i) - tol_i) > 0`` with
``tol_i = min(base * kappa_i, base / sqrt(eps))``, ``base =
state.stability_tolerance(A)`` (``1000 eps ||B||``, a few 1e-9 1/s for von
Wagner's model) and ``kappa_i`` the condition number of eigenvalue ``i``.
Since ``base <= tol_i <= cap = base / sqrt(eps)``:

* ``max Re(lambda) < base``  implies stable, and
* ``max Re(lambda) > cap``   implies unstable,

and both are questions a Hurwitz test answers without eigenvalues.

Tier 1, shifted Hurwitz test (:func:`hurwitz_test`). Substituting
``lambda = mu + s`` gives the quartic ``c(mu)`` whose roots are all in the
open left half-plane iff ``max Re(lambda) < s``. For ``c4 > 0`` (after
multiplying by ``sign(a4)``) that holds iff ``c0, c1, c3 > 0`` and
``H3 = c3 c2 c1 - c4 c1^2 - c3^2 c0 > 0`` (Lienard-Chipart; ``c2 > 0`` and
``H2 > 0`` follow). The test runs at ``s = base`` (certainly stable?) and at
``s = cap`` (certainly unstable?). The shift also makes undamped points
decidable: their roots ``+-i w`` become ``-base +- i w``, strictly stable, where
the unshifted ``a3 = a1 = H3 = 0``.

Rounding analysis of tier 1. ``H3`` is the product of all pairwise root sums,
``prod_{i<j} (mu_i + mu_j)``: for a lightly damped pair ``sigma +- i w`` next to
``-alpha +- i w'`` it is about ``-4 sigma alpha (w^2 - w'^2)^2`` while each of
its three terms is of order ``alpha^2 w^6``, so ``H3`` is a small difference of
large terms (relative size ``~ (sigma / alpha) ((w - w') / w)^2``). Each
coefficient ``c_i`` is a sum of products of matrix entries (then Taylor-
shifted), computed with absolute error at most ``e_i = COEFFICIENT_ROUNDING *
eps * S_i``, ``S_i`` the sum of the absolute values of its terms. ``H3``'s
first-order error bound is ``sum_i |dH3/dc_i| e_i + HURWITZ_ROUNDING * eps * T``,
``T`` the sum of the absolute values of its three terms. A condition counts
as decided only where its value exceeds ``BAND_FACTOR`` times its bound (the
factor covers the second-order terms and leaves a wide margin); elsewhere
(the band) the point goes to tier 2.

Tier 2, closed-form eigenvalues (:func:`quartic_roots`) and a condition
number ``kappa = ||y|| ||x|| / |y^H x|`` in the balanced state space, from the
null vectors of ``lambda^2 M + lambda D + K`` (``x = (v, lambda v)``,
``y^H = (u^H (lambda M + D), u^H M)``, ``y^H x = u^H (2 lambda M + D) v``): the
reference rule evaluated without LAPACK. This decides the points with
``base <= max Re(lambda) <= cap`` and those in tier 1's band, in particular
every step of a critical-parameter bisection close to the boundary. Only the
root with the largest real part is used: it is refined by one Newton step on
``det(lambda^2 M + lambda D + K)`` evaluated from the matrices (the expanded
quartic's coefficients alone leave errors up to ~1e-9 1/s for von Wagner's
nearly coincident modes, as large as the tolerance; the matrix evaluation is
as accurate as LAPACK). A point is handed on where that root's error bound
(the determinant's rounding over ``|det'|``) exceeds ``RELIABLE_FRACTION`` of
its tolerance (near-defective roots, e.g. at Hoffmann's coalescence), where
the margin is within :data:`SIGN_MARGIN` times that bound of zero (its sign
not known to tier 2, or not to LAPACK), where another root's real part comes
close enough to compete, or where the factorisation's residual is not at
rounding level.

Tier 3, the reference itself (LAPACK ``geev`` on the state matrix).

Classification only (``is_stable``). :func:`tier1_class` is tier 1 without
its continuous value, with a coarser bound of ``H3``, and at shifts that
bracket ``base`` and ``cap`` within about 2^-12 (:func:`_tolerance_bracket`: a
``1/sqrt`` by multiplications instead of a square root and two divisions),
one fused loop from a model's entries
(:meth:`squealjax.models.Model.entries`) to an int8 code; on the points it
leaves open, :func:`tier1b_class` decides the lightly unstable ones (growth
rate above ``1.5 * base * kappa_hat``, ``kappa_hat`` the condition number
estimated at the top pair; see there), and only what both leave open goes to
the tiered indicator. Tier 1b rests on that estimate, not on a bound: it is
checked against LAPACK on 10^6 random points of every model
(``tests/test_critical_hurwitz.py``), and trusted only where the estimate
is below :data:`KAPPA_TRUSTED` and exceeded by 50%.

Agreement. Tier 1 decides exactly the reference's question wherever it
decides (for the computed M, D, K, up to the rounding bound). Tier 2
evaluates the same rule from other, equally accurate eigenvalues, and
decides only where its margin is farther from zero than its own error bound
and LAPACK's together (:data:`SIGN_MARGIN`); inside that band (a few 1e-11 1/s
for von Wagner's model; LAPACK's margin jitters by ~1e-12 from one Omega to the
next, tier 2's is smooth) tier 3 decides with LAPACK itself. So tier 2 can
disagree with the reference only where LAPACK's rounding exceeds the bound.
Critical speeds of a bisection on this indicator and on LAPACK's differ by
~1e-11 relative, up to ~1e-10 where the growth rate crosses zero very flatly
(measured on 16384 random points, before tier 2 handed its band on: 99.9%
below 3e-11, worst 1.3e-10).
``tests/test_quartic.py`` pins identical classification on random and
near-boundary points of every model.

Batching. Under ``vmap`` a ``lax.cond`` on a per-point flag becomes a
``select`` that evaluates both branches (tiers 2 and 3 for every point: no
speed-up), so the indicator carries a custom batching rule
(:func:`jax.custom_batching.custom_vmap`): the batched version runs tier 1
over the whole batch, then tier 2 only on the points it left open, gathered
into buffers of ``max(TIER2_BUFFER, n >> TIER2_SHIFT)`` points, then tier 3 on
what tier 2 could not trust, :data:`FALLBACK_BUFFER` points at a time; each
stage is a ``while_loop`` over the *count* of its points (an unbatched value,
so it stays a real loop: zero passes where nothing is open). Nested vmaps (the
critical search's scan inside the chunk vmap) are flattened into one batch.
Measured on random von Wagner points: tier 1 decides ~97%, tier 2 ~3%, tier 3
0 to 0.04% (wider ranges); in a critical search's bisection near the boundary tier 2 does almost
everything.

Fusion. XLA's CPU fusion duplicates cheap producers into every consumer,
which in these long elementwise chains recomputes whole stages (a sorting
network after the roots made them 1000x slower); :func:`_stage` materialises
stage boundaries (``lax.optimization_barrier`` does not survive the CPU
pipeline).

Value. Tier 1 returns ``-min(c0/S0, c1/S1, c3/S3, H3/T)`` (dimensionless, of
the decisive shift), tiers 2 and 3 ``max_i (Re(lambda_i) - tol_i) / base``.
The sign is the classification; the value is continuous within each tier's
region, with jumps where the tier changes, so it suits bisection (which only
uses the sign) but not secant-type root finding.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from squealjax.kernels import state
from squealjax.models._base import is_zero

_EPS = float(jnp.finfo(jnp.float64).eps)
_TINY = float(jnp.finfo(jnp.float64).tiny)

#: Rounding of one coefficient from the matrix entries, in eps per unit of
#: ``S_i``: up to six two-factor products summed (6 roundings), plus the
#: shift's Taylor terms (4 more); rounded up.
COEFFICIENT_ROUNDING = 12.0
#: Rounding of the evaluation of ``H3`` from its coefficients, in eps per unit
#: of ``T`` (three triple products and two subtractions), rounded up.
HURWITZ_ROUNDING = 8.0
#: Safety factor on tier 1's rounding bounds before a condition counts as decided.
BAND_FACTOR = 1024.0
#: Tier 2 hands a point on where a root's error bound exceeds this fraction
#: of its tolerance.
RELIABLE_FRACTION = 1e-2
#: Tier 2 hands a point on where the factorisation's relative residual exceeds
#: this many eps.
RESIDUAL_LIMIT = 1024.0
#: Tier 2 decides a point only where its margin exceeds this many times the
#: top root's error bound: once for its own rounding (below that the sign is
#: not known), once more for LAPACK's, which the reference rule rounds with
#: (backward stable too, and no larger: measured 7e-13 1/s against a bound
#: of 3e-11 at a von Wagner point whose margin tier 2 put at +5.6e-14 and
#: LAPACK at -3.9e-13 on an AMD EPYC).
SIGN_MARGIN = 2.0
#: Cap on ``kappa`` in the reference tolerance (as in :func:`state.stability_margin`).
KAPPA_CAP = 1.0 / math.sqrt(_EPS)
#: Points per LAPACK call of the batched tier 3.
FALLBACK_BUFFER = 16
#: The batched tier 2 runs on gathered buffers of ``max(TIER2_BUFFER, n >>
#: TIER2_SHIFT)`` points, as many passes as the points tier 1 left open need
#: (one pass for the ~1-3% of a random chunk; 16 in a bisection near the boundary).
TIER2_BUFFER = 256
TIER2_SHIFT = 4
#: Newton steps polishing the factorisation of the quartic.
NEWTON_STEPS = 2
#: Rounding of ``det Q(lambda)`` evaluated from the matrix entries, in eps per
#: unit of its bound (entries: 3 roundings; products and difference: 3 more).
DETERMINANT_ROUNDING = 8.0

__all__ = [
    "BAND_FACTOR",
    "COEFFICIENT_ROUNDING",
    "FALLBACK_BUFFER",
    "CLASS_INVALID",
    "CLASS_OPEN",
    "CLASS_OPEN_1B",
    "CLASS_STABLE",
    "CLASS_UNSTABLE",
    "HURWITZ_ROUNDING",
    "KAPPA_CAP",
    "NEWTON_STEPS",
    "RELIABLE_FRACTION",
    "RESIDUAL_LIMIT",
    "SIGN_MARGIN",
    "hurwitz_class",
    "hurwitz_class_1b",
    "hurwitz_class_refined",
    "hurwitz_indicator",
    "hurwitz_indicator_matrices",
    "hurwitz_test",
    "onset_frequency",
    "pair_condition_number",
    "quartic_coefficients",
    "quartic_roots",
    "root_margin",
    "tier1_class",
    "tier1b_class",
    "tiers",
]


# ---------------------------------------------------------------------------
# small helpers (all elementwise)
# ---------------------------------------------------------------------------
def _entries(X):
    """The four entries of a 2 x 2 matrix: arrays ``(..., 2, 2)`` are sliced,
    tuples (from :meth:`squealjax.models.Model.entries`) pass through."""
    if isinstance(X, tuple):
        return X
    return X[..., 0, 0], X[..., 0, 1], X[..., 1, 0], X[..., 1, 1]


# A structural zero: an entry that squealjax.models.Model.entries gives as
# the Python number 0 (the model wrote it so). Its products are left out of
# the sums below (the same values: they add only signed zeros; tier 1 on von
# Wagner's diagonal M: 330 -> 300 operations a point, 2-5% faster on one core).
_zero = is_zero


def _total(terms):
    """The sum of ``terms`` (0.0 for none)."""
    return sum(terms[1:], terms[0]) if terms else 0.0


def _div(x, y):
    """``x / y`` where ``y != 0``, else 0 (no NaN in unselected branches)."""
    ok = y != 0
    return jnp.where(ok, x / jnp.where(ok, y, 1.0), 0.0)


def _one(x):
    """A runtime 1.0 (exactly) of ``x``'s shape, for :func:`_stage` (``x != 0``)."""
    return jnp.abs(jnp.sign(x))


def _stage(x, one):
    """Materialise the float arrays of pytree ``x`` between two stages of a kernel.

    XLA's CPU fusion duplicates cheap elementwise producers into each of their
    consumers. In these long elementwise chains that recomputes whole stages
    many times over (measured: a sorting network after the roots made them
    1000x slower; candidate selection 4x), and ``lax.optimization_barrier`` does
    not help: the CPU pipeline removes it before fusion. XLA never duplicates
    an *expensive* producer such as a division, so each staged value is divided
    by ``one``, a runtime array of exact ones (``x / 1 == x`` bit for bit,
    infinities and NaN included): each stage becomes one fused loop that
    writes its outputs once, for one division per value.
    """

    def leaf(v):
        if v.dtype == jnp.bool_:  # a mask feeding many selects: stage it as 0.0 / 1.0
            return v.astype(one.dtype) / one > 0.5
        return v / one if jnp.issubdtype(v.dtype, jnp.floating) else v

    return jax.tree_util.tree_map(leaf, x)


def _pick(take, new, old, one=None):
    """``where(take, new, old)`` over tuples; with ``one``, the mask and the
    candidates are staged first (they feed one select per component)."""
    if one is not None:
        take, new = _stage((take, new), one)
    return tuple(jnp.where(take, n_, o_) for n_, o_ in zip(new, old))


# complex numbers as (re, im) pairs of real arrays
def _cmul(x, y):
    return x[0] * y[0] - x[1] * y[1], x[0] * y[1] + x[1] * y[0]


def _cadd(*xs):
    return sum(x[0] for x in xs), sum(x[1] for x in xs)


def _cscale(x, r):
    return x[0] * r, x[1] * r


def _cabs2(x):
    return x[0] * x[0] + x[1] * x[1]


# ---------------------------------------------------------------------------
# characteristic quartic
# ---------------------------------------------------------------------------
def _coefficients_and_sums(M, D, K):
    """``((a4, a3, a2, a1, a0), (S4, S3, S2, S1, S0))``, ``S_i`` the sum of the
    absolute values of the terms of ``a_i``."""
    m11, m12, m21, m22 = _entries(M)
    d11, d12, d21, d22 = _entries(D)
    k11, k12, k21, k22 = _entries(K)

    def combo(plus, minus):
        p = [x * y for x, y in plus if not (_zero(x) or _zero(y))]
        q = [x * y for x, y in minus if not (_zero(x) or _zero(y))]
        value = _total(p)
        if q:
            value = value - _total(q)
        bound = _total([jnp.abs(t) for t in p + q])
        return value, bound

    a4, s4 = combo([(m11, m22)], [(m12, m21)])
    a3, s3 = combo([(m11, d22), (d11, m22)], [(m12, d21), (d12, m21)])
    a2, s2 = combo([(m11, k22), (d11, d22), (k11, m22)], [(m12, k21), (d12, d21), (k12, m21)])
    a1, s1 = combo([(d11, k22), (k11, d22)], [(d12, k21), (k12, d21)])
    a0, s0 = combo([(k11, k22)], [(k12, k21)])
    return (a4, a3, a2, a1, a0), (s4, s3, s2, s1, s0)


def quartic_coefficients(M, D, K):
    """Coefficients of ``det(lambda^2 M + lambda D + K)`` for 2 x 2 matrices.

    Args:
        M, D, K: float64 arrays of shape ``(..., 2, 2)`` (any entries: M need
            not be diagonal or symmetric).

    Returns:
        ``(a4, a3, a2, a1, a0)``, float64 arrays of the broadcast batch shape;
        ``a4 = det M``, ``a0 = det K``. The eigenvalues of the state matrix are
        the roots of ``a4 x^4 + a3 x^3 + a2 x^2 + a1 x + a0``.
    """
    M, D, K = (jnp.asarray(X, dtype=jnp.float64) for X in (M, D, K))
    return _coefficients_and_sums(M, D, K)[0]


def _taylor_shift(a, s):
    """Coefficients of ``p(mu + s)`` for ``p`` of degree 4, ``a = (a4, ..., a0)``."""
    a4, a3, a2, a1, a0 = a
    c3 = a3 + 4.0 * a4 * s
    c2 = a2 + s * (3.0 * a3 + 6.0 * a4 * s)
    c1 = a1 + s * (2.0 * a2 + s * (3.0 * a3 + 4.0 * a4 * s))
    c0 = a0 + s * (a1 + s * (a2 + s * (a3 + a4 * s)))
    return a4, c3, c2, c1, c0


def _state_matrix_2dof(M, D, K, a4):
    """The 4 x 4 state matrix ``[[0, I], [-M^-1 K, -M^-1 D]]`` with the explicit
    2 x 2 inverse of M (no LU): for tests and the reference fallback's inputs."""
    k, d = _minv_products(M, D, K, a4)
    zero = jnp.zeros_like(a4)
    one = jnp.ones_like(a4)
    rows = [
        [zero, zero, one, zero],
        [zero, zero, zero, one],
        [-k[0], -k[1], -d[0], -d[1]],
        [-k[2], -k[3], -d[2], -d[3]],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _minv_products(M, D, K, a4):
    """Entries of ``M^-1 K`` and ``M^-1 D`` by the explicit 2 x 2 inverse."""
    m11, m12, m21, m22 = _entries(M)
    inv = 1.0 / a4
    i11, i12, i21, i22 = (0.0 if _zero(m) else m * inv for m in (m22, -m12, -m21, m11))  # -0.0 is a zero too

    def dot(a, x, b, y):
        return _total([u * v for u, v in ((a, x), (b, y)) if not (_zero(u) or _zero(v))])

    def mul(X):
        x11, x12, x21, x22 = _entries(X)
        return (dot(i11, x11, i12, x21), dot(i11, x12, i12, x22), dot(i21, x11, i22, x21), dot(i21, x12, i22, x22))

    return mul(K), mul(D)


def _state_rows(M, D, K, a4):
    """``(row_k, row_d, n21)``: the row abs-sums of ``A21 = -M^-1 K`` and
    ``A22 = -M^-1 D`` and ``n21 = ||A21||_inf``, shared by :func:`_tolerances`
    and :func:`_tolerance_bracket`."""
    k, d = _minv_products(M, D, K, a4)
    row_k = (jnp.abs(k[0]) + jnp.abs(k[1]), jnp.abs(k[2]) + jnp.abs(k[3]))
    row_d = (jnp.abs(d[0]) + jnp.abs(d[1]), jnp.abs(d[2]) + jnp.abs(d[3]))
    return row_k, row_d, jnp.maximum(*row_k)


def _tolerances(M, D, K, a4):
    """``(base, bal)``: the reference's base tolerance
    :func:`squealjax.kernels.state.stability_tolerance` of the state matrix and
    its balancing factor ``bal = sqrt(||A21||_inf / ||A12||_inf)``, written out
    elementwise for ``n = 2`` (``A11 = 0``, ``A12 = I``, ``A21 = -M^-1 K``,
    ``A22 = -M^-1 D``; the balanced matrix has rows ``bal`` and
    ``|A21|_i / bal + |A22|_i``). ``tests/test_quartic.py`` pins it to the
    reference, which it must follow."""
    row_k, row_d, n21 = _state_rows(M, D, K, a4)
    ok = n21 > 0
    bal = jnp.where(ok, jnp.sqrt(jnp.where(ok, n21, 1.0)), 1.0)
    norm = jnp.maximum(bal, jnp.maximum(row_k[0] / bal + row_d[0], row_k[1] / bal + row_d[1]))
    return state.STABILITY_TOLERANCE_FACTOR * _EPS * norm, bal


#: Relative slack of :func:`_tolerance_bracket` on each side of ``base``: far
#: above the error of its ``1/sqrt`` (< 4.6e-6, see :func:`_rsqrt_below`),
#: and so tight that the band it adds to tier 1 is negligible (4 more open
#: points in 2^20 random von Wagner points).
TOLERANCE_SLACK = 2.0**-12
#: Initial guess of :func:`_rsqrt_below` from the bits of a float64 (the
#: 64-bit constant of the fast inverse square root: relative error < 3.44%).
_RSQRT_MAGIC = 0x5FE6EB50C7B537A9
_MAX = float(jnp.finfo(jnp.float64).max)


def _rsqrt_below(x):
    """``1 / sqrt(x)`` for normal, positive, finite float64 ``x``, below it by
    less than 4.6e-6 relative and above it by at most ~2 ulp (rounding), by
    multiplications alone: a guess from the bits of ``x`` (relative error
    ``e0`` within +-3.44%, the same in every other binade) and two Newton
    steps, each of which maps an error ``e`` to ``-e^2 (3 + e) / 2`` (never
    above the root: 4.6e-6 after two steps, and below
    :data:`TOLERANCE_SLACK` for any ``|e0|`` < 9%). The square root and two
    divisions it replaces were ~20% of tier 1's time (+25% points/s,
    measured on von Wagner's model on one core).
    """
    x = jnp.asarray(x, jnp.float64)
    bits = jax.lax.bitcast_convert_type(x, jnp.int64)
    y = jax.lax.bitcast_convert_type(jnp.int64(_RSQRT_MAGIC) - (bits >> 1), jnp.float64)
    for _ in range(2):
        # (x y) y, not (x / 2) y^2: x / 2 may be subnormal, which XLA flushes to zero
        y = y * (1.5 - 0.5 * ((x * y) * y))
    return y


def _tolerance_bracket(M, D, K, a4):
    """``(s_lo, s_hi)`` with ``s_lo <= base`` and ``s_hi >= base * KAPPA_CAP``,
    each within about :data:`TOLERANCE_SLACK` (``2^-12 + 5e-6``) relative
    (``base`` of :func:`_tolerances`), without its square root and divisions
    by the balancing factor: ``1 / bal`` comes from :func:`_rsqrt_below`
    (below ``1 / bal`` by < 5e-6, so the norm too, and the slack covers it).
    Tier 1 classifies with these: stable where ``max Re(lambda) < s_lo``,
    unstable where ``max Re(lambda) > s_hi``, both implied by the reference's
    rule as at ``base`` and ``cap`` themselves; only the open band grows, by
    the slack. ``NaN`` (so: open) where ``||A21||`` is infinite or ``NaN``;
    a subnormal one is scaled by ``2^128`` first (XLA on the CPU flushes it
    to zero anyway, and so does :func:`_tolerances`)."""
    row_k, row_d, n21 = _state_rows(M, D, K, a4)
    tiny = n21 < _TINY
    inv_bal = _rsqrt_below(jnp.where(tiny, n21 * 2.0**128, n21)) * jnp.where(tiny, 2.0**64, 1.0)
    norm = jnp.maximum(n21 * inv_bal, jnp.maximum(row_k[0] * inv_bal + row_d[0], row_k[1] * inv_bal + row_d[1]))
    # bal = 1 where A21 = 0, as in _tolerances; no bracket where the norm is not finite
    usable = (n21 > 0) & (n21 <= _MAX)
    norm = jnp.where(usable, norm, jnp.where(n21 == 0, jnp.maximum(1.0, jnp.maximum(*row_d)), jnp.nan))
    base = (state.STABILITY_TOLERANCE_FACTOR * _EPS) * norm
    return base * (1.0 - TOLERANCE_SLACK), base * ((1.0 + TOLERANCE_SLACK) * KAPPA_CAP)


def _inputs(M, D, K, tie=False):
    """float64 ``M, D, K``, staged: a model's matrix builder (divisions, stacking)
    would otherwise be fused into, and recomputed by, every consumer."""
    M, D, K = (jnp.asarray(X, dtype=jnp.float64) for X in (M, D, K))
    if tie:
        # Under vmap a matrix that does not depend on the batched parameters
        # (von Wagner's M when Theta is fixed) stays unbatched, and XLA then
        # compiles the root refinement 15x slower (measured). Adding
        # 0 * (entries of all three) ties them to the batch (it changes no
        # finite value); elsewhere the unbatched matrix is the faster one.
        zero = 0.0 * (M[..., :1, :1] + D[..., :1, :1] + K[..., :1, :1])
        M, D, K = M + zero, D + zero, K + zero
    one = _one(M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0])[..., None, None]
    return _stage((M, D, K), one)


def _prepare(M, D, K):
    """Coefficients, their abs-sums, base tolerance and balancing factor, staged."""
    a, sums = _coefficients_and_sums(M, D, K)
    base, bal = _tolerances(M, D, K, a[0])
    return _stage((a, sums, base, bal), _one(a[0]))


# ---------------------------------------------------------------------------
# tier 1: shifted Hurwitz test
# ---------------------------------------------------------------------------
def _shifted_hurwitz(a, sums, s, one_division=False):
    """Lienard-Chipart test of ``p(mu + s)``: ``(value, certainly_stable, certainly_unstable)``,
    each condition decided where it exceeds ``BAND_FACTOR`` times its rounding bound.

    With ``one_division`` the value's minimum of four ratios is found by
    cross-multiplication and only the smallest is divided (the same value up
    to rounding): each division is a fusion root that XLA's CPU fusion
    feeds with its own copy of the whole computation before it."""
    # bounds of the shifted coefficients' abs-sums: the same shift of the S_i (s > 0)
    return _hurwitz_of_shifted(_taylor_shift(a, s), _taylor_shift(sums, s), one_division=one_division)


def _hurwitz_decided_by_sums(c, shifted_sums, rounding):
    """``(certainly_stable, certainly_unstable)`` of :func:`_hurwitz_of_shifted`
    with a coarser bound for ``H3`` that costs a third of the operations: with
    ``|c_i| <= S_i`` its first-order bound is at most
    ``(3 rounding + HURWITZ_ROUNDING) eps T_S``, ``T_S = S3 S2 S1 + S4 S1^2 +
    S3^2 S0`` (the same bound where no coefficient cancels, ``S_i = |c_i|``,
    as for von Wagner's model)."""
    c4, c3, c2, c1, c0 = c = _positive_leading(c)
    s4, s3, s2, s1, s0 = shifted_sums
    h3 = c3 * c2 * c1 - c4 * c1 * c1 - c3 * c3 * c0
    bh = (BAND_FACTOR * (3.0 * rounding + HURWITZ_ROUNDING) * _EPS) * (s3 * s2 * s1 + s4 * s1 * s1 + s3 * s3 * s0)
    return _decide(c, tuple(rounding * _EPS * x for x in shifted_sums), h3, bh)


def _shifted_decision(a, sums, s):
    """``(certainly_stable, certainly_unstable)`` of the Lienard-Chipart test
    of ``p(mu + s)`` (``s >= 0``) with :func:`_hurwitz_decided_by_sums`'s
    coarser bound of ``H3``: for classification only, where no value is
    needed."""
    return _hurwitz_decided_by_sums(_taylor_shift(a, s), _taylor_shift(sums, s), COEFFICIENT_ROUNDING)


def _positive_leading(c):
    """``c`` times the sign of ``c4`` (the Lienard-Chipart test wants ``c4 > 0``)."""
    sg = jnp.where(c[0] < 0, -1.0, 1.0)
    return tuple(sg * x for x in c)


def _decide(c, e, h3, bh):
    """``(certainly_stable, certainly_unstable)``: ``c0, c1, c3`` and ``H3``
    against ``BAND_FACTOR`` times their rounding bounds ``e_i`` and ``bh``."""
    _, c3, _, c1, c0 = c
    _, e3, _, e1, e0 = e
    b0, b1, b3 = BAND_FACTOR * e0, BAND_FACTOR * e1, BAND_FACTOR * e3
    pos = (c0 > b0) & (c1 > b1) & (c3 > b3)
    neg = (c0 < -b0) | (c1 < -b1) | (c3 < -b3)
    return pos & (h3 > bh), neg | (pos & (h3 < -bh))


def _hurwitz_of_shifted(c, shifted_sums, rounding=COEFFICIENT_ROUNDING, one_division=False):
    """:func:`_shifted_hurwitz` from the shifted coefficients ``c = (c4, ..., c0)``
    and bounds of their abs-sums, each ``c_i`` computed with absolute error at
    most ``rounding * eps`` times its abs-sum."""
    c4, c3, c2, c1, c0 = c = _positive_leading(c)
    e4, e3, e2, e1, e0 = e = tuple(rounding * _EPS * x for x in shifted_sums)
    t1 = c3 * c2 * c1
    t2 = c4 * c1 * c1
    t3 = c3 * c3 * c0
    h3 = t1 - t2 - t3
    T = jnp.abs(t1) + jnp.abs(t2) + jnp.abs(t3)
    err = (
        (jnp.abs(c2 * c1) + 2.0 * jnp.abs(c3 * c0)) * e3
        + jnp.abs(c3 * c1) * e2
        + (jnp.abs(c3 * c2) + 2.0 * jnp.abs(c4 * c1)) * e1
        + c1 * c1 * e4
        + c3 * c3 * e0
        + HURWITZ_ROUNDING * _EPS * T
    )
    stable, unstable = _decide(c, e, h3, BAND_FACTOR * err)

    def rel(x, bound):  # c_i / S_i from c_i / e_i
        return jnp.where(bound > 0, x / jnp.where(bound > 0, bound, 1.0), jnp.sign(x)) * (rounding * _EPS)

    if one_division:
        _, s3, _, s1, s0 = shifted_sums

        def ratio(x, d):  # (numerator, positive denominator)
            return jnp.where(d > 0, x, jnp.sign(x)), jnp.where(d > 0, d, 1.0)

        def smaller(p, q):
            take = p[0] * q[1] <= q[0] * p[1]
            return jnp.where(take, p[0], q[0]), jnp.where(take, p[1], q[1])

        num, den = smaller(smaller(ratio(c0, s0), ratio(c1, s1)), smaller(ratio(c3, s3), ratio(h3, T)))
        return -num / den, stable, unstable

    margin = jnp.minimum(jnp.minimum(rel(c0, e0), rel(c1, e1)), rel(c3, e3))
    margin = jnp.minimum(margin, jnp.where(T > 0, h3 / jnp.where(T > 0, T, 1.0), jnp.sign(h3)))
    return -margin, stable, unstable


def _tier1(a, sums, base):
    v_lo, stable, _ = _shifted_hurwitz(a, sums, base)
    v_hi, _, unstable = _shifted_hurwitz(a, sums, base * KAPPA_CAP)
    decided = stable | unstable
    return jnp.where(stable, v_lo, v_hi), decided


def hurwitz_test(M, D, K):
    """Tier 1 alone, for one or many points.

    Args:
        M, D, K: float64 arrays of shape ``(..., 2, 2)``.

    Returns:
        ``(value, decided)``: float64 ``value`` (> 0 iff unstable, where
        decided) and bool ``decided``; where not decided the caller must use
        tier 2 or 3 (see the module docstring).
    """
    M, D, K = _inputs(M, D, K)
    a, sums, base, _ = _prepare(M, D, K)
    return _tier1(a, sums, base)


# ---------------------------------------------------------------------------
# roots
# ---------------------------------------------------------------------------
#: Newton steps for the resolvent cubic's root in the three-real-roots case.
CUBIC_NEWTON_STEPS = 6


def _cubic_isolated_root(e2, e1, e0):
    """The best-isolated real root of ``y^3 + e2 y^2 + e1 y + e0``.

    Depressed to ``t^3 + P t + Q``. With three real roots ``t0 >= t1 >= t2``
    (``r = sqrt(-P/3)``, roots ``2 r cos(theta/3 - 2 pi k/3)``) it returns ``t0``
    or ``t2``, whichever is farther from its neighbour: ``t0`` iff ``Q <= 0``
    (``t0 + t2 >= 0``). That root lies in ``[r, 2r]`` (or ``[-2r, -r]``) with
    both gaps at least ``~1.5 r``, and Newton's method from ``2r`` (``-2r``)
    converges monotonically (the cubic is convex for ``t > 0``, concave for
    ``t < 0``) and fast, so no trigonometric functions are needed. With one
    real root: Cardano in cancellation-free form. Then one safeguarded Newton
    step on the undepressed cubic.
    """
    shift = e2 / 3.0
    P = e1 - e2 * shift
    Q = (2.0 * e2 * e2 * e2) / 27.0 - e2 * e1 / 3.0 + e0
    p3 = P / 3.0
    q2 = Q / 2.0
    disc = q2 * q2 + p3 * p3 * p3
    # one real root
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    A = -jnp.where(q2 < 0, -1.0, 1.0) * jnp.cbrt(jnp.abs(q2) + sq)
    t_one = A - _div(p3, A)
    # three real roots
    r = jnp.sqrt(jnp.maximum(-p3, 0.0))
    t = jnp.where(Q <= 0, 2.0 * r, -2.0 * r)
    t = jax.lax.fori_loop(0, CUBIC_NEWTON_STEPS, lambda _, t: t - _div((t * t + P) * t + Q, 3.0 * t * t + P), t)
    y = jnp.where(disc > 0, t_one, t) - shift
    f = ((y + e2) * y + e1) * y + e0
    fp = (3.0 * y + 2.0 * e2) * y + e1
    y_new = y - _div(f, fp)
    f_new = ((y_new + e2) * y_new + e1) * y_new + e0
    return jnp.where(jnp.abs(f_new) <= jnp.abs(f), y_new, y)


def _csqrt(u, w):
    """Principal square root of ``u + i w`` as ``(re, im)``, cancellation-free."""
    m = jnp.sqrt(u * u + w * w)
    big = jnp.sqrt(0.5 * (m + jnp.abs(u)))
    other = _div(0.5 * w, big)
    re = jnp.where(u >= 0, big, jnp.abs(other))
    im = jnp.where(u >= 0, other, jnp.where(w < 0, -big, big))
    return re, im


def _complex_factor_roots(al_re, al_im, be_re, be_im):
    """The two roots of ``x^2 + alpha x + beta`` for complex ``alpha, beta``."""
    hr, hi = -0.5 * al_re, -0.5 * al_im  # -alpha / 2
    sr, si = _csqrt(hr * hr - hi * hi - be_re, 2.0 * hr * hi - be_im)
    # the root of larger modulus without cancellation, the other as beta / it
    same = hr * sr + hi * si >= 0
    zr = hr + jnp.where(same, sr, -sr)
    zi = hi + jnp.where(same, si, -si)
    n2 = zr * zr + zi * zi
    wr = _div(be_re * zr + be_im * zi, n2)
    wi = _div(be_im * zr - be_re * zi, n2)
    return zr, zi, wr, wi


def _factor_residual(x, coeffs):
    a1, b1, a2, b2 = x
    a, b, c, d = coeffs
    return (a1 + a2 - a, b1 + b2 + a1 * a2 - b, a1 * b2 + a2 * b1 - c, b1 * b2 - d)


def _factor_terms(x):
    """Sizes of the terms of each residual equation of :func:`_factor_residual`."""
    a1, b1, a2, b2 = x
    return (
        jnp.abs(a1) + jnp.abs(a2),
        jnp.abs(b1) + jnp.abs(b2) + jnp.abs(a1 * a2),
        jnp.abs(a1 * b2) + jnp.abs(a2 * b1),
        jnp.abs(b1 * b2),
    )


def _residual_size(x, coeffs, scale):
    """The residual of a factorisation, each equation relative to its rounding
    level: the coefficient's floor ``scale`` plus eps times the candidate's own
    terms. Without the terms, a coefficient that is rounding noise (``a3 ~ a1
    ~ 0`` for roots ``+-z, +-conj(z)``) made a correct candidate score worse
    than a wrong one (roots 16% off, found in review)."""
    return sum(jnp.abs(fi) / (si + _EPS * ti) for fi, si, ti in zip(_factor_residual(x, coeffs), scale, _factor_terms(x)))


def _newton_factor(x, coeffs, scale, one):
    """One safeguarded Newton step on ``(x^2 + a1 x + b1)(x^2 + a2 x + b2) = quartic``
    (kept only where it lowers the scaled residual)."""
    a1, b1, a2, b2 = x
    f1, f2, f3, f4 = _factor_residual(x, coeffs)
    da, db = a1 - a2, b1 - b2
    E = a2 * b1 - a1 * b2
    det = db * db - da * E  # resultant of the two factors
    g2 = f2 - a1 * f1
    g3 = f3 - b1 * f1
    u1 = _div(g2 * E - g3 * db + f4 * da, det)
    v1 = _div(-da * (g3 * b1 - a1 * f4) + db * (g2 * b1 - f4), det)
    v2 = _div(-da * (a2 * f4 - g3 * b2) + db * (f4 - g2 * b2), det)
    u2 = f1 - u1
    new = (a1 - u1, b1 - v1, a2 - u2, b2 - v2)
    better = _residual_size(new, coeffs, scale) < _residual_size(x, coeffs, scale)
    return _pick(better, new, x, one)


def _initial_factors(coeffs, scale, one):
    """Real quadratic factors ``(a1, b1, a2, b2)`` of ``x^4 + a x^3 + b x^2 + c x + d``
    in closed form, from the best-isolated resolvent root ``y = b1 + b2`` of the
    pairing it belongs to (whose factors may be complex conjugates). Several
    algebraically equivalent formulas are tried; the smallest residual wins.
    (Measured on random points of every built-in model, the complex form with
    ``|v|`` from its discriminant wins almost always, the real forms for
    overdamped and diverging points.)"""
    a, b, c, d = coeffs
    y = _stage(_cubic_isolated_root(-b, a * c - 4.0 * d, 4.0 * b * d - a * a * d - c * c), one)
    # factor constants: roots of z^2 - y z + d; factor linear terms: w^2 - a w + (b - y)
    hy, ha = 0.5 * y, 0.5 * a
    Db = hy * hy - d
    Da = ha * ha - (b - y)
    # real factors: beta from Db, alpha from the linear equations
    # alpha1 + alpha2 = a, alpha1 beta2 + alpha2 beta1 = c ...
    sb = jnp.sqrt(jnp.maximum(Db, 0.0))
    b1 = hy + jnp.where(hy >= 0, sb, -sb)
    b2 = jnp.where(b1 != 0, _div(d, b1), hy)
    a1_lin = _div(c - a * b1, b2 - b1)
    cands = [(a1_lin, b1, a - a1_lin, b2)]
    # ... or, where beta1 ~ beta2 (e.g. undamped real roots +-p, +-q), alpha
    # from Da and beta from the linear equation beta1 (alpha2 - alpha1) = c - alpha1 y
    sa = jnp.sqrt(jnp.maximum(Da, 0.0))
    p, q = ha + sa, ha - sa
    be = _div(c - p * y, q - p)
    cands.append((p, be, q, y - be))
    # complex-conjugate factors alpha = a/2 + i v, beta = y/2 + i t with
    # 2 v t = c - a y / 2: |t| or |v| from its discriminant, the other from that
    t0 = jnp.sqrt(jnp.maximum(-Db, 0.0))
    v0 = jnp.sqrt(jnp.maximum(-Da, 0.0))
    g = 0.5 * (c - a * hy)
    for v, t in ((_div(g, t0), t0), (v0, _div(g, v0))):
        zr, zi, wr, wi = _complex_factor_roots(ha, v, hy, t)
        cands.append((-2.0 * zr, zr * zr + zi * zi, -2.0 * wr, wr * wr + wi * wi))
    cands = _stage(cands, one)
    best = cands[0]
    best_r = _residual_size(best, coeffs, scale)
    for cand in cands[1:]:
        r = _residual_size(cand, coeffs, scale)
        take = r < best_r
        take = _stage(take, one)
        best = _pick(take, cand, best)
        best_r = jnp.where(take, r, best_r)
    return best


def _quadratic_roots(b, c):
    """Roots of ``x^2 + b x + c`` (real b, c), stable form: ``(re1, im1, re2, im2)``."""
    h = -0.5 * b
    disc = h * h - c
    real = disc >= 0
    sq = jnp.sqrt(jnp.abs(disc))
    big = h + jnp.where(h >= 0, sq, -sq)  # real root of larger modulus
    small = _div(c, big)
    r1 = jnp.where(real, jnp.maximum(big, small), h)
    r2 = jnp.where(real, jnp.minimum(big, small), h)
    i1 = jnp.where(real, 0.0, -sq)
    i2 = jnp.where(real, 0.0, sq)
    return r1, i1, r2, i2


def _factorisation(a4, a3, a2, a1, a0):
    """Monic coefficients, polished real factors and the relative residual."""
    inv = 1.0 / a4
    coeffs = (a3 * inv, a2 * inv, a1 * inv, a0 * inv)
    a, b, c, d = coeffs
    # dimensionally consistent floors: rho ~ root size, coefficient i ~ rho^i
    rho = jnp.abs(a) + jnp.sqrt(jnp.abs(b)) + jnp.cbrt(jnp.abs(c)) + jnp.sqrt(jnp.sqrt(jnp.abs(d)))
    rho = jnp.maximum(rho, _TINY)
    scale = tuple(jnp.abs(x) + _EPS * rho**k for k, x in enumerate(coeffs, start=1))
    one = _one(a4)
    coeffs, scale = _stage((coeffs, scale), one)
    x = _stage(_initial_factors(coeffs, scale, one), one)
    # a rolled loop: one copy of the step in the program (compile time)
    x = jax.lax.fori_loop(0, NEWTON_STEPS, lambda _, x: _newton_factor(x, coeffs, scale, one), x)
    # relative residual against the factorisation's own term sizes
    terms = _factor_terms(x)
    f = _factor_residual(x, coeffs)
    rel = jnp.maximum(
        jnp.maximum(jnp.abs(f[0]) / (terms[0] + scale[0]), jnp.abs(f[1]) / (terms[1] + scale[1])),
        jnp.maximum(jnp.abs(f[2]) / (terms[2] + scale[2]), jnp.abs(f[3]) / (terms[3] + scale[3])),
    )
    return x, rel


def _roots_unsorted(a):
    """``(re, im, residual)``: four roots as lists of arrays and the relative residual."""
    x, rel = _factorisation(*a)
    a1, b1, a2, b2 = x
    r1, i1, r2, i2 = _quadratic_roots(a1, b1)
    r3, i3, r4, i4 = _quadratic_roots(a2, b2)
    return _stage(([r1, r2, r3, r4], [i1, i2, i3, i4], rel), _one(a[0]))


def _det_and_derivative(lam, M, D, K):
    """``det Q(lam)``, ``d/dlam det Q(lam)`` (complex pairs) and a first-order
    rounding bound of the determinant, ``Q(lam) = lam^2 M + lam D + K`` evaluated
    entry by entry (far more accurate near a root than the expanded quartic)."""
    lam2 = _cmul(lam, lam)
    r = jnp.sqrt(_cabs2(lam))
    m, d, k = _entries(M), _entries(D), _entries(K)
    q = [_cadd(_cscale(lam2, m[j]), _cscale(lam, d[j]), (k[j], jnp.zeros_like(k[j]))) for j in range(4)]
    dq = [_cadd(_cscale(lam, 2.0 * m[j]), (d[j], jnp.zeros_like(d[j]))) for j in range(4)]
    size = [(r * r * jnp.abs(m[j]) + r * jnp.abs(d[j]) + jnp.abs(k[j])) for j in range(4)]
    q11, q12, q21, q22 = q
    det = _cadd(_cmul(q11, q22), _cscale(_cmul(q12, q21), -1.0))
    deriv = _cadd(_cmul(dq[0], q22), _cmul(q11, dq[3]), _cscale(_cmul(dq[1], q21), -1.0), _cscale(_cmul(q12, dq[2]), -1.0))
    a = [jnp.sqrt(_cabs2(x)) for x in q]
    bound = size[0] * a[3] + a[0] * size[3] + size[1] * a[2] + a[1] * size[2]
    return det, deriv, bound


def _refine_root(lam, gap2, M, D, K):
    """One Newton step on ``det Q(lam)`` (from the matrices) for the root
    ``lam = (re, im)``, ``gap2`` the squared distance to its nearest other root.

    Returns the refined root and its first-order error bound (absolute):
    the rounding bound of ``det Q`` over ``|det Q'|``.
    """
    det, deriv, bound = _det_and_derivative(lam, M, D, K)
    n2 = _cabs2(deriv)
    step = (_div(det[0] * deriv[0] + det[1] * deriv[1], n2), _div(det[1] * deriv[0] - det[0] * deriv[1], n2))
    # never step towards another root: a quarter of the gap is already far
    # outside Newton's region for roots this accurate
    ok = (n2 > 0) & (16.0 * _cabs2(step) < gap2)
    new = (jnp.where(ok, lam[0] - step[0], lam[0]), jnp.where(ok, lam[1] - step[1], lam[1]))
    err = jnp.where(n2 > 0, DETERMINANT_ROUNDING * _EPS * _div(bound, jnp.sqrt(n2)), jnp.inf)
    return new, err


def _gaps2(re, im):
    """Each of the four roots' squared distance to its nearest other root."""
    gaps = []
    for i in range(4):
        gap2 = None
        for j in range(4):
            if j != i:
                d2 = (re[i] - re[j]) ** 2 + (im[i] - im[j]) ** 2
                gap2 = d2 if gap2 is None else jnp.minimum(gap2, d2)
        gaps.append(gap2)
    return gaps


def _refine(re, im, M, D, K, one):
    """:func:`_refine_root` for all four roots: ``(re, im, errs)``."""
    out_re, out_im, errs = [], [], []
    for i, gap2 in enumerate(_gaps2(re, im)):
        (r, m), err = _refine_root((re[i], im[i]), gap2, M, D, K)
        out_re.append(r)
        out_im.append(m)
        errs.append(err)
    return _stage((out_re, out_im, errs), one)


def _sort4(re, im):
    """Sort four (re, im) pairs by decreasing re, ties by increasing im (then by position).

    By ranks rather than a sorting network: a network's layers feed each other,
    which XLA's fusion duplicates exponentially (see :func:`_stage`).
    """
    ranks = []
    for i in range(4):
        rank = jnp.zeros(re[i].shape, jnp.int32)
        for j in range(4):
            if j != i:
                tie = (im[j] < im[i]) | ((im[j] == im[i]) & (j < i))
                before = (re[j] > re[i]) | ((re[j] == re[i]) & tie)
                rank = rank + before.astype(jnp.int32)
        ranks.append(rank)

    def place(values, k):
        out = values[3]
        for i in (2, 1, 0):
            out = jnp.where(ranks[i] == k, values[i], out)
        return out

    return [place(re, k) for k in range(4)], [place(im, k) for k in range(4)]


def quartic_roots(M, D, K, refine=False):
    """The four eigenvalues of a 2-DOF model from its quartic, in real arithmetic.

    The quartic (divided by ``a4``) is factored into two real quadratics: the
    best-isolated real root of the resolvent cubic gives a pairing of the
    roots in closed form (for the usual two lightly damped pairs this is the
    pairing across the two pairs, whose resolvent root stays simple even when
    the modes nearly coincide), the real factors follow, and
    :data:`NEWTON_STEPS` safeguarded Newton steps on the factorisation polish
    them to rounding level; each quadratic is then solved in stable form.

    Accuracy. The roots of the expanded quartic are as accurate as its
    coefficients allow: for lightly damped, nearly coincident modes the
    coefficients' rounding moves them by up to ``~eps |lambda|^2 / |delta
    lambda|``. Measured against LAPACK, ``max |d lambda| / max |lambda|``:
    ``<= 1e-12`` on random points of every built-in model (typically
    ``1e-15``), up to ``2.4e-10`` on adversarial random 2 x 2 matrices with
    light damping. ``refine=True`` adds one Newton step per root on
    ``det(lambda^2 M + lambda D + K)`` evaluated from the matrices, which is as
    accurate as LAPACK's backward-stable eigenvalues (``<= 3e-15`` on the
    built-in models, ``<= 6e-12`` on the adversarial matrices), for ~1.3x the
    cost. Near a coalescence (defective roots) every method loses about half
    the digits (``~sqrt(eps)``): that is inherent to a double root.

    Args:
        M, D, K: float64 arrays ``(..., 2, 2)``.
        refine: static bool, the Newton refinement on the matrices.

    Returns:
        complex128 ``(..., 4)``, sorted like :func:`squealjax.kernels.state.eigenvalues`
        (decreasing real part, ties by increasing imaginary part).
    """
    M, D, K = _inputs(M, D, K, tie=refine)
    a, _ = _coefficients_and_sums(M, D, K)
    re, im, _ = _roots_unsorted(a)
    if refine:
        re, im, _ = _refine(re, im, M, D, K, _one(a[0]))
    re, im = _sort4(re, im)
    return jnp.stack([jax.lax.complex(r, i) for r, i in zip(re, im)], axis=-1)


# ---------------------------------------------------------------------------
# tier 2: closed-form roots and condition numbers
# ---------------------------------------------------------------------------
def _condition_number(lam, M, D, K, bal):
    """Condition number of eigenvalue ``lam = (re, im)`` of the balanced state
    matrix ``S^-1 A S``, ``S = diag(I, bal I)``, from null vectors of ``Q(lam)``."""
    lam2 = _cmul(lam, lam)
    m, d, k = _entries(M), _entries(D), _entries(K)
    q = [_cadd(_cscale(lam2, m[j]), _cscale(lam, d[j]), (k[j], jnp.zeros_like(k[j]))) for j in range(4)]
    q11, q12, q21, q22 = q
    neg = lambda z: (-z[0], -z[1])  # noqa: E731
    # right null vector from the larger row, left null vector from the larger column
    row1 = _cabs2(q11) + _cabs2(q12) >= _cabs2(q21) + _cabs2(q22)
    v1 = tuple(jnp.where(row1, x, y) for x, y in zip(q12, q22))
    v2 = tuple(jnp.where(row1, x, y) for x, y in zip(neg(q11), neg(q21)))
    col1 = _cabs2(q11) + _cabs2(q21) >= _cabs2(q12) + _cabs2(q22)
    u1 = tuple(jnp.where(col1, x, y) for x, y in zip(q21, q22))
    u2 = tuple(jnp.where(col1, x, y) for x, y in zip(neg(q11), neg(q12)))
    # lam M + D and 2 lam M + D
    lmd = [_cadd(_cscale(lam, m[j]), (d[j], jnp.zeros_like(d[j]))) for j in range(4)]
    l2md = [_cadd(_cscale(lam, 2.0 * m[j]), (d[j], jnp.zeros_like(d[j]))) for j in range(4)]
    # y^H = (u (lam M + D), bal * u M) as row vectors; x = (v, lam v / bal)
    y1 = _cadd(_cmul(u1, lmd[0]), _cmul(u2, lmd[2]))
    y2 = _cadd(_cmul(u1, lmd[1]), _cmul(u2, lmd[3]))
    y3 = _cadd(_cscale(u1, m[0]), _cscale(u2, m[2]))
    y4 = _cadd(_cscale(u1, m[1]), _cscale(u2, m[3]))
    ynorm2 = _cabs2(y1) + _cabs2(y2) + bal * bal * (_cabs2(y3) + _cabs2(y4))
    xnorm2 = (_cabs2(v1) + _cabs2(v2)) * (1.0 + _cabs2(lam) / (bal * bal))
    w1 = _cadd(_cmul(l2md[0], v1), _cmul(l2md[1], v2))
    w2 = _cadd(_cmul(l2md[2], v1), _cmul(l2md[3], v2))
    overlap2 = _cabs2(_cadd(_cmul(u1, w1), _cmul(u2, w2)))
    kappa = jnp.sqrt(_div(ynorm2 * xnorm2, overlap2))
    return jnp.where(overlap2 > 0, kappa, jnp.inf)


#: Tier 2 trusts the top root's margin only where every other root's real part
#: (unrefined, so with this relative slack of ``|lambda|``) is clearly below it.
RIVAL_SLACK = 1e-8


def _tier2(M, D, K, a, base, bal):
    """``(value, reliable)``: ``max_i (Re lambda_i - tol_i) / base`` from closed-form roots.

    Only the root with the largest real part is refined and given a
    condition number (its conjugate shares both); the rule's maximum is
    attained there because ``tol_i >= base`` for every root: another root can
    only compete where its real part is above ``Re(lambda_top) - tol_top +
    base``, and such points are handed on (unreliable).
    """
    re, im, residual = _roots_unsorted(a)
    # roots come as two factors, each with its larger real part first
    first = re[0] >= re[2]
    top = (jnp.where(first, re[0], re[2]), jnp.where(first, im[0], im[2]))
    partner = (jnp.where(first, re[1], re[3]), jnp.where(first, im[1], im[3]))
    other = (jnp.where(first, re[2], re[0]), jnp.where(first, im[2], im[0]))
    other_low = (jnp.where(first, re[3], re[1]), jnp.where(first, im[3], im[1]))
    conjugate = top[1] != 0  # the partner is conj(top): same real part and kappa
    rival = jnp.where(conjugate, other[0], jnp.maximum(other[0], partner[0]))
    gap2 = jnp.minimum(
        jnp.minimum(_cabs2((top[0] - partner[0], top[1] - partner[1])), _cabs2((top[0] - other[0], top[1] - other[1]))),
        _cabs2((top[0] - other_low[0], top[1] - other_low[1])),
    )
    lam, err = _refine_root(top, gap2, M, D, K)
    one = _one(a[0])
    lam, err = _stage((lam, err), one)
    kappa = _condition_number(lam, M, D, K, bal)
    tol = jnp.minimum(base * kappa, base * KAPPA_CAP)
    margin = lam[0] - tol
    size = jnp.sqrt(_cabs2(lam))
    reliable = (
        (residual <= RESIDUAL_LIMIT * _EPS)
        & (err <= RELIABLE_FRACTION * tol)
        & (jnp.abs(margin) > SIGN_MARGIN * err)
        & (rival - base + RIVAL_SLACK * size < margin - err)
    )
    return margin / base, reliable


def root_margin(M, D, K):
    """Tier 2 alone: ``(value, reliable)`` for one or many points (``(..., 2, 2)``).

    ``value = max_i (Re(lambda_i) - tol_i) / base``, the reference rule from
    closed-form roots and condition numbers; ``reliable`` is False where the
    roots are too ill-conditioned (or the factorisation failed) to trust it.
    """
    M, D, K = _inputs(M, D, K)
    a, sums, base, bal = _prepare(M, D, K)
    return _tier2(M, D, K, a, base, bal)


# ---------------------------------------------------------------------------
# tier 3 and the combined indicator
# ---------------------------------------------------------------------------
def _tier3(M, D, K, base):
    """The reference margin (LAPACK), in units of ``base``."""
    return state.stability_margin(state.state_matrix(M, D, K)) / base


def tiers(M, D, K):
    """Which tier decides each point: int8 1, 2 or 3 (diagnostics, benchmarks)."""
    M, D, K = _inputs(M, D, K)
    a, sums, base, bal = _prepare(M, D, K)
    _, decided1 = _tier1(a, sums, base)
    _, reliable = _tier2(M, D, K, a, base, bal)
    return jnp.where(decided1, 1, jnp.where(reliable, 2, 3)).astype(jnp.int8)


#: Tier 1b (:func:`tier1b_class`) trusts its condition-number estimate up to
#: this value (von Wagner's eigenvalues have kappa < 1.003; coalescing ones
#: grow without bound and are left to tiers 2 and 3) ...
KAPPA_TRUSTED = 10.0
#: ... and decides "unstable" only with this relative margin over it.
KAPPA_MARGIN = 0.5
#: Codes of :func:`tier1_class`.
CLASS_STABLE, CLASS_UNSTABLE, CLASS_OPEN = 0, 1, 2
#: :func:`hurwitz_class_checked`: a parameter value non-finite or out of bounds.
CLASS_INVALID = 3


def tier1_class(M, D, K):
    """Tier 1 as a classification only: int8 :data:`CLASS_STABLE`,
    :data:`CLASS_UNSTABLE` or :data:`CLASS_OPEN` (decide with
    :func:`hurwitz_indicator`).

    The test of :func:`hurwitz_test` without its continuous value (whose
    divisions XLA then drops), with the coarser rounding bound of ``H3``
    (:func:`_shifted_decision`; ~5% faster) and at the shifts of
    :func:`_tolerance_bracket` instead of ``base`` and ``cap`` (no square
    root, no division by the balancing factor: +25% points/s, von Wagner on
    one core). Measured on random points of every built-in model, it
    decides as :func:`hurwitz_test` does but for a handful it leaves open (4
    in 2^20 of von Wagner's), and it never decides the other way (both
    decisions are implied by the reference's rule). On unstaged inputs: for von Wagner's model one fused
    loop from the parameters to the code, with the model's matrices given as
    entries (:meth:`squealjax.models.Model.entries`).

    Args:
        M, D, K: arrays ``(..., 2, 2)`` or tuples of their four entries.
    """
    a, sums = _coefficients_and_sums(M, D, K)
    s_lo, s_hi = _tolerance_bracket(M, D, K, a[0])
    stable, _ = _shifted_decision(a, sums, s_lo)
    _, unstable = _shifted_decision(a, sums, s_hi)
    code = jnp.where(stable, CLASS_STABLE, jnp.where(unstable, CLASS_UNSTABLE, CLASS_OPEN))
    return code.astype(jnp.int8)


def pair_condition_number(M, D, K, a, base, bal, pair=True):
    """Condition number of the eigenvalue pair nearest the shifted axis,
    estimated without roots: at ``base + i w``, ``w^2 = c1 / c3`` of the quartic
    shifted by ``base`` (exact for a pair on that axis, as at a flutter
    crossing; elsewhere within O(growth rate / damping of the other pair)).
    Where ``pair`` is False (a real root crossing), at ``base`` itself.
    Used by tier 1b and by the critical kernel's final check."""
    _, c3, _, c1, _ = _taylor_shift(a, base)
    w2 = jnp.where(pair, jnp.maximum(_div(c1, c3), 0.0), 0.0)
    return _condition_number((base, jnp.sqrt(w2)), M, D, K, bal)


def tier1b_class(M, D, K):
    """Tier 1b, for the points :func:`tier1_class` left open: int8
    :data:`CLASS_UNSTABLE` or :data:`CLASS_OPEN`.

    Those points have ``base <= max Re(lambda) <= cap`` (growth rates 1e-9
    to 0.2 1/s for von Wagner's model: 2.8% of random points). The reference
    calls such a point unstable where that real part exceeds ``base * kappa``
    of its eigenvalue. ``kappa`` is estimated where the top pair sits, at
    ``base + i w`` with ``w^2 = c1 / c3`` of the quartic shifted by ``base``
    (exact for a pair on the shifted axis, and within O(growth rate / damping
    of the other pair) otherwise); the point is called unstable only if the
    shifted test finds it unstable even at ``base * kappa_hat * (1 +
    KAPPA_MARGIN)``, and only where ``kappa_hat <= KAPPA_TRUSTED``.
    Everything else stays open for tiers 2 and 3. A separate kernel because
    it costs ~3x tier 1 per point (the condition number's complex arithmetic).
    """
    a, sums = _coefficients_and_sums(M, D, K)
    base, bal = _tolerances(M, D, K, a[0])
    kappa = pair_condition_number(M, D, K, a, base, bal)
    trusted = jnp.isfinite(kappa) & (kappa <= KAPPA_TRUSTED)
    shift = base * jnp.where(trusted, jnp.maximum(kappa, 1.0), KAPPA_CAP) * (1.0 + KAPPA_MARGIN)
    _, unstable = _shifted_decision(a, sums, jnp.minimum(shift, base * KAPPA_CAP))
    return jnp.where(unstable, CLASS_UNSTABLE, CLASS_OPEN).astype(jnp.int8)


def hurwitz_class(model, params):
    """Per-point kernel: :func:`tier1_class` of a 2-DOF model at ``params``."""
    return tier1_class(*model.entries(params))


def hurwitz_class_checked(model, params):
    """:func:`hurwitz_class` with the parameter checks of
    :meth:`squealjax.models.Model.check_value` in the same fused loop:
    :data:`CLASS_INVALID` where a value is non-finite or out of bounds (a
    few comparisons a parameter, instead of the caller's two passes of
    min and max over every array: ~4 ms per 2^20 points of 6 parameters)."""
    code = tier1_class(*model.entries(params))
    return jnp.where(model.in_bounds(params), code, CLASS_INVALID).astype(jnp.int8)


def hurwitz_class_1b(model, params):
    """Per-point kernel: :func:`tier1b_class` of a 2-DOF model at ``params``."""
    return tier1b_class(*model.entries(params))


#: :func:`hurwitz_class_refined`: a point tier 1b ran on and left open too
#: (decide it with the tiered indicator), where :data:`CLASS_OPEN` says tier
#: 1b has not run on it.
CLASS_OPEN_1B = 4
#: :func:`hurwitz_class_refined` batched: tier 1b runs, in the same program,
#: on at most REFINE_PICKS open points of each group of REFINE_GROUP
#: consecutive points. Tier 1 leaves ~3% of random von Wagner points open
#: (~1 a group): 1 of 32 takes ~2/3 of them for tier 1b slots of 3.1% of
#: the points (each slot ~3x a point's tier 1, whether a point fills it or
#: not); a group with more open points leaves the rest :data:`CLASS_OPEN`,
#: to the caller's second tier-1b pass (~0.9% of the points). 2 of 32 took
#: ~88% for slots of 6.25%, when that pass gathered its points after every
#: chunk had run (cache misses); since it gathers them as each chunk
#: finishes (:class:`squealjax.kernels.batching._Staged`), 1 of 32 is the
#: faster: the chunk program alone 4.09 -> 3.67 ms per 2^20 points on 2
#: devices, ``is_stable`` 2-5% (alternating in one process; von Wagner's,
#: Shin's and Popp's random points, none slower).
REFINE_GROUP = 32
REFINE_PICKS = 1


def _refined_point(model, params):
    """One point: :func:`hurwitz_class_checked`, then :func:`tier1b_class` where it is open."""
    code = hurwitz_class_checked(model, params)
    later = hurwitz_class_1b(model, params)
    return jnp.where(code == CLASS_OPEN, jnp.where(later == CLASS_OPEN, CLASS_OPEN_1B, later), code).astype(jnp.int8)


def _picked(flags, group, picks):
    """``(index, valid)``, each ``(picks * m,)`` for ``m = len(flags) / group``:
    the flat indices of the first ``picks`` True entries of each group of
    ``group`` consecutive ``flags`` (``len(flags)`` a multiple of ``group``),
    an index of the group where it has fewer (``valid`` False there).

    No prefix sum: XLA's CPU cumsum costs ~13 ns an element (~1 ms a 65536
    chunk, as much as tier 1), the ``picks`` masked minimum reductions over
    the groups ~1 ns a point each."""
    rows = flags.shape[0] // group
    flags = flags.reshape(rows, group)
    column = jnp.arange(group, dtype=jnp.int32)
    previous = jnp.full((rows, 1), -1, jnp.int32)
    chosen = []
    for _ in range(picks):
        previous = jnp.min(jnp.where(flags & (column > previous), column, group), axis=1, keepdims=True)
        chosen.append(previous)
    chosen = jnp.concatenate(chosen, axis=1)  # (rows, picks)
    index = jnp.arange(rows, dtype=jnp.int32)[:, None] * group + jnp.minimum(chosen, group - 1)
    return index.reshape(-1), (chosen < group).reshape(-1)


@functools.lru_cache(maxsize=None)
def _refined_kernel(model):
    """:func:`hurwitz_class_refined`'s custom-vmapped function of ``params`` for ``model``."""
    kernel = custom_vmap(lambda params: _refined_point(model, params))

    @kernel.def_vmap
    def batched(axis_size, in_batched, params):
        axes = {k: 0 if b else None for k, b in in_batched[0].items()}
        if not any(in_batched[0].values()):  # the same point axis_size times
            return jnp.broadcast_to(_refined_point(model, params), (axis_size,)), True
        code = jax.vmap(lambda p: hurwitz_class_checked(model, p), in_axes=(axes,))(params)
        if axis_size == 0:
            return code, True
        width = -(-axis_size // REFINE_GROUP) * REFINE_GROUP
        flags = jnp.pad(code == CLASS_OPEN, (0, width - axis_size))
        index, valid = _picked(flags, REFINE_GROUP, REFINE_PICKS)
        index = jnp.minimum(index, axis_size - 1)  # a padded group's picks: a point of the batch, not used
        sub = {k: (v[index] if axes[k] == 0 else v) for k, v in params.items()}
        later = jax.vmap(lambda p: hurwitz_class_1b(model, p), in_axes=(axes,))(sub)
        later = jnp.where(later == CLASS_OPEN, CLASS_OPEN_1B, later).astype(code.dtype)
        # where a group had fewer open points the index repeats one: dropped, not written twice
        return code.at[jnp.where(valid, index, axis_size)].set(later, mode="drop"), True

    return kernel


def hurwitz_class_refined(model, params):
    """Per-point kernel: tier 1 with the parameter checks
    (:func:`hurwitz_class_checked`) and tier 1b (:func:`tier1b_class`) on
    what it leaves open, in one program: int8 :data:`CLASS_STABLE`,
    :data:`CLASS_UNSTABLE`, :data:`CLASS_INVALID`, :data:`CLASS_OPEN_1B`
    (tier 1b ran, still open) or :data:`CLASS_OPEN` (tier 1b did not run).

    Alone, a point gets tier 1b wherever tier 1 leaves it open. Under
    ``vmap`` a custom batching rule runs tier 1 on the whole batch and tier
    1b only on up to :data:`REFINE_PICKS` open points of each group of
    :data:`REFINE_GROUP` (gathered; a group's further open points stay
    :data:`CLASS_OPEN`, for the caller's own tier-1b pass). Where tier 1b
    runs it gives the code it gives alone (each is elementwise), so every
    code but the two open ones is the same as tier 1 then tier 1b.

    Why in the program: tier 1b's points handed over by the calling thread
    cost it ~7 ms a call of 2^20 von Wagner points (finding the open points
    in each chunk, gathering six parameters at them at ~7 ns an element of
    cache misses, 8 more dispatches), CPU time the two compute threads of a
    two-core machine lose; here the gather reads a chunk still in cache.
    """
    return _refined_kernel(model)(params)


def _point_indicator(M, D, K):
    M, D, K = _inputs(M, D, K)
    a, sums, base, bal = _prepare(M, D, K)
    v1, decided1 = _tier1(a, sums, base)

    def later():
        v2, reliable = _tier2(M, D, K, a, base, bal)
        return jax.lax.cond(reliable, lambda: v2, lambda: _tier3(M, D, K, base))

    return jax.lax.cond(decided1, lambda: v1, later)


def _compact(flags, size):
    """Indices of the True entries first (in order), padded; length ``n + size``."""
    n = flags.shape[0]
    position = jnp.cumsum(flags, dtype=jnp.int32) - 1
    target = jnp.where(flags, position, n + size)
    return jnp.zeros(n + size, jnp.int32).at[target].set(jnp.arange(n, dtype=jnp.int32), mode="drop")


def _for_flagged(flags, size, fn, outputs):
    """Apply ``fn`` to the flagged entries only, ``size`` at a time.

    The flagged indices are compacted to the front (cumsum + scatter, O(n));
    a ``while_loop`` over the *count* (unbatched, so a real loop) gathers
    ``size`` of them per pass (padding repeats a flagged index), calls
    ``fn(idx) -> tuple`` and scatters its results into ``outputs``. Where
    nothing is flagged a ``lax.cond`` skips even the compaction (measured:
    17 ns a point of the fast eigenvalues' ~100, on 2048-point blocks).
    """
    n = flags.shape[0]
    if n == 0:  # an empty batch: nothing to gather (its index arrays would be empty)
        return tuple(outputs)
    count = jnp.sum(flags, dtype=jnp.int32)

    def run(outputs):
        index = _compact(flags, size)

        def body(st):
            start, outs = st
            idx = jax.lax.dynamic_slice(index, (start,), (size,))
            valid = start + jnp.arange(size) < count
            idx = jnp.where(valid, idx, idx[0])
            target = jnp.where(valid, idx, n)
            new = fn(idx)
            return start + size, tuple(o.at[target].set(v, mode="drop") for o, v in zip(outs, new))

        return jax.lax.while_loop(lambda st: st[0] < count, body, (jnp.int32(0), outputs))[1]

    return jax.lax.cond(count > 0, run, lambda outs: outs, tuple(outputs))


def _batched_indicator(M, D, K):
    """Tiered indicator over a flat batch ``(n, 2, 2)``: tier 1 everywhere, tier 2
    only on what tier 1 left open, tier 3 only on what tier 2 could not trust."""
    n = M.shape[0]
    M, D, K = _inputs(M, D, K)
    a, sums, base, bal = _prepare(M, D, K)
    value, decided = _tier1(a, sums, base)

    def tier2(idx):
        pick = lambda x: x[idx]  # noqa: E731
        v2, reliable = _tier2(pick(M), pick(D), pick(K), tuple(map(pick, a)), pick(base), pick(bal))
        return v2, ~reliable

    size = min(n, max(TIER2_BUFFER, n >> TIER2_SHIFT))
    value, open3 = _for_flagged(~decided, size, tier2, (value, jnp.zeros(n, bool)))

    def tier3(idx):
        return (_tier3(M[idx], D[idx], K[idx], base[idx]),)

    (value,) = _for_flagged(open3, min(n, FALLBACK_BUFFER), tier3, (value,))
    return value


def _broadcast_batched(axis_size, in_batched, args):
    return [x if b else jnp.broadcast_to(x, (axis_size,) + x.shape) for x, b in zip(args, in_batched)]


@custom_vmap
def _flat_indicator(M, D, K):
    # M, D, K: (n, 2, 2); reached only through the vmap rules below.
    return _batched_indicator(M, D, K)


@_flat_indicator.def_vmap
def _flat_indicator_vmap(axis_size, in_batched, M, D, K):
    M, D, K = _broadcast_batched(axis_size, in_batched, (M, D, K))
    n = M.shape[1]
    flat = [X.reshape((axis_size * n, 2, 2)) for X in (M, D, K)]
    return _flat_indicator(*flat).reshape(axis_size, n), True


@custom_vmap
def hurwitz_indicator_matrices(M, D, K):
    """:func:`hurwitz_indicator` from one point's ``M, D, K`` (each ``(2, 2)``).

    Per point the tiers are chained with ``lax.cond``; under ``vmap`` (any
    nesting) a custom batching rule runs the gathered, batched version.
    """
    return _point_indicator(M, D, K)


@hurwitz_indicator_matrices.def_vmap
def _indicator_vmap(axis_size, in_batched, M, D, K):
    M, D, K = _broadcast_batched(axis_size, in_batched, (M, D, K))
    return _flat_indicator(M, D, K), True


def hurwitz_indicator(model, params):
    """Fast stability indicator of a 2-DOF model at one point: > 0 iff unstable.

    Classifies like :func:`squealjax.kernels.pointwise.eigenvalue_indicator`
    (see the module docstring for the tiers and where they may differ). The
    value is dimensionless, not a growth rate.

    Args:
        model: a Model with ``ndof == 2``.
        params: the point's parameters, scalars.

    Returns:
        float64 scalar.
    """
    M, D, K = model.build(params)
    return hurwitz_indicator_matrices(M, D, K)


def onset_frequency(M, D, K):
    """Flutter frequency (Hz) of a point on (or near) a Hopf stability boundary.

    On the boundary a pair ``s +- i w`` crosses ``Re(lambda) = s`` (``s`` the
    base tolerance, i.e. practically the imaginary axis); the shifted quartic
    then has the roots ``+-i w`` and the imaginary part of ``c(i w) = 0`` gives
    ``w^2 = c1 / c3``. Undamped points need no special case: there
    ``c1 / c3 = a2 / (2 a4) + s^2``, the double ``w^2`` at coalescence. Away
    from a boundary this is only an estimate; NaN where ``c1 / c3 < 0``.

    Args:
        M, D, K: float64 arrays ``(..., 2, 2)`` (e.g. ``model.build(params)``).

    Returns:
        float64 ``sqrt(c1 / c3) / (2 pi)``.
    """
    M, D, K = (jnp.asarray(X, dtype=jnp.float64) for X in (M, D, K))
    a, _ = _coefficients_and_sums(M, D, K)
    base, _ = _tolerances(M, D, K, a[0])
    _, c3, _, c1, _ = _taylor_shift(a, base)
    w2 = _div(c1, c3)
    return jnp.where((w2 >= 0) & (c3 != 0), jnp.sqrt(jnp.abs(w2)), jnp.nan) / (2 * jnp.pi)
