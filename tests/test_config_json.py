"""Strict JSON (``robustdrive.config.strict_json``): model cards, stickers, suites and run files are
JSON that every parser reads, no bare ``NaN`` (Python's ``json`` writes one for a float NaN, such
as the std of a single repetition), the committed ones included."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from robustdrive.bench import EpisodeResult, EpisodeSpec, ResultStore, read_run
from robustdrive.config import strict_json
from robustdrive.models.zoo import write_card

ROOT = Path(__file__).resolve().parents[1]
# every committed JSON file of cards, stickers, suites and reports' runs; paper_t4_lockstep's runs are
# left out: a background job is appending to them
COMMITTED = sorted(
    [*ROOT.glob("models/*.json"), *ROOT.glob("attacks/dots/*.json"), *ROOT.glob("robustdrive/sim/suites/*.json"),
     *(p for p in ROOT.glob("reports/*/runs/*/*.json*") if "paper_t4_lockstep" not in p.parts)])


def strict_loads(text: str):
    """``json.loads`` that refuses NaN and infinities, as JSON parsers other than Python's do."""
    def refuse(constant: str):
        raise ValueError(f"not JSON: {constant}")
    return json.loads(text, parse_constant=refuse)


def test_strict_json_writes_non_finite_floats_as_null():
    text = strict_json({"std": math.nan, "rate": [np.float32(1.5), -math.inf], "n": np.int64(3)}, sort_keys=True)
    assert text == '{"n": 3, "rate": [1.5, null], "std": null}'
    with pytest.raises(ValueError, match="not JSON: NaN"):
        strict_loads(json.dumps({"std": math.nan}))


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_committed_json_file_is_strict_json(path):
    text = path.read_text()
    for line in (text.splitlines() if path.suffix == ".jsonl" else [text]):
        strict_loads(line)


def test_the_committed_cards_are_what_the_card_writer_writes(tmp_path):
    """The cards were rewritten through write_card (not edited by hand): writing one again gives its bytes."""
    for card in sorted(ROOT.glob("models/*.json")):
        write_card(tmp_path / card.name, json.loads(card.read_text()))
        assert (tmp_path / card.name).read_bytes() == card.read_bytes(), card.name


def test_a_run_file_with_a_nan_statistic_is_strict_json_and_reads_back_as_none(tmp_path):
    spec = EpisodeSpec("dummy", "clean", "smoke", "r0", 0, 0, "cfg0", {})
    result = EpisodeResult(spec, "ok", record=None, scores={"driving_score": 50.0}, attack_stats={"linf_mean": math.nan})
    with ResultStore(tmp_path, {"model": "dummy"}) as store:
        store.append(result)
    (back,) = read_run(tmp_path).results
    assert back.attack_stats["linf_mean"] is None
    for line in (tmp_path / "episodes.jsonl").read_text().splitlines():
        strict_loads(line)
