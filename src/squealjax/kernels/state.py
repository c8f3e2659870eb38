"""State matrix, eigenvalues and the least-stable eigenvalue (any number of DOF).

Pure array functions: no I/O, no Python branching on values, no raising.
Batch dimensions lead; matrix dimensions trail.
"""

from __future__ import annotations

import jax.numpy as jnp

#: Multiple of ``eps * ||A||`` below which a positive ``max Re(lambda)`` is
#: taken as rounding noise of a marginally stable (undamped) system.
#: Backward-stable eigensolvers (LAPACK ``geev``) return eigenvalues of
#: ``A + E`` with ``||E|| ~ p(n) eps ||A||``; for well-separated eigenvalues of an
#: undamped system the spurious real parts are of that size (measured: below
#: ``4 eps ||A||`` on 10^5 random Hoffmann points). 1000 leaves a wide margin
#: there, yet for von Wagner's model (``||A|| ~ 1e8``) the tolerance is
#: ``~3e-5 1/s``, which moves the damped flutter boundary by ~1e-11 relative
#: (tests pin both).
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
    minv_k = jnp.linalg.solve(M, K)
    minv_d = jnp.linalg.solve(M, D)
    zeros = jnp.zeros(batch + (n, n), dtype=minv_k.dtype)
    eye = jnp.broadcast_to(jnp.eye(n, dtype=minv_k.dtype), batch + (n, n))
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


def stability_tolerance(A: jnp.ndarray) -> jnp.ndarray:
    """Absolute tolerance on ``max Re(lambda)`` (1/s), shape ``A.shape[:-2]``.

    ``STABILITY_TOLERANCE_FACTOR * eps * ||A||_inf``: the rounding level of a
    backward-stable eigensolver. See :data:`STABILITY_TOLERANCE_FACTOR`.
    """
    norm = jnp.max(jnp.sum(jnp.abs(A), axis=-1), axis=-1)
    return STABILITY_TOLERANCE_FACTOR * _EPS * norm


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
    """``max Re(lambda) - tolerance``: positive exactly where ``A`` is classified unstable."""
    growth, _, _ = least_stable(jnp.linalg.eigvals(A))
    return growth - stability_tolerance(A)
