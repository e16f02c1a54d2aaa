"""A randomised driver (``pcsg_sampled``) in the rollout: each slot draws from its episode's own
stream, so a drive is reproducible from its seed, a slot's plans do not depend on its companions,
and an attack's passes (EOT included) leave the driving stream alone: FGSM at eps 0 drives as clean."""

from __future__ import annotations

import pytest
import torch

from robustdrive.attacks import create_attack
from robustdrive.bench.rollout import Rollout
from robustdrive.models import load_model
from robustdrive.sim.env import TownEnv

FRAMES = 6
TOLERANCE = {"atol": 1e-5, "rtol": 1e-6}  # a sample's outputs differ at ~1e-7 with the batch width (README, lockstep),
# which a few closed-loop frames carry into the state the next plan sees


@pytest.fixture(scope="module")
def policy():
    return load_model("pcsg_sampled")


def drive(policy, width: int, slots: dict[int, tuple[int, int]], attack=None) -> dict[int, list[torch.Tensor]]:
    """The waypoints each slot planned over FRAMES frames; ``slots``: slot -> (smoke route, seed)."""
    rollout = Rollout(policy, width, attack)
    for slot, (route, seed) in slots.items():
        rollout.start(slot, TownEnv(config={"suite": "smoke", "route": route, **rollout.env_config()}), seed=seed, attack_seed=seed)
    plans: dict[int, list[torch.Tensor]] = {slot: [] for slot in slots}
    for _ in range(FRAMES):
        out = rollout.step().out["waypoints"]
        for slot in slots:
            plans[slot].append(out[slot].clone())
    return plans


def test_a_sampled_drive_is_reproducible_from_its_seed_and_differs_across_seeds(policy):
    a, b, c = (drive(policy, 1, {0: (0, seed)})[0] for seed in (5, 5, 6))
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert any(not torch.allclose(x, z, atol=1e-3) for x, z in zip(a, c))


def test_a_slots_draws_do_not_depend_on_its_companions(policy):
    alone = drive(policy, 3, {1: (0, 5)})[1]
    together = drive(policy, 3, {0: (1, 7), 1: (0, 5), 2: (1, 8)})[1]
    assert all(torch.allclose(x, y, **TOLERANCE) for x, y in zip(alone, together))


def test_an_eps_zero_attack_with_eot_drives_as_the_clean_run(policy):
    clean = drive(policy, 2, {0: (0, 5), 1: (1, 6)})
    attacked = drive(policy, 2, {0: (0, 5), 1: (1, 6)}, create_attack("fgsm", eps=0.0, eot=4))
    assert all(torch.equal(x, y) for s in clean for x, y in zip(clean[s], attacked[s]))
