"""Gradient-based gain tuning: optax through the closed loop, over a batch of sampled plants.

* `tunable`: the gains as unconstrained pytrees (`PISMCGains`, `IJCGains`,
  `ScheduledGains`, `initial_gains`): poles -exp(raw), real and in the open left
  half-plane by construction; gammas, delta and c3 exp(raw).
* `cost`: the robust cost (`Cost`): per sample the tracking error, effort, saturation,
  pressure, TV(U) and (PISMC) the sampled-loop margin terms, a failed sample's fixed cost;
  the batch reduced by the mean or the CVaR (optionally smoothed).
* `objective`: the batch cost of gains (`make_objective`, `Objective`) and its compiled
  programs (`forward`, `value_and_grad`, `tail_value_and_grad`), the batches
  (`training_draws`, `evaluation_draws`) and `assess`.
* `optimisers`: the strategies `tune` steps with (`Adam`, `LBFGS`, `Optax`, your own
  `Optimiser`); `OPTIMISERS` maps the CLI's `--method` names to them.
* `loop`: `tune` and its `TuneResult`; `checkpoint`: what `tune --resume` reads, checked
  against the run's settings.
* `evaluation`: held-out plants and `unseen_conditions` (`evaluate`, `verdict`).
* `derivative_free`: CMA-ES and Nelder-Mead on the same cost and budget, counted in
  forward-rollout equivalents (`gradient_cost_ratio`, `forward_equivalents`).
* `study`: `run`, the `jaxhydro tune` command's whole job.
"""

from .cost import Cost
from .derivative_free import BASELINES, baselines, compare, forward_equivalents, gradient_cost_ratio
from .evaluation import evaluate, unseen_conditions, verdict
from .loop import DEFAULT_MAX_START_FAILURES, TuneResult, tune
from .objective import (
    Objective,
    assess,
    evaluation_draws,
    forward,
    make_objective,
    tail_value_and_grad,
    training_draws,
    value_and_grad,
)
from .optimisers import (
    LBFGS,
    OPTIMISERS,
    Adam,
    GuardedState,
    LBFGSState,
    Optax,
    Optimiser,
    Step,
    option_names,
    resolve_optimiser,
)
from .study import run
from .tunable import GAINS, IJCGains, PISMCGains, ScheduledGains, initial_gains

METHODS = tuple(OPTIMISERS)  # the `--method` names

__all__ = [
    "BASELINES", "DEFAULT_MAX_START_FAILURES", "GAINS", "LBFGS", "METHODS", "OPTIMISERS", "Adam", "Cost",
    "GuardedState", "IJCGains", "LBFGSState", "Objective", "Optax", "Optimiser", "PISMCGains", "ScheduledGains",
    "Step", "TuneResult", "assess", "baselines", "compare", "evaluate", "evaluation_draws", "forward",
    "forward_equivalents", "gradient_cost_ratio", "initial_gains", "make_objective", "option_names",
    "resolve_optimiser", "run", "tail_value_and_grad", "training_draws", "tune", "unseen_conditions",
    "value_and_grad", "verdict",
]  # fmt: skip
