"""DAgger collection (a zoo model drives, the expert labels) and training on aggregated data sets."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import SMOKE

from robustdrive.models.zoo import checkpoint_paths, file_sha256
from robustdrive.sim.env import TownEnv
from robustdrive.training.collect import collect, future_labels
from robustdrive.training.dataset import DrivingDataset
from robustdrive.training.trainer import TrainConfig, train

from ._tiny import make_tiny

DAGGER = dataclasses.replace(SMOKE, frames=20, shard_frames=10, driver="latefusion")


@pytest.fixture(scope="module")
def dagger_data(tmp_path_factory):
    return collect(DAGGER, tmp_path_factory.mktemp("data") / "dagger", executor="serial", progress=False).root


def load(path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_driver_frames_are_labelled_with_the_expert_plan(dagger_data):
    manifest = json.loads((dagger_data / "manifest.json").read_text())
    assert manifest["identity"]["driver"] == "latefusion"
    assert manifest["identity"]["driver_sha256"] == file_sha256(checkpoint_paths("latefusion")[0])
    for shard in manifest["shards"]:
        z = load(dagger_data / shard["file"])
        np.testing.assert_array_equal(z["waypoints"], z["expert_waypoints"])
        assert z["headings"].shape == (len(z["speed"]), 5) and np.all(z["headings"][:, 0] == 0.0)


def test_the_learner_drives_not_the_expert(smoke_data, dagger_data):
    """Same routes, seeds and first frame as the expert's data set; then the drives part."""
    for route in ("smoke_00", "smoke_01"):
        ours, theirs = load(dagger_data / f"shards/{route}_rep0.npz"), load(smoke_data / f"shards/{route}_rep0.npz")
        np.testing.assert_array_equal(ours["rgb"][0], theirs["rgb"][0])
        assert np.abs(ours["speed"] - theirs["speed"][:10]).max() > 0.5


def test_plan_headings_match_the_route_the_expert_then_drives():
    """The expert's planned route headings are the headings it then has: exact on the straights; in
    a turn the road leads the car by the tracking lag, but both turn by the same total angle."""
    env = TownEnv(config={"suite": "smoke", "route": "smoke_01", "render_sensors": False})
    obs, info = env.reset(seed=0)
    poses, planned = [], []
    for _ in range(400):
        poses.append(info["privileged"]["ego_pose"])
        planned.append(info["privileged"]["expert_headings"])
        obs, _r, terminated, truncated, info = env.step(env.expert.control(env.expert_plan))
        if terminated or truncated:
            break
    poses = np.array(poses)
    turns = [(planned[k], future_labels(poses, k, 5)[1]) for k in range(0, len(poses) - 21, 5)]
    err = np.array([np.abs(p - f).max() for p, f in turns])
    planned_turn, actual_turn = (sum(t[i][1] - t[i][0] for t in turns) for i in (0, 1))
    assert abs(actual_turn) > 3.0  # the route turns
    assert np.median(err) < 0.01 and abs(planned_turn - actual_turn) < 0.15 * abs(actual_turn)


def test_unknown_or_privileged_driver_is_refused():
    with pytest.raises(ValueError, match="unknown driver 'nope'; zoo models: .*latefusion.*pcsg"):
        dataclasses.replace(DAGGER, driver="nope")
    with pytest.raises(ValueError, match="driver 'expert' is the default"):
        dataclasses.replace(DAGGER, driver="expert")


def test_aggregated_data_sets_split_by_route_together(smoke_data, dagger_data):
    both = [smoke_data, dagger_data]
    single = DrivingDataset(smoke_data, "all")
    agg = DrivingDataset(both, "all")
    assert len(agg) == len(single) + len(DrivingDataset(dagger_data, "all"))
    assert agg.data_hash != single.data_hash and single.data_hash == single.manifest["data_hash"]
    train_ds, val_ds = DrivingDataset(both, "train"), DrivingDataset(both, "val")
    assert train_ds.val_routes == val_ds.val_routes and not set(train_ds.routes) & set(val_ds.routes)
    assert {s["root"] for s in val_ds.shards} == {smoke_data, dagger_data}


def test_training_on_an_aggregate_records_every_directory(smoke_data, dagger_data, tmp_path):
    cfg = TrainConfig(model="tiny_test", data=str(smoke_data), extra_data=(str(dagger_data),), epochs=1, batch=8, out=str(tmp_path))
    res = train(cfg, progress=False, model_fn=make_tiny)
    data = res.card["data"]
    assert data["frames"] == 60 and data["train_frames"] + data["val_frames"] == 60
    assert data["extra"] == [{"dir": str(dagger_data), "manifest_sha256": file_sha256(dagger_data / "manifest.json"),
                              "data_hash": json.loads((dagger_data / "manifest.json").read_text())["data_hash"],
                              "frames": 20, "driver": "latefusion"}]
    with pytest.raises(TypeError, match="extra_data must be a sequence"):
        TrainConfig(model="tiny_test", data=str(smoke_data), extra_data=str(dagger_data))


