from __future__ import annotations

import json
import warnings

import pytest

from robustdrive.bench import (
    EpisodeResult,
    ResultStore,
    RunConfigMismatch,
    StoreCorruptError,
    StoreLockedError,
    config_hash,
    read_run,
)

from ._dummy import make_specs, run_ok

HEADER = {"model": "dummy", "suite": "smoke", "reps": 2}
SPECS = make_specs(["r0", "r1"], 2)


def _lines(store_or_dir) -> list[str]:
    path = store_or_dir.path if isinstance(store_or_dir, ResultStore) else store_or_dir / "episodes.jsonl"
    return path.read_text().splitlines()


def test_new_store_writes_header(tmp_path):
    with ResultStore(tmp_path / "run", HEADER) as store:
        assert store.results() == [] and store.done_ids() == set()
    header = json.loads(_lines(tmp_path / "run")[0])
    assert header["kind"] == "header"
    assert header["config"] == HEADER
    assert header["config_hash"] == config_hash(HEADER) == store.config_hash


def test_round_trip(tmp_path):
    results = [run_ok(s) for s in SPECS] + [EpisodeResult.failed(SPECS[0], "Traceback: boom")]
    with ResultStore(tmp_path, HEADER) as store:
        for r in results:
            store.append(r)
    with ResultStore(tmp_path, HEADER) as store:
        loaded = store.results()
        # SPECS[0] was appended twice: the later (failed) record wins, at its position in the file
        assert loaded == results[1:]
        assert store.done_ids() == {s.episode_id for s in SPECS[1:]}
    assert [json.loads(line)["kind"] for line in _lines(tmp_path)] == ["header"] + ["episode"] * 5
    assert read_run(tmp_path).results == results[1:]
    assert read_run(tmp_path).config_hash == config_hash(HEADER)


def test_truncated_last_line_is_discarded_and_appends_stay_valid(tmp_path):
    with ResultStore(tmp_path, HEADER) as store:
        store.append(run_ok(SPECS[0]))
        store.append(run_ok(SPECS[1]))
    path = tmp_path / "episodes.jsonl"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 40])  # a kill in the middle of writing the second record

    with pytest.warns(UserWarning, match="truncated last line"):
        read_run(tmp_path)  # readers skip it too, without touching the file
    assert path.read_bytes() == data[: len(data) - 40]

    with pytest.warns(UserWarning, match="truncated last line 3"):
        store = ResultStore(tmp_path, HEADER)
    with store:
        assert store.done_ids() == {SPECS[0].episode_id}
        store.append(run_ok(SPECS[2]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with ResultStore(tmp_path, HEADER) as store:
            assert [r.episode_id for r in store.results()] == [SPECS[0].episode_id, SPECS[2].episode_id]
    assert all(json.loads(line) for line in _lines(tmp_path))


def test_corrupt_terminated_last_line_is_discarded(tmp_path):
    with ResultStore(tmp_path, HEADER) as store:
        store.append(run_ok(SPECS[0]))
    with open(tmp_path / "episodes.jsonl", "ab") as f:
        f.write(b"\x00\x00garbage\n")
    with pytest.warns(UserWarning, match="corrupt last line 3"):
        store = ResultStore(tmp_path, HEADER)
    with store:
        assert store.done_ids() == {SPECS[0].episode_id}
    assert len(_lines(tmp_path)) == 2


def test_corruption_in_the_middle_raises(tmp_path):
    with ResultStore(tmp_path, HEADER) as store:
        for s in SPECS[:3]:
            store.append(run_ok(s))
    path = tmp_path / "episodes.jsonl"
    lines = path.read_bytes().split(b"\n")
    lines[2] = lines[2][:30]
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(StoreCorruptError, match="line 3 of 4 is corrupt"):
        ResultStore(tmp_path, HEADER)


def test_truncated_header_starts_afresh(tmp_path):
    (tmp_path / "episodes.jsonl").write_bytes(b'{"kind": "header", "conf')
    with pytest.warns(UserWarning, match="truncated header"):
        store = ResultStore(tmp_path, HEADER)
    store.close()
    assert json.loads(_lines(tmp_path)[0])["config_hash"] == config_hash(HEADER)


def test_foreign_file_is_refused(tmp_path):
    (tmp_path / "episodes.jsonl").write_text('{"something": "else"}\n')
    with pytest.raises(StoreCorruptError, match="not a robustdrive header"):
        ResultStore(tmp_path, HEADER)


def test_mismatched_config_is_refused(tmp_path):
    ResultStore(tmp_path, HEADER).close()
    other = {**HEADER, "reps": 3}
    with pytest.raises(RunConfigMismatch) as info:
        ResultStore(tmp_path, other)
    message = str(info.value)
    assert str(tmp_path) in message and "--out" in message and "reps" in message
    assert config_hash(HEADER) in message and config_hash(other) in message
    assert isinstance(info.value, ValueError)


def test_second_writer_is_refused(tmp_path):
    with ResultStore(tmp_path, HEADER):
        with pytest.raises(StoreLockedError, match="another process"):
            ResultStore(tmp_path, HEADER)
    ResultStore(tmp_path, HEADER).close()  # the lock is released on close


def test_unserialisable_result_writes_nothing(tmp_path):
    bad = EpisodeResult(SPECS[0], "ok", None, {"x": object()})
    with ResultStore(tmp_path, HEADER) as store:
        with pytest.raises(TypeError):
            store.append(bad)
        assert store.results() == []
    assert len(_lines(tmp_path)) == 1
