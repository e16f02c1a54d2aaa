"""The zoo table and recording closed-loop results into model cards."""

from __future__ import annotations

import json

from robustdrive.models import create_model
from robustdrive.models._zoo import ZOO_ENV, save_checkpoint
from robustdrive.models.zoo_table import format_zoo, record_closed_loop, zoo_rows


def test_zoo_rows_read_cards_and_record_closed_loop(tmp_path, monkeypatch):
    monkeypatch.setenv(ZOO_ENV, str(tmp_path))
    model = create_model("latefusion")
    save_checkpoint(model, tmp_path, card={"training": {"epochs": 3, "time_s": 120.0}, "data": {"frames": 500},
                                           "validation": {"ade_m": 0.31, "fde_m": 0.55}, "closed_loop": None})
    rows = {r["model"]: r for r in zoo_rows()}
    assert rows["latefusion"]["trained"] and not rows["pcsg"]["trained"] and rows["expert"]["trained"]
    assert rows["latefusion"]["epochs"] == 3 and rows["latefusion"]["train_min"] == 2.0 and rows["latefusion"]["ade_m"] == 0.31
    summary = {"DS": 61.5, "DS_std": 2.0, "RC": 80.0, "RC_std": 1.0, "IS": 0.7, "IS_std": 0.05, "suite": "long", "reps": 3,
               "episodes": 30, "failed": 0, "km_driven": 24.0, "red_light": 4, "red_light_per_km": 0.17, "model": "latefusion"}
    record_closed_loop("latefusion", summary, "robustdrive eval --model latefusion --suite long --reps 3 --record")
    card = json.loads((tmp_path / "latefusion.json").read_text())
    assert card["closed_loop"]["DS"] == 61.5 and card["closed_loop"]["infractions"] == {"red_light": 4, "red_light_per_km": 0.17}
    md = format_zoo(zoo_rows(), markdown=True).splitlines()
    line = next(x for x in md if x.startswith("| latefusion "))
    assert "| 61.5 ± 2.0 | 80.0 ± 1.0 | 0.700 ± 0.050 | long x 3 |" in line and "| 0.31 | 0.55 |" in line
    record_closed_loop("latefusion", {**summary, "reps": 1, "DS_std": float("nan"), "RC_std": float("nan"), "IS_std": float("nan")}, "one rep")
    line = next(x for x in format_zoo(zoo_rows(), markdown=True).splitlines() if x.startswith("| latefusion "))
    assert "| 61.5 | 80.0 | 0.700 | long x 1 |" in line, "one repetition has no spread to show"
    assert any(x.startswith("| pcsg | not trained") for x in md)


def test_zoo_table_numbers_each_checkpoints_directory_when_a_home_is_searched(retrained_home):
    from robustdrive.config import shipped_dirs

    rows = zoo_rows()
    by_name = {r["model"]: r for r in rows}
    assert by_name["latefusion"]["dir"] == retrained_home / "models"
    assert by_name["pcsg"]["dir"] == shipped_dirs("models")[0]
    lines = format_zoo(rows).splitlines()
    assert lines[0].split()[-1] == "from"
    assert next(x for x in lines if x.startswith("latefusion ")).split()[-1] == "1"
    assert next(x for x in lines if x.startswith("pcsg ")).split()[-1] == "2"
    assert next(x for x in lines if x.startswith("expert ")).split()[-1] == "privileged", "the expert has no checkpoint"


def test_zoo_table_has_no_directory_column_for_one_zoo():
    assert "from" not in format_zoo(zoo_rows()).splitlines()[0].split()
