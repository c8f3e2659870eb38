"""The public analysis API: eigenvalues, stability and critical parameters.

Unknown names, values that are not numbers, non-finite or non-physical
values and shapes that do not broadcast raise
:class:`~squealjax.errors.ParameterError` naming the value. Names, types and
shapes are checked here, in Python, before anything is traced; the values'
bounds too, except for arrays of more than :data:`PYTHON_CHECK_MAX_SIZE`
elements on the fast two-DOF paths of :meth:`Options.is_stable`,
:meth:`Options.eigenvalues`, :meth:`Options.least_stable` and
:meth:`Options.critical_result` (where its constant-sign pre-pass runs:
:func:`~squealjax.kernels.critical_hurwitz.constant_sign_applies`),
whose compiled kernels check them in their own loop (a few comparisons a point instead of
passes over every array on the calling thread) and whose results are then
discarded for the same error. The kernels run jitted and vmapped in float64
over all points.

The API's own arguments (``model``, ``over``, ``lo``, ``hi``) are
positional-only, so every model parameter name (``m``, ``h``, ``lo``...) is
free to be used as a keyword. Settings live on :class:`Options`; the
module-level functions use the defaults.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from squealjax._precision import float64
from squealjax.errors import ParameterError
from squealjax.kernels import batching, critical_hurwitz, pair_roots, pointwise, quartic
from squealjax.kernels.critical import Search, Status, critical_point
from squealjax.models import Model
from squealjax.models import model as lookup_model

#: Stability indicators by name: functions (model, params) -> scalar, > 0 iff unstable.
#: ``"fast-2dof"`` is what ``method="auto"`` picks for two-DOF models (the
#: tiered Hurwitz / closed-form-root indicator of :mod:`squealjax.kernels.quartic`,
#: same classification as the reference); ``"hurwitz"`` names it explicitly.
INDICATORS = {
    "eigenvalues": pointwise.eigenvalue_indicator,
    "fast-2dof": quartic.hurwitz_indicator,
    "hurwitz": quartic.hurwitz_indicator,
}
#: On the fast two-DOF paths, arrays of up to this many elements (and every
#: scalar) are checked against their bounds in Python before anything is
#: traced, so a bad value's error comes at once, not after the kernel's first
#: compilation (3-7 s for the eigenvalues); larger arrays are checked in the
#: kernel's loop (:func:`_bounds_checked`), where it costs a few comparisons a
#: point instead of ~5 ms of the calling thread per 2^20 points (1 << 16: ~0.3 ms).
PYTHON_CHECK_MAX_SIZE = 1 << 16
#: Per-point eigenvalue kernels of the fast path, by number of DOF (method
#: "auto"): for the eigenvalues and for the least-stable eigenvalue, a first
#: pass everywhere that also says where it is trusted, and the general path
#: for the points where it is not (see :meth:`Options._eigen_outputs`).
FAST_EIGENVALUES = {
    2: ((pair_roots.fast_eigenvalues, pair_roots.general_eigenvalues),
        (pair_roots.fast_least_stable, pair_roots.general_least_stable)),
}


@functools.lru_cache(maxsize=None)
def _bounds_checked(point_fn):
    """``point_fn`` with :meth:`Model.in_bounds` of its parameters as a second
    output, computed in the same compiled loop: :meth:`Model.resolve`'s checks
    are two passes of min and max over every array on the calling thread (~5
    ms per 2^20 points of six parameters, which the kernels wait for on two
    cores); in the kernel they are a few comparisons a point. One function per
    kernel, so its compilations are cached."""

    def checked(model, *args):  # (model, *static, params), as batching.evaluate calls a kernel
        *static, params = args
        return point_fn(model, *static, params), model.in_bounds(params)

    checked.__name__ = checked.__qualname__ = f"{point_fn.__name__}_checked"
    return checked


def _flat_view(x: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``x`` (points of ``shape``, then a per-point shape) as a view over the
    flat points, for ``batching.evaluate(..., into=...)`` to write into; an
    AssertionError where reshaping would copy (the writes would be lost)."""
    view = x.reshape((-1,) + x.shape[len(shape):])
    if not np.shares_memory(view, x):
        raise AssertionError("a first pass's outputs are not contiguous")
    return view


