"""The env settings a rollout asks for (only what its driver and attack read), and the creep rule's meter."""

from __future__ import annotations

import numpy as np
import pytest

from robustdrive.attacks import create_attack
from robustdrive.bench.episode import worker_policy
from robustdrive.bench.rollout import Rollout


@pytest.mark.parametrize("attack, expert_labels, labels", [
    (None, False, False),
    (("fgsm", {"eps": 0.01}), True, False),
    (("fog", {"severity": 3}), True, True),  # its haze reads each pixel's depth
])
def test_a_rollout_asks_for_the_labels_its_attack_reads(attack, expert_labels, labels):
    atk = create_attack(attack[0], **attack[1]) if attack else None
    config = Rollout(worker_policy("pcsg"), 2, atk).env_config()
    assert config["render_sensors"] is True
    assert config["expert_labels"] is expert_labels and config["labels"] is labels


def test_the_expert_drives_on_its_own_plan_without_label_images():
    config = Rollout(worker_policy("expert"), 1).env_config()
    assert config["expert_labels"] is True and config["labels"] is False


# ---------------------------------------------------------------------- the creep rule's meter
def _standing_controller(cfg):
    from robustdrive.models.controllers import PIDController

    ctrl = PIDController(cfg, dt=0.1)
    stand = {"waypoints": np.zeros((4, 2)), "p_red": np.float32(0.0)}
    return ctrl, lambda: ctrl.step(stand, 0.0)


def test_the_creep_meter_counts_starts_and_the_red_lights_run_while_creeping():
    from robustdrive.bench.rollout import RED_LIGHT_EVENT, CreepMeter
    from robustdrive.models.controllers import PIDConfig

    cfg = PIDConfig.pcsg()
    ctrl, step = _standing_controller(cfg)
    meter, red = CreepMeter(), [{"type": RED_LIGHT_EVENT}]
    for k in range(round(cfg.creep_after_s / 0.1) + round(cfg.creep_for_s / 0.1) + 5):
        step()
        meter.add(bool(ctrl.debug["creeping"]), red if k % 7 == 0 else [])  # a red light now and then, creeping or not
    assert meter.summary()["creep_starts"] == 1
    creep_frames = round(cfg.creep_for_s / 0.1)
    assert 0 < meter.summary()["red_lights_creeping"] <= -(-creep_frames // 7), "only the red lights of creeping frames"


def test_a_controller_without_the_creep_rule_says_nothing_of_creeping():
    from robustdrive.models.controllers import PIDConfig

    for cfg, has in ((PIDConfig.transfuser(), False), (PIDConfig.pcsg(), True), (PIDConfig.transfuser_plus(), True)):
        ctrl, step = _standing_controller(cfg)
        step()
        assert ("creeping" in ctrl.debug) == has


def test_a_driven_episode_records_the_creep_meter_only_for_a_controller_with_the_rule(tmp_path):
    from robustdrive.bench.evaluate import evaluate

    for model, has in (("pcsg", True), ("latefusion", False)):
        (result,) = evaluate(model, "smoke", routes=["smoke_00"], executor="serial", out=tmp_path / model,
                              progress=False).results
        stats = result.scores["stats"]
        assert ("creep_starts" in stats) == has and ("red_lights_creeping" in stats) == has, model
        if has:
            assert 0 <= stats["red_lights_creeping"] <= result.scores["infractions"].get("red_light", 0)
