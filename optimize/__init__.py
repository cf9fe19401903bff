"""lagrax.optimize: costs, step metrics, gain tuning, baselines and validation in MJX.

- Costs (`cost.py`): `Cost` weights and `trajectory_cost` (MSE/IAE/ITAE tracking, effort,
  torque rate, saturation and overshoot penalties, all differentiable), the single terms, and
  python-control-style `step_info` / `step_metrics` for reports.
- Tuning (`tune.py`): a `Problem` (plant, PID with drive options, reference, horizon, cost and
  a batch of `Scenarios`) with its robust `objective`; `tune_gains` (optax on log-gains in a
  box, clipping, non-finite step rejection, keep-best, multi-start, early stopping), built on
  the generic `minimize`; starting gains from `rule_gains`; baselines `relay_gains`
  (Ziegler-Nichols from a relay experiment) and `random_search`; `evaluate` for batches.
- Validation (`validate.py`): `mjx_replay` and `validate_mjx`, the transfer ratio
  J_MJX / J_lagrax.
"""

from lagrax.optimize.cost import (
    TRACKING,
    Cost,
    cost_terms,
    effort,
    overshoot,
    saturation,
    step_info,
    step_metrics,
    torque_rate,
    tracking_error,
    trajectory_cost,
)
from lagrax.optimize.tune import (
    GAINS,
    Evaluation,
    MinimizeResult,
    Problem,
    RelayResult,
    Scenarios,
    SearchResult,
    TuneResult,
    evaluate,
    gain_bounds,
    make_problem,
    make_scenarios,
    minimize,
    objective,
    random_search,
    relay_gains,
    robust_reduce,
    rule_gains,
    scenario,
    scenario_costs,
    tune_gains,
)
from lagrax.optimize.validate import (
    REPLAYS,
    Replay,
    mjx_models,
    mjx_replay,
    replay_settings,
    validate_mjx,
)

__all__ = [
    "GAINS",
    "REPLAYS",
    "TRACKING",
    "Cost",
    "Evaluation",
    "MinimizeResult",
    "Problem",
    "RelayResult",
    "Replay",
    "Scenarios",
    "SearchResult",
    "TuneResult",
    "cost_terms",
    "effort",
    "evaluate",
    "gain_bounds",
    "make_problem",
    "make_scenarios",
    "minimize",
    "mjx_models",
    "mjx_replay",
    "objective",
    "overshoot",
    "random_search",
    "relay_gains",
    "replay_settings",
    "robust_reduce",
    "rule_gains",
    "saturation",
    "scenario",
    "scenario_costs",
    "step_info",
    "step_metrics",
    "torque_rate",
    "tracking_error",
    "trajectory_cost",
    "tune_gains",
    "validate_mjx",
]

# Identification (data.py, identify.py): datasets, exciting trajectories, the autodiff regressor,
# base parameters, least squares and the physically consistent (log-Cholesky) fit.
from lagrax.optimize.data import (  # noqa: E402
    Dataset,
    Excitation,
    add_noise,
    concatenate,
    differentiate,
    exciting_trajectory,
    from_inverse_dynamics,
    from_mjx,
    from_trajectory,
    load_dataset,
    make_dataset,
    save_dataset,
)
from lagrax.optimize.identify import (  # noqa: E402
    LINK_PARAMETERS,
    ConsistentFit,
    Friction,
    Identifiability,
    LeastSquares,
    fit_consistent,
    friction_torque,
    identifiability,
    inertial_parameters,
    is_physical,
    least_squares,
    parameter_names,
    predict_torque,
    pseudo_inertia,
    regressor,
    stacked_regressor,
    torque_nmse,
    with_inertial_parameters,
)

__all__ += [
    "LINK_PARAMETERS",
    "ConsistentFit",
    "Dataset",
    "Excitation",
    "Friction",
    "Identifiability",
    "LeastSquares",
    "add_noise",
    "concatenate",
    "differentiate",
    "exciting_trajectory",
    "fit_consistent",
    "friction_torque",
    "from_inverse_dynamics",
    "from_mjx",
    "from_trajectory",
    "identifiability",
    "inertial_parameters",
    "is_physical",
    "least_squares",
    "load_dataset",
    "make_dataset",
    "parameter_names",
    "predict_torque",
    "pseudo_inertia",
    "regressor",
    "save_dataset",
    "stacked_regressor",
    "torque_nmse",
    "with_inertial_parameters",
]

# The learned Lagrangian (learned.py): Deep Lagrangian Networks and an unstructured baseline.
from lagrax.optimize.learned import (  # noqa: E402
    DELAN_EPS,
    delan_lagrangian,
    delan_system,
    fit_torque_model,
    init_delan,
    init_mlp,
    mlp,
    mlp_torque,
    predict_delan,
)

__all__ += [
    "DELAN_EPS",
    "delan_lagrangian",
    "delan_system",
    "fit_torque_model",
    "init_delan",
    "init_mlp",
    "mlp",
    "mlp_torque",
    "predict_delan",
]
