"""robustdrive.config.from_dict and with_overrides: the one way every frozen dataclass config is built
from JSON or changed by name (model configs, attack configs, episode specs), with one clear error."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest

from robustdrive.attacks import create_attack
from robustdrive.bench.spec import EpisodeSpec
from robustdrive.config import from_dict, with_overrides
from robustdrive.models.transfuser import TransFuserConfig


def test_with_overrides_coerces_json_back_and_merges_a_nested_config():
    cfg = TransFuserConfig()
    changed = with_overrides(cfg, json.loads(json.dumps({"lite_widths": [8, 16, 32, 64], "controller": {"turn_kp": 2.0}})))
    assert changed.lite_widths == (8, 16, 32, 64) and isinstance(changed.lite_widths, tuple)
    assert changed.controller.turn_kp == 2.0 and changed.controller.speed_kp == cfg.controller.speed_kp
    assert changed.image_anchors == cfg.image_anchors and cfg.lite_widths == (16, 32, 64, 128), "the original is unchanged"


def test_from_dict_is_the_inverse_of_asdict_through_json():
    cfg = with_overrides(TransFuserConfig(), {"join_dims": (96,), "controller": {"turn_kp": 1.5}})
    assert from_dict(TransFuserConfig, json.loads(json.dumps(asdict(cfg)))) == cfg


def test_an_unknown_field_names_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown TransFuserConfig fields \['lite_width'\]; valid: .*lite_widths"):
        with_overrides(TransFuserConfig(), {"lite_width": (8,)})
    with pytest.raises(ValueError, match=r"unknown attack 'fgsm' fields \['steps'\]; valid: eps, loss, target, eot"):
        create_attack("fgsm", steps=3)


def test_a_missing_required_field_is_named():
    with pytest.raises(ValueError, match=r"EpisodeSpec needs the fields \['seed', 'config_hash'\]"):
        from_dict(EpisodeSpec, {"model": "m", "attack": "clean", "suite": "smoke", "route_id": "r", "repetition": 0})
