"""Critical parameter: the smallest value of one parameter at which a point is unstable.

Method, per point: evaluate the stability indicator on a fixed scan of
``[lo, hi]`` (geometric or linear), take the first scan value that is
unstable, then bisect the bracket below it a fixed number of times, enough
for the requested relative tolerance. Everything is fixed-size, so it vmaps
and jits to one shape and never raises: outcomes are reported as a status
code per point.

The scan resolution bounds what can be seen: an unstable window narrower than
one scan step can be missed, and stability changes are counted on the scan
only.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from squealjax.kernels.pointwise import Indicator, Params
from squealjax.models import Model


class Status(enum.IntEnum):
    """Outcome of the critical-parameter search at one point (stored as int8)."""

    CROSSING = 0  #: stable at ``lo``, unstable somewhere in ``(lo, hi]``: value found
    UNSTABLE_AT_LO = 1  #: already unstable at ``lo``: value is ``lo``
    STABLE = 2  #: stable at every scanned value: value is NaN
    NOT_COMPUTED = -1  #: (sweep files) point not evaluated yet


#: Largest scan (the two-DOF kernel packs scan indices into 21 bits).
MAX_SCAN_POINTS = 1 << 20


@dataclass(frozen=True)
class Search:
    """How the critical parameter is searched for (static: one compilation each).

    Attributes:
        scan_points: number of scan values in ``[lo, hi]``, ends included.
        rtol: relative width of the final bracket; the reported value ``c``
            is unstable and ``c * (1 - rtol)`` is stable. The two-DOF fast
            path (:mod:`squealjax.kernels.critical_hurwitz`) also stops where
            the Hurwitz value is rounding noise (~1e-11 relative for von
            Wagner's model), so asking for less than that buys nothing.
        spacing: ``"log"``, ``"linear"`` or ``"auto"`` (log when ``lo > 0``
            and ``hi / lo >= 10``).
    """

    scan_points: int = 128
    rtol: float = 1e-12
    spacing: str = "auto"

    def __post_init__(self) -> None:
        from squealjax.errors import ParameterError

        if not (isinstance(self.scan_points, int) and 2 <= self.scan_points <= MAX_SCAN_POINTS):
            raise ParameterError(
                f"scan_points must be an integer in [2, {MAX_SCAN_POINTS}], got {self.scan_points!r}"
            )
        if not (0 < self.rtol < 1e-2):
            raise ParameterError(f"rtol must be in (0, 1e-2), got {self.rtol!r}")
        if self.spacing not in ("auto", "log", "linear"):
            raise ParameterError(f"spacing must be 'auto', 'log' or 'linear', got {self.spacing!r}")

    def is_log(self, lo: float, hi: float) -> bool:
        if self.spacing == "auto":
            return lo > 0 and hi / lo >= 10
        return self.spacing == "log"

    def scan(self, lo: float, hi: float) -> np.ndarray:
        """The scan values, float64, shape ``(scan_points,)``."""
        if self.is_log(lo, hi):
            values = np.geomspace(lo, hi, self.scan_points)
        else:
            values = np.linspace(lo, hi, self.scan_points)
        values[0], values[-1] = lo, hi
        return values

    def bisection_steps(self, lo: float, hi: float) -> int:
        """Bisection steps that shrink any scan bracket below ``rtol`` relative."""
        scan = self.scan(lo, hi)
        if self.is_log(lo, hi):
            width = math.log(scan[1] / scan[0])  # every bracket has this log-width
            need = width / math.log1p(self.rtol)
        else:
            step = scan[1] - scan[0]
            # worst bracket is the lowest one whose upper end is nonzero
            need = step / (self.rtol * abs(scan[1])) if scan[1] != 0 else step / self.rtol
        return max(1, math.ceil(math.log2(max(need, 1.0))) + 1)


def critical_point(
    model: Model,
    indicator: Indicator,
    over: str,
    scan: jnp.ndarray,
    log_spacing: bool,
    steps: int,
    params: Params,
    one_loop: bool = False,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Critical value of ``over`` at one point.

    Args:
        model, indicator: the model and a stability indicator (> 0: unstable).
        over: name of the parameter searched over; not in ``params``.
        scan: float64 scan values, shape ``(S,)``, increasing.
        log_spacing: bisect geometrically (True) or arithmetically.
        steps: number of bisection steps.
        params: the point's other parameters, scalars.
        one_loop: evaluate the indicator in one loop for the scan and the
            bisection (:func:`_scan_and_bisect`), so its program is compiled
            once, not twice: for an indicator that is costly to compile and
            cheap to run (the tiered indicator on von Wagner's model: ~10
            -> ~5 s of XLA compiling, 1.3x the run time on 4096 points and
            2.5x on 4, as the scan's values are then evaluated one at a
            time). The same values, bit for bit (``tests/test_critical.py``).

    Returns:
        ``(value, status, changes)``: float64 critical value (``scan[0]`` if
        unstable there, NaN if stable on the whole scan); int8 :class:`Status`;
        int32 number of stability changes along the scan.
    """

    def unstable(x):
        return indicator(model, {**params, over: x}) > 0

    if one_loop:
        flags, b = _scan_and_bisect(unstable, scan, log_spacing, steps)
    else:
        flags = jax.vmap(unstable)(scan)
        a, b = _first_bracket(flags, scan)

        def bisect(_, bracket):
            a, b = bracket
            mid = jnp.sqrt(a * b) if log_spacing else 0.5 * (a + b)
            return _bisect_step(a, b, mid, unstable(mid))

        a, b = jax.lax.fori_loop(0, steps, bisect, (a, b))
    found = jnp.any(flags)
    changes = jnp.sum(flags[1:] != flags[:-1]).astype(jnp.int32)
    status = jnp.where(
        flags[0], Status.UNSTABLE_AT_LO, jnp.where(found, Status.CROSSING, Status.STABLE)
    ).astype(jnp.int8)
    value = jnp.where(status == Status.CROSSING, b, jnp.where(status == Status.UNSTABLE_AT_LO, scan[0], jnp.nan))
    return value, status, changes


def _first_bracket(flags, scan):
    """The stable and unstable scan values around the first unstable one."""
    first = jnp.argmax(flags)
    return scan[jnp.maximum(first - 1, 0)], scan[first]


def _bisect_step(a, b, mid, u):
    """Keep the half of ``[a, b]`` (``a`` stable) whose ends differ in stability."""
    return jnp.where(u, a, mid), jnp.where(u, mid, b)


def _scan_and_bisect(unstable, scan, log_spacing, steps):
    """``(flags, b)``: :func:`critical_point`'s scan flags ``(S,)`` and the
    unstable end of its bisected bracket, from *one* loop that evaluates
    ``unstable`` in one place: its first ``S`` passes on the scan values in
    turn, the next ``steps`` on the bracket's midpoint (the bracket taken
    from the flags at the first of them). A scan and a bisection written as
    two computations compiled the indicator twice."""
    S = scan.shape[0]

    def body(i, carry):
        flags, a, b = carry
        scanning = i < S
        a0, b0 = _first_bracket(flags, scan)
        a, b = jnp.where(i == S, a0, a), jnp.where(i == S, b0, b)
        mid = jnp.sqrt(a * b) if log_spacing else 0.5 * (a + b)
        u = unstable(jnp.where(scanning, scan[jnp.minimum(i, S - 1)], mid))
        flags = jnp.where(scanning, flags.at[jnp.minimum(i, S - 1)].set(u), flags)
        a_new, b_new = _bisect_step(a, b, mid, u)
        return flags, jnp.where(scanning, a, a_new), jnp.where(scanning, b, b_new)

    flags, _, b = jax.lax.fori_loop(0, S + steps, body, (jnp.zeros(S, bool), scan[0], scan[0]))
    if steps == 0:  # no pass took the bracket from the flags
        b = _first_bracket(flags, scan)[1]
    return flags, b
