"""The one place that makes float64 certain.

JAX computes in float32 unless ``jax_enable_x64`` is set. The state matrices of
brake models have norms around 1e8 while the real parts that decide stability
are around 1, so float32 (eps ~ 1e-7) cannot decide stability at all.

Importing squealjax switches x64 on globally (so arrays users build with
``jnp`` afterwards are float64 too), and every public entry point also runs
inside :func:`float64`, so a caller who switches x64 off again still gets
float64 results: JAX caches compiled functions per x64 setting, so this never
reuses a float32 compilation.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import jax

jax.config.update("jax_enable_x64", True)


@contextlib.contextmanager
def float64() -> Iterator[None]:
    """Context in which JAX creates and computes float64 / complex128."""
    with jax.enable_x64(True):
        yield
