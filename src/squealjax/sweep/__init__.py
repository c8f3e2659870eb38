"""Sweep files: a TOML description of a parameter grid, validated and cut into chunks.

* :mod:`squealjax.sweep.expr`: safe arithmetic expressions for derived parameters.
* :mod:`squealjax.sweep.spec`: TOML -> frozen :class:`SweepSpec` (``load_spec``, ``parse_spec``).
* :mod:`squealjax.sweep.grid`: the grid as hyperslab :class:`Chunk` s and their parameter values.

The format is documented in ``docs/sweep-files.md``.
"""

from squealjax.sweep.expr import Expression
from squealjax.sweep.grid import (
    Chunk,
    check_chunk_values,
    check_grid,
    chunk_at,
    chunk_capacity,
    chunk_layout,
    chunk_points,
    count_chunks,
    derived_names,
    evaluate_on_grid,
    iter_chunks,
    pad_points,
)
from squealjax.sweep.spec import (
    DEFAULT_CHUNK_SIZE,
    OUTPUTS,
    Axis,
    CriticalSpec,
    PlotSpec,
    SweepSpec,
    load_spec,
    parse_spec,
)

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "OUTPUTS",
    "Axis",
    "Chunk",
    "CriticalSpec",
    "Expression",
    "PlotSpec",
    "SweepSpec",
    "check_chunk_values",
    "check_grid",
    "chunk_at",
    "chunk_capacity",
    "chunk_layout",
    "chunk_points",
    "count_chunks",
    "derived_names",
    "evaluate_on_grid",
    "iter_chunks",
    "load_spec",
    "pad_points",
    "parse_spec",
]
