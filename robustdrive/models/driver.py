"""The :class:`Driver` protocol: what the closed-loop rollout drives, learned policy or expert alike.

A driver turns a batch of observations into outputs (``preprocess`` then ``plan``), and each
episode's :class:`~robustdrive.models.controllers.Controller` (from ``start(env)``) turns its row of
outputs into a control. The expert implements it too: its ``plan`` is empty and its controller
reads the simulator's own plan, which is why it is not ``attackable``.

A *randomised* driver (``randomness`` not None, e.g. ``pcsg_sampled``) draws random numbers in eval
mode. Its draws come from torch generators, one per batch row, set with :func:`drawing_from`: the
rollout gives each episode its own stream (:func:`noise_generator` of the episode's seed), so an
episode is reproducible from its spec and a row's draws do not depend on the rows beside it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

from robustdrive.models.controllers import Controller
from robustdrive.sim.sensors import SensorConfig


@runtime_checkable
class Driver(Protocol):
    """A driving agent the rollout can batch over episodes."""

    name: str
    attackable: bool  # it reads the camera, so a camera attack can perturb its input
    sensors: SensorConfig | None  # what the env must render for it; None: nothing (privileged)

    def start(self, env: Any) -> Controller:
        """Begin an episode in ``env``: check its sensors, and return a fresh controller."""

    def preprocess(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """A batch of observations (a leading B on every key) -> the features ``plan`` reads."""

    def plan(self, feats: Mapping[str, Any]) -> dict[str, Any]:
        """Features -> outputs with a batch dim, without a graph."""


NOISE_STREAM = 2  # SeedSequence spawn key of a driver's own stream (the attack's is 1, bench.spec.EpisodeSpec.attack_seed)


def is_randomised(driver: Any) -> bool:
    """True when ``driver`` draws random numbers in eval mode (it names its ``randomness``)."""
    return getattr(driver, "randomness", None) is not None


def noise_generator(seed: int) -> Any:
    """The torch generator of a driver's randomness in one episode: a child stream of ``seed`` (the
    episode's reset seed, or an attack state's seed), so the draws seeded by ``seed`` itself are
    left alone."""
    import numpy as np
    import torch

    child = np.random.SeedSequence(int(seed) % (2**63), spawn_key=(NOISE_STREAM,))
    return torch.Generator().manual_seed(int(child.generate_state(1, dtype=np.uint64)[0]) & (2**63 - 1))


@contextlib.contextmanager
def drawing_from(driver: Any, generators: Sequence[Any] | None) -> Iterator[None]:
    """Inside, every forward pass of a randomised ``driver`` draws row ``i``'s randomness from
    ``generators[i]`` (one per batch row); the previous generators are restored on exit. A
    deterministic driver, or ``generators=None``, passes through."""
    if generators is None or not is_randomised(driver):
        yield
        return
    previous, driver.generators = driver.generators, list(generators)
    try:
        yield
    finally:
        driver.generators = previous
