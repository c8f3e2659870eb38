"""Design optimisation of the critical value: ``squealjax optimize SPEC.toml``.

Maximise (or minimise) the critical value of a model, or the margin
``critical - operating``, over chosen design parameters within bounds, subject
to equality constraints written as expressions (the grammar of derived
parameters, :mod:`squealjax.sweep.expr`). The format is documented for users
in ``docs/optimize.md``.

Method:

* Design variables are scaled to ``x in [0, 1]`` (``p = lower + x (upper -
  lower)``); the objective is divided by the critical value at the start,
  constraints by ``|equals|`` (1 where ``equals = 0``), so every quantity the
  optimiser sees is of order one.
* Gradient of the objective: ``d critical / d p`` from
  :func:`squealjax.derivatives.sensitivity_with` (implicit function theorem on
  the crossing eigenvalue, JAX autodiff; no finite differences). Constraint
  gradients: ``jax.jacfwd`` of the expression, evaluated by walking its
  validated syntax tree with ``jax.numpy`` (never ``eval``).
* Where a design point has no crossing the critical value is not
  differentiable; the objective uses ``critical = hi`` where the point is
  stable on the whole search range (the best possible: stable up to ``hi``)
  and ``critical = lo`` where it is already unstable at ``lo``, both with zero
  gradient. A start on such a plateau therefore stays there.
* Several starts: the given start plus ``starts - 1`` Latin-hypercube points
  of the design box from ``seed`` (deterministic). Each start is first moved
  onto the constraints (the nearest point in scaled coordinates), then
  optimised with SLSQP (default) or trust-constr from :mod:`scipy.optimize`,
  and its end point is projected back onto the constraints by Gauss-Newton
  steps (relative residual ~1e-15). The best feasible end point wins.
* A constraint that cannot be met within the bounds is reported before any
  critical value is computed (a Latin-hypercube sample of the box plus its
  corners, then a local minimisation of the residual), and again after the
  optimisation if no start ends with every relative residual <= 1e-8.

scipy is an optional dependency (``pip install 'squealjax[optimize]'``),
imported only by :func:`solve`.
"""

from __future__ import annotations

import ast
import itertools
import json
import math
import os
import time
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from squealjax.errors import ResultFileError, SpecError, SquealjaxError, describe_toml_error
from squealjax.kernels.critical import Status
from squealjax.models import Model
from squealjax.models import model as lookup_model
from squealjax.sweep.expr import CONSTANTS, Expression
from squealjax.sweep.spec import CriticalSpec, _kind, _Parser, _show, read_text_file

TOP_KEYS = (
    "title",
    "description",
    "model",
    "goal",
    "objective",
    "operating",
    "starts",
    "seed",
    "method",
    "maxiter",
    "params",
    "design",
    "constraints",
    "critical",
)
DESIGN_KEYS = ("lower", "upper", "start")
CONSTRAINT_KEYS = ("expr", "equals")
GOALS = ("maximize", "minimize")
OBJECTIVES = ("critical", "margin")
METHODS = ("SLSQP", "trust-constr")
DEFAULT_STARTS = 8
DEFAULT_MAXITER = 100
#: Largest relative constraint residual accepted as "met".
FEASIBILITY_TOL = 1e-8
#: A design value within this fraction (of max(|bound|, upper - lower)) of a bound is "at" it.
ACTIVE_TOL = 1e-9
#: SLSQP's ftol on the scaled objective (order 1): above the ~1e-12 relative noise
#: of the critical value (bisection rtol, eigenvalue rounding).
FTOL = 1e-10
#: A scaled design value this close to 0 or 1 at the end of a start is tried at the bound.
SNAP = 1e-6
#: Points sampled in the design box to screen constraints before optimising.
SCREEN_SAMPLES = 4096
FORMAT_NAME = "squealjax-optimize"
FORMAT_VERSION = 1

INSTALL_HINT = "pip install 'squealjax[optimize]'"


# ---------------------------------------------------------------------------
# the problem


@dataclass(frozen=True)
class DesignVariable:
    """One design parameter: optimised within ``[lower, upper]`` from ``start``."""

    name: str
    lower: float
    upper: float
    start: float
    unit: str = ""


@dataclass(frozen=True)
class Constraint:
    """``expression = value``; ``equals`` is the text as written (a number,
    ``"nominal"`` or an expression), ``value`` its number."""

    name: str
    expression: Expression
    equals: str
    value: float

    @property
    def scale(self) -> float:
        """What residuals are divided by: ``|value|``, or 1 where value is 0."""
        return abs(self.value) if self.value != 0 else 1.0


@dataclass(frozen=True, eq=False)
class Problem:
    """A validated optimisation file.

    Attributes:
        model: registered model name.
        goal: ``"maximize"`` or ``"minimize"``.
        objective: ``"critical"`` or ``"margin"`` (``critical - operating``).
        operating: the operating value of ``critical.over`` or None.
        starts: number of starts (the given start first).
        seed: seed of the Latin-hypercube starts.
        method: ``"SLSQP"`` or ``"trust-constr"``.
        maxiter: most iterations per start.
        params: fixed parameter values.
        design: the design variables, in file order.
        constraints: the equality constraints, in file order.
        critical: the critical-value search.
        nominal: every model parameter at the start point (design starts,
            params, defaults), except ``critical.over``.
        title, description, text, source: as written / where it came from.
    """

    model: str
    goal: str
    objective: str
    operating: float | None
    starts: int
    seed: int
    method: str
    maxiter: int
    params: dict[str, float]
    design: tuple[DesignVariable, ...]
    constraints: tuple[Constraint, ...]
    critical: CriticalSpec
    nominal: dict[str, float]
    title: str | None = None
    description: str | None = None
    text: str = ""
    source: str = "<string>"

    @property
    def design_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.design)

    @property
    def model_obj(self) -> Model:
        return lookup_model(self.model)

    @property
    def options(self):
        """:class:`squealjax.Options` with this problem's search settings."""
        from squealjax.analysis import Options

        return Options(search=self.critical.search)

    def error(self, key: str | None, message: str) -> SpecError:
        where = f"{key}: " if key else ""
        return SpecError(f"{self.source}: {where}{message}")

    def bounds_text(self) -> str:
        return ", ".join(f"{v.name} in [{v.lower:g}, {v.upper:g}]" for v in self.design)


