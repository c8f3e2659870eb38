"""Per-point kernels: a model and one point's scalar parameters in, scalars out.

These are written for a single point and batched with ``jax.vmap`` by
:mod:`squealjax.kernels.batching`, so user models may be written with scalar
arithmetic. A *stability indicator* is any function ``(model, params) ->
float64 scalar`` that is positive exactly where the point is classified
unstable; :func:`eigenvalue_indicator` is the reference one, and faster
indicators (the throughput issue's Hurwitz test) plug into
:mod:`squealjax.kernels.critical` the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import jax.numpy as jnp

from squealjax.kernels import state
from squealjax.models import Model

Params = Mapping[str, jnp.ndarray]
Indicator = Callable[[Model, Params], jnp.ndarray]


def state_matrix(model: Model, params: Params) -> jnp.ndarray:
    """The ``2n x 2n`` state matrix of ``model`` at one point."""
    return state.state_matrix(*model.build(params))


def eigenvalues(model: Model, params: Params) -> jnp.ndarray:
    """All ``2n`` eigenvalues (complex128), by decreasing real part."""
    return state.eigenvalues(state_matrix(model, params))


def least_stable(model: Model, params: Params) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """``(growth_rate [1/s], frequency [Hz], damping_ratio [-])`` of the least-stable eigenvalue."""
    return state.least_stable(state.eigenvalues(state_matrix(model, params)))


def eigenvalue_indicator(model: Model, params: Params) -> jnp.ndarray:
    """``max Re(lambda) - tolerance`` from the reference eigenvalues: > 0 iff unstable."""
    return state.stability_margin(state_matrix(model, params))
