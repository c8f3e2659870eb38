"""Errors of :mod:`squealjax.symbolic`."""

from __future__ import annotations

from squealjax.errors import SquealjaxError


class DescriptionError(SquealjaxError, ValueError):
    """A mechanics description that cannot be derived: an unknown or reserved
    name, a bad expression, a contact whose geometry does not determine the
    contact point, friction at zero sliding speed, or a linearisation point
    that is not an equilibrium."""
