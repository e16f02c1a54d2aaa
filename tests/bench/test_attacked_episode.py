"""Episodes under an attack, on a shipped policy: eps = 0 reproduces the clean episode exactly,
an attack records its statistics, a privileged model is refused."""

from __future__ import annotations

import pytest
import torch
from cli_runner import read_tables

from robustdrive.attacks import create_attack
from robustdrive.bench.evaluate import evaluate

MODEL, ROUTE = "latefusion", "smoke_00"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("attacked")
    out = {}
    for name, attack in [("clean", None), ("eps0", create_attack("fgsm", eps=0.0)), ("fgsm", create_attack("fgsm", eps=0.02))]:
        out[name] = evaluate(MODEL, "smoke", attack=attack, routes=[ROUTE], executor="serial", out=root / name, progress=False)
    return out


def strip_timing(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in ("meta", "duration_system_s")}


def test_fgsm_with_eps_zero_reproduces_the_clean_episode_exactly(runs):
    # the clean episode runs without the expert's per-frame plan (expert_labels off), the attacked
    # one with it: equality also shows that planning never feeds back into the world
    clean, zero = runs["clean"].results[0], runs["eps0"].results[0]
    assert clean.ok and zero.ok
    assert zero.spec.attack == "fgsm@0"
    assert zero.scores == clean.scores
    assert zero.events == clean.events
    assert strip_timing(zero.record) == strip_timing(clean.record)
    assert zero.timings["frames"] == clean.timings["frames"]
    assert zero.attack_stats["linf_max"] == 0.0 and zero.attack_stats["waypoint_deviation_m_mean"] == 0.0


def test_attacked_episode_records_its_statistics(runs):
    res = runs["fgsm"].results[0]
    st = res.attack_stats
    assert st["attack"] == "FGSM(eps=0.02, loss='expert_l1', target='left')"
    assert st["frames"] == res.timings["frames"]
    assert st["linf_max"] == pytest.approx(0.02, abs=1e-6)
    assert st["loss_after_mean"] > st["loss_before_mean"]
    assert st["expert_l1_attacked_mean"] > st["expert_l1_clean_mean"]
    assert st["waypoint_deviation_m_mean"] > 0
    assert st["attack_ms_mean"] > 0


def test_an_episode_records_the_machine_that_drove_it(runs):
    for run in runs.values():
        host = run.results[0].host
        assert host["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
        assert host["torch"] == torch.__version__ and host["threads"] == 1 and host["cpu"]


def test_attacked_run_prints_the_clean_row_beside_it(runs):
    from robustdrive.bench.evaluate import Evaluation, clean_table

    clean_dir = runs["clean"].run_dir
    clean = clean_table(clean_dir, n_routes=1, mode="lb1", reps=1)
    assert clean.equals(runs["clean"].table)
    atk = runs["fgsm"]
    text = str(Evaluation(atk.table, atk.results, atk.run_dir, clean, clean_dir))
    scores, counts = read_tables(text)
    assert [r["attack"] for r in scores] == [r["attack"] for r in counts] == ["clean", "fgsm@0.02"]
    assert [r["ΔDS"] for r in scores] == ["", f"{float(atk.table.iloc[0].DS - clean.iloc[0].DS):+.1f}"]
    assert text.splitlines()[-1] == f"ΔDS: against the clean run {clean_dir}"


def test_a_privileged_model_cannot_be_attacked(tmp_path):
    with pytest.raises(ValueError, match="privileged"):
        evaluate("expert", "smoke", attack=create_attack("fgsm"), executor="serial", out=tmp_path, progress=False)


def test_the_meter_pays_a_clean_forward_only_every_tenth_frame_for_a_non_gradient_attack():
    from robustdrive.bench.rollout import Rollout
    from robustdrive.models import load_model
    from robustdrive.sim.env import TownEnv

    policy = load_model(MODEL)
    attack = create_attack("noise", eps=0.02)
    rollout = Rollout(policy, 2, attack)
    rollout.start(1, TownEnv(config={"suite": "smoke", "route": 0, **rollout.env_config()}), seed=0, attack_seed=0)
    calls = []
    plan = policy.plan
    policy.plan = lambda f: calls.append(1) or plan(f)
    try:
        for _ in range(25):
            rollout.step()
    finally:
        del policy.plan
    st = rollout.slots[1].meter.summary()
    assert len(calls) == 25 + 3 and st["frames"] == 25 and st["reference_frames"] == 3  # 25 driving plans, 3 clean references
    assert st["linf_max"] == pytest.approx(0.02, abs=1e-6) and st["waypoint_deviation_m_mean"] > 0


def test_the_run_header_names_the_model_so_a_retrained_or_retuned_model_gets_a_new_run(runs):
    import json

    from robustdrive.bench.evaluate import default_run_dir, run_config
    from robustdrive.models.zoo import model_identity, read_card

    header = json.loads((runs["clean"].run_dir / "episodes.jsonl").read_text().splitlines()[0])
    card = read_card(MODEL)
    assert header["config"]["weights_sha256"] == card["sha256"]
    assert header["config"]["config_hash"] == model_identity(card)["config_hash"]
    old = run_config(MODEL, "smoke", [ROUTE], 0, "lb1", model_identity=model_identity(card))
    retrained = run_config(MODEL, "smoke", [ROUTE], 0, "lb1", model_identity=model_identity({**card, "sha256": "0" * 64}))
    retuned = model_identity({**card, "config": {**card["config"], "dropout": 0.5}})
    assert len({default_run_dir(c) for c in (old, retrained, run_config(MODEL, "smoke", [ROUTE], 0, "lb1", model_identity=retuned))}) == 3
