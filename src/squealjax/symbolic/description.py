"""The description language: rigid bodies and particles, springs, dampers,
point contacts with Coulomb friction, and prescribed spins.

A :class:`Description` is plain data (frozen dataclasses of strings and
numbers), written in Python or read from a TOML file with
:func:`load_description`. Every quantity is an expression string in the safe
syntax of :mod:`squealjax.symbolic._expr`: numbers, the names declared in the
description (parameters, coordinates, unknowns, bodies, particles, points),
``+ - * / **``, functions such as ``sin``/``cos``/``sqrt`` and the axes of the
frames, ``N.x, N.y, N.z`` for the inertial frame ``N`` and ``A.x`` ... for a
declared frame ``A``. Vectors are absolute (from the fixed origin, in any mix
of frames): the position of a body's centre, of a particle, of a point, of a
contact's surface point and follower line.

Conventions (also in ``docs``):

* coordinates are the generalised coordinates ``q``; their speeds are
  ``q'``, except a coordinate named by a :class:`Spin`, whose speed is
  replaced by the spin ``omega . axis`` and prescribed.
* the model is linearised about ``q = value`` (default 0), ``q' = 0``, with
  each spin at its prescribed value (the steady sliding state).
* a :class:`Contact` is a massless follower (a brake pad) that slides on a
  straight line fixed in its ``base`` (``N``, a body or a particle) and is
  pressed, by ``preload - stiffness*s - damping*s'`` along ``direction``
  (``s``: its displacement along ``direction`` from the linearisation point),
  onto a plane fixed in its ``surface`` body. The contact point is where the
  line meets the plane. Friction is Coulomb's, ``mu`` times the normal force,
  along the relative sliding velocity (surface material point minus follower,
  plus ``surface_velocity`` for a belt); on the surface body it acts the
  other way. The normal force follows from the follower's balance along its
  line, friction included.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import keyword
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from squealjax.errors import describe_toml_error
from squealjax.symbolic.errors import DescriptionError

#: names a description may not use for its own parameters, coordinates, ...
RESERVED = frozenset({
    "N",  # the inertial frame
    "t",  # time
    "pi",
    "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sqrt", "exp", "log",
    "sinh", "cosh", "tanh", "Abs",
})

Expr = str  # an expression in the safe syntax (numbers are accepted too)


@dataclass(frozen=True)
class Param:
    """A named parameter (becomes a :class:`squealjax.Parameter` of the model).

    ``lower``/``upper`` (with ``*_open``) are the physical bounds; they also set
    the sympy assumptions used while deriving (``lower >= 0``: nonnegative,
    ``lower > 0`` or open at 0: positive), so the derivation is valid inside
    the bounds only (e.g. ``Omega > 0``).
    """

    name: str
    unit: str = "-"
    default: float = 1.0
    description: str = ""
    lower: float = -math.inf
    upper: float = math.inf
    lower_open: bool = False
    upper_open: bool = False
    default_rule: str | None = None


@dataclass(frozen=True)
class Coordinate:
    """A generalised coordinate, linearised about ``value``."""

    name: str
    value: Expr = "0"
    unit: str = "rad"
    description: str = ""


@dataclass(frozen=True)
class Frame:
    """Frame ``name``: ``parent`` rotated by ``angle`` about ``axis`` (a vector
    fixed in ``parent``, e.g. ``"N.x"``), right-handed."""

    name: str
    parent: str
    axis: Expr
    angle: Expr


@dataclass(frozen=True)
class Body:
    """A rigid body fixed in ``frame`` with centre of mass at ``center``.

    ``inertia`` is ``(Ixx, Iyy, Izz)`` or ``(Ixx, Iyy, Izz, Ixy, Iyz, Izx)``
    about the centre, in ``frame``'s axes.
    """

    name: str
    frame: str
    inertia: tuple[Expr, ...]
    mass: Expr = "0"
    center: Expr = "0"


@dataclass(frozen=True)
class Particle:
    """A point mass at ``position``."""

    name: str
    mass: Expr
    position: Expr


@dataclass(frozen=True)
class Point:
    """A named position (usable by name in later expressions)."""

    name: str
    position: Expr


@dataclass(frozen=True)
class Spring:
    """A linear spring between the points at positions ``a`` and ``b``.

    With ``direction`` (a unit vector): the force on ``b`` is
    ``-(preload + stiffness*delta)*direction``, ``delta`` the change of
    ``(b - a) . direction`` from the linearisation point (a spring that keeps
    its direction, as in Hoffmann's model). Without: a spring along the line
    ``a -> b`` of free length ``length`` (default: the length at the
    linearisation point), tension ``preload`` there.
    """

    a: Expr
    b: Expr
    stiffness: Expr
    preload: Expr = "0"
    direction: Expr | None = None
    length: Expr | None = None
    name: str = ""


@dataclass(frozen=True)
class Damper:
    """A linear damper between the points at ``a`` and ``b`` (along the fixed
    unit vector ``direction``, or along the line ``a -> b``)."""

    a: Expr
    b: Expr
    damping: Expr
    direction: Expr | None = None
    name: str = ""


@dataclass(frozen=True)
class TorsionSpring:
    """A torque ``-(stiffness*angle + damping*angle')*axis`` on ``body`` (and
    the opposite on ``reference`` unless that is ``N``)."""

    body: str
    axis: Expr
    angle: Expr
    stiffness: Expr = "0"
    damping: Expr = "0"
    reference: str = "N"


@dataclass(frozen=True)
class Force:
    """A force ``vector`` applied at the point at position ``point`` (fixed in
    the body that position moves with)."""

    point: Expr
    vector: Expr


@dataclass(frozen=True)
class Torque:
    """A torque ``vector`` applied to ``body``."""

    body: str
    vector: Expr


@dataclass(frozen=True)
class Contact:
    """A massless follower (pad) pressed onto a plane, with Coulomb friction.

    Attributes:
        surface: body (or particle, or ``"N"``) the plane is fixed in.
        surface_point, normal: a point of the plane and its outward unit
            normal (pointing toward the follower).
        base: body, particle or ``"N"`` the follower's line is fixed in.
        base_point, direction: a point of that line and its unit direction,
            the direction in which the follower presses on the plane.
        preload, stiffness, damping: the follower's normal loading
            ``preload - stiffness*s - damping*s'`` along ``direction``.
        mu: the (constant) friction coefficient.
        surface_velocity: velocity of the surface's material relative to its
            body (a belt's speed), tangential.
    """

    name: str
    surface: str
    surface_point: Expr
    normal: Expr
    base: str
    base_point: Expr
    direction: Expr
    preload: Expr = "0"
    stiffness: Expr = "0"
    damping: Expr = "0"
    mu: Expr = "0"
    surface_velocity: Expr = "0"


@dataclass(frozen=True)
class Spin:
    """The constraint ``omega(body) . axis = value`` (``axis`` fixed in ``N``).

    The speed of ``coordinate`` is replaced by this spin and prescribed; the
    constraint torque ``reaction*axis`` that keeps it is eliminated, and its
    steady value is reported as the zeroth-order balance (the driving torque).
    """

    body: str
    axis: Expr
    value: Expr
    coordinate: str
    reaction: str = "M_A"


@dataclass(frozen=True)
class Description:
    """A minimal model, as mechanics. See the module docstring."""

    name: str
    coordinates: tuple[Coordinate, ...]
    parameters: tuple[Param, ...]
    frames: tuple[Frame, ...] = ()
    bodies: tuple[Body, ...] = ()
    particles: tuple[Particle, ...] = ()
    points: tuple[Point, ...] = ()
    springs: tuple[Spring, ...] = ()
    dampers: tuple[Damper, ...] = ()
    torsion_springs: tuple[TorsionSpring, ...] = ()
    forces: tuple[Force, ...] = ()
    torques: tuple[Torque, ...] = ()
    contacts: tuple[Contact, ...] = ()
    spins: tuple[Spin, ...] = ()
    unknowns: tuple[str, ...] = ()
    title: str = ""
    reference: str = ""
    notes: str = ""

    # -- identity ----------------------------------------------------------
    def canonical(self) -> str:
        """Canonical JSON text of the description (the cache key's input)."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True, separators=(",", ":"))

    def key(self, version: str) -> str:
        """sha256 of the description and the derivation ``version``."""
        return hashlib.sha256(f"{version}\n{self.canonical()}".encode()).hexdigest()

    # -- checks ------------------------------------------------------------
    def validate(self) -> None:
        """Names: identifiers, unique, not reserved; references resolve."""
        if not self.coordinates:
            raise DescriptionError(f"description {self.name!r} declares no coordinates")
        seen: dict[str, str] = {}

        def declare(name: str, kind: str) -> None:
            if not isinstance(name, str) or not name.isidentifier() or keyword.iskeyword(name) or name.startswith("_"):
                raise DescriptionError(
                    f"{kind} name {name!r} must be a Python identifier that is not a keyword "
                    "and does not start with '_'"
                )
            if name in RESERVED:
                raise DescriptionError(
                    f"{kind} name {name!r} clashes with a reserved name "
                    f"({'the inertial frame' if name == 'N' else 'time' if name == 't' else 'a function or constant'}); "
                    f"rename it (reserved: {', '.join(sorted(RESERVED))})"
                )
            if name in seen:
                raise DescriptionError(f"{kind} name {name!r} is already used by a {seen[name]}; names must be unique")
            seen[name] = kind

        for p in self.parameters:
            declare(p.name, "parameter")
        for c in self.coordinates:
            declare(c.name, "coordinate")
        for u in self.unknowns:
            declare(u, "unknown")
        for s in self.spins:
            declare(s.reaction, "reaction")
        for f in self.frames:
            declare(f.name, "frame")
        for b in self.bodies:
            declare(b.name, "body")
        for p in self.particles:
            declare(p.name, "particle")
        for p in self.points:
            declare(p.name, "point")
        for c in self.contacts:
            declare(c.name, "contact")

        frames = {"N"} | {f.name for f in self.frames}
        for b in self.bodies:
            if b.frame not in frames:
                raise DescriptionError(f"body {b.name!r}: unknown frame {b.frame!r}; frames: {', '.join(sorted(frames))}")
            if len(b.inertia) not in (3, 6):
                raise DescriptionError(
                    f"body {b.name!r}: inertia must be (Ixx, Iyy, Izz) or (Ixx, Iyy, Izz, Ixy, Iyz, Izx), "
                    f"got {len(b.inertia)} entries"
                )
        movers = {b.name for b in self.bodies} | {p.name for p in self.particles}
        for ts in self.torsion_springs:
            for what, name in (("body", ts.body), ("reference", ts.reference)):
                if name != "N" and name not in {b.name for b in self.bodies}:
                    raise DescriptionError(f"torsion spring on {ts.body!r}: {what} {name!r} is not a rigid body")
        for tq in self.torques:
            if tq.body not in {b.name for b in self.bodies}:
                raise DescriptionError(f"torque: {tq.body!r} is not a rigid body")
        for c in self.contacts:
            for what, name in (("surface", c.surface), ("base", c.base)):
                if name != "N" and name not in movers:
                    raise DescriptionError(
                        f"contact {c.name!r}: {what} {name!r} is not 'N', a body or a particle"
                    )
        coords = {c.name for c in self.coordinates}
        spun: set[str] = set()
        for s in self.spins:
            if s.body not in {b.name for b in self.bodies}:
                raise DescriptionError(f"spin: {s.body!r} is not a rigid body")
            if s.coordinate not in coords:
                raise DescriptionError(f"spin of {s.body!r}: {s.coordinate!r} is not a coordinate")
            if s.coordinate in spun:
                raise DescriptionError(f"coordinate {s.coordinate!r} is named by two spins")
            spun.add(s.coordinate)
        if spun == coords:
            raise DescriptionError("every coordinate is prescribed by a spin; nothing is left to vibrate")
        for p in self.parameters:
            if not (isinstance(p.default, (int, float)) and math.isfinite(p.default)):
                raise DescriptionError(f"parameter {p.name!r}: default must be a finite number, got {p.default!r}")


# -- TOML ---------------------------------------------------------------------
_TABLES = {
    "coordinates": Coordinate,
    "parameters": Param,
    "frames": Frame,
    "bodies": Body,
    "particles": Particle,
    "points": Point,
    "springs": Spring,
    "dampers": Damper,
    "torsion_springs": TorsionSpring,
    "forces": Force,
    "torques": Torque,
    "contacts": Contact,
    "spins": Spin,
}
_SCALARS = {"name", "title", "reference", "notes", "unknowns"}


def _item(cls: type, raw: Any, where: str) -> Any:
    if isinstance(raw, str) and cls is Coordinate:
        raw = {"name": raw}
    if not isinstance(raw, dict):
        raise DescriptionError(f"{where}: expected a table, got {raw!r}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = set(raw) - set(names)
    if unknown:
        raise DescriptionError(f"{where}: unknown key(s) {sorted(unknown)}; valid keys: {', '.join(names)}")
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [n for n in required if n not in raw]
    if missing:
        raise DescriptionError(f"{where}: missing key(s) {missing}")
    values = dict(raw)
    if cls is Body:
        values["inertia"] = tuple(values["inertia"])
    if cls is Param:
        for k in ("default", "lower", "upper"):
            if k in values:
                if isinstance(values[k], str) and values[k] in ("inf", "-inf", "+inf"):
                    values[k] = float(values[k])
                if not isinstance(values[k], (int, float)) or isinstance(values[k], bool):
                    raise DescriptionError(f"{where}: {k} must be a number, got {values[k]!r}")
                values[k] = float(values[k])
    return cls(**values)


def parse_description(data: dict[str, Any], *, source: str = "description") -> Description:
    """A :class:`Description` from the dictionary form of the TOML file."""
    if not isinstance(data, dict):
        raise DescriptionError(f"{source}: expected a table at the top level")
    unknown = set(data) - set(_TABLES) - _SCALARS
    if unknown:
        raise DescriptionError(
            f"{source}: unknown top-level key(s) {sorted(unknown)}; valid: {', '.join(sorted(set(_TABLES) | _SCALARS))}"
        )
    for required in ("name", "coordinates", "parameters"):
        if required not in data:
            raise DescriptionError(f"{source}: missing top-level key {required!r}")
    kwargs: dict[str, Any] = {}
    for key, cls in _TABLES.items():
        items = data.get(key, [])
        if not isinstance(items, list):
            raise DescriptionError(f"{source}: {key!r} must be an array of tables ([[{key}]])")
        kwargs[key] = tuple(_item(cls, raw, f"{source}: {key}[{i}]") for i, raw in enumerate(items))
    unknowns = data.get("unknowns", [])
    if not isinstance(unknowns, list) or not all(isinstance(u, str) for u in unknowns):
        raise DescriptionError(f"{source}: 'unknowns' must be a list of names")
    for key in ("name", "title", "reference", "notes"):
        if key in data and not isinstance(data[key], str):
            raise DescriptionError(f"{source}: {key!r} must be a string")
    desc = Description(
        name=data["name"], unknowns=tuple(unknowns),
        title=data.get("title", ""), reference=data.get("reference", ""), notes=data.get("notes", ""),
        **kwargs,
    )
    desc.validate()
    return desc


def load_description(path: str | Path) -> Description:
    """Read a TOML description file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DescriptionError(f"cannot read description {str(path)!r}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DescriptionError(f"{path}: not valid TOML ({describe_toml_error(exc, text)})") from None
    return parse_description(data, source=str(path))


__all__ = [
    "Body", "Contact", "Coordinate", "Damper", "Description", "Force", "Frame", "Param", "Particle",
    "Point", "RESERVED", "Spin", "Spring", "Torque", "TorsionSpring", "load_description", "parse_description",
]
