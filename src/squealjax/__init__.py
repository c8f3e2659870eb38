"""squealjax: where does a disk brake start to squeal?

Flutter-instability analysis of the minimal brake models of von Wagner,
Hochlenert & Hagedorn (J. Sound Vib. 302, 2007) with float64 JAX kernels.

    >>> import squealjax as sj
    >>> float(sj.critical("vonwagner", "Omega", 1e-2, 1e4))  # rad/s  # doctest: +SKIP
"""

from squealjax import _precision  # noqa: F401  (first: float64 before any array exists)
from squealjax import devices as _devices

_devices.configure()  # one CPU device per core, before JAX's backends start

__version__ = "0.1.0"

from squealjax.analysis import (
    CriticalResult,
    LeastStable,
    Options,
    Search,
    Status,
    critical,
    critical_result,
    eigenvalues,
    is_stable,
    least_stable,
)
from squealjax.errors import ParameterError, ResultFileError, SpecError, SquealjaxError, UnknownModelError
from squealjax.models import Model, Parameter, matrix, model, models, register, unregister
from squealjax.onset import HopfRecord, Mechanism, hopf
from squealjax.derivatives import Sensitivity, sensitivity
from squealjax.io.hdf5 import SweepResult, load
from squealjax.sweep.spec import load_spec, parse_spec
from squealjax.sweep.run import run_sweep
from squealjax.scatter import Propensity, propensity
from squealjax.rootlocus import Branches, branches
from squealjax.timedomain import VerifyResult, verify

__all__ = [
    "Branches",
    "HopfRecord",
    "Mechanism",
    "Propensity",
    "Sensitivity",
    "SweepResult",
    "VerifyResult",
    "branches",
    "hopf",
    "load",
    "load_spec",
    "parse_spec",
    "propensity",
    "run_sweep",
    "sensitivity",
    "verify",
    "CriticalResult",
    "LeastStable",
    "Model",
    "Options",
    "Parameter",
    "ParameterError",
    "ResultFileError",
    "Search",
    "SpecError",
    "SquealjaxError",
    "Status",
    "UnknownModelError",
    "critical",
    "critical_result",
    "eigenvalues",
    "is_stable",
    "least_stable",
    "matrix",
    "model",
    "models",
    "register",
    "unregister",
]