def _raise_out_of_bounds(model: Model, values: dict[str, np.ndarray]):
    """Raise :meth:`Model.check_value`'s ParameterError (with the bad value
    in the message) for values an in-kernel bounds check flagged."""
    for name, value in values.items():
        model.check_value(name, value)
    raise AssertionError("the in-kernel bounds check and Model.check_value disagree")


def _refuse_non_finite(model: Model, values: dict[str, np.ndarray], shape: tuple[int, ...], margin: np.ndarray,
                       at: np.ndarray | None = None) -> None:
    """Raise ParameterError where a stability margin is NaN (its matrices or
    eigenvalues overflowed float64), naming the first such point: a NaN
    margin is not ``> 0``, and a classification must never read it as stable.
    ``margin``: of every point, or of the flat points ``at``."""
    bad = np.flatnonzero(np.isnan(np.asarray(margin).reshape(-1)))
    if not bad.size:
        return
    flat = int(bad[0] if at is None else np.asarray(at).reshape(-1)[bad[0]])
    point = {name: float(np.broadcast_to(v, shape).reshape(-1)[flat]) for name, v in values.items()}
    raise ParameterError(
        f"model {model.name!r}: no finite stability margin at {bad.size} point(s), e.g. "
        + ", ".join(f"{k}={v:.6g}" for k, v in point.items())
        + ": its matrices or eigenvalues overflow float64 there; parameters are in SI units: check them"
    )


@dataclass(frozen=True)
class LeastStable:
    """The least-stable eigenvalue at each point (arrays of the points' shape).

    Attributes:
        growth_rate: ``max Re(lambda)``, 1/s (> 0: unstable).
        frequency: ``|Im(lambda)| / 2 pi`` of that eigenvalue, Hz.
        damping_ratio: ``-Re(lambda) / |lambda|``, dimensionless.
    """

    growth_rate: np.ndarray
    frequency: np.ndarray
    damping_ratio: np.ndarray


@dataclass(frozen=True)
class CriticalResult:
    """Critical-parameter search result (arrays of the points' shape).

    Attributes:
        value: float64 critical value (unit of ``over``): the smallest value
            in ``[lo, hi]`` found unstable, to the search's relative
            tolerance; ``lo`` where already unstable at ``lo``; NaN where
            stable on the whole range.
        status: int8 :class:`~squealjax.Status` codes.
        changes: int32 number of stability changes along the scan (> 1 means
            the point re-stabilises, and possibly loses stability again).
        over, lo, hi: the searched parameter and range.
    """

    value: np.ndarray
    status: np.ndarray
    changes: np.ndarray
    over: str
    lo: float
    hi: float


def _model(model: str | Model) -> Model:
    return lookup_model(model)


