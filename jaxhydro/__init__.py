"""jaxhydro: hydraulically actuated robot manipulators and their robust controllers, in JAX.

The physics is described in docs/model.md; docstrings cite its sections and the paper's
equation numbers. Importing jaxhydro

* turns on JAX's float64 mode (stiff hydraulics need it); set JAXHYDRO_X64=0 before import
  to keep float32, or cast a plant with `jaxhydro.astype(plant, jnp.float32)`;
* configures XLA for this package if JAX has not started yet and the user has not set
  XLA_FLAGS: one CPU device per core and the compiler flags of `jaxhydro.xla_flags()`
  (`jaxhydro._xla`); JAXHYDRO_CONFIGURE_XLA=0 opts out.
"""

import os as _os

import jax as _jax

from . import _xla

_xla.configure()
if _os.environ.get("JAXHYDRO_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

# the rest after configuring XLA (E402), before anything computes
from . import capacity
from ._version import __version__
from ._xla import xla_flags
from .actuator import Actuators
from .arm import Arm, anthropomorphic_arm
from .controller import AbstractController, ControlInfo, ControllerState
from .estimators import (
    AbstractEstimator,
    ExactState,
    FilteredDifference,
    LevantDifferentiator,
    PressureObserver,
)
from .friction import Friction
from .ijc import IJC
from .loop import Loop
from .nominal import nominal_model
from .pismc import PISMC
from .plant import (
    AbstractPlant,
    LinearPlant,
    Plant,
    default_plant,
    gravity,
    inverse_dynamics,
    load_pressure,
    mass_matrix,
    plant_rhs,
)
from .reference import AbstractReference, CycloidalReference
from .rollout import RK4, SimResult, Status, Summary, compile_ahead, simulate, simulate_batch
from .schedule import Scheduled
from .sensors import Measurement, Sensors
from .splines import SampledReference, WaypointReference
from .studies import LogNormal, MonteCarloResult, Normal, Uncertainty, Uniform, monte_carlo
from .switching import AbstractSwitching, BoundaryLayer, Tanh, UnitVector
from .utils import astype
from .valve import AbstractValve, FirstOrderValve, IdealValve, SecondOrderValve

__all__ = [
    "__version__",
    "xla_flags",
    "capacity",
    "AbstractController",
    "AbstractEstimator",
    "ExactState",
    "FilteredDifference",
    "LevantDifferentiator",
    "Measurement",
    "PressureObserver",
    "Sensors",
    "AbstractSwitching",
    "AbstractValve",
    "FirstOrderValve",
    "Friction",
    "IdealValve",
    "SecondOrderValve",
    "BoundaryLayer",
    "ControlInfo",
    "ControllerState",
    "AbstractReference",
    "CycloidalReference",
    "SampledReference",
    "WaypointReference",
    "IJC",
    "Loop",
    "PISMC",
    "RK4",
    "Scheduled",
    "SimResult",
    "Status",
    "Summary",
    "Tanh",
    "UnitVector",
    "simulate",
    "simulate_batch",
    "compile_ahead",
    "LogNormal",
    "MonteCarloResult",
    "Normal",
    "Uncertainty",
    "Uniform",
    "monte_carlo",
    "AbstractPlant",
    "Actuators",
    "Arm",
    "LinearPlant",
    "Plant",
    "anthropomorphic_arm",
    "astype",
    "default_plant",
    "gravity",
    "inverse_dynamics",
    "load_pressure",
    "mass_matrix",
    "nominal_model",
    "plant_rhs",
]