def load_problem(path: str | os.PathLike) -> Problem:
    """Read and validate the optimisation file at ``path``.

    Raises:
        SpecError: the file cannot be read (naming the path) or is malformed.
    """
    p = Path(path)
    text = read_text_file(p, "optimisation file")
    return parse_problem(text, source=str(p))


def parse_problem(text: str, source: str = "<string>") -> Problem:
    """Parse and validate optimisation-file TOML ``text``; ``source`` names it in errors.

    Every error is a :class:`~squealjax.errors.SpecError` ``"<source>: <key>: message"``.
    """
    return _ProblemParser(text, source).parse_problem()


class _ProblemParser(_Parser):
    """The sweep-file parser's checks (types, ranges, names), for this format."""

    def parse_problem(self) -> Problem:
        try:
            doc = tomllib.loads(self.text)
        except tomllib.TOMLDecodeError as exc:
            raise self.error(None, f"invalid TOML: {describe_toml_error(exc, self.text)}") from None
        self.known_keys(doc, None, TOP_KEYS)

        title = self.string(doc["title"], "title") if "title" in doc else None
        description = self.string(doc["description"], "description") if "description" in doc else None
        if "model" not in doc:
            raise self.error("model", f'missing; name one of: {self.model_list()} (e.g. model = "vonwagner")')
        model_name = self.string(doc["model"], "model")
        try:
            mdl = lookup_model(model_name)
        except SquealjaxError:
            raise self.error("model", f"unknown model {model_name!r}; valid models: {self.model_list()}") from None

        goal = self.string(doc.get("goal", "maximize"), "goal")
        if goal not in GOALS:
            raise self.error("goal", f'unknown goal {goal!r}; valid: "maximize", "minimize"')
        objective = self.string(doc.get("objective", "critical"), "objective")
        if objective not in OBJECTIVES:
            raise self.error("objective", f'unknown objective {objective!r}; valid: "critical", "margin"')
        starts = self.integer(doc.get("starts", DEFAULT_STARTS), "starts", 1)
        if starts > 1000:
            raise self.error("starts", f"is {starts}; at most 1000 starts are allowed")
        seed = self.integer(doc.get("seed", 0), "seed", 0)
        method = self.string(doc.get("method", "SLSQP"), "method")
        if method not in METHODS:
            raise self.error("method", f'unknown method {method!r}; valid: "SLSQP", "trust-constr"')
        maxiter = self.integer(doc.get("maxiter", DEFAULT_MAXITER), "maxiter", 1)

        if "critical" not in doc:
            raise self.error(
                "critical",
                'missing; the objective needs a [critical] table, e.g. [critical] over = "Omega", lo = 1e-2, hi = 1e4',
            )
        critical = self.parse_critical(doc, mdl)
        over = critical.over
        unit = mdl.parameter(over).unit

        operating = None
        if "operating" in doc:
            operating = self.number(doc["operating"], "operating")
            self.check_value(mdl, over, np.asarray(operating), "operating")
        if objective == "margin" and operating is None:
            raise self.error(
                "operating",
                f'missing; objective = "margin" (critical - operating) needs the operating value of {over!r} '
                f"({unit}), e.g. operating = 30.0",
            )

        raw_params = self.table(doc.get("params", {}), "params", None)
        params: dict[str, float] = {}
        for name, raw in raw_params.items():
            key = f"params.{name}"
            self.parameter(mdl, name, key)
            if name == over:
                raise self.error(key, f"{name!r} is searched over (critical.over), so it cannot have a fixed value; remove it")
            value = self.number(raw, key)
            self.check_value(mdl, name, np.asarray(value), key)
            params[name] = value

        if "design" not in doc:
            raise self.error("design", "missing; name at least one design parameter, e.g. [design] mu = { lower = 0.1, upper = 1.0 }")
        raw_design = self.table(doc["design"], "design", None)
        if not raw_design:
            raise self.error("design", "is empty; name at least one design parameter, e.g. mu = { lower = 0.1, upper = 1.0 }")
        bounds: dict[str, tuple[float, float, float | None]] = {}
        for name, raw in raw_design.items():
            key = f"design.{name}"
            self.parameter(mdl, name, key)
            if name == over:
                raise self.error(key, f"{name!r} is searched over (critical.over), so it cannot be a design parameter")
            if name in params:
                raise self.error(key, f"{name!r} is given both in [params] and in [design]; remove one of them")
            if not isinstance(raw, dict):
                raise self.error(
                    key, f"must be a table such as {{ lower = 0.1, upper = 1.0, start = 0.6 }}, got {_show(raw)} ({_kind(raw)})"
                )
            self.known_keys(raw, key, DESIGN_KEYS)
            for k in ("lower", "upper"):
                if k not in raw:
                    raise self.error(f"{key}.{k}", "missing; a design parameter is { lower = ..., upper = ...[, start = ...] }")
            lower = self.number(raw["lower"], f"{key}.lower")
            upper = self.number(raw["upper"], f"{key}.upper")
            if not lower < upper:
                raise self.error(f"{key}.lower", f"must be less than upper, got lower = {lower!r} >= upper = {upper!r}")
            self.check_value(mdl, name, np.asarray(lower), f"{key}.lower")
            self.check_value(mdl, name, np.asarray(upper), f"{key}.upper")
            start = self.number(raw["start"], f"{key}.start") if "start" in raw else None
            if start is not None and not lower <= start <= upper:
                raise self.error(
                    f"{key}.start", f"start = {start!r} is outside the bounds [{lower!r}, {upper!r}]; choose a start inside them"
                )
            bounds[name] = (lower, upper, start)

        # The nominal point: params, explicit starts, defaults; then defaults of design
        # parameters without a start (a dependent default follows the others).
        base = {p.name: float(p.default) for p in mdl.parameters if p.name not in mdl.dependent_defaults}
        base.update(params)
        base.update({n: s for n, (_, _, s) in bounds.items() if s is not None})
        design: list[DesignVariable] = []
        for name, (lower, upper, start) in bounds.items():
            if start is None:
                rule = mdl.dependent_defaults.get(name)
                start = float(rule({k: np.float64(v) for k, v in base.items()})) if rule else float(mdl.defaults[name])
                if not lower <= start <= upper:
                    raise self.error(
                        f"{_design_key(name)}.start",
                        f"missing, and the model default {name} = {start!r} {mdl.parameter(name).unit} is outside the "
                        f"bounds [{lower!r}, {upper!r}]; give a start inside the bounds",
                    )
                base[name] = start
            design.append(DesignVariable(name, lower, upper, start, mdl.parameter(name).unit))
        nominal = {k: float(v) for k, v in mdl.complete({k: np.float64(v) for k, v in base.items()}).items() if k != over}

        constraints = self.parse_constraints(doc, mdl, over, params, [v.name for v in design], nominal)

        return Problem(
            model=model_name,
            goal=goal,
            objective=objective,
            operating=operating,
            starts=starts,
            seed=seed,
            method=method,
            maxiter=maxiter,
            params=params,
            design=tuple(design),
            constraints=tuple(constraints),
            critical=critical,
            nominal=nominal,
            title=title,
            description=description,
            text=self.text,
            source=self.source,
        )

    def parse_constraints(self, doc, mdl: Model, over: str, params, design_names, nominal) -> list[Constraint]:
        raw_constraints = self.table(doc.get("constraints", {}), "constraints", None)
        if len(raw_constraints) > len(design_names):
            raise self.error(
                "constraints",
                f"{len(raw_constraints)} equality constraints on {len(design_names)} design parameter"
                f"{'s' if len(design_names) > 1 else ''} leave nothing to optimise; remove constraints or add design parameters",
            )
        names = mdl.parameter_names
        out: list[Constraint] = []
        for cname, raw in raw_constraints.items():
            key = f"constraints.{cname}"
            if not isinstance(raw, dict):
                raise self.error(
                    key,
                    f'must be a table such as {{ expr = "2*mu*r*N0", equals = "nominal" }}, got {_show(raw)} ({_kind(raw)})',
                )
            self.known_keys(raw, key, CONSTRAINT_KEYS)
            for k in CONSTRAINT_KEYS:
                if k not in raw:
                    raise self.error(
                        f"{key}.{k}", 'missing; a constraint is { expr = "...", equals = <number> | "nominal" | "<expression>" }'
                    )
            expr = self.expression(raw["expr"], f"{key}.expr", names)
            self.no_over(expr, over, f"{key}.expr")
            used = self.effective_names(mdl, expr, params, design_names)
            if not used & set(design_names):
                raise self.error(
                    f"{key}.expr",
                    f"{expr.text!r} uses no design parameter ({', '.join(design_names)}), so the design cannot change it; "
                    "remove the constraint or move a parameter it uses to [design]",
                )
            equals_raw = raw["equals"]
            if isinstance(equals_raw, str):
                if equals_raw.strip() == "nominal":
                    value = float(expr.evaluate(nominal))
                    what = "the nominal point"
                else:
                    target = self.expression(equals_raw, f"{key}.equals", names)
                    self.no_over(target, over, f"{key}.equals")
                    value = float(target.evaluate(nominal))
                    what = f"{equals_raw!r} at the nominal point"
                if not math.isfinite(value):
                    raise self.error(f"{key}.equals", f"{what} gives {value!r}; the value must be finite")
                equals = equals_raw.strip()
            else:
                value = self.number(equals_raw, f"{key}.equals")
                equals = repr(value)
            out.append(Constraint(cname, expr, equals, value))
        return out

    def no_over(self, expr: Expression, over: str, key: str) -> None:
        if over in expr.names:
            raise self.error(
                key, f"{expr.text!r} uses {over!r}, which is searched over (critical.over) and has no value here"
            )

    @staticmethod
    def effective_names(mdl: Model, expr: Expression, params, design_names) -> set[str]:
        """Names ``expr`` depends on, looking through dependent defaults not given."""
        from squealjax.sweep.spec import dependent_default_inputs

        seen: set[str] = set()
        todo = list(expr.names)
        while todo:
            n = todo.pop()
            if n in seen:
                continue
            seen.add(n)
            if n in mdl.dependent_defaults and n not in params and n not in design_names:
                todo.extend(dependent_default_inputs(mdl, n))
        return seen


