"""example_frames with the shipped pcsg checkpoint on a real frame of the smoke suite."""

from __future__ import annotations

import io
import sys
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from robustdrive.attacks.base import Attack, AttackResult
from robustdrive.pipelines.frames import _bev_px, _camera_px, example_frames
from robustdrive.report.scenes import ExampleFramesUnavailable
from robustdrive.sim.sensors import SensorConfig


@dataclass(frozen=True)
class _Eps:
    eps: float = 0.05


class SignNoise(Attack):
    """Random-sign noise of size eps (the honest control of DESIGN §7), recording its calls."""

    Config = _Eps

    def __init__(self, eps: float):
        super().__init__(_Eps(eps))
        self.calls = []

    @property
    def tag(self) -> str:
        return f"sign@{self.config.eps}"

    def _perturb(self, policy, feats, privileged, states):
        self.calls.append((feats["rgb"].shape, sorted(privileged)))
        g = torch.Generator().manual_seed(0)
        sign = torch.randint(0, 2, feats["rgb"].shape, generator=g).float() * 2 - 1
        return AttackResult((feats["rgb"] + self.config.eps * sign).clamp(0, 1))


class Broken(SignNoise):
    def _perturb(self, policy, feats, privileged, states):
        raise RuntimeError("sticker not fitted")


def _png_size(data: bytes) -> tuple[int, int]:
    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(data), format="png")
    return img.shape[1], img.shape[0]


@pytest.mark.skipif(not (__import__("pathlib").Path(__file__).parents[2] / "models" / "pcsg.safetensors").exists(),
                    reason="needs the shipped pcsg checkpoint")
def test_frames_run_each_attack_on_the_policy_input_and_explain_failures():
    noise = SignNoise(0.05)
    notes: list[str] = []
    png = example_frames("pcsg", "smoke_00", [noise, Broken(0.05)], suite="smoke", warmup_frames=5, notes=notes)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = _png_size(png)
    assert w > 2 * h  # three columns side by side: clean, noise, broken
    assert len(noise.calls) == 1
    shape, privileged_keys = noise.calls[0]
    assert tuple(shape) == (1, 3, 64, 160)
    assert "expert_waypoints" in privileged_keys
    assert len(notes) == 1 and "sticker not fitted" in notes[0]


def test_frames_need_the_attacks_module_for_named_attacks(monkeypatch):
    monkeypatch.setitem(sys.modules, "robustdrive.attacks", None)
    with pytest.raises(ExampleFramesUnavailable, match="robustdrive.attacks is not available"):
        example_frames("pcsg", 0, ["fgsm"], suite="smoke")


def test_frames_refuse_the_privileged_expert():
    with pytest.raises(ExampleFramesUnavailable, match="privileged"):
        example_frames("expert", 0, [SignNoise(0.01)], suite="smoke")


def test_waypoint_projection_puts_straight_ahead_on_the_centre_line_and_left_to_the_left():
    cfg = SensorConfig()
    (u_ahead, v_ahead), (u_left, _), (_, v_far) = _camera_px(np.array([[10.0, 0.0], [10.0, 2.0], [30.0, 0.0]]), cfg, 1.0)
    assert u_ahead == cfg.camera_width_px // 2
    assert u_left < u_ahead
    assert cfg.camera_height_px / 2 < v_far < v_ahead  # farther ground points sit nearer the horizon
    assert _camera_px(np.array([[0.5, 0.0]]), cfg, 1.0) == []  # behind the camera: not drawn
    (c0, r0), (c1, r1) = _bev_px(np.array([[0.0, 0.0], [16.0, 8.0]]), cfg, 64)
    assert (c0, r0) == (32, 64)  # the ego centre: bottom middle
    assert (c1, r1) == (16, 32)  # 16 m ahead, 8 m left: half way up, a quarter from the left


def test_frames_refuse_a_checkpoint_other_than_the_one_the_runs_drove():
    """A report of runs made with other weights (the previous zoo's pcsg) does not show the shipped
    pcsg's frames as theirs: it names the weights and the --home that finds them."""
    import json
    from pathlib import Path

    previous = Path(__file__).resolve().parents[2] / "reports" / "pcsg_dagger_zoo" / "models" / "pcsg.json"
    sha = json.loads(previous.read_text())["sha256"]
    with pytest.raises(ExampleFramesUnavailable, match=f"the runs drove pcsg weights {sha[:12]}, .* robustdrive --home DIR report"):
        example_frames("pcsg", 0, [SignNoise(0.01)], suite="smoke", weights_sha256=sha)
