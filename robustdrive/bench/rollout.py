"""The rollout: the one frame pipeline of the toolkit, batched over episodes in lockstep (DESIGN §8).

Every closed-loop drive goes through here — eval/attack/bench episodes, ``render``, the report's
example frames and DAgger collection. A frame is: stack the W slots' observations, ``preprocess``
once, attack the batch (one forward and backward for all W), ``plan`` once on what the driver saw,
then each episode's own controller turns its row into a control and its env steps.

A policy's output for one sample depends, at ~1e-7, on the batch width and the sample's slot, but
not on what the other slots hold. So the layout is fixed for a group: a :class:`Rollout` always
runs its driver at width ``W``; an episode keeps its slot for its whole drive, and a slot whose
episode has finished (or was never started) is padded with zeros. An episode's record then
depends only on its spec and its (width, slot), whatever its companions or executor.

A randomised driver (``pcsg_sampled``) draws, in each slot, from that episode's own generator
(:func:`~robustdrive.models.driver.noise_generator` of its reset seed): one draw per frame for the
plan it drives on, whatever the attack; the attack's passes (and the meter's clean reference) draw
from the attack state's ``noise`` stream instead, so an eps-0 attack drives as the clean run.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from robustdrive.models.driver import Driver, drawing_from, is_randomised, noise_generator
from robustdrive.scoring import EventType

RED_LIGHT_EVENT = EventType.TRAFFIC_LIGHT_INFRACTION.value  # an event's "type" in info["events"]


def stack_rows(rows: Sequence[Mapping[str, Any] | None]) -> dict[str, np.ndarray]:
    """The per-slot dicts stacked into arrays with a leading W; a padded slot (None) is zeros.

    Only the keys whose values are numeric arrays (or numbers) of one shape in every present row are
    stacked: the observation, and of the privileged info what attacks read (``expert_waypoints``,
    ``depth_front``, ...), not the ragged ``boxes``."""
    present = [r for r in rows if r is not None]
    if not present:
        raise ValueError("a frame needs at least one slot with an observation")
    out: dict[str, np.ndarray] = {}
    for key, first in present[0].items():
        first = np.asarray(first)
        if first.dtype.kind not in "biuf" or any(np.shape(r.get(key)) != first.shape for r in present):
            continue
        pad = np.zeros_like(first)
        out[key] = np.stack([np.asarray(r[key]) if r is not None else pad for r in rows])
    return out


@dataclass
class FramePlan:
    """One policy frame of a batch: the features, what the driver saw and planned, the attack's result."""

    feats: dict[str, Any]  # the clean features (W, ...)
    out: dict[str, Any]  # the driver's outputs on what it saw (the attacked image when attacked)
    attack: Any = None  # the AttackResult, when attacked
    attack_s: float = 0.0  # wall time of the attack on the batch

    @property
    def seen_rgb(self) -> Any:
        """The camera (W, 3, H, W) in [0, 1] the driver planned on."""
        return self.attack.adv if self.attack is not None else self.feats.get("rgb")


def plan_frame(driver: Driver, obs: Sequence[Mapping[str, Any] | None], privileged: Mapping[str, np.ndarray] | None = None,
               attack: Any = None, states: Sequence[Any] | None = None, noise: Sequence[Any] | None = None) -> FramePlan:
    """Preprocess the slots' observations as one batch, attack it (when ``attack``; ``privileged``
    is the slots' ground truth stacked by :func:`stack_rows`), plan on it; a randomised driver's
    plan draws row ``i`` from ``noise[i]`` (its episode's generator)."""
    feats = driver.preprocess(stack_rows(obs))
    if attack is None:
        with drawing_from(driver, noise):
            return FramePlan(feats, driver.plan(feats))
    t0 = time.perf_counter()
    result = attack(driver, feats, privileged, states)
    with drawing_from(driver, noise):
        out = driver.plan({**feats, "rgb": result.adv})
    return FramePlan(feats, out, result, time.perf_counter() - t0)


