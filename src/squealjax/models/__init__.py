"""Models: named parameters plus a pure function building ``M, D, K``.

Importing this package registers the seed's five models: ``vonwagner``,
``shin``, ``hoffmann``, ``popp`` and ``popp-preload``.
"""

from squealjax.models import hoffmann, popp, shin, vonwagner  # noqa: F401  (registers them)
from squealjax.models._base import Matrices, Model, Parameter, matrix, model, models, register, unregister

__all__ = ["Matrices", "Model", "Parameter", "matrix", "model", "models", "register", "unregister"]