def _design_key(name: str) -> str:
    return f"design.{name}"


# ---------------------------------------------------------------------------
# expressions with jax.numpy (for exact constraint gradients)


def _jax_functions():
    import jax.numpy as jnp

    return {
        "sqrt": jnp.sqrt, "exp": jnp.exp, "log": jnp.log, "log10": jnp.log10,
        "sin": jnp.sin, "cos": jnp.cos, "tan": jnp.tan,
        "arcsin": jnp.arcsin, "asin": jnp.arcsin, "arccos": jnp.arccos, "acos": jnp.arccos,
        "arctan": jnp.arctan, "atan": jnp.arctan,
        "sinh": jnp.sinh, "cosh": jnp.cosh, "tanh": jnp.tanh,
        "abs": jnp.abs, "hypot": jnp.hypot, "min": jnp.minimum, "max": jnp.maximum,
    }


def _tree(expr: Expression) -> ast.expr:
    """The validated syntax tree of ``expr`` (re-parsed from its text, which
    :meth:`Expression.parse` validated, if the tree is not exposed)."""
    tree = getattr(expr, "_tree", None)
    return tree if tree is not None else ast.parse(expr.text.strip(), mode="eval").body


def jax_evaluate(expr: Expression, env: Mapping[str, object]):
    """Value of a validated :class:`Expression` with ``jax.numpy``: traceable,
    so ``jax.grad`` of it is exact. ``env`` holds every name in ``expr.names``."""
    import jax.numpy as jnp

    fns = _jax_functions()
    binary = {ast.Add: jnp.add, ast.Sub: jnp.subtract, ast.Mult: jnp.multiply, ast.Div: jnp.true_divide,
              ast.Pow: jnp.power}
    unary = {ast.UAdd: jnp.positive, ast.USub: jnp.negative}

    def walk(node):
        if isinstance(node, ast.Constant):
            return jnp.float64(float(node.value))
        if isinstance(node, ast.Name):
            if node.id in expr.names:
                return jnp.asarray(env[node.id], dtype=jnp.float64)
            return jnp.float64(CONSTANTS[node.id])
        if isinstance(node, ast.BinOp):
            return binary[type(node.op)](walk(node.left), walk(node.right))
        if isinstance(node, ast.UnaryOp):
            return unary[type(node.op)](walk(node.operand))
        if isinstance(node, ast.Call):
            fn = fns[node.func.id]
            args = [walk(a) for a in node.args]
            if len(args) == 1:
                return fn(args[0])
            result = args[0]
            for a in args[1:]:
                result = fn(result, a)
            return result
        raise SpecError(f"expression {expr.text!r}: unsupported syntax {type(node).__name__}")  # pragma: no cover

    return walk(_tree(expr))


