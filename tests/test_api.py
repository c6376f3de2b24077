"""The public API (hydrojax/__init__.py): every name in __all__ exists and is the documented
object of its module, nothing private is exported, and the version is the package's."""
import tomllib
from pathlib import Path

import hydrojax as hj
from hydrojax import closed_loop, config, params, simulation

ROOT = Path(__file__).resolve().parents[1]

# the documented home of every exported name (the module docstring's API and the README's)
HOMES = {
    config: ("Config", "ConfigError", "default_config", "load_config"),
    simulation: ("simulate", "compare", "Result", "write_result", "load_result", "run_batch", "stack_params",
                 "result_metrics"),
    closed_loop: ("run", "SimConfig", "ClosedLoopState", "RunResult", "RECORD_FIELDS"),
    params: ("Params", "PlantParams", "ScenarioParams", "Gains", "Variant"),
}


def test_all_names_the_documented_objects_and_nothing_private():
    want = {"__version__"} | {name for names in HOMES.values() for name in names}
    assert len(hj.__all__) == len(set(hj.__all__))  # no name twice
    assert set(hj.__all__) == want
    for module, names in HOMES.items():
        for name in names:
            assert getattr(hj, name) is getattr(module, name), (module.__name__, name)
    star = {}
    exec("from hydrojax import *", star)  # every exported name exists (an absent one raises here)
    assert {k for k in star if k != "__builtins__"} == want
    assert not [n for n in hj.__all__ if n.startswith("_") and n != "__version__"]


def test_the_version_is_pyprojects():
    with open(ROOT / "pyproject.toml", "rb") as f:
        assert hj.__version__ == tomllib.load(f)["project"]["version"]
