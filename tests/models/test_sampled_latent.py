"""``pcsg_sampled``: the pcsg checkpoint with its Gaussian latents sampled in eval mode, each batch row
from its episode's seeded generator; the mean path of ``pcsg`` stays as it was."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from attacks._frames import real_frame

from robustdrive.bench.evaluate import run_config
from robustdrive.config import config_hash
from robustdrive.models import load_model
from robustdrive.models._zoo import checkpoint_paths, model_identity, read_card
from robustdrive.models.driver import drawing_from, is_randomised, noise_generator

# The previous zoo's pcsg (reports/pcsg_dagger_zoo, then the shipped one) on real_frame("pcsg") before
# sample_latent existed (commit ef5d8ce, an AVX-512 torch); across kinds of CPU a policy's outputs
# differ at ~1e-7, hence the tolerance.
PREVIOUS_ZOO = Path(__file__).resolve().parents[2] / "reports" / "pcsg_dagger_zoo"
MEAN_PATH_WAYPOINTS = [[2.9590957164764404, -0.014122933149337769], [5.914916515350342, -0.01752202957868576],
                       [8.870026588439941, -0.018316589295864105], [11.824166297912598, -0.016999244689941406]]
# One sample's outputs differ at ~1e-7 with the batch width and slot (README, lockstep): measured here up
# to 2.4e-7 m on waypoints of 3-12 m, a few float32 ulps; the comparison allows 1e-6 absolute + 1e-6 relative.
BATCH_TOLERANCE = {"atol": 1e-6, "rtol": 1e-6}


def plan(policy, feats, seeds):
    """Waypoints of ``feats`` with row i drawing from the generator of ``seeds[i]``."""
    with drawing_from(policy, [noise_generator(s) for s in seeds]):
        return policy.plan(feats)["waypoints"]


def batch_of(*frames):
    return {k: torch.cat([f[k] for f in frames]) for k in frames[0]}


@pytest.fixture(scope="module")
def sampled():
    return load_model("pcsg_sampled")


def test_pcsg_sampled_drives_the_pcsg_checkpoint_and_says_it_is_randomised(sampled):
    mean = load_model("pcsg")
    assert sampled.config.sample_latent and not mean.config.sample_latent
    assert is_randomised(sampled) and not is_randomised(mean)
    assert all(torch.equal(a, b) for a, b in zip(sampled.state_dict().values(), mean.state_dict().values(), strict=True))
    assert checkpoint_paths("pcsg_sampled") == checkpoint_paths("pcsg")
    assert mean.identity == model_identity(read_card("pcsg")), "pcsg's run identity is as it was"
    assert sampled.identity == {**mean.identity, "randomness": sampled.randomness}
    configs = [run_config(m.name, "long", ["long_00"], 0, "lb1", model_identity=m.identity) for m in (mean, sampled)]
    assert config_hash(configs[0]) != config_hash(configs[1]), "mean and sampled runs of the same weights are different runs"


def test_mean_path_is_unchanged():
    _, feats, _ = real_frame("pcsg")  # the same architecture's inputs
    policy = load_model("pcsg", zoo_dir=PREVIOUS_ZOO / "models")
    out = policy.plan(feats)["waypoints"][0]
    assert torch.allclose(out, torch.tensor(MEAN_PATH_WAYPOINTS), atol=1e-5, rtol=0)
    with drawing_from(policy, [noise_generator(3)]):
        assert torch.equal(policy.plan(feats)["waypoints"][0], out), "a deterministic policy ignores generators"


def test_sampled_outputs_are_reproducible_per_seed_and_differ_across_seeds(sampled):
    _, feats, _ = real_frame("pcsg")
    a, b, c = plan(sampled, feats, [7]), plan(sampled, feats, [7]), plan(sampled, feats, [8])
    assert torch.equal(a, b)
    assert (a - c).abs().max() > 1e-3
    mean = load_model("pcsg").plan(feats)["waypoints"]
    assert (a - mean).abs().max() > 1e-3, "the sample is not the mean"
    g = noise_generator(7)
    with drawing_from(sampled, [g]):
        first, second = sampled.plan(feats)["waypoints"], sampled.plan(feats)["waypoints"]
    assert torch.equal(first, a) and not torch.equal(first, second), "every forward pass draws afresh"


def test_a_rows_draws_in_a_batch_of_three_are_its_episodes_draws_alone(sampled):
    frames = [real_frame("pcsg", steps)[1] for steps in (40, 60, 80)]
    seeds = [11, 12, 13]
    together = plan(sampled, batch_of(*frames), seeds)
    for i, (frame, seed) in enumerate(zip(frames, seeds)):
        alone = plan(sampled, frame, [seed])[0]
        assert torch.allclose(together[i], alone, **BATCH_TOLERANCE), f"row {i}"
    swapped = plan(sampled, batch_of(frames[0], frames[2], frames[1]), [11, 99, 12])
    assert torch.allclose(swapped[0], together[0], **BATCH_TOLERANCE), "companions' content and streams do not matter"
    with pytest.raises(ValueError, match="3 rows"):
        plan(sampled, batch_of(*frames), [1, 2])
