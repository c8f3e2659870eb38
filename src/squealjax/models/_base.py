"""The Model type and the model registry.

A model is data (named parameters with units, defaults and physical bounds)
plus one pure function that builds its mass, damping and stiffness matrices
``M, D, K`` of the linearised equations of motion ``M q'' + D q' + K q = 0``.
Kernels only ever see ``Model.build``; adding a model never edits a kernel.
"""

from __future__ import annotations

import contextvars
import keyword
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from squealjax.errors import ParameterError, UnknownModelError
from squealjax.models.laurent import Laurent

Matrices = tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]



def _order_key(value):
    """int64 keys of float64 ``value`` in the order of the values: the bits
    themselves for a positive sign, their magnitude bits flipped for a
    negative one (so ``-0.0`` gets -1 and ``+0.0`` 0; positive NaNs lie above
    ``+inf``'s key, negative ones below ``-inf``'s)."""
    bits = jax.lax.bitcast_convert_type(jnp.asarray(value, jnp.float64), jnp.int64)
    return bits ^ ((bits >> 63) & np.int64(0x7FFFFFFFFFFFFFFF))


def _scalar_key(x: float) -> int:
    bits = int(np.array(x, np.float64).view(np.int64))
    return bits ^ 0x7FFFFFFFFFFFFFFF if bits < 0 else bits


#: The largest magnitude any parameter may have, in its SI unit, whatever its
#: bounds: the kernels multiply parameters (von Wagner's quartic has ``k^2``
#: terms, its Hurwitz determinant ``k^3`` ones and their error bounds more),
#: so values far beyond any brake's (a stiffness of 1e150 N/m) overflow float64
#: into NaN, which no classification may read as "stable"; at 1e30 even the
#: largest of those products stays finite. No physical parameter of a brake
#: model comes near it in SI units: one that does is in the wrong unit.
MAGNITUDE_LIMIT = 1e30


def _bound_key(bound: float, included: bool, upper: bool) -> np.int64:
    """The key of the last value within ``bound`` (a lower bound: values
    pass with ``key >=`` it; ``upper``: with ``key <=`` it): the bound's own
    key where it is ``included``, else the next key inward. An infinite
    bound stands for the largest finite float64, included. ``-0.0`` and
    ``+0.0`` are one value with two adjacent keys: a bound at zero takes
    both in or leaves both out."""
    if abs(bound) > MAGNITUDE_LIMIT:  # infinite bounds too: the limit, included
        return np.int64(_scalar_key(math.copysign(MAGNITUDE_LIMIT, bound)))
    # the lowest and highest key of the bound's value: two for zero (-1, 0), else one
    lowest, highest = (_scalar_key(-0.0), _scalar_key(0.0)) if bound == 0.0 else (_scalar_key(bound),) * 2
    if upper:
        return np.int64(highest if included else lowest - 1)
    return np.int64(lowest if included else highest + 1)


