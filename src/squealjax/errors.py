"""One exception family for squealjax.

Every message names the offending value and says how to fix it. Errors are
raised at the edges (argument checking, sweep-file parsing, file handling),
never inside a traced JAX computation: kernels report failures as status data.
"""

from __future__ import annotations


class SquealjaxError(Exception):
    """Base class of every error squealjax raises on purpose."""


class UnknownModelError(SquealjaxError, KeyError):
    """A model name that is not registered."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class ParameterError(SquealjaxError, ValueError):
    """An unknown parameter name, or a value that is non-finite, out of its
    physical bounds, or of a shape that does not broadcast."""


class SpecError(SquealjaxError, ValueError):
    """A malformed sweep file: unknown key, wrong type, bad expression..."""


class ResultFileError(SquealjaxError, OSError):
    """An HDF5 result file that cannot be created, resumed or read."""
