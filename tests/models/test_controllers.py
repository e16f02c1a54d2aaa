"""TransFuser's PID controller against hand-computed controls, its creep rule, and InterFuser's
safety controller braking for objects on the path, red lights and stop signs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from robustdrive.models.controllers import (
    DensityGrid,
    PIDConfig,
    PIDController,
    SafetyController,
    decode_density,
    resample_path,
)
from robustdrive.models.interfuser import density_targets

EMPTY = np.zeros((DensityGrid().rows, DensityGrid().cols, 7))  # a density map without objects
WP = np.array([[2.0, 0.5], [4.0, 1.0], [6.0, 1.5], [8.0, 2.0]])  # a plan curving left


def test_pid_reproduces_hand_computed_controls():
    ctrl = PIDController(PIDConfig.transfuser())
    steer, throttle, brake = ctrl.step({"waypoints": WP}, speed=4.0)
    # aim = (3, 0.75): angle = deg(atan2(0.75, 3)) / 90; first step: window mean e / 40, derivative e
    e = math.degrees(math.atan2(0.75, 3.0)) / 90
    assert steer == pytest.approx(e * (1.25 + 0.75 / 40 + 0.3), rel=1e-6)
    assert steer > 0  # the plan bends left: positive steer is left
    # desired speed ||w1 - w0|| / 0.5 = 2 sqrt(4.25); error clipped to 0.25? no: 4.123 - 4 = 0.123
    dv = 2 * math.sqrt(4.25) - 4.0
    assert throttle == pytest.approx(dv * (5.0 + 0.5 / 40 + 1.0), rel=1e-6)
    assert brake == 0.0
    steer2, throttle2, _ = ctrl.step({"waypoints": WP}, speed=4.0)
    # second step: the window holds the error twice, the derivative is 0
    assert steer2 == pytest.approx(e * (1.25 + 0.75 * 2 / 40), rel=1e-6)
    assert throttle2 == pytest.approx(dv * (5.0 + 0.5 * 2 / 40), rel=1e-6)


def test_pid_brakes_for_a_standing_plan_and_for_overspeed_and_clips_throttle():
    c = PIDController(PIDConfig.transfuser()).step({"waypoints": np.zeros((4, 2))}, speed=2.0)
    assert c.tolist() == [0.0, 0.0, 1.0]  # desired speed 0 < 0.1; the aim is the ego itself (angle 0)
    c = PIDController(PIDConfig.transfuser()).step({"waypoints": WP}, speed=5.0)
    assert c[1] == 0.0 and c[2] == 1.0  # 5 / 4.12 > 1.1
    c = PIDController(PIDConfig.transfuser()).step({"waypoints": WP * 3}, speed=0.0)
    assert c[1] == pytest.approx(0.75) and c[0] == 0.0  # error clipped to 0.25 -> PID 1.5 -> max_throttle; no steer at standstill
    assert PIDController(PIDConfig.latefusion()).step({"waypoints": WP * 0.05}, speed=0.0)[2] == 1.0  # 0.2 m/s < 0.4


def test_pid_creeps_after_standing_unless_red_or_blocked():
    cfg = PIDConfig.pcsg()
    stand = {"waypoints": np.zeros((4, 2)), "p_red": np.float32(0.0)}
    steps = round(cfg.creep_after_s / 0.1) + 1

    def run(out, lidar=None):
        ctrl = PIDController(cfg, dt=0.1)
        return [ctrl.step(out, 0.0, lidar) for _ in range(steps)]

    controls = run(stand)
    assert all(c[2] == 1.0 for c in controls[:-1])
    assert controls[-1][1] > 0 and controls[-1][2] == 0.0  # creeping at 4 m/s
    assert run({**stand, "p_red": np.float32(0.9)})[-1][2] == 1.0  # the light head says red: keep waiting
    blocked = np.zeros((2, 64, 64), np.float32)
    blocked[1, 56:61, 30:34] = 1.0  # returns 1.5-4.5 m ahead, within +-1 m: something in front
    assert run(stand, blocked)[-1][2] == 1.0


def test_resample_path_extends_straight_to_the_lookahead():
    path = resample_path(np.zeros((4, 2)), 0.5, 3.0)
    assert np.allclose(path, np.stack([np.arange(0, 3.01, 0.5), np.zeros(7)], axis=1))
    path = resample_path(np.array([[0.0, 1.0], [0.0, 2.0]]), 1.0, 4.0)
    assert np.allclose(path[-1], [0.0, 4.0])


def grid_with(objects: list[tuple[float, float, float, float]]) -> np.ndarray:
    """Density map of vehicles (x, y, yaw, speed) through the model's target encoding."""
    boxes = torch.zeros(1, 16, 7)
    for i, (x, y, yaw, v) in enumerate(objects):
        boxes[0, i] = torch.tensor([0, x, y, yaw, 4.6, 2.0, v])
    mask = torch.zeros(1, 16, dtype=torch.bool)
    mask[0, :len(objects)] = True
    return density_targets(boxes, mask, DensityGrid())[0].numpy()