@dataclass(frozen=True)
class Parameter:
    """One named model parameter.

    Attributes:
        name: the name used by the Python API, the CLI and sweep files.
        unit: SI unit, written out ("kg m^2", "N s/m", "rad/s", "-" if none).
        default: default value in ``unit``.
        description: what the parameter is, in a few words.
        lower, upper: physical bounds.
        lower_open, upper_open: if True the bound itself is excluded
            (``value > lower`` rather than ``value >= lower``).
        default_rule: for a parameter whose default follows others (von
            Wagner's ``Phi = 2*Theta``), that rule as text; ``default`` then
            holds its value at the other defaults.
    """

    name: str
    unit: str
    default: float
    description: str
    lower: float = -math.inf
    upper: float = math.inf
    lower_open: bool = False
    upper_open: bool = False
    default_rule: str | None = None

    def __post_init__(self) -> None:
        if not self.name.isidentifier() or keyword.iskeyword(self.name) or self.name.startswith("_"):
            raise ParameterError(
                f"parameter name {self.name!r} must be a Python identifier that is not a "
                "keyword and does not start with '_' (it is used as a keyword argument)"
            )
        if not self.contains(np.asarray(self.default)).all():
            raise ParameterError(
                f"default {self.default!r} of parameter {self.name!r} is outside its bounds {self.bounds_text()}"
            )

    def contains(self, value: np.ndarray) -> np.ndarray:
        """Elementwise: is ``value`` within the physical bounds (and of at
        most :data:`MAGNITUDE_LIMIT`)?"""
        lower_ok = value > self.lower if self.lower_open else value >= self.lower
        upper_ok = value < self.upper if self.upper_open else value <= self.upper
        return lower_ok & upper_ok & (abs(value) <= MAGNITUDE_LIMIT)

    def finite_and_contains(self, value):
        """Elementwise ``isfinite(value) & contains(value)`` for the kernels
        (pure, traceable; float64 values), in two integer comparisons of an
        order-preserving key of the bits, which XLA's flushing of subnormals
        to zero (the CPU's DAZ mode, in which ``5e-324 > 0`` is False) cannot
        change, so the kernels' check answers as :meth:`check_value`'s numpy
        comparisons do at every value: NaN, +-inf, -0.0, subnormals and the
        bounds themselves (a test checks them against numpy). An infinite
        bound (or one beyond :data:`MAGNITUDE_LIMIT`) becomes that limit,
        inclusive, which rejects the infinities; NaN's keys lie beyond them. Measured in the tier-1
        program (2^20 von Wagner points, six varying parameters, 2 devices):
        ``isfinite`` and the float comparisons cost ~0.45 ms there (3.02-3.23
        ms against 2.63-2.66 unchecked), these keys nothing measurable
        (2.65-2.68 ms)."""
        key = _order_key(value)
        lower_ok = key >= _bound_key(self.lower, included=not self.lower_open, upper=False)
        upper_ok = key <= _bound_key(self.upper, included=not self.upper_open, upper=True)
        return lower_ok & upper_ok

    def bounds_text(self) -> str:
        lo = "(" if self.lower_open or math.isinf(self.lower) else "["
        hi = ")" if self.upper_open or math.isinf(self.upper) else "]"
        return f"{lo}{self.lower:g}, {self.upper:g}{hi}"


