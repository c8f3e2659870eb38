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


def describe_toml_error(exc: Exception, text: str) -> str:
    """tomllib's message for ``text``, with the line it points at and, for
    the mistakes its wording leaves obscure, what to do: a key or table given
    twice ("Cannot overwrite a value"), an inline table ``{ ... }`` spread
    over several lines (TOML wants it on one)."""
    import re

    message = str(exc)
    hints = []
    at = re.search(r"\(at line (\d+), column \d+\)", message)
    line = ""
    if at:
        lines = text.splitlines()
        n = int(at.group(1))
        if 1 <= n <= len(lines):
            line = lines[n - 1].strip()
    if message.startswith(("Cannot overwrite a value", "Cannot declare")):
        hints.append("a key or table is given twice; give each once")
    elif line.endswith("{") or ("{" in line and "}" not in line) or message.startswith("Unclosed inline table"):
        hints.append("an inline table { ... } must be written on one line")
    shown = f" in line {at.group(1)}: {line!r}" if line else ""
    return message + shown + ("; " + "; ".join(hints) if hints else "")
