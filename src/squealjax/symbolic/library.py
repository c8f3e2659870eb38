"""The shipped descriptions (TOML files in ``descriptions/``)."""

from __future__ import annotations

import tomllib
from importlib import resources

from squealjax.symbolic.derive import derive
from squealjax.symbolic.description import Description, parse_description
from squealjax.symbolic.errors import DescriptionError
from squealjax.symbolic.model import DerivedModel

#: names of the shipped descriptions
SHIPPED = ("wobbling_disk", "hoffmann_block")


def shipped_description(name: str) -> Description:
    """The shipped description called ``name`` (see :data:`SHIPPED`)."""
    if name not in SHIPPED:
        raise DescriptionError(f"no shipped description {name!r}; shipped: {', '.join(SHIPPED)}")
    text = resources.files("squealjax.symbolic").joinpath("descriptions", f"{name}.toml").read_text(encoding="utf-8")
    return parse_description(tomllib.loads(text), source=f"{name}.toml")


def wobbling_disk_description() -> Description:
    """The wobbling disk of Section 3 (eqs. 7-35) as a description."""
    return shipped_description("wobbling_disk")


def hoffmann_block_description() -> Description:
    """Hoffmann's block on a belt (eq. 3) as a description."""
    return shipped_description("hoffmann_block")


def wobbling_disk(**kwargs) -> DerivedModel:
    """The derived wobbling disk: eq. (36) and ``M_A = 2*mu*r*N0``.

    Keyword arguments go to :func:`~squealjax.symbolic.derive` (``cache``,
    ``directory``).
    """
    return derive(wobbling_disk_description(), **kwargs)


def hoffmann_block(**kwargs) -> DerivedModel:
    """The derived Hoffmann block on a belt: eq. (3)."""
    return derive(hoffmann_block_description(), **kwargs)
