"""robustdrive: adversarial-robustness benchmarking of end-to-end driving policies.

The small public API (re-exports only)::

    import robustdrive as rd
    env = rd.make_env(suite="long", route=3, seed=0)      # a gymnasium.Env ("robustdrive/Town-v0")
    venv = rd.make_vec_env(suite="long", seeds=0)         # a gymnasium VectorEnv over the suite's routes
    rd.list_models()                                      # the model zoo
    policy = rd.load_model("expert")
    res = rd.evaluate("expert", suite="smoke", reps=1)    # DS/RC/IS table + run directory
    atk = rd.create_attack("fgsm", eps=0.01)               # rd.list_attacks()
    res = rd.evaluate("pcsg", suite="smoke", attack=atk)   # the same under attack
"""

from __future__ import annotations

from typing import Any

from robustdrive.bench.evaluate import evaluate
from robustdrive.models import list_models, load_model
from robustdrive.sim.make import make_env, make_vec_env

__version__ = "0.1.0"
__all__ = ["create_attack", "evaluate", "list_attacks", "list_models", "load_model", "make_env", "make_vec_env", "__version__"]


def __getattr__(name: str) -> Any:
    """``create_attack`` and ``list_attacks`` import torch, so they load on first use."""
    if name in ("create_attack", "list_attacks"):
        from robustdrive import attacks

        return getattr(attacks, name)
    raise AttributeError(f"module 'robustdrive' has no attribute {name!r}")