class AttackMeter:
    """Per-episode attack statistics: L-inf of the perturbation, the attack objective before and
    after, the expert-L1 error of the clean and attacked predictions, the waypoint deviation of the
    attacked from the clean prediction, and the attack's time per frame; for an ensemble
    (``auto``), each component's mean gain of the damage objective and the share of frames driven
    on its image (``auto_gain_<component>``, ``auto_chosen_<component>``).

    The clean-prediction statistics need the policy's clean outputs. Gradient attacks compute them
    anyway; for the others (stickers, noise, corruptions) the rollout pays a clean forward pass of
    the batch only every ``reference_every``-th frame, so measuring does not double the cost."""

    KEYS = ("linf", "loss_before", "loss_after", "expert_l1_clean", "expert_l1_attacked", "waypoint_deviation_m", "attack_ms")

    def __init__(self) -> None:
        self.values: dict[str, list[float]] = {k: [] for k in self.KEYS}

    def add(self, row: Mapping[str, float | None]) -> None:
        for k, v in row.items():
            if v is not None:
                self.values.setdefault(k, []).append(float(v))  # an ensemble adds a gain and a share per component

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"frames": len(self.values["linf"]), "reference_frames": len(self.values["expert_l1_clean"])}
        for k, vals in self.values.items():
            out[f"{k}_mean"] = float(np.mean(vals)) if vals else None
        out["linf_max"] = float(np.max(self.values["linf"])) if self.values["linf"] else None
        return out


def attack_statistics(driver: Driver, plan: FramePlan, privileged: Mapping[str, np.ndarray], clean_out: Mapping[str, Any] | None
                      ) -> dict[str, np.ndarray]:
    """The meter's per-row values of one attacked frame (arrays of W), computed once for the batch."""
    import torch

    from robustdrive.attacks.losses import WaypointLoss

    res = plan.attack
    x = plan.feats["rgb"]
    stats: dict[str, Any] = {"linf": (res.adv - x).abs().flatten(1).max(dim=1).values}
    stats["loss_before"] = res.objective_before
    after = res.objective_after
    if after is None and res.objective is not None and res.ctx is not None:
        after = res.objective(plan.out, res.ctx)
    stats["loss_after"] = after
    damages = getattr(res, "damages", None)  # an ensemble (attacks.auto): each component's gain, and which one drove
    if damages is not None:
        for j, name in enumerate(res.components):
            stats[f"auto_gain_{name}"] = damages[:, j] - res.objective_before
            stats[f"auto_chosen_{name}"] = (res.chosen == j).float()
    clean_out = res.clean_out if res.clean_out is not None else clean_out
    if clean_out is not None:  # the clean/attacked comparisons are made on the same frames
        expert_l1 = WaypointLoss("expert_l1")
        ctx = expert_l1.prepare(driver, plan.feats, privileged)
        stats["expert_l1_attacked"] = expert_l1(plan.out, ctx)
        stats["expert_l1_clean"] = expert_l1(clean_out, ctx)
        stats["waypoint_deviation_m"] = (plan.out["waypoints"] - clean_out["waypoints"]).norm(dim=-1).mean(dim=-1)
    return {k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v for k, v in stats.items() if v is not None}


class CreepMeter:
    """How an episode's creep rule acted, for a controller whose ``debug`` says when it creeps
    (the PID agents' crawl after a long standstill unless the traffic-light head says red,
    robustdrive.models.controllers): how often it began to creep, and how many red lights the car
    ran while creeping, the infraction a blinded traffic-light head lets through."""

    KEYS = ("creep_starts", "red_lights_creeping")

    def __init__(self) -> None:
        self.starts = 0
        self.red_lights = 0
        self._creeping = False

    def add(self, creeping: bool, events: Sequence[Mapping[str, Any]]) -> None:
        """One frame: whether the controller crept in it, and the events the env emitted in it."""
        if creeping and not self._creeping:
            self.starts += 1
        self._creeping = creeping
        if creeping:
            self.red_lights += sum(e["type"] == RED_LIGHT_EVENT for e in events)

    def summary(self) -> dict[str, int]:
        return dict(zip(self.KEYS, (self.starts, self.red_lights), strict=True))


@dataclass
class Slot:
    """One episode of a rollout, in its fixed slot."""

    env: Any
    controller: Any
    obs: dict[str, Any]
    info: dict[str, Any]
    attack_state: Any = None
    noise: Any = None  # the torch generator a randomised driver's plans draw from in this episode
    meter: AttackMeter | None = None
    creep: CreepMeter | None = None  # for a controller with a creep rule
    frames: int = 0
    share_s: float = 0.0  # this episode's share of the group's wall time (a frame's time / its live slots)
    policy_s: float = 0.0  # its share of the driver's (and attack's) time
    done: bool = False
    error: str | None = None  # the traceback that ended it, when it crashed


