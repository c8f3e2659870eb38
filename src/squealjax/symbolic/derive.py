"""Kane's method, linearisation about the steady sliding state, and the cache.

:func:`derive` turns a :class:`~squealjax.symbolic.description.Description`
into a :class:`~squealjax.symbolic.model.DerivedModel`:

1. the kinematics (frames, positions, velocities by differentiation in the
   inertial frame ``N``) and the loads are built with
   :mod:`sympy.physics.mechanics`, exactly (no small-angle approximation);
2. ``KanesMethod`` gives the nonlinear equations ``Fr + Fr* = 0``, one per
   generalised speed; the speed of a spun coordinate is the spin
   ``omega . axis`` itself, so its constraint torque enters only its own
   equation, which is solved for the torque and dropped;
3. the remaining equations are linearised about ``q = q0, q' = 0, q'' = 0``
   with each spin at its prescribed value: ``M = dE/dq''``, ``D = dE/dq'``,
   ``K = dE/dq`` at that point, with ``E = -(Fr + Fr*)``. The friction
   direction, the normalised relative sliding velocity, is differentiated as
   it is (no hand linearisation of the unit vector);
4. the zeroth-order equations must vanish there (after solving for the
   declared unknowns); they give the balance (e.g. the driving torque ``M_A``).

Derivations are cached as JSON (the matrices as text in the safe expression
syntax, parsed back without ``eval``) in ``$SQUEALJAX_CACHE_DIR/symbolic``,
else ``$XDG_CACHE_HOME/squealjax/symbolic``, else
``~/.cache/squealjax/symbolic``, keyed by the sha256 of the description.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import sympy as sp
from sympy.physics import mechanics as me
from sympy.physics.vector import ReferenceFrame, Vector

from squealjax.symbolic._expr import parse
from squealjax.symbolic.description import Description
from squealjax.symbolic.errors import DescriptionError
from squealjax.symbolic.model import DerivedModel

#: bump when the derivation changes what it produces (invalidates the cache)
VERSION = "squealjax.symbolic/1"

_COUNTER = {"derivations": 0}


def derivation_count() -> int:
    """How many derivations (not cache hits) this process has run."""
    return _COUNTER["derivations"]


def cache_dir() -> Path:
    """Directory of the derivation cache (see the module docstring)."""
    env = os.environ.get("SQUEALJAX_CACHE_DIR")
    if env:
        return Path(env) / "symbolic"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "squealjax" / "symbolic"


def derive(description: Description, *, cache: bool = True, directory: str | Path | None = None) -> DerivedModel:
    """Derive and linearise ``description`` (served from the cache when possible).

    Args:
        description: the mechanics.
        cache: read and write the on-disk cache.
        directory: cache directory (default :func:`cache_dir`).

    Raises:
        DescriptionError: bad names or expressions, an undetermined contact
            point, friction at zero sliding speed, a linearisation point that
            is not an equilibrium (the residual is reported).
    """
    description.validate()
    key = description.key(VERSION)
    folder = Path(directory) if directory is not None else cache_dir()
    if cache:
        hit = _load(folder / f"{key}.json", description, key)
        if hit is not None:
            return hit
    result = _Derivation(description).run(key)
    _COUNTER["derivations"] += 1
    if cache:
        _store(folder / f"{key}.json", result)
    return result


# ---------------------------------------------------------------------------
def _assumptions(p) -> dict[str, bool]:
    lower = float(p.lower)
    if lower > 0 or (lower == 0 and p.lower_open):
        return {"positive": True}
    if lower >= 0:
        return {"nonnegative": True}
    upper = float(p.upper)
    if upper < 0 or (upper == 0 and p.upper_open):
        return {"negative": True}
    if upper <= 0:
        return {"nonpositive": True}
    return {"real": True}


def _simplify(expr: sp.Expr, *, thorough: bool = False) -> sp.Expr:
    """A readable canonical form: the expanded sum of terms, each over its
    denominator (as papers print them). With ``thorough``, where functions
    (e.g. trigonometric ones) remain, ``sympy.simplify`` is tried as well and
    wins if it removes symbols (an identity such as sin**2 + cos**2 = 1, or a
    residual that vanishes) or is much shorter."""
    expr = sp.sympify(expr)
    if expr.is_number:
        return expr
    expanded = sp.expand(sp.cancel(expr))
    if expanded == 0 or not expanded.atoms(sp.Function) or not thorough:
        return expanded
    simple = sp.simplify(expr)
    # prefer the expanded sum of terms (the way papers print them) unless
    # simplify found a shorter form or identities that remove symbols
    if expanded.free_symbols == simple.free_symbols and sp.count_ops(expanded) <= 1.5 * sp.count_ops(simple) + 2:
        return expanded
    return simple


class _InvSqrt(sp.Function):
    """``1/sqrt(x)``, kept unevaluated while deriving and linearising.

    The friction direction is ``v_rel * _InvSqrt(v_rel . v_rel)``: it is
    differentiated exactly (``d/dx x**-1/2 = -x**-3/2 / 2``), and only at the
    linearisation point is its argument, the squared steady sliding speed,
    simplified (e.g. ``Omega**2*r**2*(sin(psi)**2 + cos(psi)**2)`` to
    ``Omega**2*r**2``) and the root taken.
    """

    nargs = 1

    def fdiff(self, argindex=1):
        return -_InvSqrt(self.args[0]) ** 3 / 2


class _Derivation:
    def __init__(self, desc: Description):
        self.desc = desc
        self.t = me.dynamicsymbols._t
        self.N = ReferenceFrame("N")
        self.O = me.Point("O")
        self.O.set_vel(self.N, 0)
        self.ns: dict[str, object] = {"N": self.N}
        self.params = {p.name: sp.Symbol(p.name, **_assumptions(p)) for p in desc.parameters}
        self.ns.update(self.params)
        self.unknowns = {u: sp.Symbol(u, real=True) for u in desc.unknowns}
        self.ns.update(self.unknowns)
        self.reactions = {s.reaction: sp.Symbol(s.reaction, real=True) for s in desc.spins}
        self.ns.update(self.reactions)
        self.q = {c.name: me.dynamicsymbols(c.name, real=True) for c in desc.coordinates}
        self.ns.update(self.q)
        self.spun = {s.coordinate: s for s in desc.spins}
        self.frames: dict[str, ReferenceFrame] = {"N": self.N}
        self.omega: dict[str, Vector] = {"N": Vector(0)}  # angular velocity of each body/particle
        self.position: dict[str, Vector] = {"N": Vector(0)}
        self.spin_axis: dict[str, Vector] = {}
        self._points = 0
        for p in desc.parameters:
            if p.default_rule:
                rule = self.scalar(p.default_rule, f"parameter {p.name!r}: default_rule")
                stray = {s.name for s in rule.free_symbols} - set(self.params)
                if stray or p.name in {s.name for s in rule.free_symbols}:
                    raise DescriptionError(
                        f"parameter {p.name!r}: default_rule {p.default_rule!r} may use only the other parameters"
                        + (f", not {sorted(stray)}" if stray else "")
                    )

    # -- expressions --------------------------------------------------------
    def scalar(self, text, where: str) -> sp.Expr:
        value = parse(text, self.ns, where=where)
        if isinstance(value, Vector):
            raise DescriptionError(f"{where}: expected a scalar, got the vector {text!r}")
        return sp.sympify(value)

    def vector(self, text, where: str) -> Vector:
        value = parse(text, self.ns, where=where)
        if isinstance(value, Vector):
            return value
        if sp.sympify(value) == 0:
            return Vector(0)
        raise DescriptionError(f"{where}: expected a vector (e.g. r*N.x), got the scalar {text!r}")

    def point(self, position: Vector, velocity: Vector | None = None) -> me.Point:
        self._points += 1
        P = self.O.locatenew(f"P{self._points}", position)
        P.set_vel(self.N, position.dt(self.N) if velocity is None else velocity)
        return P

    # -- the linearisation point -------------------------------------------
    def at_point(self, expr, *, speeds: bool = True):
        """``expr`` at the linearisation point (spun angles stay symbolic)."""
        if speeds:
            expr = me.msubs(expr, self.qdot_map)
            expr = me.msubs(expr, {u.diff(self.t): 0 for u in self.u.values()})
            expr = me.msubs(expr, self.u_point)
        return me.msubs(expr, self.q_point)

    def is_zero(self, expr) -> bool:
        expr = sp.sympify(expr)
        return expr == 0 or sp.simplify(expr) == 0

    # -- build ----------------------------------------------------------------
    def build_kinematics(self) -> None:
        d = self.desc
        self.q0 = {}
        for c in d.coordinates:
            if c.name in self.spun:
                continue
            self.q0[c.name] = self.scalar(c.value, f"coordinate {c.name!r}: value")
        self.theta = {name: sp.Symbol(f"_theta_{name}", real=True) for name in self.spun}
        self.q_point = {self.q[n]: v for n, v in self.q0.items()} | {self.q[n]: th for n, th in self.theta.items()}
        for f in d.frames:
            if f.parent not in self.frames:
                raise DescriptionError(f"frame {f.name!r}: parent {f.parent!r} is not declared before it")
            axis = self.vector(f.axis, f"frame {f.name!r}: axis")
            angle = self.scalar(f.angle, f"frame {f.name!r}: angle")
            if self.is_zero(axis.magnitude()):
                raise DescriptionError(f"frame {f.name!r}: the axis {f.axis!r} is the zero vector")
            F = ReferenceFrame(f.name)
            F.orient_axis(self.frames[f.parent], axis, angle)
            self.frames[f.name] = F
            self.ns[f.name] = F
        self.bodies = []
        self.body_frames: dict[str, ReferenceFrame] = {}
        for b in d.bodies:
            F = self.frames[b.frame]
            center = self.vector(b.center, f"body {b.name!r}: center")
            mass = self.scalar(b.mass, f"body {b.name!r}: mass")
            I = [self.scalar(x, f"body {b.name!r}: inertia") for x in b.inertia] + [0] * (6 - len(b.inertia))
            C = self.point(center)
            self.bodies.append(me.RigidBody(b.name, C, F, mass, (me.inertia(F, *I), C)))
            self.body_frames[b.name] = F
            self.omega[b.name] = F.ang_vel_in(self.N)
            self.position[b.name] = center
            self.ns[b.name] = center
        for p in d.particles:
            position = self.vector(p.position, f"particle {p.name!r}: position")
            mass = self.scalar(p.mass, f"particle {p.name!r}: mass")
            self.bodies.append(me.Particle(p.name, self.point(position), mass))
            self.omega[p.name] = Vector(0)
            self.position[p.name] = position
            self.ns[p.name] = position
        for p in d.points:
            self.ns[p.name] = self.vector(p.position, f"point {p.name!r}: position")
        if not self.bodies:
            raise DescriptionError(f"description {d.name!r} has no bodies or particles (nothing has inertia)")

    def build_speeds(self) -> None:
        t = self.t
        self.u: dict[str, sp.Function] = {}
        kd = []
        self.u_point = {}
        for c in self.desc.coordinates:
            q = self.q[c.name]
            if c.name in self.spun:
                s = self.spun[c.name]
                u = me.dynamicsymbols(f"_w_{c.name}", real=True)
                axis = self.vector(s.axis, f"spin of {s.body!r}: axis")
                value = self.scalar(s.value, f"spin of {s.body!r}: value")
                spin = self.omega[s.body].dot(axis)
                if self.is_zero(self.at_point(spin.diff(q.diff(t)), speeds=False)):
                    raise DescriptionError(
                        f"spin of {s.body!r}: omega.{s.axis} does not involve {c.name}' at the linearisation point, "
                        f"so {c.name!r} cannot carry the spin; name the coordinate of the rotation about that axis"
                    )
                kd.append(u - spin)
                self.u_point[u] = value
                self.spin_axis[c.name] = axis
            else:
                u = me.dynamicsymbols(f"_u_{c.name}", real=True)
                kd.append(u - q.diff(t))
                self.u_point[u] = 0
            self.u[c.name] = u
        self.km = me.KanesMethod(self.N, q_ind=list(self.q.values()), u_ind=list(self.u.values()), kd_eqs=kd)
        self.qdot_map = self.km.kindiffdict()

    def build_loads(self) -> None:
        d, t, N = self.desc, self.t, self.N
        loads: list = []
        self.contact_forces: dict[str, sp.Expr] = {}
        for i, s in enumerate(d.springs):
            where = f"spring {s.name or i}"
            ra, rb = self.vector(s.a, f"{where}: a"), self.vector(s.b, f"{where}: b")
            k = self.scalar(s.stiffness, f"{where}: stiffness")
            pre = self.scalar(s.preload, f"{where}: preload")
            if s.direction is not None:
                e = self.vector(s.direction, f"{where}: direction")
                ext = (rb - ra).dot(e)
                delta = ext - self.at_point(ext, speeds=False)
            else:
                dv = rb - ra
                length = sp.sqrt(dv.dot(dv))
                L0 = self.at_point(length, speeds=False)
                if self.is_zero(L0):
                    raise DescriptionError(f"{where}: a and b coincide at the linearisation point, so its direction is undefined; give direction=")
                e = dv / length
                delta = length - (self.scalar(s.length, f"{where}: length") if s.length is not None else L0)
            F = -(pre + k * delta) * e
            loads += [(self.point(rb), F), (self.point(ra), -F)]
        for i, s in enumerate(d.dampers):
            where = f"damper {s.name or i}"
            ra, rb = self.vector(s.a, f"{where}: a"), self.vector(s.b, f"{where}: b")
            c = self.scalar(s.damping, f"{where}: damping")
            if s.direction is not None:
                e = self.vector(s.direction, f"{where}: direction")
            else:
                dv = rb - ra
                if self.is_zero(self.at_point(dv.magnitude(), speeds=False)):
                    raise DescriptionError(f"{where}: a and b coincide at the linearisation point; give direction=")
                e = dv.normalize()
            F = -c * (rb.dt(N) - ra.dt(N)).dot(e) * e
            loads += [(self.point(rb), F), (self.point(ra), -F)]
        for ts in d.torsion_springs:
            where = f"torsion spring on {ts.body!r}"
            axis = self.vector(ts.axis, f"{where}: axis")
            angle = self.scalar(ts.angle, f"{where}: angle")
            k = self.scalar(ts.stiffness, f"{where}: stiffness")
            c = self.scalar(ts.damping, f"{where}: damping")
            T = -(k * angle + c * angle.diff(t)) * axis
            loads.append((self.body_frame(ts.body), T))
            if ts.reference != "N":
                loads.append((self.body_frame(ts.reference), -T))
        for f in d.forces:
            loads.append((self.point(self.vector(f.point, "force: point")), self.vector(f.vector, "force: vector")))
        for tq in d.torques:
            loads.append((self.body_frame(tq.body), self.vector(tq.vector, f"torque on {tq.body!r}")))
        for s in d.spins:
            loads.append((self.body_frame(s.body), self.reactions[s.reaction] * self.spin_axis[s.coordinate]))
        for c in d.contacts:
            loads += self.contact(c)
        self.loads = loads

    def body_frame(self, name: str) -> ReferenceFrame:
        if name not in self.body_frames:
            raise DescriptionError(f"{name!r} is not a rigid body")
        return self.body_frames[name]

    def contact(self, c) -> list:
        t, N = self.t, self.N
        where = f"contact {c.name!r}"
        sp0 = self.vector(c.surface_point, f"{where}: surface_point")
        n = self.vector(c.normal, f"{where}: normal")
        bp = self.vector(c.base_point, f"{where}: base_point")
        e = self.vector(c.direction, f"{where}: direction")
        pre = self.scalar(c.preload, f"{where}: preload")
        k = self.scalar(c.stiffness, f"{where}: stiffness")
        dmp = self.scalar(c.damping, f"{where}: damping")
        mu = self.scalar(c.mu, f"{where}: mu")
        vs = self.vector(c.surface_velocity, f"{where}: surface_velocity")
        for label, vec in (("normal", n), ("direction", e)):
            if not self.is_zero(self.at_point(vec.dot(vec), speeds=False) - 1):
                raise DescriptionError(f"{where}: {label} must be a unit vector, got {getattr(c, label)!r}")
        den = e.dot(n)
        den0 = self.at_point(den, speeds=False)
        if self.is_zero(den0):
            raise DescriptionError(
                f"{where}: the follower's line ({c.direction}) is parallel to the surface (normal {c.normal}) "
                "at the linearisation point, so the geometry does not determine the contact point"
            )
        if sp.simplify(den0).is_positive:
            raise DescriptionError(
                f"{where}: the normal {c.normal} and the pressing direction {c.direction} point the same way; "
                "give the outward normal of the surface (pointing toward the follower, against direction)"
            )
        if not self.is_zero(self.at_point((sp0 - bp).dot(n), speeds=False)):
            gap = sp.simplify(self.at_point((sp0 - bp).dot(n), speeds=False))
            raise DescriptionError(
                f"{where}: the follower's line point {c.base_point} is not on the surface at the "
                f"linearisation point (normal gap {gap}); put base_point where the follower touches the plane"
            )
        s = (sp0 - bp).dot(n) / den  # follower displacement along e
        P = bp + s * e
        vP = P.dt(N)
        v_surface_material = sp0.dt(N) + self.omega[c.surface].cross(P - sp0)
        v_rel = v_surface_material + vs - vP
        speed2 = v_rel.dot(v_rel)
        speed2_0 = sp.simplify(self.at_point(speed2))
        if speed2_0 == 0:
            raise DescriptionError(
                f"{where}: the sliding speed is zero at the linearisation point, so the friction direction is "
                "undefined (Coulomb friction needs steady sliding: give the surface a spin or a surface_velocity)"
            )
        r = v_rel * _InvSqrt(speed2)
        normal = (pre - k * s - dmp * s.diff(t)) / (-n.dot(e) - mu * r.dot(e))
        self.contact_forces[c.name] = normal
        Fc = normal * n + mu * normal * r  # on the follower, from the surface
        loads = []
        if c.surface != "N":
            loads.append((self.point(P, v_surface_material), -Fc))
        if c.base != "N":
            vb = bp.dt(N) + self.omega[c.base].cross(P - bp)
            loads.append((self.point(P, vb), Fc))
        return loads

    # -- equations ------------------------------------------------------------
    def run(self, key: str) -> DerivedModel:
        self.build_kinematics()
        self.build_speeds()
        self.build_loads()
        fr, frstar = self.km.kanes_equations(self.bodies, self.loads)
        E = -(fr + frstar)
        names = [c.name for c in self.desc.coordinates]
        free = [n for n in names if n not in self.spun]
        t = self.t
        # plain symbols for the state, the spins at their values
        qs = {n: sp.Symbol(f"_q_{n}", real=True) for n in free}
        us = {n: sp.Symbol(f"_u_{n}", real=True) for n in free}
        ud = {n: sp.Symbol(f"_ud_{n}", real=True) for n in free}
        first = {self.u[n].diff(t): ud[n] for n in free} | {self.u[n].diff(t): 0 for n in self.spun}
        second = ({self.u[n]: us[n] for n in free} | {self.u[n]: self.u_point[self.u[n]] for n in self.spun}
                  | {self.q[n]: qs[n] for n in free} | {self.q[n]: self.theta[n] for n in self.spun})
        # one structural pass: a derivative node is replaced before its argument is reached
        rows = [E[i].xreplace(first | second) for i in range(len(names))]
        leftover = set().union(*(me.find_dynamicsymbols(r) for r in rows))
        if leftover:  # pragma: no cover - guards against a sympy behaviour change
            raise DescriptionError(f"internal: time-dependent terms left after substitution: {leftover}")
        # eliminate each spin's constraint torque with its own equation
        balance: dict[str, sp.Expr] = {}
        point = {qs[n]: self.q0[n] for n in free} | {us[n]: 0 for n in free} | {ud[n]: 0 for n in free}
        for n in self.spun:
            s = self.spun[n]
            R = self.reactions[s.reaction]
            i = names.index(n)
            g = sp.diff(rows[i], R)
            if self.is_zero(g.xreplace(point)):
                raise DescriptionError(f"spin of {s.body!r}: its constraint torque does not enter its equation")
            a = rows[i].xreplace({R: 0})
            solution = -a / g
            for j, row in enumerate(rows):
                if j != i and R in row.free_symbols:
                    rows[j] = row.xreplace({R: solution})
            balance[s.reaction] = solution.xreplace(point)
        rows = [rows[names.index(n)] for n in free]
        # linearise: derivative in each state variable with the others at the point
        n_free = len(free)
        M = sp.zeros(n_free)
        D = sp.zeros(n_free)
        K = sp.zeros(n_free)
        zeroth = sp.zeros(n_free, 1)
        for i, row in enumerate(rows):
            zeroth[i] = row.xreplace(point)
            for j, name in enumerate(free):
                for target, var in ((M, ud[name]), (D, us[name]), (K, qs[name])):
                    others = {k: v for k, v in point.items() if k is not var}
                    target[i, j] = sp.diff(row.xreplace(others), var).xreplace({var: point[var]})
        contact_forces = {name: self.at_point(f) for name, f in self.contact_forces.items()}
        roots: dict[sp.Expr, sp.Expr] = {}

        def root(arg):  # 1/sqrt of the squared steady sliding speed, simplified once
            if arg not in roots:
                roots[arg] = 1 / sp.sqrt(_simplify(arg, thorough=True))
            return roots[arg]

        def unroot(x):
            return x.replace(_InvSqrt, root) if x.has(_InvSqrt) else x

        M, D, K, zeroth = (X.applyfunc(unroot) for X in (M, D, K, zeroth))
        balance = {k: unroot(v) for k, v in balance.items()}
        contact_forces = {k: unroot(v) for k, v in contact_forces.items()}
        # unknowns (e.g. prestress) from the zeroth-order balance
        zeroth = zeroth.applyfunc(lambda x: _simplify(x, thorough=True))
        if self.unknowns:
            sol = sp.solve(list(zeroth), list(self.unknowns.values()), dict=True)
            if len(sol) != 1:
                raise DescriptionError(
                    f"the zeroth-order balance does not determine the unknowns {list(self.unknowns)} "
                    f"uniquely; zeroth-order residual: {self._residual_text(zeroth, free)}"
                )
            sol = sol[0]
            missing = [u for u, sym in self.unknowns.items() if sym not in sol]
            if missing:
                raise DescriptionError(f"the zeroth-order balance does not determine the unknowns {missing}")
            zeroth = zeroth.xreplace(sol).applyfunc(lambda x: _simplify(x, thorough=True))
            M, D, K = (X.xreplace(sol) for X in (M, D, K))
            balance = {k: v.xreplace(sol) for k, v in balance.items()}
            balance.update({u: sol[sym] for u, sym in self.unknowns.items()})
        if any(x != 0 for x in zeroth):
            raise DescriptionError(
                "the linearisation point is not an equilibrium: zeroth-order residual "
                f"{self._residual_text(zeroth, free)}; move the point (coordinate values), add a preload, "
                "or declare the static loads that hold it as unknowns"
            )
        theta = set(self.theta.values())

        def finish(x):  # trigonometric simplification only where a spun angle must cancel
            x = _simplify(x)
            return _simplify(x, thorough=True) if x.free_symbols & theta else x

        M, D, K = (X.applyfunc(finish) for X in (M, D, K))
        for label, X in (("M", M), ("D", D), ("K", K)):
            if any(th in X.free_symbols for th in theta):
                raise DescriptionError(
                    f"the linearised {label} depends on the angle of a spun coordinate ({', '.join(self.spun)}), "
                    "so steady rotation is not a steady state of these equations (a non-axisymmetric body or contact?)"
                )
        balance = {k: _simplify(v) for k, v in balance.items()}
        contact_forces = {k: _simplify(v) for k, v in contact_forces.items()}
        plain = {sym: sp.Symbol(name) for name, sym in (self.params | self.unknowns | self.reactions).items()}
        to_plain = lambda x: sp.sympify(x).xreplace(plain)  # noqa: E731
        return DerivedModel(
            description=self.desc,
            coordinates=tuple(free),
            M=sp.ImmutableMatrix(M.applyfunc(to_plain)),
            D=sp.ImmutableMatrix(D.applyfunc(to_plain)),
            K=sp.ImmutableMatrix(K.applyfunc(to_plain)),
            balance={k: to_plain(v) for k, v in balance.items()},
            contact_forces={k: to_plain(v) for k, v in contact_forces.items()},
            key=key,
            from_cache=False,
        )

    @staticmethod
    def _residual_text(zeroth, free) -> str:
        return "; ".join(f"equation of {n}: {sp.sstr(z)}" for n, z in zip(free, zeroth))


# -- cache ------------------------------------------------------------------
def _store(path: Path, model: DerivedModel) -> None:
    data = {
        "version": VERSION,
        "key": model.key,
        "name": model.description.name,
        "coordinates": list(model.coordinates),
        "M": [[sp.sstr(x) for x in model.M.row(i)] for i in range(model.M.rows)],
        "D": [[sp.sstr(x) for x in model.D.row(i)] for i in range(model.D.rows)],
        "K": [[sp.sstr(x) for x in model.K.row(i)] for i in range(model.K.rows)],
        "balance": {k: sp.sstr(v) for k, v in model.balance.items()},
        "contact_forces": {k: sp.sstr(v) for k, v in model.contact_forces.items()},
        "srepr": {"M": sp.srepr(model.M), "D": sp.srepr(model.D), "K": sp.srepr(model.K)},
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".json")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=1)
        os.replace(tmp, path)
    except OSError:  # an unwritable cache only costs a re-derivation
        return


def _load(path: Path, description: Description, key: str) -> DerivedModel | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("version") != VERSION or data.get("key") != key:
        return None
    names = [p.name for p in description.parameters] + list(description.unknowns) + [s.reaction for s in description.spins]
    ns = {name: sp.Symbol(name) for name in names}
    try:
        def matrix(rows):
            return sp.ImmutableMatrix([[sp.sympify(parse(x, ns, where="cache")) for x in row] for row in rows])

        return DerivedModel(
            description=description,
            coordinates=tuple(data["coordinates"]),
            M=matrix(data["M"]), D=matrix(data["D"]), K=matrix(data["K"]),
            balance={k: sp.sympify(parse(v, ns, where="cache")) for k, v in data["balance"].items()},
            contact_forces={k: sp.sympify(parse(v, ns, where="cache")) for k, v in data["contact_forces"].items()},
            key=key,
            from_cache=True,
        )
    except (DescriptionError, KeyError, TypeError, ValueError):
        return None

