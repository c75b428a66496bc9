"""Studies over many plants, above the rollout: Monte Carlo robustness, worst cases, tuning."""

from .montecarlo import MonteCarloResult, monte_carlo
from .uncertainty import LogNormal, Normal, Uncertainty, Uniform

__all__ = ["LogNormal", "MonteCarloResult", "Normal", "Uncertainty", "Uniform", "monte_carlo"]
