"""von Wagner, Hochlenert & Hagedorn's wobbling disk between two pads, eq. (36).

Coordinates ``q = (q1, q2)``: the two tilt angles of the rigid disk (rad).
Defaults are the paper's values (Section 4). ``Omega`` enters as ``1/Omega``
(friction-induced damping, large at low speed) and in the gyroscopic terms
``+-Phi*Omega``, so ``Omega > 0``. The braking torque is ``M_A = 2*mu*r*N0``
(eq. 35).
"""

from __future__ import annotations

import math

from squealjax.models._base import Model, Parameter, matrix, register


def _matrices(p):
    h, r, Theta, Phi = p["h"], p["r"], p["Theta"], p["Phi"]
    k_t, d_t, k, d = p["k_t"], p["d_t"], p["k"], p["d"]
    N0, mu, Omega = p["N0"], p["mu"], p["Omega"]
    M = matrix([[Theta, 0.0], [0.0, Theta]])
    D = matrix(
        [
            [mu * N0 * h**2 / (2 * r * Omega) + 2 * d * r**2 + d_t, Phi * Omega],
            [-Phi * Omega - mu * d * h * r, d_t],
        ]
    )
    K = matrix(
        [
            [k_t + 2 * k * r**2 + N0 * h, mu * N0 * h**2 / (2 * r)],
            [-mu * (k * h * r + 2 * N0 * r), k_t + (1 + mu**2) * N0 * h],
        ]
    )
    return M, D, K


VONWAGNER = register(
    Model(
        name="vonwagner",
        title="wobbling disk between two pads (von Wagner, Hochlenert, Hagedorn 2007)",
        reference="J. Sound Vib. 302 (2007) 527-539, eq. (36); defaults from Section 4",
        ndof=2,
        parameters=(
            Parameter("h", "m", 0.02, "disk thickness", 0.0, lower_open=True),
            Parameter("r", "m", 0.13, "radius of the pad contact points", 0.0, lower_open=True),
            Parameter("Theta", "kg m^2", 0.16, "disk moment of inertia about a diameter", 0.0, lower_open=True),
            Parameter("Phi", "kg m^2", 0.32, "polar moment of inertia of the disk", 0.0, lower_open=True,
                      default_rule="2*Theta"),
            Parameter("k_t", "N m/rad", 1.88e7, "rotational stiffness of the disk support", 0.0),
            Parameter("d_t", "N m s/rad", 0.1, "rotational damping of the disk support", 0.0),
            Parameter("k", "N/m", 6.0e6, "pad stiffness", 0.0),
            Parameter("d", "N s/m", 5.0, "pad damping", 0.0),
            Parameter("N0", "N", 3000.0, "pad preload", 0.0),
            Parameter("mu", "-", 0.6, "friction coefficient", 0.0),
            Parameter("Omega", "rad/s", 5 * math.pi, "disk speed", 0.0, lower_open=True),
        ),
        matrices=_matrices,
        dependent_defaults={"Phi": lambda p: 2 * p["Theta"]},
        notes="All defaults are the paper's. Phi defaults to 2*Theta (a thin disk) and follows Theta "
        "when Theta is swept, unless Phi is given. Braking torque M_A = 2*mu*r*N0.",
    )
)
