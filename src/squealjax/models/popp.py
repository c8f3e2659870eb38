"""Popp et al.: a disk section between two pads, eqs. (4) and (5).

Coordinates ``q = (x, phi)``: translation (m) and rotation (rad) of the pad
assembly. ``c3`` is the contact stiffness, ``s`` and ``h`` lever arms (m).

Both equations are implemented exactly as printed. As printed, eq. (5) with
``N0 = 0`` does **not** reduce to eq. (4): the ``mu*h*s`` term of K22 has the
opposite sign (``- mu*h*s`` in (4), ``+ mu*h*s`` in (5)). The seed does not
say which is right; ``popp`` and ``popp-preload`` keep both, so results can be
compared with either.

Eq. (6), for (4) without damping: instability needs ``s != 0`` and
``mu > s/h > 0``.

The seed gives no numbers: every default below is an illustrative choice,
not a value from the paper.
"""

from __future__ import annotations

from squealjax.models._base import Model, Parameter, matrix, register


def _common(p):
    M = matrix([[p["m"], 0.0], [0.0, p["J"]]])
    D = matrix([[p["d1"], 0.0], [0.0, p["d2"]]])
    return M, D


def _matrices_eq4(p):
    c1, c2, c3, s, h, mu = p["c1"], p["c2"], p["c3"], p["s"], p["h"], p["mu"]
    M, D = _common(p)
    K = matrix([[c1 + c3, -c3 * s], [-c3 * (s - mu * h), c2 + c3 * (s**2 - mu * h * s)]])
    return M, D, K


def _matrices_eq5(p):
    c1, c2, c3, s, h, mu, N0 = p["c1"], p["c2"], p["c3"], p["s"], p["h"], p["mu"], p["N0"]
    M, D = _common(p)
    K = matrix(
        [
            [c1 + c3, -c3 * s],
            [-c3 * (s - mu * h), c2 + c3 * (s**2 + mu * h * s) + 2 * N0 * (h * (1 + mu**2) + mu * s)],
        ]
    )
    return M, D, K


_PARAMETERS = (
    Parameter("m", "kg", 1.0, "mass (illustrative default)", 0.0, lower_open=True),
    Parameter("J", "kg m^2", 6.0e-4, "moment of inertia (illustrative default)", 0.0, lower_open=True),
    Parameter("d1", "N s/m", 1.0, "translational damping (illustrative default)", 0.0),
    Parameter("d2", "N m s/rad", 1.0e-3, "rotational damping (illustrative default)", 0.0),
    Parameter("c1", "N/m", 1.0e5, "translational support stiffness (illustrative default)", 0.0),
    Parameter("c2", "N m/rad", 1.0e2, "rotational support stiffness (illustrative default)", 0.0),
    Parameter("c3", "N/m", 1.0e5, "contact stiffness (illustrative default)", 0.0),
    Parameter("s", "m", 0.01, "lever arm of the contact force (illustrative default)"),
    Parameter("h", "m", 0.02, "lever arm of the friction force (illustrative default)"),
    Parameter("mu", "-", 0.3, "friction coefficient (illustrative default)", 0.0),
)

_SIGN_NOTE = (
    "As printed, eq. (5) with N0 = 0 does not reduce to eq. (4): the sign of mu*h*s in K22 differs. "
    "Both are implemented as printed. Defaults are illustrative (the seed prints none)."
)

POPP = register(
    Model(
        name="popp",
        title="disk section with two pads (Popp et al.), eq. (4)",
        reference="seed eq. (4); undamped instability condition eq. (6)",
        ndof=2,
        parameters=_PARAMETERS,
        matrices=_matrices_eq4,
        notes=_SIGN_NOTE,
    )
)

POPP_PRELOAD = register(
    Model(
        name="popp-preload",
        title="disk section with two pads and preload (Popp et al.), eq. (5)",
        reference="seed eq. (5)",
        ndof=2,
        parameters=_PARAMETERS + (Parameter("N0", "N", 100.0, "preload (illustrative default)", 0.0),),
        matrices=_matrices_eq5,
        notes=_SIGN_NOTE,
    )
)
