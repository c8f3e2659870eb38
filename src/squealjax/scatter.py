"""Squeal propensity under scatter: statistics over a sweep's ``sample`` axis.

For a result file of a sweep with a ``[sample]`` table, :func:`propensity`
summarises, at every point of the other axes (or once, for a pure sample
sweep): the distribution of the critical value and the probability of
instability at the operating value, with a Wilson score interval. Only
computed samples count (a partial file gives the statistics of what is done).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from squealjax.errors import ResultFileError
from squealjax.io.hdf5 import SweepResult
from squealjax.sweep.sample import SAMPLE_AXIS, wilson_interval

QUANTILES = (0.05, 0.5, 0.95)


@dataclass(frozen=True)
class Propensity:
    """Statistics over the samples, arrays shaped like the other axes (0-d if none).

    Attributes:
        axes: the other axes, ``{name: values}``.
        n: number of computed samples.
        critical_mean, critical_std: of the critical value over the samples
            that cross in ``[lo, hi]`` (unit of ``over``).
        critical_quantiles: 5 %, 50 %, 95 % quantiles of the critical value
            (trailing axis of 3), counting samples stable on the whole range as
            above ``hi`` (NaN if that quantile lies there).
        share_stable: share of samples stable on the whole range.
        operating: the operating value, or None.
        p_unstable, ci_low, ci_high: probability of instability at
            ``operating`` and its interval at ``confidence`` (NaN without one).
        confidence: level of the interval.
    """

    axes: dict[str, np.ndarray]
    n: np.ndarray
    critical_mean: np.ndarray
    critical_std: np.ndarray
    critical_quantiles: np.ndarray
    share_stable: np.ndarray
    operating: float | None
    p_unstable: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    confidence: float


def propensity(result: SweepResult) -> Propensity:
    """Statistics over the ``sample`` axis of ``result``."""
    if SAMPLE_AXIS not in result.axes or list(result.axes)[-1] != SAMPLE_AXIS:
        raise ResultFileError(f"{result.path} has no [sample] axis; propensity needs a sweep with a [sample] table")
    if "critical" not in result.maps:
        raise ResultFileError(f"{result.path} has no critical map; add [critical] to the sweep")
    sample = result.attrs.get("sample") or {}
    operating = sample.get("operating")
    confidence = float(sample.get("confidence", 0.95))
    done = result.done
    crit = np.where(done, result.maps["critical"], np.nan)
    status = result.maps["status"]
    n = done.sum(axis=-1)
    stable = (status == 2) & done
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: no crossing sample there
        share_stable = stable.sum(axis=-1) / n
        crossing = np.where((status != 2) & done, crit, np.nan)
        mean = np.nanmean(crossing, axis=-1) if np.isfinite(crossing).any() else np.full(n.shape, np.nan)
        std = np.nanstd(crossing, axis=-1, ddof=1) if np.isfinite(crossing).any() else np.full(n.shape, np.nan)
        # stable samples rank above hi: quantiles of the full population
        ranked = np.where(stable, np.inf, np.where(done, crit, np.nan))
        q = np.nanquantile(ranked, QUANTILES, axis=-1, method="linear")
        q = np.where(np.isfinite(q), q, np.nan)
        q = np.moveaxis(q, 0, -1)
    if operating is not None and "unstable_at_operating" in result.maps:
        unstable = ((result.maps["unstable_at_operating"] == 1) & done).sum(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            p = unstable / n
        lo, hi = wilson_interval(unstable, n, confidence)
    else:
        p = lo = hi = np.full(n.shape, np.nan)
    others = {k: v for k, v in result.axes.items() if k != SAMPLE_AXIS}
    return Propensity(others, n, mean, std, q, share_stable, operating, p, lo, hi, confidence)
