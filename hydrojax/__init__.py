"""hydrojax: batched, differentiable simulation of electro-hydraulic robot arms
under adaptive neural-network / extended-state-observer control (Yang & Shi 2025).

Public API::

    cfg = hydrojax.load_config("my.toml")          # or hydrojax.default_config()
    res = hydrojax.simulate(cfg, "C1", duration=5.0)
    runs = hydrojax.compare(cfg)                   # C1, C2, C3 on one noise draw

Lower level (pure functions over pytrees): ``closed_loop.init_state``,
``closed_loop.step``, ``closed_loop.run`` with ``Config.params()`` and
``Config.sim_config()``.
"""
__version__ = "0.1.0"

from .closed_loop import RECORD_FIELDS, ClosedLoopState, RunResult, SimConfig, run  # noqa: E402
from .config import Config, ConfigError, default_config, load_config  # noqa: E402
from .params import Gains, Params, PlantParams, ScenarioParams, Variant  # noqa: E402
from .simulation import (Result, compare, load_result, result_metrics, run_batch, simulate,  # noqa: E402
                         stack_params, write_result)

__all__ = ["__version__", "Config", "ConfigError", "default_config", "load_config", "simulate", "compare",
           "Result", "write_result", "load_result", "run_batch", "stack_params", "result_metrics", "run", "SimConfig",
           "ClosedLoopState", "RunResult", "RECORD_FIELDS", "Params", "PlantParams", "ScenarioParams",
           "Gains", "Variant"]
