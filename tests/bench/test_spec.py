from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from robustdrive.bench import EpisodeResult, EpisodeSpec
from robustdrive.config import canonical_json, config_hash

REPO = Path(__file__).resolve().parents[2]


@dataclasses.dataclass(frozen=True)
class _Cfg:
    eps: float
    steps: int
    name: str = "fgsm"


CONFIG = {"model": "pcsg", "attack": _Cfg(0.01, 3), "routes": ("a", "b"), "z": {"y": 1.5, "x": [1, 2.25]}}
SPEC = EpisodeSpec("pcsg", "fgsm", "long", "route_03", 2, 7, "abc123def456", {"eps": 0.01, "steps": (3, 4)})

_CHILD = """
import dataclasses, json
from robustdrive.bench import EpisodeSpec, config_hash

@dataclasses.dataclass(frozen=True)
class _Cfg:
    eps: float
    steps: int
    name: str = "fgsm"

config = {"z": {"x": [1, 2.25], "y": 1.5}, "routes": ["a", "b"], "attack": _Cfg(0.01, 3), "model": "pcsg"}
spec = EpisodeSpec("pcsg", "fgsm", "long", "route_03", 2, 7, "abc123def456", {"eps": 0.01, "steps": [3, 4]})
print(json.dumps({"config": config_hash(config), "spec": config_hash(spec), "rng_seed": spec.rng_seed}))
"""


def test_canonical_json_is_sorted_and_compact():
    assert canonical_json({"b": 1, "a": [1.5, {"d": None, "c": True}]}) == '{"a":[1.5,{"c":true,"d":null}],"b":1}'
    assert config_hash({"a": 1}) == hashlib.sha256(b'{"a":1}').hexdigest()[:12]
    assert len(config_hash(CONFIG)) == 12


def test_config_hash_expands_dataclasses_and_numpy():
    assert config_hash(_Cfg(0.01, 3)) == config_hash({"eps": 0.01, "steps": 3, "name": "fgsm"})
    assert config_hash({"n": np.int64(3), "x": np.float32(0.5)}) == config_hash({"n": 3, "x": 0.5})
    assert config_hash({"a": 1}) != config_hash({"a": 2})


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_config_hash_rejects_non_finite_floats(bad):
    with pytest.raises(ValueError):
        config_hash({"eps": bad})


def test_config_hash_rejects_unknown_types():
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        config_hash({"f": object()})


def test_hashes_and_seeds_are_stable_across_processes():
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONHASHSEED": "random"}
    out = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, check=True)
    child = json.loads(out.stdout)
    assert child == {"config": config_hash(CONFIG), "spec": config_hash(SPEC), "rng_seed": SPEC.rng_seed}


def test_episode_id():
    assert SPEC.episode_id == "pcsg/fgsm/long/route_03/rep2"


def test_rng_seed_stable_and_distinct():
    same = dataclasses.replace(SPEC)
    assert same.rng_seed == SPEC.rng_seed
    seeds = {dataclasses.replace(SPEC, repetition=r).rng_seed for r in range(50)}
    assert len(seeds) == 50
    assert dataclasses.replace(SPEC, route_id="route_04").rng_seed != SPEC.rng_seed
    assert dataclasses.replace(SPEC, seed=8).rng_seed != SPEC.rng_seed
    assert 0 <= SPEC.rng_seed < 2**63


def test_rng_seed_is_shared_across_models_and_attacks():
    """Paired comparisons: every model and attack meets the same traffic on a route and repetition."""
    other = dataclasses.replace(SPEC, model="transfuser", attack="clean", params={})
    assert other.rng_seed == SPEC.rng_seed


def test_spec_validation():
    with pytest.raises(ValueError, match="repetition"):
        EpisodeSpec("m", "a", "s", "r", -1, 0, "h")
    with pytest.raises(ValueError, match="seed"):
        EpisodeSpec("m", "a", "s", "r", 0, True, "h")
    with pytest.raises(TypeError, match="route_id"):
        EpisodeSpec("m", "a", "s", 3, 0, 0, "h")
    assert EpisodeSpec("m", "a", "s", "r", np.int64(1), 0, "h").repetition == 1


def test_spec_round_trip_and_hashable():
    back = EpisodeSpec.from_dict(json.loads(json.dumps(SPEC.to_dict())))
    assert back == SPEC
    assert back.params == {"eps": 0.01, "steps": [3, 4]}
    assert hash(back) == hash(SPEC)
    with pytest.raises(ValueError, match=r"unknown EpisodeSpec fields \['extra'\]; valid: model, attack"):
        EpisodeSpec.from_dict({**SPEC.to_dict(), "extra": 1})


def test_result_round_trip():
    result = EpisodeResult(
        spec=SPEC,
        status="ok",
        record={"route_id": "route_03", "events": []},
        scores={"driving_score": 42.5, "route_completion": 85.0, "infraction_penalty": 0.5},
        events=[{"type": "COLLISION_PEDESTRIAN", "frame": 120, "position": [3.0, -1.0]}],
        attack_stats={"linf": 0.01},
        timings={"wall_s": 1.25},
        host={"cpu": "Intel(R) Xeon(R) Processor", "cpu_capability": "AVX512", "torch": "2.13.0+cpu", "threads": 1},
    )
    data = json.loads(json.dumps(result.to_dict()))
    assert data["episode_id"] == SPEC.episode_id
    assert EpisodeResult.from_dict(data) == result
    before_hosts = {k: v for k, v in data.items() if k != "host"}  # stored before episodes recorded their machine
    assert EpisodeResult.from_dict(before_hosts).host == {}
    with pytest.raises(ValueError, match="does not match"):
        EpisodeResult.from_dict({**data, "episode_id": "x"})


def test_failed_constructor():
    failed = EpisodeResult.failed(SPEC, "Traceback ...", {"wall_s": 0.5})
    assert (failed.status, failed.ok, failed.scores, failed.record) == ("failed", False, None, None)
    assert failed.error == "Traceback ..." and failed.timings == {"wall_s": 0.5}
    assert EpisodeResult.from_dict(json.loads(json.dumps(failed.to_dict()))) == failed
    with pytest.raises(ValueError, match="status"):
        EpisodeResult(SPEC, "crashed", None, None)