def test_a_learners_round_replays_as_the_learner_drove_it(dagger_data):
    """WOR's values are computed on a replay of each logged drive: a DAgger round is replayed with
    the learner that drove it (the expert's replay of the same episode is another drive)."""
    from robustdrive.training.rails import replay_episode
    from robustdrive.training.shards import read_manifest, read_shard

    m = read_manifest(dagger_data)
    ident, s = m["identity"], m["shards"][0]
    arrays, _meta = read_shard(dagger_data / s["file"], ident["sensors"])
    every = int(ident["every"])
    n = (s["frames"] - 1) * every + 1
    args = (ident["suite"], s["route_id"], int(s["episode_seed"]), float(ident["noise"]), ident["traffic"], n, arrays["speed"], every)
    ep = replay_episode(*args, driver=ident["driver"], sensors=ident["sensors"])
    assert np.allclose(ep.ego[::every, 3], arrays["speed"], atol=1e-4)
    with pytest.raises(RuntimeError, match="does not reproduce"):
        replay_episode(*args)


def test_wor_dagger_values_each_round_on_rails_and_its_card_names_the_drivers(smoke_data, tmp_path):
    from robustdrive.pipelines.dagger import DaggerConfig, run_dagger
    from robustdrive.training.rails import EgoFitConfig
    from robustdrive.training.shards import read_manifest

    cfg = DaggerConfig(model="wor", data=str(smoke_data), out=str(tmp_path / "wor"), rounds=(20,), suite="smoke", shard_frames=10,
                       epochs=1, batch=8, wor_ego=EgoFitConfig(suite="smoke", frames=150, iterations=10))
    res = run_dagger(cfg, executor="serial", progress=False, log=lambda _line: None)
    round1 = tmp_path / "wor" / "round1"
    assert res.rounds == [round1] and res.weights == tmp_path / "wor" / "r1" / "wor.safetensors"
    assert read_manifest(round1)["identity"]["driver"] == str(res.checkpoints[0])  # r0 drove round 1
    card = json.loads((tmp_path / "wor" / "r1" / "wor.json").read_text())
    values = card["rails"]["labels"]["dirs"]
    assert [v["frames"] for v in values] == [read_manifest(smoke_data)["frames"], read_manifest(round1)["frames"]]
    assert [v["dir"] for v in values] == [str(tmp_path / "wor" / "wor_q"), str(round1 / "wor_q")]
    assert not (smoke_data / "wor_q").exists()  # the expert's data directory is left as it was
    assert [d.get("driver") for d in [card["data"], *card["data"]["extra"]]] == [None, str(res.checkpoints[0])]


def test_interfuser_dagger_calibrates_each_round_before_it_drives(smoke_data, tmp_path):
    """The round-k InterFuser drives with decode thresholds chosen on its own held-out routes, as
    the shipped one does; without them it brakes for phantom objects and its round is standing still."""
    from robustdrive.pipelines.dagger import DaggerConfig, run_dagger
    from robustdrive.training.shards import read_manifest

    cfg = DaggerConfig(model="interfuser", data=str(smoke_data), out=str(tmp_path / "ifu"), rounds=(20,), suite="smoke",
                       shard_frames=10, epochs=1, batch=8, val_fraction=0.5)
    logged: list[str] = []
    res = run_dagger(cfg, executor="serial", progress=False, log=logged.append)
    r0 = json.loads((tmp_path / "ifu" / "r0" / "interfuser.json").read_text())
    ident = read_manifest(res.rounds[0])["identity"]
    assert ident["driver"] == str(res.checkpoints[0]) and ident["driver_sha256"] == r0["sha256"]
    for card in (r0, json.loads((tmp_path / "ifu" / "r1" / "interfuser.json").read_text())):
        cal = card["calibration"]
        assert (card["config"]["controller"]["peak_p"], card["config"]["controller"]["local_p"]) == (cal["peak_p"], cal["local_p"])
        assert cal["val_routes"] == card["data"]["val_routes"] and card["training"]["epochs"] == 1
    assert sum("decode thresholds" in line for line in logged) == 2
    mtime = (tmp_path / "ifu" / "r1" / "interfuser.json").stat().st_mtime_ns
    run_dagger(cfg, executor="serial", progress=False, log=logged.append)  # resumed: nothing retrained or recalibrated
    assert sum("decode thresholds" in line for line in logged) == 2
    assert (tmp_path / "ifu" / "r1" / "interfuser.json").stat().st_mtime_ns == mtime


def test_dagger_trains_for_the_shipped_cards_epochs_unless_told():
    from robustdrive.models.zoo import read_card
    from robustdrive.pipelines.dagger import DaggerConfig

    for model in ("pcsg", "transfuser_plus", "latefusion", "interfuser_pid"):
        shipped = read_card("interfuser" if model == "interfuser_pid" else model)["training"]["epochs"]
        assert DaggerConfig(model=model, data="d", out="o").training_epochs == shipped
    assert {read_card(m)["training"]["epochs"] for m in ("pcsg", "transfuser_plus", "latefusion")} == {6, 4, 3}
    assert DaggerConfig(model="pcsg", data="d", out="o", epochs=2).training_epochs == 2
    with pytest.raises(ValueError, match="epochs must be a positive integer or None"):
        DaggerConfig(model="pcsg", data="d", out="o", epochs=0)
