"""Eigenvalues of a two-DOF model with two complex-conjugate pairs, the fast way.

A lightly damped or fluttering brake has two eigenvalue pairs ``z, conj(z),
w, conj(w)``. Their *across* pairing ``(x - z)(x - w) = x^2 + alpha x + beta``
and its conjugate factor the characteristic quartic (monic, coefficients
``A, B, C, D``) with ``Re alpha = A / 2`` and ``Re beta = y / 2``, ``y`` the
resolvent cubic's root of that pairing: the smallest of its three real
roots, which stays simple when the two modes nearly coincide
(the natural pairing's does not; see :func:`squealjax.kernels.quartic.quartic_roots`).
Then ``(Im alpha)^2 = B - y - A^2 / 4`` (a sum of squares of the modes'
frequencies, no cancellation), ``Im beta`` follows from ``C``, the two roots
of the complex quadratic give ``z`` and ``w``, and one Newton step on
``det(lambda^2 M + lambda D + K)`` evaluated from the matrices (as in
:func:`squealjax.kernels.quartic.quartic_roots` with ``refine=True``) makes
each as accurate as LAPACK's. The conjugates are exact conjugates, so each
pair costs one refinement instead of two.

Trust. A point is taken from this path only where every step is in its
regime: the resolvent has three real roots, ``(Im alpha)^2 > 0``, and for
both refined roots the Newton step is below a quarter of the distance
``g`` to the nearest other root and its quadratic truncation estimate
``3 |step|^2 / g`` (the step's own error, ``|p''/2p'| <= 3/g``) is below
``eps * rho``, ``rho`` the largest root modulus. Elsewhere (real roots,
overdamped modes, a singular K, coalescing pairs, a failed closed form) the
point takes :func:`squealjax.kernels.quartic.quartic_roots` with the
refinement, the general real factorisation, whose one Newton step is
checked in turn (:func:`_general_or_reference`: LAPACK's roots where it has
not converged to :data:`TRUSTED_ERROR`). Measured on random points of
the built-in models (``tests/test_pair_roots.py``): this path takes all
of von Wagner's, Shin's, Hoffmann's and Popp's, 99% of Popp's with
preload, and 87-99.9% over much wider ranges (overdamped and real roots
decline).

Speed. Every intermediate that several later values use is staged
(:func:`squealjax.kernels.quartic._stage`), except the matrices themselves:
a model's builder is cheaper to recompute in each consumer than its 12
entries are to stage (a division each). Measured on one core, in cache:
170 ns a point unstaged, 92 staged, 79 with the matrices left unstaged,
against 345 for ``quartic_roots`` with the refinement. Under ``vmap`` a
custom batching rule runs the fast path over the batch and the general one
only on the points it leaves, like the tiered indicator
(:func:`squealjax.kernels.quartic._for_flagged`): one program, for callers
that compose :func:`eigenvalues` into kernels of their own.

Two programs. The public API (``squealjax.eigenvalues``, ``least_stable``)
runs :func:`fast_eigenvalues` everywhere and :func:`general_eigenvalues`,
a program of its own, only on the points the first declines, so a call
that declines none (every random point of von Wagner's model) never
compiles the general path: that was two thirds of the one program's
compile time (40 von Wagner points: 3.7 s against 1.0 s for the fast pass
alone, measured on a 2-vCPU AMD EPYC).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from squealjax.kernels import quartic, state
from squealjax.kernels.quartic import _cabs2, _div, _one, _stage

__all__ = [
    "FALLBACK_BUFFER", "NEWTON_STEPS_CUBIC", "TRUSTED_ERROR", "eigenvalues", "eigenvalues_matrices", "fast_eigenvalues",
    "fast_least_stable", "general_eigenvalues", "general_least_stable", "least_stable", "pair_roots",
]

#: Newton steps for the resolvent's smallest root from a lower bound, where
#: it converges monotonically (see :func:`_resolvent_root`); one more step on
#: the undepressed cubic follows.
NEWTON_STEPS_CUBIC = 6
#: Points the general path handles per pass of its loop (it gathers them).
FALLBACK_BUFFER = 64
_EPS2 = float(jnp.finfo(jnp.float64).eps) ** 2
#: The general path's roots are trusted where each refined root's error
#: estimate (the Newton step's quadratic truncation, and its rounding bound)
#: is at most this fraction of the largest root's modulus: the eigenvalues'
#: accuracy is 1e-10 of it, with a margin of 10; elsewhere LAPACK's are taken.
TRUSTED_ERROR = 1e-11


def _resolvent_root(e2, e1, e0, d, one):
    """The smallest root of ``y^3 + e2 y^2 + e1 y + e0`` where all three are
    real, and whether they are (three real roots: ``disc <= 0``). For two
    pairs ``z, w`` (upper half plane) the roots are ``2 Re(z w) <= 2 Re(z
    conj(w)) <= |z|^2 + |w|^2``: the smallest is always the across pairing,
    ``4 Im z Im w`` from the next. (The best-isolated root, which the general
    factorisation takes, is the natural pairing's once the two frequencies
    differ by more than ``3 + 2 sqrt(2)``: this path then declined every such
    point, found in review.) Newton converges to it monotonically from any
    lower bound (the cubic is concave left of its mean root): the larger of
    ``-2r`` (depressed) and ``-2 sqrt(d)`` (``2 Re(z w) >= -2 |z w|``, ``d``
    the quartic's monic constant ``|z w|^2``), the latter within ``~(Re/Im)^2``
    of the root for lightly damped modes. From ``-2r`` alone, modes 100x apart
    needed more than the 6 steps."""
    shift = e2 / 3.0
    P = e1 - e2 * shift
    Q = (2.0 * e2 * e2 * e2) / 27.0 - e2 * e1 / 3.0 + e0
    p3 = P / 3.0
    disc = 0.25 * Q * Q + p3 * p3 * p3
    P, Q, p3, disc, shift = _stage((P, Q, p3, disc, shift), one)
    r = jnp.sqrt(jnp.maximum(-p3, 0.0))
    t = jnp.maximum(-2.0 * r, shift - 2.0 * jnp.sqrt(jnp.maximum(d, 0.0)))
    for _ in range(NEWTON_STEPS_CUBIC):
        t = t - _div((t * t + P) * t + Q, 3.0 * t * t + P)
    y = t - shift
    y = y - _div(((y + e2) * y + e1) * y + e0, (3.0 * y + 2.0 * e2) * y + e1)
    return _stage(y, one), disc <= 0


def pair_roots(M, D, K):
    """The two roots ``z, w`` (as ``(re, im)`` pairs) whose conjugates are the
    other two, for 2 x 2 ``M, D, K`` (arrays ``(..., 2, 2)``, float64), and
    the bool ``ok`` where they are trusted (see the module docstring).
    Elementwise: no per-point branches."""
    M, D, K = (jnp.asarray(X, dtype=jnp.float64) for X in (M, D, K))
    a, _ = quartic._coefficients_and_sums(M, D, K)
    one = _one(a[0])
    inv = 1.0 / a[0]
    A, B, C, Dm = _stage((a[1] * inv, a[2] * inv, a[3] * inv, a[4] * inv), one)
    y, three_real = _resolvent_root(-B, A * C - 4.0 * Dm, 4.0 * B * Dm - A * A * Dm - C * C, Dm, one)
    ha, hy = 0.5 * A, 0.5 * y
    v2 = B - y - ha * ha  # (Im alpha)^2
    v = jnp.sqrt(jnp.maximum(v2, 0.0))
    t = _div(0.5 * (C - A * hy), v)  # Im beta, from C = 2 Re(alpha conj(beta))
    z = quartic._complex_factor_roots(ha, v, hy, t)
    zr, zi, wr, wi = _stage(z, one)
    rho2 = jnp.maximum(zr * zr + zi * zi, wr * wr + wi * wi)
    across = jnp.minimum((zr - wr) ** 2 + (zi - wi) ** 2, (zr - wr) ** 2 + (zi + wi) ** 2)
    ok = three_real & (v2 > 0)
    refined = []
    for (lr, li), gap2 in (((zr, zi), jnp.minimum(across, 4.0 * zi * zi)), ((wr, wi), jnp.minimum(across, 4.0 * wi * wi))):
        det, deriv, _ = quartic._det_and_derivative((lr, li), M, D, K)
        det, deriv = _stage((det, deriv), one)
        inv_n2 = _div(1.0, _cabs2(deriv))
        sr = (det[0] * deriv[0] + det[1] * deriv[1]) * inv_n2
        si = (det[1] * deriv[0] - det[0] * deriv[1]) * inv_n2
        s2 = sr * sr + si * si
        ok = ok & (inv_n2 > 0) & (16.0 * s2 < gap2) & (9.0 * s2 * s2 <= _EPS2 * rho2 * gap2)
        refined.append((lr - sr, li - si))
    return refined[0], refined[1], ok


def _sorted(z, w):
    """complex128 ``(..., 4)`` of ``z, conj(z), w, conj(w)`` in the reference's
    order (decreasing real part, ties by increasing imaginary part): a pair's
    members share their real part, so one comparison orders the pairs, and
    only equal real parts need the imaginary parts sorted (a fifth of the
    operations of :func:`squealjax.kernels.quartic._sort4`)."""
    za, wa = jnp.abs(z[1]), jnp.abs(w[1])
    z_first = z[0] > w[0]
    tie = z[0] == w[0]
    r1, i1 = jnp.where(z_first, z[0], w[0]), jnp.where(z_first, za, wa)
    r2, i2 = jnp.where(z_first, w[0], z[0]), jnp.where(z_first, wa, za)
    hi, lo = jnp.maximum(za, wa), jnp.minimum(za, wa)
    re = (r1, r1, r2, r2)
    im = (jnp.where(tie, -hi, -i1), jnp.where(tie, -lo, i1), jnp.where(tie, lo, -i2), jnp.where(tie, hi, i2))
    return jnp.stack([jax.lax.complex(r, i) for r, i in zip(re, im)], axis=-1)


def _general(M, D, K):
    return quartic.quartic_roots(M, D, K, refine=True)


def _general_or_reference(M, D, K):
    """:func:`squealjax.kernels.quartic.quartic_roots` with the refinement,
    and LAPACK's eigenvalues of the state matrix where that one Newton step
    has not converged: a root's step's quadratic-truncation estimate
    ``3 |step|^2 / g`` (``g`` its distance to the nearest other root), or its
    rounding bound, above :data:`TRUSTED_ERROR` of the largest root, or a
    value that is not finite (overflowing coefficients). Measured at von
    Wagner points with every parameter at its default times 10^U(-4, 4): 47
    of 10^5 points' general-path roots were off by 1e-10 to 1.7e-8 of the
    largest (two pairs of nearly equal frequency, whose quartic factors badly
    while the balanced state matrix separates them to 4.5e-15). Under
    ``vmap`` both run on every point of this pass, which takes only the
    points the fast path declines; it calls LAPACK, so it is not spread
    over devices."""
    M, D, K = quartic._inputs(M, D, K, tie=True)
    a, _ = quartic._coefficients_and_sums(M, D, K)
    re0, im0, _ = quartic._roots_unsorted(a)
    re, im, errs = quartic._refine(re0, im0, M, D, K, _one(a[0]))
    rho2 = None
    for r, i in zip(re, im):
        m2 = r * r + i * i
        rho2 = m2 if rho2 is None else jnp.maximum(rho2, m2)
    ok = rho2 > 0
    for k, gap2 in enumerate(quartic._gaps2(re0, im0)):  # the gaps _refine stepped within
        s2 = (re[k] - re0[k]) ** 2 + (im[k] - im0[k]) ** 2
        ok = (ok & jnp.isfinite(re[k]) & jnp.isfinite(im[k])
              & (9.0 * s2 * s2 <= TRUSTED_ERROR * TRUSTED_ERROR * rho2 * gap2)
              & (errs[k] * errs[k] <= TRUSTED_ERROR * TRUSTED_ERROR * rho2))
    re, im = quartic._sort4(re, im)
    roots = jnp.stack([jax.lax.complex(r, i) for r, i in zip(re, im)], axis=-1)
    reference = state.eigenvalues(state.state_matrix(M, D, K))
    return jnp.where(ok[..., None], roots, reference)


def _batched(M, D, K):
    """Flat batch ``(n, 2, 2)``: the fast path everywhere, the general one
    only where it is not trusted."""
    n = M.shape[0]
    z, w, ok = pair_roots(M, D, K)
    lam = _sorted(z, w)

    def general(idx):
        return (_general(M[idx], D[idx], K[idx]),)

    (lam,) = quartic._for_flagged(~ok, min(n, FALLBACK_BUFFER), general, (lam,))
    return lam


@custom_vmap
def _flat(M, D, K):
    # M, D, K: (n, 2, 2); reached only through the vmap rules.
    return _batched(M, D, K)


@_flat.def_vmap
def _flat_vmap(axis_size, in_batched, M, D, K):
    M, D, K = quartic._broadcast_batched(axis_size, in_batched, (M, D, K))
    n = M.shape[1]
    flat = [X.reshape((axis_size * n, 2, 2)) for X in (M, D, K)]
    return _flat(*flat).reshape(axis_size, n, 4), True


@custom_vmap
def eigenvalues_matrices(M, D, K):
    """The four eigenvalues of one point's ``M, D, K`` (each ``(2, 2)``),
    complex128 ``(4,)`` sorted like :func:`squealjax.kernels.state.eigenvalues`.

    :func:`pair_roots` where it is trusted, else
    :func:`squealjax.kernels.quartic.quartic_roots` with the refinement
    (a ``lax.cond`` per point; under ``vmap``, any nesting, a batching rule
    runs the general path only on the points that need it).
    """
    z, w, ok = pair_roots(M, D, K)
    return jax.lax.cond(ok, lambda: _sorted(z, w), lambda: _general(M, D, K))


@eigenvalues_matrices.def_vmap
def _eigenvalues_vmap(axis_size, in_batched, M, D, K):
    M, D, K = quartic._broadcast_batched(axis_size, in_batched, (M, D, K))
    return _flat(M, D, K), True


def eigenvalues(model, params):
    """Per-point kernel: the four eigenvalues of a 2-DOF model (1/s), complex128
    ``(4,)``, as accurate as LAPACK's (see :func:`eigenvalues_matrices`)."""
    return eigenvalues_matrices(*model.build(params))


def least_stable(model, params):
    """Per-point kernel: ``(growth_rate, frequency, damping_ratio)`` from :func:`eigenvalues`."""
    return state.least_stable(eigenvalues(model, params))


# The public API's two passes (see the module docstring). Of one program's
# backend compile (40 points of von Wagner's: 2.45 s), quartic_roots with
# the refinement alone takes 1.57 s and pair_roots 0.50 s; random points of
# the built-in models need the general path for ~1% of Popp's with preload
# at most, and for none of the others'.
def fast_eigenvalues(model, params):
    """Per-point kernel, the API's first pass: :func:`pair_roots`'s four
    eigenvalues (complex128 ``(4,)``, sorted like :func:`eigenvalues`) and
    the bool ``ok`` where they are trusted; where it is False the values are
    meaningless and :func:`general_eigenvalues` gives the point's."""
    z, w, ok = pair_roots(*model.build(params))
    return _sorted(z, w), ok


def general_eigenvalues(model, params):
    """Per-point kernel, the API's second pass: the four eigenvalues by
    :func:`squealjax.kernels.quartic.quartic_roots` with the refinement
    (what :func:`eigenvalues` takes where :func:`pair_roots` declines), and
    LAPACK's where its Newton step has not converged
    (:func:`_general_or_reference`)."""
    return _general_or_reference(*model.build(params))


def fast_least_stable(model, params):
    """:func:`fast_eigenvalues`' least-stable eigenvalue
    (:func:`squealjax.kernels.state.least_stable`) and ``ok``."""
    lam, ok = fast_eigenvalues(model, params)
    return state.least_stable(lam), ok


def general_least_stable(model, params):
    """:func:`general_eigenvalues`' least-stable eigenvalue."""
    return state.least_stable(general_eigenvalues(model, params))

