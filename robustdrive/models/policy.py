"""The policy interface every learned driving model implements (DESIGN §6), and its data contract.

Features (``preprocess`` output; what ``forward`` reads), torch tensors with a batch dim B:

======================  ==================  =================================================
key                     dtype, shape        meaning
======================  ==================  =================================================
``rgb``                 float (B, 3, H, W)  front camera in [0, 1] (ImageNet normalisation
                                            happens inside ``forward``, so attacks perturb
                                            this [0, 1] pixel space)
``lidar_bev``           float (B, 2, Hb, Wb) BEV LiDAR histogram as the observation (0..1)
``speed``               float (B,)          ego speed, m/s
``target_point``        float (B, 2)        next route point, ego frame (x forward, y left), m
``command``             float (B, 4)        one-hot: follow, left, right, straight
``prev_control``        float (B, 3)        steer, throttle, brake of the last policy step
======================  ==================  =================================================

Training labels (the dataset adds them to the features of the same batch; ``loss`` reads them):

======================  ==================  =================================================
``waypoints``           float (B, 4, 2)     expert's future ego positions at 0.5 s spacing,
                                            ego frame m
``seg_front``           long (B, H, W)      camera semantics: 0 drivable, 1 non-drivable,
                                            2 objects on drivable area, 3 other
``seg_bev``             long (B, Hb, Wb)    the same classes top-down, aligned with lidar_bev
``depth_front``         float (B, H, W)     camera z-depth, m (sky 1000)
``light_state``         long (B,)           0 none, 1 red, 2 yellow, 3 green
``stop_line_x``         float (B,)          ego-frame x of that light's stop line, m; 1000.0
                                            when there is none
``stop_sign``           float (B,)          1 inside a stop sign's zone before having stopped
``headings``            float (B, 5)        expert heading at t, t+0.5, .., t+2 s relative to
                                            now, rad, counter-clockwise positive
``boxes``               float (B, 16, 7)    actors: class (0 vehicle, 1 pedestrian,
                                            2 obstacle), x, y, yaw, length, width, speed
                                            (ego frame, m, rad, m/s); padded rows
``boxes_mask``          bool (B, 16)        valid rows of ``boxes``
======================  ==================  =================================================

``preprocess`` accepts one observation of the env (numpy, DESIGN §3: rgb uint8 (H, W, 3),
command an int) or a batch of them (a leading B on every key), or an already preprocessed batch
(returned as is, on the policy's device). Driving: ``reset(env)`` at the start of an episode
(fresh controller, eval mode, sensor check), then ``act(obs, info)`` per policy step. Both are the
single-episode face of the :class:`~robustdrive.models.driver.Driver` protocol the closed-loop rollout
uses (``start(env)`` per episode, ``preprocess`` and ``plan`` on a batch, the controller per row), so a
policy has one inference path.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import asdict, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from robustdrive.config import with_overrides
from robustdrive.models.contract import FEATURE_KEYS, N_COMMANDS
from robustdrive.models.controllers import Controller
from robustdrive.sim.sensors import SensorConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # RGB mean of ImageNet, on [0, 1] pixels
IMAGENET_STD = (0.229, 0.224, 0.225)  # RGB std of ImageNet
_SENSOR_FLAGS = ("render_camera", "render_lidar", "render_seg_bev")  # SensorConfig fields that do not change the observation


def output_row(out: Mapping[str, Any], i: int) -> dict[str, np.ndarray]:
    """Row ``i`` of a batch of outputs as numpy (what a controller reads); scalars are left out."""
    return {k: v[i].detach().cpu().numpy() for k, v in out.items() if isinstance(v, Tensor) and v.dim() > 0}


def _tensor(x: Any) -> Tensor:
    return x if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x))


class DrivingPolicy(nn.Module, ABC):
    """A learned driving policy: sensors -> waypoints (+ auxiliary heads) -> controller -> control."""

    family: str = ""
    attackable = True  # it sees only ``obs`` (never ``info["privileged"]``): the camera can be attacked
    original_frame = "tf21"  # ORIGINAL_FRAMES key: where the original's waypoints live (the authors' FGSM reads it)
    trains_on_frames = True  # its training loss reads only the labels a collected data set's frames carry

    def __init__(self, name: str, sensors: SensorConfig, preset: str, config: Any):
        super().__init__()
        self.name = name
        self.sensors = sensors
        self.preset = preset
        self.config = config
        self.control_dt = 0.1  # policy period, s (set from the env in reset)
        self.register_buffer("rgb_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self._controller: Controller | None = None
        self.generators: list[torch.Generator] | None = None  # one per batch row while drawing (models.driver.drawing_from)

    # ------------------------------------------------------------------ model
    @property
    def device(self) -> torch.device:
        return self.rgb_mean.device

    @property
    def randomness(self) -> str | None:
        """What the policy draws at random in eval mode, for run headers; None: it is deterministic
        (the same input, the same output), which every family is unless its config says otherwise."""
        return None

    def normalize_rgb(self, rgb: Tensor) -> Tensor:
        """[0, 1] pixels -> ImageNet-normalised network input (differentiable)."""
        return (rgb - self.rgb_mean) / self.rgb_std

    def preprocess(self, obs: Mapping[str, Any]) -> dict[str, Tensor]:
        """Observation(s) -> the feature tensors of the contract, with a batch dim, on this device."""
        missing = [k for k in FEATURE_KEYS if k not in obs]
        if missing:
            raise KeyError(f"observation lacks {missing}; a policy needs {', '.join(FEATURE_KEYS)}")
        dev = self.device
        rgb = _tensor(obs["rgb"])
        if rgb.dtype == torch.uint8:
            rgb = rgb if rgb.dim() == 4 else rgb[None]
            rgb = rgb.permute(0, 3, 1, 2).float() / 255.0
        else:
            rgb = (rgb if rgb.dim() == 4 else rgb[None]).float()
        b = rgb.shape[0]
        lidar = _tensor(obs["lidar_bev"]).float()
        lidar = lidar if lidar.dim() == 4 else lidar[None]
        command = _tensor(obs["command"])
        if command.is_floating_point() and command.shape[-1:] == (N_COMMANDS,):
            onehot = command.reshape(b, N_COMMANDS).float()
        else:
            onehot = torch.nn.functional.one_hot(command.reshape(b).long().clamp(0, N_COMMANDS - 1), N_COMMANDS).float()
        feats = {
            "rgb": rgb,
            "lidar_bev": lidar,
            "speed": _tensor(obs["speed"]).float().reshape(b),
            "target_point": _tensor(obs["target_point"]).float().reshape(b, 2),
            "command": onehot,
            "prev_control": _tensor(obs["prev_control"]).float().reshape(b, 3),
        }
        return {k: v.to(dev) for k, v in feats.items()}

    @abstractmethod
    def forward(self, feats: Mapping[str, Tensor], aux: bool = True) -> dict[str, Tensor]:
        """Features -> outputs with a batch dim: at least ``waypoints`` (B, 4, 2), ego frame m.
        ``aux=False`` skips the heads that only training reads (dense segmentation, depth and
        detection decoders); the outputs the controller reads are the same either way."""

    @abstractmethod
    def loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Training terms (already weighted) and their sum ``total``."""

    @abstractmethod
    def controller(self) -> Controller:
        """A fresh controller for one episode."""

    # ------------------------------------------------------------------ driving
    def start(self, env: Any = None) -> Controller:
        """Begin an episode: eval mode, the env's policy period, a check that the env renders the
        sensors this policy was built for; returns the episode's fresh controller."""
        self.eval()
        if env is not None:
            self.check_sensors(env.sensor_cfg)
            self.control_dt = 1.0 / float(env.config["policy_hz"])
        return self.controller()

    def reset(self, env: Any = None) -> None:
        """Start a single episode driven by :meth:`act` (the rollout calls :meth:`start` per episode)."""
        self._controller = self.start(env)

    def check_sensors(self, sensors: SensorConfig) -> None:
        """Raise a ValueError when ``sensors`` would not produce the observations this policy reads."""
        diff = [f.name for f in fields(SensorConfig)
                if f.name not in _SENSOR_FLAGS and getattr(sensors, f.name) != getattr(self.sensors, f.name)]
        if diff:
            raise ValueError(f"policy {self.name!r} needs other sensors than the env renders (fields {diff}); "
                             f"make the env with sensors=policy.sensors")

    def plan(self, feats: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The outputs for a batch of (possibly perturbed) features, without a graph."""
        with torch.no_grad():
            return self(feats, aux=False)

    def act(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> np.ndarray:
        """One policy step of the episode begun by :meth:`reset`, on one env observation (``info``
        is not read: the policy is not privileged): ``[steer, throttle, brake]``."""
        if self._controller is None:
            self._controller = self.start()
        out = self.plan(self.preprocess(obs))
        return self._controller.step(output_row(out, 0), float(np.asarray(obs["speed"])), np.asarray(obs["lidar_bev"]))

    # ------------------------------------------------------------------ description
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def describe(self) -> dict[str, Any]:
        """What the model card records about the architecture."""
        return {"name": self.name, "family": self.family, "preset": self.preset, "parameters": self.num_parameters(),
                "sensors": self.sensors.to_dict(), "config": _jsonable(asdict(self.config))}


PRESETS = ("cpu", "paper")


def preset_config(cfg: Any, preset: str, paper: Mapping[str, Any], overrides: Mapping[str, Any],
                  sensors: SensorConfig | Mapping[str, Any] | None, paper_sensors: SensorConfig) -> tuple[Any, SensorConfig]:
    """A family's config and sensors for ``preset``: ``cfg`` is the ``cpu`` preset, ``paper`` its
    changes for the ``paper`` preset, then the user's ``overrides``; ``sensors`` (a SensorConfig or
    its dict) replaces the preset's sensors."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    if preset == "paper":
        cfg = with_overrides(cfg, paper)
    cfg = with_overrides(cfg, overrides)
    if isinstance(sensors, Mapping):
        sensors = SensorConfig.from_dict(dict(sensors))
    return cfg, sensors or (SensorConfig() if preset == "cpu" else paper_sensors)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x
