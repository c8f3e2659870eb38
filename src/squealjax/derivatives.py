"""Sensitivities of the critical value: ``d critical / d p`` for any parameters.

See :mod:`squealjax.kernels.sensitivity` for the method (implicit function
theorem on the crossing eigenvalue's real part, JAX autodiff).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from squealjax._precision import float64
from squealjax.analysis import DEFAULT_OPTIONS, Options, check_range
from squealjax.errors import ParameterError
from squealjax.kernels import batching
from squealjax.kernels.sensitivity import sensitivity_point
from squealjax.models import Model
from squealjax.models import model as lookup_model


@dataclass(frozen=True)
class Sensitivity:
    """Critical values and their derivatives (arrays of the points' shape).

    Attributes:
        critical, status: as :class:`~squealjax.CriticalResult`.
        derivatives: ``{p: d critical / d p}``, unit of ``over`` per unit of
            ``p``; NaN where the status is not CROSSING (no crossing, so no
            derivative).
    """

    critical: np.ndarray
    status: np.ndarray
    derivatives: dict[str, np.ndarray]
    over: str


def _point(model, indicator, over, scan, log_spacing, steps, wrt, params):
    return sensitivity_point(model, indicator, over, jnp.asarray(scan), log_spacing, steps, wrt, params)


def sensitivity_with(
    options: Options, model: str | Model, over: str, lo: float, hi: float, wrt: Sequence[str], params: dict
) -> Sensitivity:
    """:func:`sensitivity` with explicit :class:`~squealjax.Options`."""
    mdl = lookup_model(model)
    lo, hi = check_range(mdl, over, lo, hi)
    if isinstance(wrt, str):
        wrt = [wrt]
    wrt = tuple(wrt)
    if not wrt:
        raise ParameterError("wrt is empty: name at least one parameter to differentiate with respect to")
    for name in wrt:
        mdl.parameter(name)
        if name == over:
            raise ParameterError(f"wrt cannot contain {over!r}, the parameter searched over")
    if len(set(wrt)) != len(wrt):
        raise ParameterError(f"wrt lists a parameter twice: {list(wrt)}")
    if over in params:
        raise ParameterError(
            f"{over!r} is searched over (over={over!r}), so it cannot also be given as a parameter; remove it"
        )
    values, shape = mdl.resolve(params, exclude=(over,))
    # A dependent default (Phi = 2*Theta) that is differentiated is held at its value.
    with float64():
        for name in wrt:
            if name not in values:
                rule = mdl.dependent_defaults[name]
                values[name] = np.asarray(rule({k: jnp.asarray(v) for k, v in values.items()}))
    search = options.search
    static = (
        mdl, options.indicator(mdl), over, tuple(float(x) for x in search.scan(lo, hi)),
        search.is_log(lo, hi), search.bisection_steps(lo, hi), wrt,
    )
    with float64():
        value, status, derivs = batching.evaluate(_point, static, values, shape, options.chunk_size)
    return Sensitivity(value, status, {p: derivs[..., i] for i, p in enumerate(wrt)}, over)


def sensitivity(model: str | Model, over: str, lo: float, hi: float, /, wrt: Sequence[str], **params) -> Sensitivity:
    """``d critical / d p`` for each parameter ``p`` in ``wrt``, at every point.

    Args:
        model: a Model or registered name.
        over, lo, hi: the critical-parameter search (as :func:`squealjax.critical`).
        wrt: parameter names to differentiate with respect to (not ``over``).
        **params: the other parameters, scalars or arrays that broadcast.
    """
    return sensitivity_with(DEFAULT_OPTIONS, model, over, lo, hi, wrt, params)
