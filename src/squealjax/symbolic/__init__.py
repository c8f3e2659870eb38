"""Models from mechanics: derive ``M, D, K`` by Kane's method and compile them
into squealjax models (optional extra: ``pip install 'squealjax[symbolic]'``).

    >>> import squealjax.symbolic as sym                      # doctest: +SKIP
    >>> dm = sym.wobbling_disk()           # eq. (36) of the paper, derived
    >>> dm.K[1, 0]                          # -mu*(h*k*r + 2*N0*r)
    >>> dm.balance["M_A"]                   # 2*N0*mu*r
    >>> model = dm.to_model("vonwagner-derived", register=True)
    >>> squealjax.critical("vonwagner-derived", "Omega", 1e-2, 1e4)

A description (:class:`Description`, or a TOML file read by
:func:`load_description`) lists rigid bodies and particles with their
inertia, generalised coordinates, springs, dampers, point contacts with a
normal preload and Coulomb friction along the relative sliding velocity, and
prescribed spins. :func:`derive` derives the nonlinear equations with
``sympy.physics.mechanics.KanesMethod``, linearises them about the steady
sliding state and caches the result on disk; ``DerivedModel.to_model()``
lambdifies ``M, D, K`` to plain ``jax.numpy`` code.
"""

from __future__ import annotations

try:
    import sympy  # noqa: F401
    import sympy.physics.mechanics  # noqa: F401
except ImportError as exc:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(
        "squealjax.symbolic needs sympy, which is not installed: pip install 'squealjax[symbolic]'"
    ) from exc

from squealjax.symbolic.derive import VERSION, cache_dir, derivation_count, derive
from squealjax.symbolic.description import (
    Body,
    Contact,
    Coordinate,
    Damper,
    Description,
    Force,
    Frame,
    Param,
    Particle,
    Point,
    Spin,
    Spring,
    Torque,
    TorsionSpring,
    load_description,
    parse_description,
)
from squealjax.symbolic.errors import DescriptionError
from squealjax.symbolic.library import (
    SHIPPED,
    hoffmann_block,
    hoffmann_block_description,
    shipped_description,
    wobbling_disk,
    wobbling_disk_description,
)
from squealjax.symbolic.model import DerivedModel

__all__ = [
    "Body",
    "Contact",
    "Coordinate",
    "Damper",
    "DerivedModel",
    "Description",
    "DescriptionError",
    "Force",
    "Frame",
    "Param",
    "Particle",
    "Point",
    "SHIPPED",
    "Spin",
    "Spring",
    "Torque",
    "TorsionSpring",
    "VERSION",
    "cache_dir",
    "derivation_count",
    "derive",
    "hoffmann_block",
    "hoffmann_block_description",
    "load_description",
    "parse_description",
    "shipped_description",
    "wobbling_disk",
    "wobbling_disk_description",
]