@dataclass(frozen=True)
class Options:
    """Settings of the analysis functions, which are its methods.

    Attributes:
        search: scan and bisection settings of the critical-parameter search.
        chunk_size: maximum number of points per compiled kernel call
            (eigenvalues, critical parameters, ...).
        stability_chunk_size: the same for the cheap classifications:
            :meth:`is_stable`'s, whose points cost ~15 ns each, and the
            constant-sign pre-pass of :meth:`critical_result` (~40 ns), so
            that their chunks amortise the ~0.2 ms a kernel call costs on
            its own (is_stable: 65536 1.9x faster than 16384 on 2^20
            points, 2^18 slower again; the pre-pass: 12 ms less of the
            calling thread's CPU and 16 ms less wall time a 2^20-point
            critical search; measured).
        method: stability indicator: ``"eigenvalues"`` (reference, LAPACK,
            any number of DOF), ``"hurwitz"`` (two-DOF fast path, see
            :mod:`squealjax.kernels.quartic`) or ``"auto"`` (the fastest
            available for the model). For two-DOF models every method but
            ``"eigenvalues"`` also computes eigenvalues in closed form.
    """

    search: Search = field(default_factory=Search)
    chunk_size: int = batching.DEFAULT_CHUNK_SIZE
    method: str = "auto"
    stability_chunk_size: int = batching.CLASSIFICATION_CHUNK_SIZE

    def __post_init__(self) -> None:
        for name in ("chunk_size", "stability_chunk_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int) and value >= 1):
                raise ParameterError(f"{name} must be a positive integer, got {value!r}")
        if self.method != "auto" and self.method not in INDICATORS:
            raise ParameterError(
                f"unknown method {self.method!r}; valid: 'auto', {', '.join(map(repr, INDICATORS))}"
            )

    def indicator(self, model: Model):
        """The stability indicator this configuration uses for ``model``."""
        if self.method == "auto":
            return INDICATORS.get(f"fast-{model.ndof}dof", INDICATORS["eigenvalues"])
        if self.method in ("hurwitz", "fast-2dof") and model.ndof != 2:
            raise ParameterError(
                f"method {self.method!r} is for two-DOF models; model {model.name!r} has "
                f"{model.ndof}: use method='auto' or 'eigenvalues'"
            )
        return INDICATORS[self.method]

    def _fast_eigenvalues(self, model: Model) -> bool:
        """Closed-form eigenvalues (no LAPACK, so they may spread over devices)?"""
        return self.method != "eigenvalues" and model.ndof in FAST_EIGENVALUES

    def _eigen_kernels(self, model: Model):
        """(eigenvalues, least_stable) per-point kernels: closed-form roots
        (:mod:`squealjax.kernels.pair_roots`, with the general quartic
        factorisation where it declines: each a ``(first pass, second
        pass)`` pair, see :data:`FAST_EIGENVALUES`) for two-DOF models
        unless ``method="eigenvalues"`` (LAPACK: one kernel each)."""
        if self._fast_eigenvalues(model):
            return FAST_EIGENVALUES[model.ndof]
        return pointwise.eigenvalues, pointwise.least_stable

    # -- eigenvalues ------------------------------------------------------
    def eigenvalues(self, model: str | Model, /, **params) -> np.ndarray:
        """All eigenvalues of the state matrix.

        Args:
            model: a Model or registered name.
            **params: parameter values (scalars or arrays that broadcast);
                parameters not given take their defaults.

        Returns:
            complex128 array of shape ``broadcast(params) + (2n,)``, each row
            sorted by decreasing real part (1/s).
        """
        return self._eigen_outputs(_model(model), 0, params)

    def least_stable(self, model: str | Model, /, **params) -> LeastStable:
        """Growth rate (1/s), frequency (Hz) and damping ratio of the least-stable eigenvalue."""
        return LeastStable(*self._eigen_outputs(_model(model), 1, params))

    def _eigen_outputs(self, mdl: Model, which: int, params: dict):
        """Outputs of :meth:`_eigen_kernels`'s kernel ``which`` (0: eigenvalues,
        1: least stable) at ``params``. The fast path's first pass checks the
        bounds of large arrays in its own loop (:func:`_bounds_checked`; see
        :data:`PYTHON_CHECK_MAX_SIZE`), runs on every device and is always
        looped (``batching.evaluate``'s ``looped``); its second pass, never
        looped, runs only on the points the first declined (none of random
        von Wagner points), so a call without any compiles only the first."""
        fast = self._fast_eigenvalues(mdl)
        values, shape = mdl.resolve(params, check_max_size=PYTHON_CHECK_MAX_SIZE if fast else None)
        kernel = self._eigen_kernels(mdl)[which]
        with float64():
            if not fast:
                return batching.evaluate(kernel, (mdl,), values, shape, self.chunk_size)
            first, second = kernel
            (out, trusted), ok = batching.evaluate(_bounds_checked(first), (mdl,), values, shape, self.chunk_size,
                                                   spread=True, looped=True, size_growth=batching.CHEAP_SIZE_GROWTH)
            if not ok.all():
                _raise_out_of_bounds(mdl, values)
            declined = np.flatnonzero(~trusted.reshape(-1))
            if declined.size:
                into = tuple(_flat_view(x, shape) for x in out) if isinstance(out, tuple) else _flat_view(out, shape)
                # not spread: the general path takes LAPACK's roots where its own have not
                # converged or are not finite (pair_roots._general_or_reference; the closed
                # forms' coefficients overflow at extreme magnitudes, the balanced state matrix not)
                batching.evaluate(second, (mdl,), values, shape, self.chunk_size, at=declined,
                                  min_chunk=batching.FALLBACK_MIN_CHUNK, size_growth=batching.CHEAP_SIZE_GROWTH,
                                  into=into)
        return out

    def is_stable(self, model: str | Model, /, **params) -> np.ndarray:
        """Bool array: True where the steady sliding state is (at least marginally) stable.

        A point is unstable when ``max Re(lambda)`` exceeds the rounding
        tolerance of :func:`squealjax.kernels.state.stability_tolerance`, so
        undamped, marginally stable points count as stable.
        """
        mdl = _model(model)
        indicator = self.indicator(mdl)
        if indicator is not quartic.hurwitz_indicator:
            values, shape = mdl.resolve(params)
            with float64():
                margin = batching.evaluate(indicator, (mdl,), values, shape, self.chunk_size)
            _refuse_non_finite(mdl, values, shape, margin)
            return margin <= 0
        # large arrays' bounds are checked inside the tier-1 kernel (see stability_codes)
        values, shape = mdl.resolve(params, check_max_size=PYTHON_CHECK_MAX_SIZE)
        code, _ = self.stability_codes(mdl, values, shape)
        return (code != quartic.CLASS_UNSTABLE).reshape(shape)

    def stability_codes(self, model: Model, values: dict[str, np.ndarray], shape: tuple[int, ...]):
        """:meth:`is_stable`'s two-DOF stages on resolved ``values``, which
        may come unchecked from ``resolve`` (``check=False``, or large arrays
        under ``check_max_size``): tier 1 checks them
        (:func:`quartic.hurwitz_class_checked`), and a value out of bounds
        raises :meth:`Model.check_value`'s ParameterError before the last
        stage runs.

        Stages: tier 1 everywhere, and tier 1b (with an estimated condition
        number) on most of the points it leaves open (~3% of random von
        Wagner points: growth rates between the rounding tolerance and its
        kappa cap), both in each chunk's one program
        (:func:`quartic.hurwitz_class_refined`); tier 1b again on the open
        points that program had no room for (~0.9% of von Wagner's), gathered
        and started from each chunk's as it finishes (:func:`batching.evaluate_refined`;
        open points are in bounds); the tiered indicator on what is still
        open (~0 of von Wagner's).

        Returns:
            ``(code, open_counts)``: flat int8 :data:`quartic.CLASS_STABLE` /
            :data:`quartic.CLASS_UNSTABLE` per point, and how many points the
            chunks' programs left to the second tier-1b pass and how many
            tier 1b left to the tiered indicator.
        """
        with float64():
            # marked: the codes above CLASS_OPEN (CLASS_INVALID, CLASS_OPEN_1B), found chunk by chunk
            code, open_, first_open, marked = batching.evaluate_refined(
                quartic.hurwitz_class_refined, quartic.hurwitz_class_1b, (model,), values, shape,
                self.stability_chunk_size, quartic.CLASS_OPEN, looped=True)
            if (code[marked] == quartic.CLASS_INVALID).any():
                _raise_out_of_bounds(model, values)
            open_ = np.union1d(open_, marked)
            counts = (first_open, int(open_.size))
            if open_.size:
                margin = batching.evaluate(self.indicator(model), (model,), values, shape, self.chunk_size, at=open_,
                                           min_chunk=batching.REFERENCE_MIN_CHUNK)
                _refuse_non_finite(model, values, shape, margin, at=open_)
                code[open_] = np.where(margin > 0, quartic.CLASS_UNSTABLE, quartic.CLASS_STABLE)
        return code, counts

    # -- critical parameter -----------------------------------------------
    def critical_result(self, model: str | Model, over: str, lo: float, hi: float, /, **params) -> CriticalResult:
        """Smallest value of ``over`` in ``[lo, hi]`` at which each point is unstable.

        Args:
            model: a Model or registered name.
            over: name of the parameter to search over (e.g. ``"Omega"``).
            lo, hi: the search range, in the unit of ``over``, ``lo < hi``,
                both within the parameter's physical bounds.
            **params: the other parameters (scalars or arrays that broadcast);
                ``over`` itself must not be among them.

        Returns:
            :class:`CriticalResult` with value, status and stability changes.
        """
        mdl = _model(model)
        lo, hi = check_range(mdl, over, lo, hi)
        if over in params:
            raise ParameterError(
                f"{over!r} is searched over (over={over!r}), so it cannot also be given as a parameter; remove it"
            )
        scan = tuple(float(x) for x in self.search.scan(lo, hi))
        log = self.search.is_log(lo, hi)
        indicator = self.indicator(mdl)
        # where the constant-sign pre-pass runs, it checks large arrays' bounds in its loop
        signs = indicator is quartic.hurwitz_indicator and critical_hurwitz.constant_sign_applies(mdl, over, scan)
        values, shape = mdl.resolve(params, exclude=(over,), check_max_size=PYTHON_CHECK_MAX_SIZE if signs else None)
        static = (mdl, indicator, over, scan, log, self.search.bisection_steps(lo, hi))
        with float64():
            if indicator is not quartic.hurwitz_indicator:
                value, status, changes = batching.evaluate(_critical_point, static, values, shape, self.chunk_size)
                return CriticalResult(value, status, changes, over, lo, hi)
            # Two-DOF fast path: scan + ITP on the Hurwitz condition; slow
            # crossings get a second pass with more steps, skewed ones (kappa_hat
            # > 1 + KAPPA_SLACK) one at the reference's boundary base * kappa_hat,
            # and the points none of them can vouch for (rounding bands, nearly
            # defective crossings) are searched again with the tiered indicator.
            fast = (mdl, over, scan, log, self.search.rtol)
            value, status, changes, fallback = self._critical_fast(mdl, over, scan, fast, values, shape, signs)
            # slow crossings: the same kernel with more ITP steps; then the crossings whose pair is
            # not nearly normal (kappa_hat > 1 + KAPPA_SLACK: about half of Shin's and all of
            # Popp's): refined again at the reference's boundary, base * kappa_hat
            for flag, kernel in critical_hurwitz.LATER_PASSES:
                again = np.flatnonzero(fallback == flag)
                if again.size:
                    v, st, ch, fb = batching.evaluate(kernel, fast, values, shape, self.chunk_size, at=again,
                                                      spread=True, min_chunk=batching.SLOW_PASS_MIN_CHUNK,
                                                      size_growth=batching.CHEAP_SIZE_GROWTH)
                    value[again], status[again], changes[again], fallback[again] = v, st, ch, fb
            redo = np.flatnonzero(fallback != critical_hurwitz.FALLBACK_NONE)
            if redo.size:
                v, st, ch = batching.evaluate(_critical_point, static, values, shape, self.chunk_size, at=redo,
                                              min_chunk=batching.REFERENCE_MIN_CHUNK)
                value[redo], status[redo], changes[redo] = v, st, ch
        value, status, changes = (x.reshape(shape) for x in (value, status, changes))
        return CriticalResult(value, status, changes, over, lo, hi)

    def _critical_fast(self, mdl, over, scan, fast, values, shape, signs):
        """The two-DOF fast search's first pass: flat ``(value, status,
        changes, fallback)`` arrays (fresh: the later passes write into them).
        Where :func:`critical_hurwitz.constant_sign` proves a point's sign
        the same at every scan value (about half of random von Wagner points:
        ~1/12 of the scan kernel's cost a point), that is its answer; the
        points where it proves every condition's sign but ``H3``'s
        (:data:`critical_hurwitz.SIGN_CHANGES`: the other half) are scanned
        on ``H3`` alone (:func:`critical_hurwitz.critical_point_hurwitz_h3`,
        ~0.78 of the cost), and the rest by the general scan kernel.
        ``signs``: whether the pre-pass applies
        (:func:`critical_hurwitz.constant_sign_applies`); it then also checks
        the bounds of arrays ``resolve`` left unchecked, and a bad value
        raises before any scan runs."""
        n = math.prod(shape)
        args = (values, shape, self.chunk_size)
        if signs:
            sign, ok = batching.evaluate(_bounds_checked(critical_hurwitz.constant_sign), (mdl, over, scan), values,
                                         shape, self.stability_chunk_size, spread=True,
                                         size_growth=batching.CHEAP_SIZE_GROWTH)
            if not ok.all():
                _raise_out_of_bounds(mdl, values)
            sign = np.asarray(sign).reshape(-1)
        else:
            sign = np.full(n, critical_hurwitz.SIGN_UNKNOWN, np.int8)
        for code, kernel in critical_hurwitz.SCAN_KERNELS.items():
            if (sign == code).all():
                out = batching.evaluate(kernel, fast, *args, spread=True, size_growth=batching.CHEAP_SIZE_GROWTH)
                # evaluate's outputs are fresh arrays of this call (no copy: ~14 MB for 2^20 points)
                return tuple(np.asarray(x).reshape(-1) for x in out)

        @functools.cache
        def answers():
            """The answers of the points the pre-pass decided, the outputs the
            scans write into: built once, while the first scan's chunks run."""
            # branch-free (np.where on these codes, random-looking, mispredicts:
            # ~15 ms a 2^20 points on the calling thread, against ~4 ms)
            unstable = (sign == critical_hurwitz.SIGN_UNSTABLE).view(np.int8)
            value = np.array([np.nan, float(scan[0])]).take(unstable)
            status = np.int8(Status.STABLE) + np.int8(Status.UNSTABLE_AT_LO - Status.STABLE) * unstable
            return value, status, np.zeros(n, np.int32), np.full(n, critical_hurwitz.FALLBACK_NONE, np.int8)

        for code, kernel in critical_hurwitz.SCAN_KERNELS.items():
            rest = np.flatnonzero(sign == code)
            if rest.size:
                batching.evaluate(kernel, fast, *args, at=rest, spread=True, size_growth=batching.CHEAP_SIZE_GROWTH,
                                  into=answers)
        return answers()

    def critical(self, model: str | Model, over: str, lo: float, hi: float, /, **params) -> np.ndarray:
        """float64 array of critical values: NaN where stable on ``[lo, hi]``,
        ``lo`` where already unstable at ``lo``. See :meth:`critical_result`."""
        return self.critical_result(model, over, lo, hi, **params).value


def _critical_point(model, indicator, over, scan, log_spacing, steps, params):
    import jax.numpy as jnp

    # the tiered indicator compiles for ~5 s a copy and runs only on the
    # points the fast search hands over: one copy (see critical_point)
    return critical_point(model, indicator, over, jnp.asarray(scan), log_spacing, steps, params,
                          one_loop=indicator is quartic.hurwitz_indicator)


def check_range(model: Model, over: str, lo: float, hi: float) -> tuple[float, float]:
    """Validate a search range for parameter ``over``; returns it as floats."""
    model.parameter(over)
    try:
        lo, hi = float(lo), float(hi)
    except (TypeError, ValueError):
        raise ParameterError(f"lo and hi must be numbers, got lo={lo!r}, hi={hi!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ParameterError(f"lo and hi must be finite, got lo={lo!r}, hi={hi!r}")
    if not lo < hi:
        raise ParameterError(f"lo must be less than hi, got lo={lo!r} >= hi={hi!r}")
    model.check_value(over, np.asarray(lo), what=f"lo of the search over {over!r}")
    model.check_value(over, np.asarray(hi), what=f"hi of the search over {over!r}")
    return lo, hi


DEFAULT_OPTIONS = Options()
eigenvalues = DEFAULT_OPTIONS.eigenvalues
least_stable = DEFAULT_OPTIONS.least_stable
is_stable = DEFAULT_OPTIONS.is_stable
critical = DEFAULT_OPTIONS.critical
critical_result = DEFAULT_OPTIONS.critical_result

__all__ = [
    "CriticalResult",
    "LeastStable",
    "Options",
    "Search",
    "Status",
    "critical",
    "critical_result",
    "eigenvalues",
    "is_stable",
    "least_stable",
]
