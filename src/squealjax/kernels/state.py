"""State matrix, eigenvalues and the least-stable eigenvalue (any number of DOF).

Pure array functions: no I/O, no Python branching on values, no raising.
Batch dimensions lead; matrix dimensions trail.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: Multiple of the rounding level below which a positive ``Re(lambda)`` is taken
#: as rounding noise of a marginally stable (undamped) system.
#: Backward-stable eigensolvers (LAPACK ``geev``) return eigenvalues of
#: ``B + E`` with ``||E|| ~ p(n) eps ||B||``, ``B`` the balanced state matrix
#: (:func:`_balanced`), so eigenvalue ``i`` is off by about ``kappa_i eps ||B||``
#: (``kappa_i`` its condition number). The tolerance on ``Re(lambda_i)`` is
#: ``1000 kappa_i eps ||B||`` (:func:`stability_margin`). Measured: spurious
#: real parts of undamped Hoffmann points below 3 eps ||B|| up to 0.98 mu_crit,
#: and the tolerance keeps Hoffmann's critical mu within 1e-10 of its closed
#: form; for von Wagner's model (``||B|| ~ 1.1e4`` while ``||A||_inf ~ 1.2e8``,
#: ``kappa ~ 1``) it is ``~2.4e-9 1/s`` and moves the damped flutter boundary by
#: tol / (d max Re / d Omega): ~3e-9 relative at the paper's defaults, up to
#: ~1e-7 where max Re(lambda) crosses zero slowly (tests pin both). The
#: unbalanced ``1000 eps ||A||_inf`` would be ~2.6e-5 1/s there and move the
#: critical speed by ~3e-5 relative (the rule before this change); without
#: ``kappa_i`` the balanced tolerance would misplace Hoffmann's coalescence by
#: ~2e-7 relative.
STABILITY_TOLERANCE_FACTOR = 1000.0

_EPS = float(jnp.finfo(jnp.float64).eps)


def state_matrix(M: jnp.ndarray, D: jnp.ndarray, K: jnp.ndarray) -> jnp.ndarray:
    """First-order form ``x' = A x`` of ``M q'' + D q' + K q = 0``, ``x = (q, q')``.

    Args:
        M, D, K: float64 arrays of shape ``(..., n, n)``.

    Returns:
        ``A = [[0, I], [-M^-1 K, -M^-1 D]]``, float64, shape ``(..., 2n, 2n)``.
    """
    n = M.shape[-1]
    batch = jnp.broadcast_shapes(M.shape[:-2], D.shape[:-2], K.shape[:-2])
    M, D, K = (jnp.broadcast_to(X, batch + (n, n)) for X in (M, D, K))
    # One solve for both: two would be two independent chains of LAPACK
    # calls in one program, which can deadlock (squealjax.kernels.lapack_order).
    minv = jnp.linalg.solve(M, jnp.concatenate([K, D], axis=-1))
    return _assemble(minv[..., :n], minv[..., n:], identity=True)


def state_matrix_tangents(M, D, K, dM, dD, dK) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The state matrix and its derivatives along ``q`` directions, from one solve.

    Args:
        M, D, K: float64, shape ``(n, n)`` (one point; vmap for more).
        dM, dD, dK: their derivatives along each direction, shape ``(q, n, n)``.

    Returns:
        ``(A, dA)``: :func:`state_matrix`, shape ``(2n, 2n)``, and its
        derivatives, shape ``(q, 2n, 2n)``, from ``d(M^-1 B) = M^-1 dB -
        (M^-1 dM)(M^-1 B)``. One LAPACK solve with every right-hand side,
        where ``jax.jvp`` through :func:`state_matrix` solves for the
        tangents apart from the values (independent LAPACK calls where ``M``
        does not depend on the direction: see squealjax.kernels.lapack_order).
    """
    n, q = M.shape[-1], dM.shape[0]

    def columns(X):  # (q, n, n) -> (n, q n): the q blocks side by side
        return jnp.moveaxis(X, 0, -2).reshape(n, q * n)

    def blocks(Y):  # (n, q n) -> (q, n, n)
        return jnp.moveaxis(Y.reshape(n, q, n), -2, 0)

    rhs = jnp.concatenate([K, D, columns(dK), columns(dD), columns(dM)], axis=-1)
    X = jnp.linalg.solve(M, rhs)
    minv_k, minv_d = X[:, :n], X[:, n : 2 * n]
    s_dk, s_dd, s_dm = (blocks(X[:, 2 * n + j * q * n : 2 * n + (j + 1) * q * n]) for j in range(3))
    d_minv_k = s_dk - s_dm @ minv_k
    d_minv_d = s_dd - s_dm @ minv_d
    return _assemble(minv_k, minv_d, identity=True), _assemble(d_minv_k, d_minv_d, identity=False)


def _assemble(minv_k: jnp.ndarray, minv_d: jnp.ndarray, identity: bool) -> jnp.ndarray:
    """``[[0, I], [-minv_k, -minv_d]]`` (``I`` zero unless ``identity``), shape ``(..., 2n, 2n)``."""
    n = minv_k.shape[-1]
    zeros = jnp.zeros(minv_k.shape, dtype=minv_k.dtype)
    eye = jnp.broadcast_to(jnp.eye(n, dtype=minv_k.dtype), minv_k.shape) if identity else zeros
    top = jnp.concatenate([zeros, eye], axis=-1)
    bottom = jnp.concatenate([-minv_k, -minv_d], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)


def eigenvalues(A: jnp.ndarray) -> jnp.ndarray:
    """Eigenvalues of ``A`` (shape ``(..., m, m)``) as complex128, shape ``(..., m)``,
    sorted by decreasing real part (ties: by increasing imaginary part).
    CPU only: XLA has no non-symmetric eigensolver on GPUs."""
    lam = jnp.linalg.eigvals(A)
    order = jnp.lexsort((lam.imag, -lam.real), axis=-1)
    return jnp.take_along_axis(lam, order, axis=-1)


def _balanced(A: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(B, ||B||_inf)`` with ``B = S^-1 A S``, ``S = diag(I, s I)``,
    ``s = sqrt(||A21||_inf / ||A12||_inf)``: the state matrix with its two
    off-diagonal blocks balanced (same eigenvalues; for a state matrix
    ``A12 = I``, ``A21 = -M^-1 K``, so ``s`` is about the highest natural frequency)."""
    n = A.shape[-1] // 2
    n12 = jnp.max(jnp.sum(jnp.abs(A[..., :n, n:]), axis=-1), axis=-1)
    n21 = jnp.max(jnp.sum(jnp.abs(A[..., n:, :n]), axis=-1), axis=-1)
    ok = (n12 > 0) & (n21 > 0)
    s = jnp.where(ok, jnp.sqrt(jnp.where(ok, n21, 1.0) / jnp.where(ok, n12, 1.0)), 1.0)[..., None, None]
    top = jnp.concatenate([A[..., :n, :n], A[..., :n, n:] * s], axis=-1)
    bottom = jnp.concatenate([A[..., n:, :n] / s, A[..., n:, n:]], axis=-1)
    B = jnp.concatenate([top, bottom], axis=-2)
    return B, jnp.max(jnp.sum(jnp.abs(B), axis=-1), axis=-1)


def stability_tolerance(A: jnp.ndarray) -> jnp.ndarray:
    """Base absolute tolerance on ``Re(lambda)`` (1/s) for a state matrix ``A``
    (shape ``(..., 2n, 2n)``); result of shape ``A.shape[:-2]``.

    ``STABILITY_TOLERANCE_FACTOR * eps * ||B||_inf``, ``B`` the balanced state
    matrix (see :func:`_balanced`): the rounding level of a backward-stable
    eigensolver for a well-conditioned eigenvalue. :func:`stability_margin`
    multiplies it by each eigenvalue's condition number. See
    :data:`STABILITY_TOLERANCE_FACTOR`.
    """
    return STABILITY_TOLERANCE_FACTOR * _EPS * _balanced(A)[1]


def least_stable(lam: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The eigenvalue with the largest real part, described three ways.

    Args:
        lam: complex eigenvalues, shape ``(..., m)``.

    Returns:
        ``(growth_rate, frequency, damping_ratio)``, float64, shape ``(...)``:
        ``max Re(lambda)`` in 1/s; ``|Im(lambda)| / (2 pi)`` of that eigenvalue in
        Hz; ``-Re(lambda) / |lambda|`` (negative when growing; NaN for
        ``lambda = 0``).
    """
    # Conjugate pairs share their real part, and |Im|, |lambda| are the same for
    # both members, so which member argmax picks does not matter.
    idx = jnp.argmax(lam.real, axis=-1)
    top = jnp.take_along_axis(lam, idx[..., None], axis=-1)[..., 0]
    growth = top.real
    frequency = jnp.abs(top.imag) / (2 * jnp.pi)
    modulus = jnp.abs(top)
    damping = jnp.where(modulus > 0, -growth / jnp.where(modulus > 0, modulus, 1.0), jnp.nan)
    return growth, frequency, damping


def stability_margin(A: jnp.ndarray) -> jnp.ndarray:
    """``max_i (Re(lambda_i) - tol_i)``: positive exactly where ``A`` is classified unstable.

    ``tol_i = stability_tolerance(A) * kappa_i``, capped at
    ``stability_tolerance(A) / sqrt(eps)``, where ``kappa_i = ||y_i|| ||x_i|| /
    |y_i^H x_i|`` is the condition number of eigenvalue ``i`` of the balanced
    state matrix (``x_i``, ``y_i`` its right and left eigenvectors): the
    first-order bound on that eigenvalue's rounding error. Near a coalescence
    of an undamped system (Hoffmann's flutter boundary) ``kappa_i`` grows like
    ``1/sqrt(distance)`` exactly as the spurious real parts do, so marginally
    stable points stay stable up to the boundary; for well-separated
    eigenvalues ``kappa_i ~ 1`` and the tolerance stays at the rounding level.
    The cap is the rounding level of a double (defective) eigenvalue, so any
    growth rate above it is always reported.
    """
    B, norm = _balanced(A)
    lam, left, right = jax.lax.linalg.eig(B, compute_left_eigenvectors=True, compute_right_eigenvectors=True)
    overlap = jnp.abs(jnp.sum(jnp.conj(left) * right, axis=-2))
    lengths = jnp.linalg.norm(left, axis=-2) * jnp.linalg.norm(right, axis=-2)
    base = (STABILITY_TOLERANCE_FACTOR * _EPS * norm)[..., None]
    cap = base / jnp.sqrt(_EPS)
    tol = jnp.minimum(base * lengths / jnp.where(overlap > 0, overlap, 1.0), cap)
    tol = jnp.where(overlap > 0, tol, cap)
    return jnp.max(lam.real - tol, axis=-1)
