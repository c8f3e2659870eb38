"""The result of a derivation: linearised ``M, D, K`` as sympy matrices, and
their compilation into a squealjax :class:`~squealjax.Model`."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import sympy as sp

from squealjax.symbolic._expr import parse
from squealjax.symbolic.description import Description
from squealjax.symbolic.errors import DescriptionError


@dataclass(frozen=True, eq=False)
class DerivedModel:
    """Linearised equations ``M q'' + D q' + K q = 0`` of a description.

    Attributes:
        description: the mechanics it came from.
        coordinates: the coordinates ``q`` (spun coordinates excluded).
        M, D, K: sympy matrices in plain symbols named as the parameters.
        balance: zeroth-order balance: each spin's constraint torque (the
            driving torque, e.g. ``M_A``) and each declared unknown, at the
            steady sliding state.
        contact_forces: the normal force of each contact there.
        key: sha256 of the description (the cache key).
        from_cache: True if this result was read from the cache.
    """

    description: Description
    coordinates: tuple[str, ...]
    M: sp.ImmutableMatrix
    D: sp.ImmutableMatrix
    K: sp.ImmutableMatrix
    balance: Mapping[str, sp.Expr]
    contact_forces: Mapping[str, sp.Expr]
    key: str
    from_cache: bool = False

    @property
    def name(self) -> str:
        return self.description.name

    @property
    def ndof(self) -> int:
        return len(self.coordinates)

    @property
    def symbols(self) -> dict[str, sp.Symbol]:
        """``{name: Symbol}`` for every parameter of the description."""
        return {p.name: sp.Symbol(p.name) for p in self.description.parameters}

    @property
    def parameters(self) -> tuple[str, ...]:
        """Parameters that enter ``M, D, K`` (and the ones their default rules
        use), in description order. Others (e.g. a belt speed) only fix the
        steady state and do not enter the linear stability."""
        used = {s.name for X in (self.M, self.D, self.K) for s in X.free_symbols}
        params = {p.name: p for p in self.description.parameters}
        changed = True
        while changed:
            changed = False
            for name in list(used):
                rule = params[name].default_rule if name in params else None
                if rule:
                    extra = {s.name for s in self._rule(rule).free_symbols} - used
                    if extra:
                        used |= extra
                        changed = True
        unknown = used - set(params)
        if unknown:
            raise DescriptionError(f"M, D, K depend on {sorted(unknown)}, which are not parameters")
        return tuple(p.name for p in self.description.parameters if p.name in used)

    def _rule(self, rule: str) -> sp.Expr:
        return sp.sympify(parse(rule, self.symbols, where="default_rule"))

    # -- algebra ------------------------------------------------------------
    def characteristic_polynomial(self, lam: sp.Symbol | None = None) -> sp.Expr:
        """``det(lam**2 M + lam D + K)``, expanded."""
        lam = sp.Symbol("lambda") if lam is None else lam
        return sp.expand((lam**2 * self.M + lam * self.D + self.K).det(method="berkowitz"))

    def cse(self):
        """Common-subexpression elimination of ``[M, D, K]``: ``(replacements, [M, D, K])``."""
        return sp.cse([self.M, self.D, self.K])

    # -- compilation --------------------------------------------------------
    def _function(self):
        names = self.parameters
        args = [sp.Symbol(n) for n in names]
        exprs = [self.M.tolist(), self.D.tolist(), self.K.tolist()]
        try:  # sympy >= 1.13 has a JAX printer
            fn = sp.lambdify(args, exprs, modules="jax", cse=True)
        except Exception:  # noqa: BLE001 - older sympy: the plain printer with jax.numpy as namespace
            import jax.numpy as jnp

            fn = sp.lambdify(args, exprs, modules=[jnp], cse=True)
        return names, fn

    def source(self) -> str:
        """The generated Python source of the matrix function (plain jax.numpy)."""
        return inspect.getsource(self._function()[1])

    def to_model(self, name: str | None = None, *, register: bool = False, replace: bool = False):
        """A squealjax :class:`~squealjax.Model` whose ``M, D, K`` are
        lambdified to plain ``jax.numpy`` code (no sympy when it runs).

        Args:
            name: registry name (default: the description's name).
            register: also register it (``squealjax.register``).
            replace: replace a registered model of that name.
        """
        import jax.numpy as jnp

        from squealjax.models._base import Model, Parameter
        from squealjax.models._base import register as register_model

        names, fn = self._function()
        n = self.ndof
        specs = {p.name: p for p in self.description.parameters}

        def matrices(p):
            values = [jnp.asarray(p[k], dtype=jnp.float64) for k in names]
            shape = jnp.broadcast_shapes(*(v.shape for v in values)) if values else ()
            out = fn(*values)
            return tuple(
                jnp.broadcast_to(
                    jnp.stack([jnp.stack([jnp.broadcast_to(jnp.asarray(e, dtype=jnp.float64), shape) for e in row], axis=-1)
                               for row in X], axis=-2),
                    shape + (n, n),
                )
                for X in out
            )

        dependent = {}
        for k in names:
            rule = specs[k].default_rule
            if rule:
                expr = self._rule(rule)
                rule_args = sorted(s.name for s in expr.free_symbols)
                try:
                    rule_fn = sp.lambdify([sp.Symbol(a) for a in rule_args], expr, modules="jax")
                except Exception:  # noqa: BLE001 - older sympy
                    rule_fn = sp.lambdify([sp.Symbol(a) for a in rule_args], expr, modules=[jnp])
                dependent[k] = (lambda f, a: lambda p: f(*(p[x] for x in a)))(rule_fn, rule_args)
        d = self.description
        model = Model(
            name=name or d.name,
            title=d.title or f"derived from the description {d.name!r}",
            reference=(d.reference + "; " if d.reference else "") + "derived by squealjax.symbolic (Kane's method)",
            ndof=n,
            parameters=tuple(
                Parameter(
                    s.name, s.unit, float(s.default), s.description, float(s.lower), float(s.upper),
                    bool(s.lower_open), bool(s.upper_open), s.default_rule,
                )
                for s in (specs[k] for k in names)
            ),
            matrices=matrices,
            dependent_defaults=dependent,
            notes=d.notes,
        )
        if register:
            register_model(model, replace=replace)
        return model

    # -- printing -----------------------------------------------------------
    def text(self) -> str:
        """M, D, K entry by entry and the zeroth-order balance, as plain text."""
        lines = [f"{self.name}: {self.ndof} DOF, q = ({', '.join(self.coordinates)})"
                 + ("  [from cache]" if self.from_cache else "")]
        for label, X in (("M", self.M), ("D", self.D), ("K", self.K)):
            lines.append(f"{label} =")
            for i in range(X.rows):
                for j in range(X.cols):
                    lines.append(f"  {label}[{i + 1},{j + 1}] = {sp.sstr(X[i, j])}")
        lines.append("zeroth-order balance (steady sliding state):")
        for k, v in self.balance.items():
            lines.append(f"  {k} = {sp.sstr(v)}")
        for k, v in self.contact_forces.items():
            lines.append(f"  normal force at {k} = {sp.sstr(v)}")
        lines.append("  residual of the equations of motion: 0 (the linearisation point is an equilibrium)")
        return "\n".join(lines)

    def latex(self) -> str:
        """The same in LaTeX."""
        q = r"\begin{bmatrix}" + r" \\ ".join(sp.latex(sp.Symbol(c)) for c in self.coordinates) + r"\end{bmatrix}"
        lines = [
            f"{sp.latex(self.M)} \\ddot{{q}} + {sp.latex(self.D)} \\dot{{q}} + {sp.latex(self.K)} q = 0,"
            f" \\quad q = {q}"
        ]
        for k, v in self.balance.items():
            lines.append(f"{sp.latex(sp.Symbol(k))} = {sp.latex(v)}")
        for k, v in self.contact_forces.items():
            lines.append(f"N_{{\\mathrm{{{k}}}}} = {sp.latex(v)}")
        return "\n".join(lines)

    # -- comparison ---------------------------------------------------------
    def compare(self, model, *, points: int = 4, seed: int = 0, rtol: float = 1e-9) -> list[str]:
        """Every term of ``M, D, K`` that differs from a (built-in) model.

        The built-in model's matrices are JAX code, so they are compared by
        value at ``points`` random parameter points (each parameter within
        20 % of its default and inside its bounds). Returns one line per
        difference; an empty list means identical.
        """
        import jax.numpy as jnp

        import squealjax as sj
        from squealjax._precision import float64

        other = sj.model(model)
        mine = self.to_model(name=f"{self.name} (derived)")
        diffs: list[str] = []
        if other.ndof != mine.ndof:
            return [f"ndof: derived {mine.ndof}, {other.name} {other.ndof}"]
        theirs, ours = set(other.parameter_names), set(mine.parameter_names)
        for name in sorted(ours - theirs):
            diffs.append(f"parameter {name!r} enters the derived model but is not a parameter of {other.name!r}")
        for name in sorted(theirs - ours):
            diffs.append(f"parameter {name!r} of {other.name!r} does not enter the derived model")
        rng = np.random.default_rng(seed)
        specs = {p.name: p for p in mine.parameters} | {p.name: p for p in other.parameters}
        samples = []
        for _ in range(points):
            values = {}
            for name, p in specs.items():
                v = p.default * rng.uniform(0.8, 1.2) if p.default != 0 else rng.uniform(0.1, 1.0)
                values[name] = v if p.contains(np.asarray(v)) else p.default
            samples.append(values)
        with float64():
            a = [[np.asarray(X) for X in mine.build({k: jnp.asarray(v[k]) for k in mine.parameter_names})]
                 for v in samples]
            b = [[np.asarray(X) for X in other.build({k: jnp.asarray(v[k]) for k in other.parameter_names})]
                 for v in samples]
        used: set[int] = set()
        for m, label in enumerate("MDK"):
            X = (self.M, self.D, self.K)[m]
            for i in range(mine.ndof):
                for j in range(mine.ndof):
                    for s, values in enumerate(samples):
                        x, y = a[s][m][i, j], b[s][m][i, j]
                        scale = max(np.abs(a[s][m]).max(), np.abs(b[s][m]).max(), 1e-300)
                        if abs(x - y) > rtol * max(abs(x), abs(y)) and abs(x - y) > 1e-14 * scale:
                            diffs.append(
                                f"{label}[{i + 1},{j + 1}]: derived {sp.sstr(X[i, j])} = {x:.12g}, "
                                f"{other.name} = {y:.12g} (at sample point {s + 1})"
                            )
                            used.add(s)
                            break
        for s in sorted(used):
            at = ", ".join(f"{k}={samples[s][k]:.6g}" for k in sorted(samples[s]))
            diffs.append(f"sample point {s + 1}: {at}")
        return diffs
