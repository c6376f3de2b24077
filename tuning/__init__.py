"""Gradient-based gain tuning for hydrojax controllers (issue 4).

Tune a controller's gains by the gradient of a tracking cost through whole
closed-loop trajectories, over a batch of Monte Carlo realizations, with
optax; validate on other realizations; compare with the Table 2 gains and
equal-budget random search / CEM on held-out realizations.

    hydrojax tune --quick --out runs/quick          # command line (tuning.cli)

    import hydrojax as hj
    from tuning import load_tuning, build, train
    ctx = build(hj.default_config(), load_tuning(preset="quick"))
    res = train(ctx.setup, ctx.theta0)
    gains = ctx.problem.space.gains(res.best_theta)  # name -> array, inside the box

Modules: ``space`` (the log-space box and theta <-> Gains), ``objective``
(the cost in the scan carry, mean/CVaR aggregation), ``problem`` (batched
forward and gradient functions), ``optimize`` (the jitted update, the loop,
checkpoints), ``baselines`` (random search, CEM), ``realizations`` (the one
seam to the Monte Carlo distribution), ``evaluate``, ``report``, ``run``
(the whole ``hydrojax tune``), ``config`` (the tuning TOML), ``cli`` (the
``hydrojax tune`` command), ``measure`` (gradient time and memory against
horizon and batch), ``compare`` (two held-out sweeps side by side).
"""
from .config import TuningConfig, load_tuning
from .objective import ObjectiveSpec, Refs
from .optimize import OptimizerConfig, TrainResult, TrainSetup, make_update, train
from .problem import Problem, make_problem
from .run import build, tune
from .space import DEFAULT_KEYS, GainSpace, make_space

__all__ = ["TuningConfig", "load_tuning", "ObjectiveSpec", "Refs", "OptimizerConfig", "TrainSetup", "TrainResult",
           "make_update", "train", "Problem", "make_problem", "build", "tune", "DEFAULT_KEYS", "GainSpace",
           "make_space"]
