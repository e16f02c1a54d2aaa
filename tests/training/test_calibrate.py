"""InterFuser's density decode threshold chosen on the held-out routes and written into its card."""

from __future__ import annotations

import pytest

from robustdrive.config import ZOO_ENV
from robustdrive.models import load_model
from robustdrive.models.zoo import model_identity, read_card
from robustdrive.training.calibrate import THRESHOLDS, calibrate_density_threshold
from robustdrive.training.trainer import TrainConfig, train


@pytest.fixture(scope="module")
def tiny_zoo(smoke_data, tmp_path_factory):
    """An InterFuser trained for one epoch on the smoke data, one of its two routes held out."""
    zoo = tmp_path_factory.mktemp("zoo")
    train(TrainConfig(model="interfuser", data=str(smoke_data), epochs=1, batch=8, out=str(zoo), val_fraction=0.5, threads=1), progress=False)
    return zoo


def test_the_sweep_decodes_fewer_objects_as_the_threshold_rises_and_picks_the_best_f1(tiny_zoo, monkeypatch):
    monkeypatch.setenv(ZOO_ENV, str(tiny_zoo))
    points, best = calibrate_density_threshold("interfuser", frames=10)
    assert [(p.peak_p, p.local_p) for p in points] == list(THRESHOLDS)
    for peak in {p.peak_p for p in points}:
        counts = [p.objects_per_frame for p in points if p.peak_p == peak]
        assert counts == sorted(counts, reverse=True)
    assert points[0].objects_per_frame > 0
    assert best.f1 == max(p.f1 for p in points)
    assert all(0 <= p.precision <= 1 and 0 <= p.recall <= 1 for p in points)
    assert read_card("interfuser")["config"]["controller"]["local_p"] == 0.4  # not written without write=True


def test_writing_the_threshold_changes_the_controller_and_the_run_identity(tiny_zoo, tmp_path, monkeypatch):
    import shutil

    zoo = tmp_path / "zoo"
    shutil.copytree(tiny_zoo, zoo)
    monkeypatch.setenv(ZOO_ENV, str(zoo))
    before = model_identity(read_card("interfuser"))
    _points, best = calibrate_density_threshold("interfuser", frames=10, thresholds=((0.95, 0.05), (0.99, 0.95)), write=True)
    card = read_card("interfuser")
    assert card["config"]["controller"]["local_p"] == best.local_p == card["calibration"]["local_p"]
    assert card["config"]["controller"]["peak_p"] == best.peak_p == card["calibration"]["peak_p"]
    assert card["closed_loop"] is None and len(card["calibration"]["points"]) == 2
    cfg = load_model("interfuser").controller().cfg
    assert (cfg.peak_p, cfg.local_p) == (best.peak_p, best.local_p)
    after = model_identity(card)
    assert after["weights_sha256"] == before["weights_sha256"] and after["config_hash"] != before["config_hash"]


def test_a_model_without_a_density_map_is_refused():
    with pytest.raises(ValueError, match="no object density map"):
        calibrate_density_threshold("pcsg")


def test_the_calibrate_command_prints_the_sweep_and_refuses_a_model_without_a_density_map(tiny_zoo, capsys, monkeypatch):
    from cli_runner import cli

    monkeypatch.setenv(ZOO_ENV, str(tiny_zoo))
    code, out, _err = cli(capsys, "calibrate", "--frames", "10")
    assert code == 0 and out.count("\n0.") == len(THRESHOLDS) and out.count("<- best F1") == 1 and "--write stores" in out
    code, out, err = cli(capsys, "calibrate", "--model", "expert")
    assert code == 2 and "no object density map" in err and "Traceback" not in err