# ---------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class Iterate:
    """One point of an optimisation path."""

    point: dict[str, float]
    objective: float
    critical: float
    status: int


@dataclass(frozen=True)
class StartOutcome:
    """What one start gave.

    Attributes:
        start: the start point as drawn (design values).
        projected: the start moved onto the constraints (what was optimised from).
        optimum: the end point, projected onto the constraints.
        objective, critical, status: at ``optimum``.
        residual: largest relative constraint residual at ``optimum`` (0 without constraints).
        feasible: ``residual <= 1e-8``.
        success, message: the optimiser's report.
        iterations, evaluations: optimiser iterations; critical-value evaluations.
        path: iterates from ``projected`` to ``optimum``.
    """

    start: dict[str, float]
    projected: dict[str, float]
    optimum: dict[str, float]
    objective: float
    critical: float
    status: int
    residual: float
    feasible: bool
    success: bool
    message: str
    iterations: int
    evaluations: int
    path: tuple[Iterate, ...] = field(repr=False, default=())


@dataclass(frozen=True, eq=False)
class OptimizeResult:
    """The outcome of :func:`solve`.

    Attributes:
        problem: what was solved.
        optimum: design values at the best end point (model units).
        critical: critical value there (unit of ``critical.over``; ``hi`` if
            stable on the whole range, ``lo`` if unstable at ``lo``).
        status: :class:`~squealjax.Status` code there.
        objective: the objective there (``critical``, or ``critical - operating``).
        start: the given start (moved onto the constraints if it was off them).
        critical_start, objective_start: at ``start``.
        improvement: how much better the optimum is than the start, in the
            objective's unit (positive is better, for either goal).
        active_bounds: ``{name: "lower" | "upper"}`` for design values at a bound.
        residuals: ``{constraint: (expr - value) / |value|}`` at the optimum.
        path: the iterates of the best start.
        starts: every start's outcome, the given start first.
        best: index of the best start in ``starts``.
        success, message: the best start's optimiser report (success also
            needs the constraints met).
        evaluations: critical-value evaluations over all starts.
        seconds: wall time of :func:`solve`.
    """

    problem: Problem
    optimum: dict[str, float]
    critical: float
    status: int
    objective: float
    start: dict[str, float]
    critical_start: float
    objective_start: float
    improvement: float
    active_bounds: dict[str, str]
    residuals: dict[str, float]
    path: tuple[Iterate, ...]
    starts: tuple[StartOutcome, ...]
    best: int
    success: bool
    message: str
    evaluations: int
    seconds: float

    @property
    def iterations(self) -> int:
        """Optimiser iterations of the best start."""
        return self.starts[self.best].iterations

    def to_dict(self) -> dict:
        """Plain JSON-able data (what ``--json`` prints)."""
        p = self.problem
        mdl = p.model_obj
        return {
            "title": p.title,
            "model": p.model,
            "goal": p.goal,
            "objective_kind": p.objective,
            "operating": p.operating,
            "over": p.critical.over,
            "unit": mdl.parameter(p.critical.over).unit,
            "optimum": self.optimum,
            "units": {v.name: v.unit for v in p.design},
            "critical": self.critical,
            "status": Status(self.status).name.lower(),
            "objective": self.objective,
            "start": self.start,
            "critical_start": self.critical_start,
            "objective_start": self.objective_start,
            "improvement": self.improvement,
            "active_bounds": self.active_bounds,
            "residuals": self.residuals,
            "success": self.success,
            "message": self.message,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "seconds": self.seconds,
            "best_start": self.best,
            "starts": [
                {
                    "start": s.start, "optimum": s.optimum, "objective": s.objective, "critical": s.critical,
                    "status": Status(s.status).name.lower(), "residual": s.residual, "feasible": s.feasible,
                    "success": s.success, "message": s.message, "iterations": s.iterations,
                    "evaluations": s.evaluations,
                }
                for s in self.starts
            ],
            "path": [
                {"point": it.point, "objective": it.objective, "critical": it.critical,
                 "status": Status(it.status).name.lower()}
                for it in self.path
            ],
        }