@dataclass(frozen=True, eq=False)
class Model:
    """A linear minimal model ``M q'' + D q' + K q = 0`` of ``ndof`` degrees of freedom.

    Attributes:
        name: registry name (``squealjax.model(name)``).
        title: one line saying what it is.
        reference: where its equations come from.
        ndof: number of degrees of freedom ``n``; the state matrix is 2n x 2n.
        parameters: the named parameters, in a fixed order.
        matrices: pure JAX function of a mapping ``{name: array}`` holding
            every parameter, returning ``(M, D, K)``, each of shape
            ``broadcast(params) + (n, n)``. It is called inside ``jit`` and
            ``vmap`` (then with scalar parameters) and must not branch on
            values in Python.
        dependent_defaults: for parameters whose default follows others,
            ``{name: function(params) -> array}``; applied when the caller does
            not give that parameter, after any swept parameter is substituted.
        notes: documentation shown by ``squealjax models``.

    Models compare and hash by identity, so a Model can be a static argument
    of ``jax.jit``.
    """

    name: str
    title: str
    reference: str
    ndof: int
    parameters: tuple[Parameter, ...]
    matrices: Callable[[Mapping[str, jnp.ndarray]], Matrices]
    dependent_defaults: Mapping[str, Callable[[Mapping[str, jnp.ndarray]], jnp.ndarray]] = field(
        default_factory=dict
    )
    notes: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.ndof, int) or self.ndof < 1:
            raise ParameterError(f"model {self.name!r}: ndof must be a positive integer, got {self.ndof!r}")
        names = [p.name for p in self.parameters]
        if len(set(names)) != len(names):
            raise ParameterError(f"model {self.name!r}: duplicate parameter names in {names}")
        unknown = set(self.dependent_defaults) - set(names)
        if unknown:
            raise ParameterError(f"model {self.name!r}: dependent defaults for unknown parameters {sorted(unknown)}")

    # -- parameters -------------------------------------------------------
    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def defaults(self) -> dict[str, float]:
        """``{name: default value}`` as floats, dependent defaults included."""
        return {p.name: float(p.default) for p in self.parameters}

    def parameter(self, name: str) -> Parameter:
        """The parameter called ``name``; a clear error lists the valid names."""
        for p in self.parameters:
            if p.name == name:
                return p
        raise ParameterError(
            f"model {self.name!r} has no parameter {name!r}; valid names: {', '.join(self.parameter_names)}"
        )

    def check_value(self, name: str, value: np.ndarray, what: str | None = None) -> None:
        """Raise ParameterError if any element of ``value`` is non-finite or out of bounds."""
        p = self.parameter(name)
        label = what or f"parameter {name!r} of model {self.name!r}"
        if value.size:
            # fast path: the extremes decide (NaN propagates through min and max)
            lo, hi = value.min(), value.max()
            if math.isfinite(lo) and math.isfinite(hi) and p.contains(np.array([lo, hi])).all():
                return
        if not np.all(np.isfinite(value)):
            bad = value[~np.isfinite(value)].flat[0] if value.ndim else value
            raise ParameterError(f"{label} must be finite, got {float(bad)!r}")
        inside = p.contains(value)
        if not np.all(inside):
            bad = value[~inside].flat[0] if value.ndim else value
            if abs(bad) > MAGNITUDE_LIMIT and p.contains(np.array(math.copysign(MAGNITUDE_LIMIT, bad))):
                raise ParameterError(
                    f"{label} = {float(bad)!r} {p.unit} is beyond {MAGNITUDE_LIMIT:g} in magnitude, where the "
                    "kernels' float64 products overflow; parameters are in SI units: check the unit"
                )
            raise ParameterError(
                f"{label} = {float(bad)!r} {p.unit} is outside its physical range {p.bounds_text()}"
            )

    def in_bounds(self, params: Mapping[str, jnp.ndarray]) -> jnp.ndarray:
        """Bool (pure, traceable): every value in ``params`` finite and within
        its physical bounds (what :meth:`check_value` checks), elementwise."""
        ok = True
        for name, value in params.items():
            ok = ok & self.parameter(name).finite_and_contains(value)
        return jnp.asarray(ok)

    def resolve(
        self, params: Mapping[str, object], *, exclude: Iterable[str] = (), check: bool = True,
        check_max_size: int | None = None,
    ) -> tuple[dict[str, np.ndarray], tuple[int, ...]]:
        """Check user parameter values and fill in defaults.

        Args:
            params: ``{name: scalar or array}`` as given by the caller.
            exclude: names the caller will supply later (a swept parameter);
                they are neither required nor filled.
            check: check every value against its physical bounds (names and
                types are always checked). ``False`` only for callers that
                check the values themselves, e.g. inside a kernel with
                :meth:`in_bounds`, and then call :meth:`check_value` for
                the error message.
            check_max_size: with ``check``, check only the values of at most
                this many elements (scalars always); larger arrays are left
                to the caller's kernel, as with ``check=False``.

        Returns:
            ``(values, shape)``: float64 numpy arrays for every parameter
            except ``exclude`` and dependent defaults the caller did not give
            (those are computed in the kernel), and the broadcast shape of the
            given values.
        """
        exclude = set(exclude)
        values: dict[str, np.ndarray] = {}
        for name, raw in params.items():
            self.parameter(name)  # unknown name -> error listing valid names
            try:
                arr = np.asarray(raw, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ParameterError(
                    f"parameter {name!r} of model {self.name!r} must be a number or an array of numbers, got {raw!r}"
                ) from exc
            if check and (check_max_size is None or arr.size <= check_max_size):
                self.check_value(name, arr)
            values[name] = arr
        try:
            shape = np.broadcast_shapes(*(v.shape for v in values.values())) if values else ()
        except ValueError as exc:
            shapes = ", ".join(f"{n}: {v.shape}" for n, v in values.items() if v.ndim)
            raise ParameterError(
                f"parameter arrays of model {self.name!r} do not broadcast together ({shapes}); "
                "give arrays of equal shape, or shapes numpy can broadcast (e.g. (n, 1) with (1, m))"
            ) from exc
        for p in self.parameters:
            if p.name in values or p.name in exclude or p.name in self.dependent_defaults:
                continue
            values[p.name] = np.asarray(p.default, dtype=np.float64)
        for name in exclude:
            values.pop(name, None)
        return values, tuple(shape)

    # -- matrices ---------------------------------------------------------
    def complete(self, params: Mapping[str, jnp.ndarray]) -> dict[str, jnp.ndarray]:
        """Add the dependent defaults that ``params`` lacks (pure, traceable)."""
        full = dict(params)
        for name, rule in self.dependent_defaults.items():
            if name not in full:
                full[name] = rule(full)
        missing = set(self.parameter_names) - set(full)
        if missing:
            raise ParameterError(f"model {self.name!r}: no value for parameters {sorted(missing)}")
        return full

    def build(self, params: Mapping[str, jnp.ndarray]) -> Matrices:
        """``(M, D, K)`` for complete-or-completable ``params`` (pure, traceable)."""
        return self.matrices(self.complete(params))

    def entries(self, params: Mapping[str, jnp.ndarray]) -> tuple[tuple[jnp.ndarray, ...], ...]:
        """``(M, D, K)`` as tuples of their entries in row-major order (pure, traceable).

        The same values as :meth:`build`, without stacking them into
        ``(..., n, n)`` arrays: elementwise kernels (the two-DOF fast path)
        read the entries directly, which lets XLA fuse the model into the
        kernel (stacked matrices are materialised and read back: 2.5x slower,
        measured on von Wagner's model). Matrices the builder makes with
        :func:`matrix` come out unstacked; any other array is sliced; a
        builder that cannot run on unstacked matrices is called normally.
        """
        full = self.complete(params)
        token = _UNSTACKED.set(True)
        try:
            built = self.matrices(full)
        except Exception:  # noqa: BLE001 - e.g. jnp.zeros_like(M): build stacked instead
            built = None
        finally:
            _UNSTACKED.reset(token)
        if built is None or any(not isinstance(X, (Unstacked, jnp.ndarray, np.ndarray)) for X in built):
            built = self.matrices(full)
        n = self.ndof
        return tuple(
            X.flat if isinstance(X, Unstacked) else tuple(jnp.asarray(X)[..., i, j] for i in range(n) for j in range(n))
            for X in built
        )

    def laurent_entries(self, params: Mapping[str, jnp.ndarray], over: str) -> tuple[tuple[Laurent, ...], ...] | None:
        """``(M, D, K)``'s entries as Laurent polynomials in parameter ``over``, or None.

        The builder is called with ``over`` replaced by the variable of
        :class:`squealjax.models.laurent.Laurent` and the other parameters as
        given (pure, traceable): where it only adds, multiplies, divides by
        monomials and takes integer powers of ``over``, each entry comes back
        as ``{power: coefficient}``, coefficients computed by the builder's
        own arithmetic. Anything else (a function of ``over``, a branch on it,
        a builder that stacks its matrices itself) gives None: the model is
        then not Laurent in ``over`` as far as kernels can tell.
        """
        self.parameter(over)
        given = {**params, over: Laurent.variable()}
        # a missing value is the caller's error, not a model that is not Laurent
        missing = set(self.parameter_names) - set(given) - set(self.dependent_defaults)
        if missing:
            raise ParameterError(f"model {self.name!r}: no value for parameters {sorted(missing)} "
                                 f"(laurent_entries needs every parameter but {over!r})")
        token = _UNSTACKED.set(_LAURENT)
        try:
            # the dependent defaults too may use the variable (Phi = 2*Theta)
            built = self.matrices(self.complete(given))
        except Exception:  # noqa: BLE001 - anything beyond Laurent arithmetic: not Laurent
            return None
        finally:
            _UNSTACKED.reset(token)
        if len(built) != 3 or not all(isinstance(X, Unstacked) for X in built):
            return None
        return tuple(X.flat for X in built)

    def __repr__(self) -> str:
        return f"Model({self.name!r}, ndof={self.ndof}, parameters={list(self.parameter_names)})"


#: Set while :meth:`Model.entries` calls a builder: :func:`matrix` then returns
#: :class:`Unstacked` entries instead of a stacked array.
_UNSTACKED = contextvars.ContextVar("squealjax_unstacked_matrices", default=False)
#: The value of ``_UNSTACKED`` inside :meth:`Model.laurent_entries`: entries
#: stay Laurent polynomials (constants lifted, no broadcasting).
_LAURENT = "laurent"


class Unstacked:
    """A matrix kept as its entries (what :func:`matrix` returns inside
    :meth:`Model.entries`). ``flat``: the entries in row-major order, float64
    arrays broadcast to one shape, except structural zeros (entries the
    builder wrote as the number 0), which are the Python float ``0.0``
    (:func:`is_zero`). Converts to the stacked array on demand."""

    def __init__(self, flat: tuple[jnp.ndarray, ...], ncols: int):
        self.flat = flat
        self.ncols = ncols

    def stacked(self) -> jnp.ndarray:
        c = self.ncols
        flat = jnp.broadcast_arrays(*(jnp.asarray(e, dtype=jnp.float64) for e in self.flat))
        rows = [jnp.stack(flat[i * c : (i + 1) * c], axis=-1) for i in range(len(flat) // c)]
        return jnp.stack(rows, axis=-2)

    def __jax_array__(self) -> jnp.ndarray:
        return self.stacked()


def is_zero(x) -> bool:
    """Whether ``x`` is a structural zero: a Python number equal to 0 (not an array)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and x == 0


def matrix(rows: list[list[object]]) -> jnp.ndarray:
    """Stack nested lists of scalars/arrays into shape ``broadcast(entries) + (n, m)``.

    Entries may be Python numbers (e.g. ``0``) or arrays; all are broadcast
    together, so a model written with scalars works on arrays too.
    """
    mode = _UNSTACKED.get()
    if mode == _LAURENT:
        return Unstacked(tuple(Laurent.lift(e) for row in rows for e in row), len(rows[0]))
    if mode:
        # Structural zeros (entries written as the number 0) stay Python
        # zeros: the elementwise kernels leave their products out instead of
        # multiplying by a zero array (XLA keeps x * 0 for floats: NaN).
        entries = [e for row in rows for e in row]
        keep = [i for i, e in enumerate(entries) if not is_zero(e)]
        flat: list = [0.0] * len(entries)
        for i, v in zip(keep, jnp.broadcast_arrays(*(jnp.asarray(entries[i], dtype=jnp.float64) for i in keep))):
            flat[i] = v
        return Unstacked(tuple(flat), len(rows[0]))
    flat = [jnp.asarray(e, dtype=jnp.float64) for row in rows for e in row]
    flat = jnp.broadcast_arrays(*flat)
    ncols = len(rows[0])
    stacked = [jnp.stack(flat[i * ncols : (i + 1) * ncols], axis=-1) for i in range(len(rows))]
    return jnp.stack(stacked, axis=-2)


_REGISTRY: dict[str, Model] = {}


def register(model: Model, *, replace: bool = False) -> Model:
    """Add ``model`` to the registry so ``squealjax.model(model.name)``, the CLI
    and sweep files find it. Returns the model (usable as a decorator result)."""
    if not isinstance(model, Model):
        raise TypeError(f"register() takes a squealjax Model, got {type(model).__name__}")
    if model.name in _REGISTRY and not replace:
        raise ParameterError(
            f"a model named {model.name!r} is already registered; pass replace=True to replace it"
        )
    _REGISTRY[model.name] = model
    return model


def unregister(name: str) -> None:
    """Remove a model from the registry (mainly for tests)."""
    _REGISTRY.pop(name, None)


def model(name: str | Model) -> Model:
    """The registered model called ``name`` (a Model is returned as is)."""
    if isinstance(name, Model):
        return name
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownModelError(
            f"unknown model {name!r}; valid models: {', '.join(sorted(_REGISTRY))}"
        ) from None


def models() -> tuple[Model, ...]:
    """All registered models, sorted by name."""
    return tuple(_REGISTRY[n] for n in sorted(_REGISTRY))
