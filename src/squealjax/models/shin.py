"""Shin et al.: pad and disk as two oscillators coupled by a falling friction law, eqs. (1)-(2).

Coordinates ``q = (x1, x2)``: pad and disk displacement (m). The friction
force ``N*mu(v_rel)`` with a characteristic falling at slope ``alpha``
(``mu' = -alpha``, in s/m) adds the damping ``-N*alpha`` (negative damping)
to both equations. ``mu_s`` and ``v0`` only shift the equilibrium and do not
enter the linear stability, so they are not parameters here.

The seed gives no numbers: every default below is an illustrative choice
(a light pad on a heavier disk, lightly damped), not a value from the paper.
"""

from __future__ import annotations

from squealjax.models._base import Model, Parameter, matrix, register


def _matrices(p):
    m1, m2, c1, c2, k1, k2 = p["m1"], p["m2"], p["c1"], p["c2"], p["k1"], p["k2"]
    na = p["N"] * p["alpha"]
    M = matrix([[m1, 0.0], [0.0, m2]])
    D = matrix([[c1 - na, na], [na, c2 - na]])
    K = matrix([[k1, 0.0], [0.0, k2]])
    return M, D, K


SHIN = register(
    Model(
        name="shin",
        title="pad and disk oscillators with a falling friction characteristic (Shin et al.)",
        reference="seed eqs. (1)-(2)",
        ndof=2,
        parameters=(
            Parameter("m1", "kg", 0.5, "pad mass (illustrative default)", 0.0, lower_open=True),
            Parameter("m2", "kg", 2.0, "disk (modal) mass (illustrative default)", 0.0, lower_open=True),
            Parameter("c1", "N s/m", 2.0, "pad damping (illustrative default)", 0.0),
            Parameter("c2", "N s/m", 5.0, "disk damping (illustrative default)", 0.0),
            Parameter("k1", "N/m", 2.0e4, "pad stiffness (illustrative default)", 0.0),
            Parameter("k2", "N/m", 1.28e5, "disk stiffness (illustrative default)", 0.0),
            Parameter("N", "N", 1000.0, "normal force (illustrative default)", 0.0),
            Parameter("alpha", "s/m", 1.0e-3,
                      "slope of the falling friction characteristic, mu'(v) = -alpha (illustrative default)"),
        ),
        matrices=_matrices,
        notes="Defaults are illustrative (the seed prints none). Instability is negative damping: "
        "it sets in when N*alpha outweighs the structural damping.",
    )
)
