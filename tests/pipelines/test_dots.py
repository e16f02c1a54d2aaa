"""Dot stickers for the zoo (robustdrive.pipelines.dots): frames from collected training-town data,
a route-disjoint held-out split, and the fit-once sticker cache."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from robustdrive.attacks.dot import read_sticker_json
from robustdrive.config import HOME_ENV
from robustdrive.pipelines.dots import load_frames, split_frames, sticker_for
from robustdrive.training.collect import CollectConfig, collect

H, W = 64, 160  # the default camera


def test_load_frames_reads_the_training_dataset(train_data):
    frames = load_frames(train_data, max_frames=30, seed=0)
    assert len(frames) == 30 and frames.image_size == (H, W)
    assert frames.description["towns"] and all(t.startswith("train") for t in frames.description["towns"])
    b = frames.batch(slice(0, 4))
    assert b["rgb"].dtype == torch.float32 and 0 <= float(b["rgb"].min()) and float(b["rgb"].max()) <= 1
    assert b["waypoints"].shape == (4, 4, 2) and b["command"].shape == (4, 4)
    fit, held = split_frames(frames, 0.2, seed=0)
    assert not set(fit.routes) & set(held.routes) and len(fit) + len(held) == 30
    assert torch.equal(load_frames(train_data, max_frames=30, seed=0).tensors["rgb"], frames.tensors["rgb"])


def test_a_drive_variant_is_fitted_as_its_owners_network(train_data, tmp_path):
    """interfuser_pid drives interfuser's checkpoint: its sticker is interfuser's, named and recorded so."""
    path = sticker_for("interfuser_pid", data_dir=train_data, dots_dir=tmp_path, progress=False, max_frames=24, epochs=1,
                       batch=8, n_random=2, threads=1)
    rec = read_sticker_json(path)
    assert path == tmp_path / "interfuser.json" and rec["model"]["name"] == "interfuser"
    assert rec["command"].startswith("robustdrive dots fit --model interfuser ")


def test_load_frames_refuses_the_evaluation_town(tmp_path):
    root = collect(CollectConfig(suite="smoke", frames=4, shard_frames=2, every=5), tmp_path / "smoke", executor="serial",
                   progress=False).root
    with pytest.raises(ValueError, match="evaluation town"):
        load_frames(root, max_frames=4)
    assert load_frames(root, max_frames=4, allow_eval_town=True).description["in_distribution"]


def test_sticker_for_fits_once_and_then_returns_the_cache(train_data, tmp_path):
    path = sticker_for("latefusion", data_dir=train_data, dots_dir=tmp_path, progress=False, max_frames=24, epochs=1,
                       batch=8, n_random=2, threads=1)
    assert path == tmp_path / "latefusion.json" and path.is_file()
    rec = read_sticker_json(path)
    assert rec["model"]["name"] == "latefusion" and len(rec["controls"]["random"]) == 2 and "--frames 24" in rec["command"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latefusion.json", "latefusion.png", "latefusion_loss.png"], \
        "the fit's checkpoint is removed once the sticker is saved"
    mtime = path.stat().st_mtime_ns
    assert sticker_for("latefusion", data_dir=train_data, dots_dir=tmp_path, progress=False) == path
    assert path.stat().st_mtime_ns == mtime


def test_the_authors_recipe_is_its_own_sticker_beside_the_shipped_one(train_data, tmp_path):
    path = sticker_for("pcsg", data_dir=train_data, dots_dir=tmp_path, fit="authors", progress=False, max_frames=16,
                       epochs=1, n_random=1, threads=1)
    assert path == tmp_path / "pcsg-authors.json"
    rec = read_sticker_json(path)
    assert rec["fit_recipe"] == "authors" and rec["loss"] == "training" and "--fit authors" in rec["command"]
    assert rec["fit"]["settings"]["batch"] == 8 and rec["fit"]["settings"]["lr"] == 0.008
    assert set(rec["controls"]["training_loss"]) >= {"clean", "fitted", "random_mean"}
    assert not (tmp_path / "pcsg.json").exists()


def test_compare_measures_every_sticker_on_the_same_held_out_frames(train_data):
    from robustdrive.attacks.dot import DOTS_DIR, Dot, held_out_objective
    from robustdrive.models import load_model
    from robustdrive.pipelines.dots import compare_stickers, format_comparison

    path = DOTS_DIR / "latefusion.json"
    (row,) = compare_stickers([path], train_data, max_frames=24, n_random=2)
    _fit, held = split_frames(load_frames(train_data, max_frames=24, seed=0, labels=True), 0.2, seed=0)
    policy = load_model("latefusion")
    for objective in ("expert_l1", "training"):
        assert row[objective]["fitted"] == pytest.approx(held_out_objective(policy, held, Dot.load(path).apply, objective=objective))
        assert row[objective]["clean"] == pytest.approx(held_out_objective(policy, held, None, objective=objective))
    assert row["held_out_frames"] == len(held) and "latefusion.json" in format_comparison([row])
    assert not row["stale"] and "(stale)" not in format_comparison([row])


def test_compare_tells_two_stickers_of_one_file_name_apart_and_marks_a_stale_one(train_data):
    """The previous zoo's pcsg sticker beside the shipped one, both measured on the shipped pcsg: the
    table names each by its folder, and the previous one as fitted to other weights."""
    from robustdrive.attacks.dot import DOTS_DIR
    from robustdrive.pipelines.dots import compare_stickers, distinct_names, format_comparison

    previous = DOTS_DIR.parents[1] / "reports" / "pcsg_dagger_zoo" / "dots" / "pcsg.json"
    rows = compare_stickers([previous, DOTS_DIR / "pcsg.json"], train_data, max_frames=24, n_random=1)
    assert [(r["sticker"], r["stale"]) for r in rows] == [("pcsg_dagger_zoo/dots/pcsg.json", True), ("attacks/dots/pcsg.json", False)]
    lines = format_comparison(rows).splitlines()
    assert lines[2].startswith("pcsg_dagger_zoo/dots/pcsg.json (stale) ") and lines[3].startswith("attacks/dots/pcsg.json ")
    assert lines[-1].startswith("(stale): fitted to other weights")
    assert distinct_names([Path("a/x.json"), Path("b/y.json")]) == ["x.json", "y.json"]


def _run(root, model: str, label: str, attack: dict | None, ds: list[float]):
    """A run directory of ``model`` under ``attack`` on two long routes, one episode per score."""
    from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
    from robustdrive.bench.store import ResultStore

    routes = ["long_00", "long_01"]
    config = {"model": model, "attack": label, "suite": "long", "routes": routes, "seed": 0, "scoring": "lb1",
              **({"attack_spec": attack} if attack else {})}
    with ResultStore(root / f"{model}-{label}", header=config) as store:
        for k, score in enumerate(ds):
            spec = EpisodeSpec(model, label, "long", routes[k % 2], k // 2, k % 2, "h", {"attack": attack} if attack else {})
            store.append(EpisodeResult(spec, "ok", {}, {"driving_score": score, "route_completion": 100.0,
                                                       "infraction_penalty": score / 100}, [], {}, {}))
    return root / f"{model}-{label}"


def test_closed_loop_rows_pair_the_sticker_with_clean_and_the_random_dots_control(tmp_path):
    from robustdrive.pipelines.dots import closed_loop_rows, format_closed_loop

    dot, rnd = {"name": "dot", "params": {"preset": "pcsg"}}, {"name": "random_dots", "params": {"preset": "pcsg"}}
    dirs = [_run(tmp_path, "pcsg", "clean", None, [80.0, 60.0, 70.0, 50.0]),
            _run(tmp_path, "pcsg", "dot,preset=pcsg", dot, [40.0, 30.0, 50.0, 20.0]),
            _run(tmp_path, "pcsg", "random_dots,preset=pcsg", rnd, [78.0, 52.0]),  # one repetition: pairs with rep 0
            _run(tmp_path, "wor", "dot,preset=pcsg", dot, [5.0, 5.0])]  # no clean run, no control
    rows = {r["model"]: r for r in closed_loop_rows(dirs)}
    assert set(rows) == {"pcsg", "wor"}
    assert rows["pcsg"]["sticker_vs_clean"][0] == pytest.approx((-40 - 30 - 20 - 30) / 4)
    assert rows["pcsg"]["random_vs_clean"][0] == pytest.approx((-2 - 8) / 2)
    assert rows["pcsg"]["sticker_vs_random"][0] == pytest.approx((40 - 78 + 30 - 52) / 2)
    assert rows["wor"]["sticker_vs_clean"] is None and rows["wor"]["random_vs_clean"] is None
    text = format_closed_loop(list(rows.values()))
    assert "-30.00 [" in text and "-5.00 [" in text and text.splitlines()[2].split()[3] == "-"


def test_the_authors_recipe_refuses_a_model_whose_loss_the_frames_cannot_give(train_data, tmp_path):
    with pytest.raises(ValueError, match="the authors recipe ascends wor's whole training loss, .*fit it with --fit robustdrive"):
        sticker_for("wor", data_dir=train_data, dots_dir=tmp_path, fit="authors", progress=False, max_frames=16)
    assert not list(tmp_path.iterdir()), "refused before anything is fitted or written"


def test_compare_leaves_out_the_training_loss_where_the_frames_cannot_give_it(train_data):
    from robustdrive.attacks.dot import DOTS_DIR
    from robustdrive.pipelines.dots import compare_stickers, format_comparison

    (row,) = compare_stickers([DOTS_DIR / "wor.json"], train_data, max_frames=24, n_random=1)
    assert row["training"] is None and row["expert_l1"]["fitted"] > 0
    assert format_comparison([row]).splitlines()[2].startswith("wor.json")


def test_show_lists_the_home_sticker_before_the_shipped_one_of_the_same_name(tmp_path, monkeypatch):
    from robustdrive.attacks.dot import DOTS_DIR
    from robustdrive.pipelines.dots import summary_rows

    (tmp_path / "dots").mkdir()
    (tmp_path / "dots" / "pcsg.json").write_text((DOTS_DIR / "pcsg.json").read_text())
    monkeypatch.setenv(HOME_ENV, str(tmp_path))
    rows = {r["sticker"]: r for r in summary_rows()}
    assert rows["pcsg.json"]["path"] == str(tmp_path / "dots" / "pcsg.json")
    assert rows["pcsg-authors.json"]["path"] == str(DOTS_DIR / "pcsg-authors.json"), "the others still the shipped ones"
    assert len(rows) == len(list(DOTS_DIR.glob("*.json"))), "one row per file name"


def test_a_sticker_fitted_to_other_weights_is_refused_naming_the_refit(retrained_home):
    from robustdrive.attacks.dot import StaleStickerError

    with pytest.raises(StaleStickerError, match=f"fitted to latefusion weights .*: robustdrive --home {retrained_home} "
                                                "dots fit --model latefusion --fit robustdrive"):
        sticker_for("latefusion", progress=False)
    assert not (retrained_home / "dots").exists()


def test_a_stale_sticker_is_refitted_into_the_home_and_the_shipped_one_is_kept(retrained_home, train_data):
    from robustdrive.attacks.dot import DOTS_DIR, stale_reason
    from robustdrive.models.zoo import read_card

    shipped = (DOTS_DIR / "latefusion.json").read_bytes()
    path = sticker_for("latefusion", data_dir=train_data, fit_stale=True, progress=False, max_frames=24, epochs=1, batch=8,
                       n_random=1, threads=1)
    assert path == retrained_home / "dots" / "latefusion.json"
    assert read_sticker_json(path)["model"]["sha256"] == read_card("latefusion")["sha256"] != json.loads(shipped)["model"]["sha256"]
    assert stale_reason(path) is None and (DOTS_DIR / "latefusion.json").read_bytes() == shipped
    assert sticker_for("latefusion", progress=False) == path, "the refit is what the attacks find now"


def test_a_grid_refuses_every_stale_sticker_before_driving_a_cell(retrained_home, tmp_path):
    from robustdrive.attacks.dot import StaleStickerError
    from robustdrive.bench.grids import grid_cells
    from robustdrive.pipelines.grids import refuse_stale_stickers, run_grid

    refuse_stale_stickers(grid_cells("attacks", models=["pcsg"]))  # shipped model, shipped sticker: fine
    with pytest.raises(StaleStickerError, match="1 Dot sticker.*dots fit --model latefusion --fit robustdrive$"):
        run_grid("attacks", tmp_path / "runs", models=["latefusion", "pcsg"], attacks=["clean", "dot"], reps=1,
                 max_routes=1, progress=False, log=lambda _: None)
    assert not (tmp_path / "runs").exists(), "nothing driven"



def test_a_fit_starts_from_the_given_sticker_and_records_it(train_data, tmp_path):
    from robustdrive.attacks.dot import DOTS_DIR, Dot, DotConfig, held_out_objective
    from robustdrive.models import load_model
    from robustdrive.models.zoo import file_sha256

    start = DOTS_DIR / "latefusion.json"
    path = sticker_for("latefusion", data_dir=train_data, dots_dir=tmp_path, progress=False, max_frames=24, epochs=1,
                       batch=8, n_random=1, threads=1, start=start)
    rec = read_sticker_json(path)
    assert rec["start"] == {"path": str(start), "sha256": file_sha256(start)} and f"--start {start}" in rec["command"]
    _fit, held = split_frames(load_frames(train_data, max_frames=24, seed=0), 0.2, seed=0)
    from_start = held_out_objective(load_model("latefusion"), held, Dot.load(start).apply)
    from_grid = held_out_objective(load_model("latefusion"), held, Dot(DotConfig()).sticker_for_size(H, W).apply)
    assert rec["initial_held_out_loss"] == pytest.approx(from_start, rel=1e-5) and from_start != pytest.approx(from_grid, rel=1e-3)


def test_a_start_of_another_dot_count_is_refused_before_any_work(tmp_path):
    from robustdrive.attacks.dot import DOTS_DIR

    with pytest.raises(ValueError, match="--start .* 9 dots.* this fit is 5 dots"):
        sticker_for("latefusion", data_dir=tmp_path / "no-data", dots_dir=tmp_path, progress=False, n_dots=5,
                    start=DOTS_DIR / "latefusion.json")


@pytest.mark.parametrize("fitted, flagged", [(0.2731, True), (0.2785, True), (0.2790, False), (None, False)])
def test_show_flags_a_sticker_no_better_than_its_random_dots(fitted, flagged):
    from robustdrive.pipelines.dots import STALLED, format_summary

    row = {"model": "lav", "clean": 0.2704, "initial": 0.2719, "random_mean": 0.2731, "random_std": 0.0027, "fitted": fitted,
           "best_epoch": 4, "fit_s": 250.0, "stale": None}
    assert (STALLED in format_summary([row])) is flagged
