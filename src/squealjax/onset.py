"""Squeal onset in full: the Hopf record of every point.

:func:`hopf` answers, per point: where stability is first lost (the critical
value), at what frequency the crossing mode will squeal, how fast its growth
rate rises past onset (the crossing slope), how the brake behaves at ``hi``,
every stability change on ``[lo, hi]`` (so re-stabilisation shows), and
whether the onset is mode coupling or negative damping. See
:mod:`squealjax.kernels.onset` for the method.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from squealjax._precision import float64
from squealjax.analysis import DEFAULT_OPTIONS, Options, check_range
from squealjax.errors import ParameterError
from squealjax.kernels import batching
from squealjax.kernels.onset import COUPLING_GAP, Mechanism, hopf_point
from squealjax.models import Model
from squealjax.models import model as lookup_model

#: Default number of stability changes recorded per point (more are counted
#: in ``changes`` but not located).
MAX_CHANGES = 4


@dataclass(frozen=True)
class HopfRecord:
    """The onset record, arrays of the points' shape (``change_*``: plus a
    trailing axis of length ``max_changes``).

    Attributes:
        critical: first loss of stability (unit of ``over``); ``lo`` if
            unstable there, NaN if stable on the whole range.
        status: :class:`~squealjax.Status` codes (int8).
        changes: number of stability changes seen on the scan (int32).
        change_values: each located change, the unstable side (NaN padding).
        change_directions: +1 loses stability, -1 regains it, 0 padding (int8).
        onset_frequency: ``Im(lambda)/2 pi`` of the crossing eigenvalue, Hz.
        crossing_slope: ``d Re(lambda) / d over`` of it at the crossing.
        growth_at_hi, frequency_at_hi: least-stable eigenvalue at ``hi``.
        mechanism: :class:`Mechanism` codes (int8).
    """

    critical: np.ndarray
    status: np.ndarray
    changes: np.ndarray
    change_values: np.ndarray
    change_directions: np.ndarray
    onset_frequency: np.ndarray
    crossing_slope: np.ndarray
    growth_at_hi: np.ndarray
    frequency_at_hi: np.ndarray
    mechanism: np.ndarray
    over: str
    lo: float
    hi: float


FIELDS = (
    "critical", "status", "changes", "change_values", "change_directions", "onset_frequency",
    "crossing_slope", "growth_at_hi", "frequency_at_hi", "mechanism",
)


def _hopf_point(model, indicator, over, scan, log_spacing, steps, max_changes, params):
    return hopf_point(model, indicator, over, jnp.asarray(scan), log_spacing, steps, max_changes, params)


def hopf_with(
    options: Options, model: str | Model, over: str, lo: float, hi: float, params: dict, max_changes: int = MAX_CHANGES
) -> HopfRecord:
    """:func:`hopf` with explicit :class:`~squealjax.Options` and ``max_changes``."""
    mdl = lookup_model(model)
    lo, hi = check_range(mdl, over, lo, hi)
    if not (isinstance(max_changes, int) and max_changes >= 1):
        raise ParameterError(f"max_changes must be a positive integer, got {max_changes!r}")
    if over in params:
        raise ParameterError(
            f"{over!r} is searched over (over={over!r}), so it cannot also be given as a parameter; remove it"
        )
    values, shape = mdl.resolve(params, exclude=(over,))
    search = options.search
    static = (
        mdl, options.indicator(mdl), over, tuple(float(x) for x in search.scan(lo, hi)),
        search.is_log(lo, hi), search.bisection_steps(lo, hi), max_changes,
    )
    with float64():
        out = batching.evaluate(_hopf_point, static, values, shape, options.chunk_size)
    return HopfRecord(**{k: out[k] for k in FIELDS}, over=over, lo=lo, hi=hi)


def hopf(model: str | Model, over: str, lo: float, hi: float, /, **params) -> HopfRecord:
    """The Hopf record of every point (default settings; see :func:`hopf_with`).

    Args:
        model: a Model or registered name.
        over: the parameter searched over; lo, hi: the range (its unit).
        **params: the other parameters, scalars or arrays that broadcast.
    """
    return hopf_with(DEFAULT_OPTIONS, model, over, lo, hi, params)


__all__ = ["COUPLING_GAP", "HopfRecord", "MAX_CHANGES", "Mechanism", "hopf", "hopf_with"]