def test_density_targets_decode_back_to_the_boxes():
    dens = grid_with([(7.3, 0.4, 0.5, 3.0), (15.0, -6.0, -1.0, 0.0)])
    objs = decode_density(dens, DensityGrid())
    assert len(objs) == 2
    near = objs[np.argmin(objs[:, 0])]
    assert near[:2] == pytest.approx([7.3, 0.4], abs=1e-5)
    assert near[2] == pytest.approx(0.5, abs=1e-5) and near[5] == pytest.approx(3.0, abs=1e-5)
    assert near[3] == pytest.approx(2.3, abs=1e-5) and near[4] == pytest.approx(1.0, abs=1e-5)


def drive(ctrl: SafetyController, density: np.ndarray, speed: float, p_red: float = 0.0, p_stop: float = 0.0) -> np.ndarray:
    straight = np.array([[3.0, 0.0], [6.0, 0.0], [9.0, 0.0], [12.0, 0.0]])
    return ctrl.step({"waypoints": straight, "density": density, "p_red": np.float32(p_red), "p_stop": np.float32(p_stop)}, speed)


def test_safety_controller_drives_on_a_free_road_and_brakes_for_an_object_on_the_path():
    free = drive(SafetyController(), EMPTY, 5.0)
    assert free[1] > 0 and free[2] == 0.0
    ctrl = SafetyController()
    blocked = drive(ctrl, grid_with([(7.0, 0.0, 0.0, 0.0)]), 5.0)
    assert blocked[1] == 0.0 and blocked[2] == 1.0 and ctrl.debug["reason"] == "object"
    aside = drive(SafetyController(), grid_with([(7.0, 7.0, 0.0, 0.0)]), 5.0)  # parked 7 m to the left
    assert aside[1] > 0 and aside[2] == 0.0


def test_safety_controller_passes_a_far_object_but_stops_for_an_oncoming_one():
    ctrl = SafetyController()
    c = drive(ctrl, grid_with([(14.0, 0.0, 0.0, 0.0)]), 2.0)
    # rear 11.7 m ahead, the ego box reaches 1.49 m ahead of its centre: ~10.2 m free less 2 m
    assert 7.5 < ctrl.debug["d0"] < 9.0 and c[2] == 0.0
    ctrl = SafetyController()
    c = drive(ctrl, grid_with([(16.0, 0.0, math.pi, 5.0)]), 2.0)  # facing the ego at 5 m/s
    assert ctrl.debug["d0"] > ctrl.debug["d05"] > ctrl.debug["d1"] and ctrl.debug["d1"] < 0.5  # it reaches ~3.7 m in 2 s
    assert ctrl.debug["desired_speed"] == 0.0 and c[2] == 1.0


def test_safety_controller_ego_box_is_interfusers_effective_box():
    """InterFuser scales its buffered box by the unnormalised heading step (0.3 at 0.2 m spacing):
    a car whose rear is 4.4 m ahead of the front bumper leaves about 6.7 - 1.49 - 2 m free, and a
    car in the next lane, 2.5 m beside the path of a left turn, does not block it."""
    ctrl = SafetyController()
    c = drive(ctrl, grid_with([(9.0, 0.0, 0.0, 0.0)]), 1.0)  # rear 6.7 m ahead of the ego centre
    assert ctrl.debug["d0"] == pytest.approx(6.7 - 1.485 - 2.0, abs=0.3)
    assert c[2] == 0.0 and ctrl.debug["reason"] == "free"
    ctrl = SafetyController()
    beside = grid_with([(6.0, 4.0, 0.0, 0.0)])  # the plan passes x = 6 m at y = 1.5 m
    c = ctrl.step({"waypoints": WP, "density": beside, "p_red": np.float32(0.0), "p_stop": np.float32(0.0)}, 3.0)
    assert ctrl.debug["d0"] > 6.0 and c[1] > 0 and c[2] == 0.0


def test_safety_controller_brakes_for_red_light_and_holds_at_a_stop_sign():
    ctrl = SafetyController()
    c = drive(ctrl, EMPTY, 4.0, p_red=0.9)
    assert c[2] == 1.0 and ctrl.debug["reason"] == "red"
    ctrl = SafetyController()
    assert drive(ctrl, EMPTY, 3.0, p_stop=0.9)[2] == 1.0
    assert drive(ctrl, EMPTY, 1.0, p_stop=0.9)[2] == 1.0  # held until standing
    go = drive(ctrl, EMPTY, 0.0, p_stop=0.9)  # stopped: done; the block distance suppresses a re-trigger
    assert go[1] > 0 and go[2] == 0.0
    for _ in range(5):  # 2.5 m at 5 m/s clears the 2 m block: a sign still seen triggers again
        c = drive(ctrl, EMPTY, 5.0, p_stop=0.9)
    assert c[2] == 1.0 and ctrl.debug["reason"] == "stop"
