"""Robustness cards and the leaderboard, on the committed Table 4 runs of reports/paper_t4."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from robustdrive.cli import main
from robustdrive.report.cards import CARD_FORMAT, CardError, leaderboard, read_card, robustness_cards, write_cards
from robustdrive.report.data import load_runs, summary_table

RUNS = sorted(p.parent for p in (Path(__file__).resolve().parents[2] / "reports" / "paper_t4" / "runs").glob("*/episodes.jsonl"))


@pytest.fixture(scope="module")
def pool():
    return load_runs(RUNS)


@pytest.fixture(scope="module")
def cards(pool):
    return robustness_cards(pool, "test")


def test_one_card_per_attacked_model_with_its_clean_run(pool, cards):
    table = summary_table(pool)
    attacked = table[(table.attack_name != "clean") & (table.model != "expert")]
    assert len(cards) == len(attacked) == 8
    for c in cards:
        row = attacked[(attacked.model == c["model"]) & (attacked.attack == c["threat_model"]["label"])].iloc[0]
        assert c["attacked"]["DS"] == pytest.approx(row.DS) and c["delta_DS"]["mean"] == pytest.approx(row.dDS)
        assert c["delta_DS"]["ci95"] == [pytest.approx(row.dDS_lo), pytest.approx(row.dDS_hi)]
        assert c["weights_sha256"] and len(c["weights_sha256"]) == 64
        assert {k["check"] for k in c["checks"]} >= {"eps 0 is clean", "attack raises its objective"}
        assert c["format"] == CARD_FORMAT and c["runs"]


def test_a_card_round_trips_through_strict_json(cards, tmp_path):
    paths = write_cards(cards, tmp_path)
    assert len({p.name for p in paths}) == len(cards) and all("[" not in p.name for p in paths)
    for card, path in zip(cards, paths):
        assert "NaN" not in path.read_text() and "Infinity" not in path.read_text()
        assert read_card(path) == json.loads(json.dumps(card))


def test_the_leaderboard_ranks_by_attacked_ds_within_each_threat_model(cards):
    text = leaderboard(cards)
    section = text.split("## `fgsm@0.01` on suite `long`")[1].split("##")[0]
    rows = [ln.split("|") for ln in section.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    ds = [float(r[4].split("±")[0]) for r in rows]
    assert [int(r[1]) for r in rows] == [1, 2, 3, 4] and ds == sorted(ds, reverse=True)


def test_something_else_is_refused_naming_the_file(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text('{"kind": "model card"}')
    with pytest.raises(CardError, match="x.json is not a robustness card"):
        read_card(bad)


def test_the_cli_writes_cards_and_reads_them_back(tmp_path, capsys):
    assert main(["leaderboard", *map(str, RUNS), "--cards", str(tmp_path / "cards")]) == 0
    made = capsys.readouterr().out
    assert main(["leaderboard", str(tmp_path / "cards"), "--out", str(tmp_path / "board.md")]) == 0
    board = (tmp_path / "board.md").read_text()
    command = lambda text: text.split("```")[1].strip()  # noqa: E731
    assert command(made) == shlex.join(["robustdrive", "leaderboard", *map(str, RUNS), "--cards", str(tmp_path / "cards")])
    assert command(board) == f"robustdrive leaderboard {tmp_path / 'cards'}", "the table says what made it"
    assert board.split("```")[2] == made.split("```")[2], "the same table from the cards as from their runs"
    assert main(["leaderboard", str(tmp_path / "board.md")]) == 2
    assert "is not a robustness card" in capsys.readouterr().err
