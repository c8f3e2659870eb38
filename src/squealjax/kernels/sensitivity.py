"""Derivatives of the critical value with respect to any parameters.

At a crossing ``c`` the crossing eigenvalue's real part ``g(over, p)``
vanishes, so by the implicit function theorem

    d c / d p = - (d g / d p) / (d g / d over).

Both derivatives come from first-order eigenvalue perturbation,
``d lambda = y^H (dA) x / (y^H x)`` (``x``, ``y``: right and left
eigenvectors), with ``dA`` the exact derivative of the state matrix by
forward-mode autodiff: no finite differences anywhere.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from squealjax.kernels import quartic, state
from squealjax.kernels.critical import Status, critical_point
from squealjax.kernels.lapack_order import after
from squealjax.kernels.pointwise import Indicator, Params
from squealjax.models import Model


def eigenvalue_derivatives(A: jnp.ndarray, dAs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(lambda_k, d lambda_k)`` of the least-stable eigenvalue (upper member
    of its pair) of ``A`` along each direction in ``dAs`` (shape ``(q, m, m)``)."""
    lam, left, right = jax.lax.linalg.eig(A, compute_left_eigenvectors=True, compute_right_eigenvectors=True)
    k = jnp.argmax(jnp.where(lam.imag >= 0, lam.real, -jnp.inf))
    x, y = right[:, k], left[:, k]
    norm = jnp.vdot(y, x)
    d = jax.vmap(lambda dA: jnp.vdot(y, dA.astype(lam.dtype) @ x) / norm)(dAs)
    return lam[k], d


def sensitivity_point(
    model: Model,
    indicator: Indicator,
    over: str,
    scan: jnp.ndarray,
    log_spacing: bool,
    steps: int,
    wrt: tuple[str, ...],
    params: Params,
):
    """``(critical, status, derivatives)`` at one point; ``derivatives`` has
    shape ``(len(wrt),)``: ``d critical / d wrt[i]`` (NaN unless a crossing
    was found)."""
    # one copy of the tiered indicator (~5 s less compiling, 1.3x its run time; see critical_point)
    value, status, _ = critical_point(model, indicator, over, scan, log_spacing, steps, params,
                                      one_loop=indicator is quartic.hurwitz_indicator)
    crossing = status == Status.CROSSING
    c = jnp.where(crossing, value, scan[0])
    names = (over,) + tuple(wrt)
    # LAPACK calls in a chain (squealjax.kernels.lapack_order): the
    # parameters after the search (M may not depend on `over`, so its LU
    # would otherwise run beside the search's), the state matrix and its
    # derivatives from one solve, then the eigenproblem
    later = after(params, c)
    base = jnp.stack([c] + [later[p] for p in wrt])

    def matrices(v):
        return model.build({**later, **{n: v[i] for i, n in enumerate(names)}})

    (M, D, K), tangent = jax.linearize(matrices, base)
    dMs, dDs, dKs = jax.vmap(tangent)(jnp.eye(len(names), dtype=base.dtype))
    A, dAs = state.state_matrix_tangents(M, D, K, dMs, dDs, dKs)
    _, dlam = eigenvalue_derivatives(A, dAs)
    g = dlam.real
    derivatives = -g[1:] / g[0]
    return value, status, jnp.where(crossing, derivatives, jnp.nan)
