"""Scatter: parameter sets drawn from named distributions, reproducibly.

A sweep's ``[sample]`` table draws ``n`` parameter sets. Sample ``i`` of
parameter ``p`` is a pure function of ``(seed, p's position, i)``: a
counter-based generator (JAX's threefry, keyed by ``fold_in``) gives one
uniform per (parameter, index), and the inverse CDF maps it to the
distribution. So a sample never depends on how the sweep is chunked,
resumed or distributed, and the same seed always gives the same file.

Distributions (parameters in the unit of the model parameter):

- ``normal``: ``mean``, ``std`` (> 0);
- ``lognormal``: ``mean`` (> 0) and ``std`` (> 0) of the parameter itself
  (not of its logarithm);
- ``uniform``: ``low`` < ``high``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import numpy as np

from squealjax._precision import float64

#: Name of the grid axis that indexes the samples (innermost axis).
SAMPLE_AXIS = "sample"
KINDS = {"normal": ("mean", "std"), "lognormal": ("mean", "std"), "uniform": ("low", "high")}


@dataclass(frozen=True)
class Distribution:
    """One sampled parameter: ``kind`` with its two numbers ``a``, ``b``
    (mean/std for normal and lognormal, low/high for uniform)."""

    name: str
    kind: str
    a: float
    b: float

    def transform(self, u: np.ndarray) -> np.ndarray:
        """Inverse CDF: uniforms in (0, 1) -> samples (float64)."""
        if self.kind == "uniform":
            return self.a + (self.b - self.a) * u
        from jax.scipy.special import ndtri

        with float64():
            z = np.asarray(ndtri(u), dtype=np.float64)
        if self.kind == "normal":
            return self.a + self.b * z
        sigma2 = math.log1p((self.b / self.a) ** 2)
        return np.exp(math.log(self.a) - 0.5 * sigma2 + math.sqrt(sigma2) * z)

    @property
    def mean(self) -> float:
        return 0.5 * (self.a + self.b) if self.kind == "uniform" else self.a

    @property
    def std(self) -> float:
        return (self.b - self.a) / math.sqrt(12.0) if self.kind == "uniform" else self.b

    def as_dict(self) -> dict[str, object]:
        keys = KINDS[self.kind]
        return {"dist": self.kind, keys[0]: self.a, keys[1]: self.b}


@dataclass(frozen=True)
class SampleSpec:
    """The ``[sample]`` table.

    Attributes:
        n: number of parameter sets.
        seed: non-negative integer seed.
        distributions: one per sampled parameter, in file order.
        operating: value of ``critical.over`` at which the probability of
            instability is computed, or None.
        confidence: level of the reported interval for that probability.
    """

    n: int
    seed: int
    distributions: tuple[Distribution, ...]
    operating: float | None = None
    confidence: float = 0.95

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.distributions)

    def draw(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """``{parameter: float64 samples}`` at the given sample indices."""
        indices = np.asarray(indices, dtype=np.uint32)
        out = {}
        with float64():
            base = jax.random.key(self.seed)
            for j, dist in enumerate(self.distributions):
                stream = jax.random.fold_in(base, j)
                u = np.asarray(_uniforms(stream, indices), dtype=np.float64)
                out[dist.name] = dist.transform(u)
        return out

    def as_dict(self) -> dict[str, object]:
        return {
            "n": self.n,
            "seed": self.seed,
            "distributions": {d.name: d.as_dict() for d in self.distributions},
            "operating": self.operating,
            "confidence": self.confidence,
        }


@jax.jit
def _uniforms(stream, indices):
    keys = jax.vmap(lambda i: jax.random.fold_in(stream, i))(indices)
    # open interval (0, 1): the inverse normal CDF is finite everywhere
    return jax.vmap(lambda k: jax.random.uniform(k, (), minval=2.0**-53, maxval=1.0))(keys)


def wilson_interval(successes: np.ndarray, n: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion (elementwise)."""
    from statistics import NormalDist

    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    n = np.asarray(n, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = successes / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half