# ---------------------------------------------------------------------------
# solving


def _require_scipy():
    try:
        import scipy.optimize as so
    except ImportError:
        raise SquealjaxError(
            f"squealjax optimize needs scipy, which is not installed: {INSTALL_HINT}"
        ) from None
    return so


def latin_hypercube(n: int, dim: int, seed: int) -> np.ndarray:
    """``n`` Latin-hypercube points in ``[0, 1]^dim`` (deterministic for ``seed``):
    each coordinate has exactly one point in each of ``n`` equal strata."""
    rng = np.random.default_rng(seed)
    u = rng.random((n, dim))
    strata = np.stack([rng.permutation(n) for _ in range(dim)], axis=1) if n else np.zeros((0, dim))
    return (strata + u) / max(n, 1)


class _Evaluator:
    """Objective and constraints of a problem in scaled coordinates ``x in [0, 1]^n``."""

    def __init__(self, problem: Problem) -> None:
        import jax

        from squealjax._precision import float64

        self.problem = problem
        self.mdl = problem.model_obj
        self.names = problem.design_names
        self.lower = np.array([v.lower for v in problem.design])
        self.upper = np.array([v.upper for v in problem.design])
        self.width = self.upper - self.lower
        self.options = problem.options
        self.sign = -1.0 if problem.goal == "maximize" else 1.0
        self.scale = 1.0
        self.cache: dict[bytes, tuple[float, float, int, np.ndarray]] = {}
        self.evaluations = 0
        self.float64 = float64
        # Values for the constraints' environment (``over`` at its default: no
        # constraint may use it, but the model's completion needs every name).
        fixed = {p.name: float(p.default) for p in self.mdl.parameters if p.name not in self.mdl.dependent_defaults}
        fixed.update(problem.params)
        self.fixed = fixed
        self.constraints = problem.constraints
        if self.constraints:
            values = np.array([c.value for c in self.constraints])
            scales = np.array([c.scale for c in self.constraints])
            lower, width, names, mdl, cons = self.lower, self.width, self.names, self.mdl, self.constraints

            def g(x):
                import jax.numpy as jnp

                env = dict(fixed)
                p = lower + x * width
                env.update({n: p[i] for i, n in enumerate(names)})
                env = mdl.complete(env)
                vals = jnp.stack([jax_evaluate(c.expression, env) for c in cons])
                return (vals - values) / scales

            with float64():
                self._g = jax.jit(g)
                self._jg = jax.jit(jax.jacfwd(g))

    # -- coordinates --------------------------------------------------------
    def physical(self, x: np.ndarray) -> np.ndarray:
        return self.lower + np.clip(x, 0.0, 1.0) * self.width

    def scaled(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=np.float64) - self.lower) / self.width

    def point(self, x: np.ndarray) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.physical(x))}

    # -- constraints ----------------------------------------------------------
    def g(self, x: np.ndarray) -> np.ndarray:
        if not self.constraints:
            return np.zeros(0)
        with self.float64():
            return np.asarray(self._g(np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)))

    def jg(self, x: np.ndarray) -> np.ndarray:
        with self.float64():
            return np.asarray(self._jg(np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)))

    def residual(self, x: np.ndarray) -> float:
        r = self.g(x)
        return float(np.max(np.abs(r))) if r.size else 0.0

    def polish(self, x: np.ndarray, iterations: int = 30) -> np.ndarray:
        """Gauss-Newton (minimum-norm) steps onto the constraints, keeping
        variables at a bound there where the others suffice."""
        if not self.constraints:
            return x
        x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
        best, best_r = x.copy(), self.residual(x)
        free = (x > 0.0) & (x < 1.0)
        if free.sum() < len(self.constraints):
            free = np.ones_like(free)
        for _ in range(iterations):
            r = self.g(x)
            if np.max(np.abs(r)) <= 1e-15:
                break
            J = self.jg(x)[:, free]
            step = -np.linalg.lstsq(J, r, rcond=None)[0]
            trial = x.copy()
            trial[free] += step
            clipped = (trial < 0.0) | (trial > 1.0)
            x = np.clip(trial, 0.0, 1.0)
            res = self.residual(x)
            if res < best_r:
                best, best_r = x.copy(), res
            free = free & ~clipped
            if free.sum() == 0:
                break
        return best

    # -- objective ------------------------------------------------------------
    def evaluate(self, x: np.ndarray) -> tuple[float, float, int, np.ndarray]:
        """``(objective, critical, status, d objective / d p)`` at scaled ``x``."""
        from squealjax.derivatives import sensitivity_with

        x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
        key = x.tobytes()
        if key in self.cache:
            return self.cache[key]
        p = self.physical(x)
        crit = self.problem.critical
        params = {**self.problem.params, **{n: float(v) for n, v in zip(self.names, p)}}
        sens = sensitivity_with(self.options, self.problem.model, crit.over, crit.lo, crit.hi, self.names, params)
        self.evaluations += 1
        status = int(sens.status)
        if status == Status.CROSSING:
            c = float(sens.critical)
            grad = np.array([float(sens.derivatives[n]) for n in self.names])
            grad = np.where(np.isfinite(grad), grad, 0.0)
        else:  # no crossing: not differentiable; stable up to hi (best) or unstable at lo
            c = crit.hi if status == Status.STABLE else crit.lo
            grad = np.zeros(len(self.names))
        obj = c - self.problem.operating if self.problem.objective == "margin" else c
        out = (obj, c, status, grad)
        self.cache[key] = out
        return out

    def fun(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        obj, _, _, grad = self.evaluate(x)
        return self.sign * obj / self.scale, self.sign * grad * self.width / self.scale

    def iterate(self, x: np.ndarray) -> Iterate:
        obj, c, status, _ = self.evaluate(x)
        return Iterate(self.point(x), obj, c, status)


def _better(a: float, b: float, goal: str) -> bool:
    return a > b if goal == "maximize" else a < b


def _screen_constraints(ev: _Evaluator, so) -> None:
    """Raise SpecError for a constraint that no point of the design box meets."""
    problem = ev.problem
    n = len(ev.names)
    samples = latin_hypercube(SCREEN_SAMPLES, n, problem.seed + 7919)
    if n <= 10:
        corners = np.array(list(itertools.product((0.0, 1.0), repeat=n)))
        samples = np.concatenate([samples, corners])
    P = ev.lower + samples * ev.width
    env = {k: np.full(len(P), v) for k, v in ev.fixed.items()}
    env.update({name: P[:, i] for i, name in enumerate(ev.names)})
    env = ev.mdl.complete(env)
    for i, c in enumerate(problem.constraints):
        vals = np.asarray(c.expression.evaluate(env), dtype=np.float64)
        r = (vals - c.value) / c.scale
        ok = np.isfinite(r)
        if ok.any() and (np.min(np.abs(r[ok])) <= FEASIBILITY_TOL or (r[ok].min() < 0 < r[ok].max())):
            continue
        # No sign change on the sample: try to reach the value by a local minimisation.
        order = np.argsort(np.where(ok, np.abs(r), np.inf))[:3]
        best = np.inf

        def sq(x, i=i):
            r = ev.g(x)[i]
            return 0.5 * r * r, r * ev.jg(x)[i]

        for j in order:
            res = so.minimize(sq, samples[j], jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * n,
                              options={"ftol": 1e-30, "gtol": 1e-16, "maxiter": 200})
            best = min(best, abs(float(ev.g(res.x)[i])))
            if best <= FEASIBILITY_TOL:
                break
        if best <= FEASIBILITY_TOL:
            continue
        span = f"[{np.min(vals[ok]):.6g}, {np.max(vals[ok]):.6g}]" if ok.any() else "no finite values"
        raise problem.error(
            f"constraints.{c.name}",
            f"constraint {c.name!r} cannot be met within the bounds of {problem.bounds_text()}: "
            f"{c.expression.text!r} takes values in {span} there, but must equal {c.value:.10g}; "
            "widen the bounds or change equals",
        )


def _run_start(ev: _Evaluator, so, x0: np.ndarray) -> StartOutcome:
    """Project ``x0`` onto the constraints, optimise, project the end point."""
    problem = ev.problem
    n = len(ev.names)
    bounds = [(0.0, 1.0)] * n
    start = ev.point(x0)
    before = ev.evaluations
    xs = np.clip(x0, 0.0, 1.0)
    if problem.constraints and ev.residual(xs) > 1e-14:
        res = so.minimize(
            lambda x: (0.5 * float(np.sum((x - x0) ** 2)), x - x0), xs, jac=True, method="SLSQP", bounds=bounds,
            constraints=[{"type": "eq", "fun": ev.g, "jac": ev.jg}], options={"ftol": 1e-14, "maxiter": 200},
        )
        xs = ev.polish(res.x)
    projected = ev.point(xs)
    if ev.residual(xs) > FEASIBILITY_TOL:
        it = ev.iterate(xs)
        return StartOutcome(start, projected, projected, it.objective, it.critical, it.status, ev.residual(xs),
                            False, False, "could not reach the constraints from this start", 0,
                            ev.evaluations - before, (it,))
    trail: list[np.ndarray] = [xs.copy()]

    def callback(x, *_):
        trail.append(np.clip(np.array(x, dtype=np.float64), 0.0, 1.0))

    if problem.method == "SLSQP":
        cons = [{"type": "eq", "fun": ev.g, "jac": ev.jg}] if problem.constraints else []
        res = so.minimize(ev.fun, xs, jac=True, method="SLSQP", bounds=bounds, constraints=cons,
                          callback=callback, options={"ftol": FTOL, "maxiter": problem.maxiter})
    else:
        import warnings

        cons = [so.NonlinearConstraint(ev.g, 0.0, 0.0, jac=ev.jg, hess=so.BFGS())] if problem.constraints else []
        with warnings.catch_warnings():  # BFGS updates on a plateau (zero gradient) warn
            warnings.filterwarnings("ignore", message="delta_grad == 0.0", category=UserWarning)
            res = so.minimize(ev.fun, xs, jac=True, hess=so.BFGS(), method="trust-constr",
                              bounds=so.Bounds(np.zeros(n), np.ones(n)), constraints=cons, callback=callback,
                              options={"maxiter": problem.maxiter, "gtol": 1e-10, "xtol": 1e-12})
    xe = np.clip(np.asarray(res.x, dtype=np.float64), 0.0, 1.0)
    # The optimiser's end point may not be the best feasible iterate (a line search
    # across a discontinuity, an early stop): take the best feasible one of them.
    if ev.residual(xe) <= FEASIBILITY_TOL:
        for c in trail:
            if ev.residual(c) <= FEASIBILITY_TOL and _better(ev.evaluate(c)[0], ev.evaluate(xe)[0], problem.goal):
                xe = c
    xp = ev.polish(xe)
    # Interior-point ends (trust-constr) stop just short of an active bound: try the
    # bound itself, and keep it unless it is worse.
    near = (xe < SNAP) | (xe > 1.0 - SNAP)
    if near.any():
        snapped = ev.polish(np.where(xe < SNAP, 0.0, np.where(xe > 1.0 - SNAP, 1.0, xe)))
        if ev.residual(snapped) <= max(ev.residual(xp), FEASIBILITY_TOL):
            a, b = ev.evaluate(snapped)[0], ev.evaluate(xp)[0]
            if not _better(b, a, problem.goal) or abs(a - b) <= 1e-10 * max(abs(a), abs(b), 1e-300):
                xp = snapped
    if not np.array_equal(xp, trail[-1]):
        trail.append(xp)
    path = tuple(ev.iterate(x) for x in trail)
    end = ev.iterate(xp)
    residual = ev.residual(xp)
    return StartOutcome(
        start, projected, end.point, end.objective, end.critical, end.status, residual,
        residual <= FEASIBILITY_TOL, bool(res.success), str(res.message), int(getattr(res, "nit", 0)),
        ev.evaluations - before, path,
    )


def solve(problem: Problem) -> OptimizeResult:
    """Optimise ``problem`` from all its starts; returns the best.

    Raises:
        SquealjaxError: scipy is not installed (``pip install 'squealjax[optimize]'``).
        SpecError: a constraint cannot be met within the design bounds.
    """
    so = _require_scipy()
    t0 = time.perf_counter()
    ev = _Evaluator(problem)
    if problem.constraints:
        _screen_constraints(ev, so)
    n = len(ev.names)
    x_given = ev.scaled([v.start for v in problem.design])
    others = latin_hypercube(problem.starts - 1, n, problem.seed)
    points = [x_given] + list(others)

    # Objective scale: the critical value at the given start (moved onto the constraints).
    xs = x_given
    if problem.constraints and ev.residual(xs) > 1e-14:
        xs = ev.polish(xs)
    _, c0, _, _ = ev.evaluate(xs)
    crit = problem.critical
    ev.scale = abs(c0) if c0 != 0 else max(abs(crit.hi - crit.lo), 1e-300)

    outcomes = [_run_start(ev, so, x) for x in points]
    feasible = [i for i, o in enumerate(outcomes) if o.feasible]
    if not feasible:
        worst = {}
        ob = min(outcomes, key=lambda o: o.residual)
        x = ev.scaled([ob.optimum[k] for k in ev.names])
        r = ev.g(x)
        for c, v in zip(problem.constraints, r):
            worst[c.name] = abs(float(v))
        name = max(worst, key=worst.get)
        if len(problem.constraints) > 1:
            what = "constraints " + " and ".join(repr(c.name) for c in problem.constraints) + " cannot be met together"
        else:
            what = f"constraint {name!r} cannot be met"
        raise problem.error(
            f"constraints.{name}",
            f"{what} within the bounds of {problem.bounds_text()} "
            f"(smallest relative residual reached from {len(outcomes)} starts: {worst[name]:.3g} > {FEASIBILITY_TOL:g}); "
            "widen the bounds or change equals",
        )
    # Best objective; among ends equal to ~1e-10 relative (the same optimum reached
    # from several starts), the first whose optimiser reported success.
    best = feasible[0]
    for i in feasible[1:]:
        a, b = outcomes[i], outcomes[best]
        tie = abs(a.objective - b.objective) <= 1e-10 * max(abs(a.objective), abs(b.objective), 1e-300)
        if (not tie and _better(a.objective, b.objective, problem.goal)) or (tie and a.success and not b.success):
            best = i
    ob = outcomes[best]
    given = outcomes[0]
    start_it = ev.iterate(ev.scaled([given.projected[k] for k in ev.names]))
    x_opt = ev.scaled([ob.optimum[k] for k in ev.names])
    r = ev.g(x_opt)
    residuals = {c.name: float(v) for c, v in zip(problem.constraints, r)}
    active: dict[str, str] = {}
    for v in problem.design:
        val = ob.optimum[v.name]
        tol_lo = ACTIVE_TOL * max(abs(v.lower), v.upper - v.lower)
        tol_hi = ACTIVE_TOL * max(abs(v.upper), v.upper - v.lower)
        if abs(val - v.lower) <= tol_lo:
            active[v.name] = "lower"
        elif abs(val - v.upper) <= tol_hi:
            active[v.name] = "upper"
    improvement = ob.objective - start_it.objective
    if problem.goal == "minimize":
        improvement = -improvement
    message = ob.message
    if ob.status != Status.CROSSING:
        message += (
            f" (no crossing at the optimum: {'stable up to hi' if ob.status == Status.STABLE else 'unstable at lo'}, "
            f"critical taken as {'hi' if ob.status == Status.STABLE else 'lo'} = {ob.critical:g})"
        )
    return OptimizeResult(
        problem=problem,
        optimum=ob.optimum,
        critical=ob.critical,
        status=ob.status,
        objective=ob.objective,
        start=start_it.point,
        critical_start=start_it.critical,
        objective_start=start_it.objective,
        improvement=improvement,
        active_bounds=active,
        residuals=residuals,
        path=ob.path,
        starts=tuple(outcomes),
        best=best,
        success=bool(ob.success and ob.feasible),
        message=message,
        evaluations=ev.evaluations,
        seconds=time.perf_counter() - t0,
    )


# ---------------------------------------------------------------------------
# output


def write_path(result: OptimizeResult, path: str | os.PathLike, *, force: bool = False) -> Path:
    """Write the best start's path and every start's outcome to HDF5.

    Layout: ``path/<param>``, ``path/objective``, ``path/critical``,
    ``path/status`` (one entry per iterate); ``starts/start/<param>``,
    ``starts/optimum/<param>``, ``starts/objective``, ``starts/critical``,
    ``starts/residual``, ``starts/success``; root attributes ``format``,
    ``problem`` (the TOML text), ``optimum`` (JSON), ``success``, ``message``,
    ``model``, ``goal``, ``objective``, ``critical``. An existing file is
    refused unless ``force``.
    """
    import h5py

    path = Path(path)
    if path.exists() and not force:
        raise ResultFileError(f"{path} already exists; pass --force to replace it, or choose another -o")
    if not path.parent.exists():
        raise ResultFileError(f"directory {path.parent} does not exist; create it or choose another -o")
    p = result.problem
    mdl = p.model_obj
    over_unit = mdl.parameter(p.critical.over).unit
    tmp = path.with_name(path.name + ".tmp")
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT_NAME
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["problem"] = p.text
            f.attrs["optimum"] = json.dumps(result.optimum)
            f.attrs["success"] = bool(result.success)
            f.attrs["message"] = result.message
            f.attrs["model"] = p.model
            f.attrs["goal"] = p.goal
            f.attrs["objective"] = p.objective
            f.attrs["critical"] = float(result.critical)
            f.attrs["objective_value"] = float(result.objective)
            f.attrs["over"] = p.critical.over
            f.attrs["residuals"] = json.dumps(result.residuals)
            f.attrs["active_bounds"] = json.dumps(result.active_bounds)
            g = f.create_group("path")
            for v in p.design:
                ds = g.create_dataset(v.name, data=np.array([it.point[v.name] for it in result.path]))
                ds.attrs["units"] = v.unit
            g.create_dataset("objective", data=np.array([it.objective for it in result.path])).attrs["units"] = over_unit
            g.create_dataset("critical", data=np.array([it.critical for it in result.path])).attrs["units"] = over_unit
            g.create_dataset("status", data=np.array([it.status for it in result.path], dtype=np.int8))
            s = f.create_group("starts")
            for sub, attr in (("start", "start"), ("optimum", "optimum")):
                h = s.create_group(sub)
                for v in p.design:
                    h.create_dataset(v.name, data=np.array([getattr(o, attr)[v.name] for o in result.starts]))
            s.create_dataset("objective", data=np.array([o.objective for o in result.starts]))
            s.create_dataset("critical", data=np.array([o.critical for o in result.starts]))
            s.create_dataset("residual", data=np.array([o.residual for o in result.starts]))
            s.create_dataset("success", data=np.array([o.success for o in result.starts], dtype=bool))
            s.attrs["best"] = int(result.best)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ResultFileError(f"cannot write {path}: {exc}") from exc
    return path


def main_text(result: OptimizeResult) -> str:
    """A human summary: optimum, active bounds, improvement, constraint residuals."""
    p = result.problem
    mdl = p.model_obj
    over = p.critical.over
    unit = mdl.parameter(over).unit
    what = f"{over}_crit" if p.objective == "critical" else f"margin {over}_crit - {p.operating:g}"
    lines = [f"{p.goal} {what} ({unit}) over {', '.join(p.design_names)}: "
             f"{'converged' if result.success else 'NOT CONVERGED'} ({result.message})"]
    lines.append("optimum:")
    for v in p.design:
        bound = result.active_bounds.get(v.name)
        mark = f"  (at its {bound} bound)" if bound else ""
        lines.append(f"  {v.name:<8} = {result.optimum[v.name]:.10g} {v.unit}{mark}   start {result.start[v.name]:.6g}")
    status = Status(result.status)
    note = {Status.CROSSING: "", Status.STABLE: "  (stable up to hi: no crossing in the search range)",
            Status.UNSTABLE_AT_LO: "  (already unstable at lo)"}.get(status, "")
    lines.append(f"{over}_crit = {result.critical:.10g} {unit}{note}   start {result.critical_start:.10g} {unit}")
    if p.objective == "margin" or p.operating is not None:
        lines.append(f"margin over operating {p.operating:g} {unit}: {result.critical - p.operating:.10g} {unit}")
    rel = result.improvement / abs(result.critical_start) if result.critical_start else math.nan
    lines.append(f"improvement over the start: {result.improvement:+.6g} {unit} ({rel:+.2%} of {over}_crit there)")
    lines.append("active bounds: " + (", ".join(f"{k} ({v})" for k, v in result.active_bounds.items()) or "none"))
    if result.residuals:
        lines.append("constraint residuals (relative):")
        for c in p.constraints:
            lines.append(f"  {c.name:<8} {c.expression.text} = {c.value:.10g}: {result.residuals[c.name]:.2e}")
    n_ok = sum(1 for s in result.starts if s.feasible)
    lines.append(
        f"{len(result.starts)} starts ({n_ok} feasible), best start {result.best}: {result.iterations} iterations; "
        f"{result.evaluations} critical-value evaluations in {result.seconds:.2f} s"
    )
    return "\n".join(lines)


__all__ = [
    "Constraint",
    "DesignVariable",
    "Iterate",
    "OptimizeResult",
    "Problem",
    "StartOutcome",
    "jax_evaluate",
    "latin_hypercube",
    "load_problem",
    "main_text",
    "parse_problem",
    "solve",
    "write_path",
]