class Rollout:
    """W episodes of one driver (and attack) stepping in lockstep at a fixed batch width.

    ``start(slot, env, seed, attack_seed)`` resets an env into a free slot; ``step()`` drives every
    live slot one policy frame and returns the :class:`FramePlan` (row ``i`` is slot ``i``);
    ``release(slot)`` frees a finished slot for the next episode. An exception
    in one slot's controller or env ends that episode alone (``Slot.error``); its companions drive
    on. A slot that finished, crashed or was never started is padded.
    """

    def __init__(self, driver: Driver, width: int, attack: Any = None, reference_every: int = 10):
        if not isinstance(width, int) or width < 1:
            raise ValueError(f"the lockstep width must be a positive integer, got {width!r}")
        if attack is not None and not driver.attackable:
            raise ValueError(f"model {driver.name!r} is privileged (it drives on the simulator's state, not the camera) "
                             "and cannot be attacked")
        self.driver = driver
        self.width = width
        self.attack = attack
        self.reference_every = reference_every
        self.slots: list[Slot | None] = [None] * width
        self.frame = 0
        self._pad_state = attack.new_state(0) if attack is not None else None
        self._pad_noise = noise_generator(0) if is_randomised(driver) else None

    def env_config(self) -> dict[str, Any]:
        """The env settings this driver and attack need: the sensors it reads, the expert's plan
        in ``info`` only where an attack's objective and meter, or the expert itself, read it, and
        the label images and boxes only for an attack that reads them (no driver does)."""
        sensors = self.driver.sensors
        config: dict[str, Any] = {"render_sensors": sensors is not None,
                                  "expert_labels": self.attack is not None or not self.driver.attackable,
                                  "labels": bool(self.attack is not None and self.attack.reads_labels)}
        if sensors is not None:
            config["sensors"] = sensors.to_dict()
        return config

    def start(self, slot: int, env: Any, seed: int, attack_seed: int = 0) -> Slot:
        """Reset ``env`` with ``seed`` into ``slot`` and begin the episode (a randomised driver's
        stream is seeded from ``seed`` too)."""
        if not 0 <= slot < self.width or self.slots[slot] is not None:
            raise ValueError(f"slot {slot} is outside the width {self.width} or already taken")
        obs, info = env.reset(seed=seed)
        s = Slot(env, self.driver.start(env), obs, info)
        if self._pad_noise is not None:
            s.noise = noise_generator(seed)
        if self.attack is not None:
            s.attack_state = self.attack.new_state(attack_seed)
            s.meter = AttackMeter()
        self.slots[slot] = s
        return s

    def release(self, slot: int) -> None:
        """Free a finished slot (padded until an episode is started in it)."""
        if self.slots[slot] is not None and not self.slots[slot].done:
            raise ValueError(f"slot {slot} is still driving")
        self.slots[slot] = None

    @property
    def live(self) -> list[int]:
        return [i for i, s in enumerate(self.slots) if s is not None and not s.done]

    def step(self) -> FramePlan:
        """One policy frame for every live slot."""
        live = self.live
        if not live:
            raise RuntimeError("no live episode in this rollout")
        t0 = time.perf_counter()
        rows = [self.slots[i] if i in live else None for i in range(self.width)]
        obs = [s.obs if s is not None else None for s in rows]
        privileged = states = noise = None
        if self.attack is not None:
            privileged = stack_rows([s.info["privileged"] if s is not None else None for s in rows])
            states = [s.attack_state if s is not None else self._pad_state for s in rows]
        if self._pad_noise is not None:
            noise = [s.noise if s is not None else self._pad_noise for s in rows]
        plan = plan_frame(self.driver, obs, privileged, self.attack, states, noise)
        stats = None
        if plan.attack is not None:
            clean = None
            if plan.attack.clean_out is None and self.frame % self.reference_every == 0:
                with drawing_from(self.driver, [st.noise for st in states]):
                    clean = self.driver.plan(plan.feats)
            stats = attack_statistics(self.driver, plan, privileged, clean)
        t_policy = time.perf_counter() - t0
        outs = {k: v.detach().cpu().numpy() for k, v in plan.out.items() if hasattr(v, "dim") and v.dim() > 0}
        share = 1.0 / len(live)
        for i in live:
            s = self.slots[i]
            try:
                control = s.controller.step({k: v[i] for k, v in outs.items()}, float(np.asarray(s.obs["speed"])),
                                            np.asarray(s.obs["lidar_bev"]) if "lidar_bev" in s.obs else None)
                s.obs, _reward, terminated, truncated, s.info = s.env.step(control)
                creeping = getattr(s.controller, "debug", {}).get("creeping")
                if creeping is not None:
                    s.creep = s.creep or CreepMeter()
                    s.creep.add(bool(creeping), s.info["events"])
                s.done = bool(terminated or truncated)
                s.frames += 1
            except Exception:
                s.error, s.done = traceback.format_exc(), True
            s.policy_s += t_policy * share
            if stats is not None:
                s.meter.add({k: v[i] for k, v in stats.items()} | {"attack_ms": 1000.0 * plan.attack_s * share})
        wall = time.perf_counter() - t0
        for i in live:
            self.slots[i].share_s += wall * share
        self.frame += 1
        return plan
