"""The env settings a rollout asks for: only what its driver and attack read."""

from __future__ import annotations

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
