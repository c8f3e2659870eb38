"""Hoffmann, Gaul et al.: a block on a moving belt, held by three springs, eq. (3).

Coordinates ``q = (x, y)``: tangential and normal displacement of the block
(m). Springs ``k1``, ``k2`` are inclined at ``alpha1``, ``alpha2`` (rad), ``k3``
is the normal contact stiffness. There is no damping: stable points are only
marginally stable (purely imaginary eigenvalues), and instability is pure mode
coupling. The flutter boundary is

    (k11 - k22)**2 + 4*k21*(k12 - mu*k3) = 0.

The seed gives no numbers: every default below is an illustrative choice,
not a value from the paper.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from squealjax.models._base import Model, Parameter, matrix, register


def stiffness_entries(p):
    """``(k11, k12, k21, k22)`` of eq. (3) before the friction term."""
    c1, s1 = jnp.cos(p["alpha1"]), jnp.sin(p["alpha1"])
    c2, s2 = jnp.cos(p["alpha2"]), jnp.sin(p["alpha2"])
    k11 = p["k1"] * c1**2 + p["k2"] * c2**2
    k12 = p["k1"] * s1 * c1 + p["k2"] * s2 * c2
    k22 = p["k1"] * s1**2 + p["k2"] * s2**2 + p["k3"]
    return k11, k12, k12, k22


def _matrices(p):
    k11, k12, k21, k22 = stiffness_entries(p)
    m = p["m"]
    M = matrix([[m, 0.0], [0.0, m]])
    D = jnp.zeros_like(M)  # undamped; batch shape like M (a (2, 2) zero matrix * m does not broadcast)
    K = matrix([[k11, k12 - p["mu"] * p["k3"]], [k21, k22]])
    return M, D, K


HOFFMANN = register(
    Model(
        name="hoffmann",
        title="mode-coupling block on a belt, undamped (Hoffmann, Gaul et al.)",
        reference="seed eq. (3)",
        ndof=2,
        parameters=(
            Parameter("m", "kg", 1.0, "block mass (illustrative default)", 0.0, lower_open=True),
            Parameter("k1", "N/m", 2.0e4, "first inclined spring (illustrative default)", 0.0),
            Parameter("k2", "N/m", 1.0e4, "second inclined spring (illustrative default)", 0.0),
            Parameter("k3", "N/m", 2.0e4, "normal contact stiffness (illustrative default)", 0.0),
            Parameter("alpha1", "rad", math.pi / 6, "inclination of k1 (illustrative default)", -math.pi, math.pi),
            Parameter("alpha2", "rad", 5 * math.pi / 6, "inclination of k2 (illustrative default)", -math.pi, math.pi),
            Parameter("mu", "-", 0.2, "friction coefficient (illustrative default)", 0.0),
        ),
        matrices=_matrices,
        notes="Undamped: stable points are marginally stable. Defaults are illustrative (the seed prints none).",
    )
)
