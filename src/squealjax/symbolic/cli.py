"""Body of ``squealjax derive FILE [--check MODEL] [--latex]``.

Registered in :mod:`squealjax.cli`; kept here so that the main CLI imports
sympy only when this command runs.
"""

from __future__ import annotations

from pathlib import Path

import typer

from squealjax.symbolic.derive import derive
from squealjax.symbolic.description import Description, load_description
from squealjax.symbolic.errors import DescriptionError
from squealjax.symbolic.library import SHIPPED, shipped_description


def resolve_description(file: str | Path) -> Description:
    """A TOML file, or the name of a shipped description (``wobbling_disk``,
    ``hoffmann_block``; a file of that name takes precedence)."""
    path = Path(file)
    if path.is_file():
        return load_description(path)
    name = path.name[:-5] if path.name.endswith(".toml") else path.name
    if str(file) in SHIPPED or (name in SHIPPED and not path.parent.parts):
        return shipped_description(name)
    raise DescriptionError(
        f"no description file {str(file)!r}; give a TOML file or a shipped description: {', '.join(SHIPPED)}"
    )


def derive_command(file: Path, check: str | None, latex: bool) -> list[str] | None:
    """Print the linearised M, D, K of ``file`` and its zeroth-order balance.

    With ``check``, compare every term with the built-in model of that name
    and print ``identical`` or each differing term; exits with status 1 if
    any differs. Returns the list of differences (None without ``check``).
    """
    import squealjax  # noqa: F401  (registers the built-in models)

    description = resolve_description(file)
    dm = derive(description)
    typer.echo(dm.text())
    if latex:
        typer.echo("")
        typer.echo("LaTeX:")
        typer.echo(dm.latex())
    if check is None:
        return None
    diffs = dm.compare(check)
    typer.echo("")
    if not diffs:
        typer.echo(f"check against {check!r}: identical (every term of M, D, K agrees)")
        return diffs
    typer.echo(f"check against {check!r}: {len(diffs)} differing term(s):")
    for line in diffs:
        typer.echo(f"  {line}")
    raise typer.Exit(1)
