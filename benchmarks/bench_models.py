"""Policy speed: per model, the parameter count, one-frame forward latency (eval, batch 1, the
driving case), one FGSM step on that frame (forward + input gradient of the expert-L1 objective:
what a gradient attack pays per frame) and the training step (forward + loss + backward + AdamW,
batch 32; also as samples/s) on random batches built to the data contract. Prints one JSON line
per model. ``--lockstep N`` adds what batching the N routes of a grid cell in lockstep would pay
per frame: the forward and the forward + input gradient at batch 1 and at batch N (ms per frame).
``NAME@shipped`` builds NAME as its shipped card records it (preset, sensors, config) rather than
as the registry builds it now, so a changed preset is timed against the shipped one in one run.

    python benchmarks/bench_models.py [--models pcsg,latefusion] [--preset cpu] [--threads 2] [--batch 32] [--lockstep 10]
    python benchmarks/bench_models.py --models lav,lav@shipped --threads 1

On a shared machine, compare figures taken in the same run only: the machine's load (printed)
moves them a lot, and more threads than free cores is much slower than one thread.
``train_step_cpu_s`` is the process CPU time of a step: with one thread it is the step time on an
otherwise idle core.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from robustdrive.attacks import create_attack
from robustdrive.models import create_model
from robustdrive.models.zoo import learned_models, read_card


def random_batch(model, b: int) -> dict[str, torch.Tensor]:
    """Features and labels of the contract in robustdrive.models.policy, random."""
    s = model.sensors
    h, w, hb, wb = s.camera_height_px, s.camera_width_px, s.bev_height_px, s.bev_width_px
    boxes = torch.rand(b, 16, 7) * torch.tensor([3, 30, 30, 6, 5, 2, 6]) - torch.tensor([0, 0, 15, 3, 0, 0, 0])
    boxes[..., 0] = boxes[..., 0].floor()
    light = torch.randint(0, 4, (b,))
    extra = {"q_values": torch.randn(b, *model.q_shape)} if hasattr(model, "q_shape") else {}  # wor's action values
    return {**extra, "rgb": torch.rand(b, 3, h, w), "lidar_bev": torch.rand(b, 2, hb, wb), "speed": torch.rand(b) * 6,
            "target_point": torch.randn(b, 2) * 5, "command": torch.nn.functional.one_hot(torch.randint(0, 4, (b,)), 4).float(),
            "prev_control": torch.rand(b, 3), "waypoints": torch.cumsum(torch.rand(b, 4, 2) * 3, dim=1),
            "seg_front": torch.randint(0, 4, (b, h, w)), "seg_bev": torch.randint(0, 4, (b, hb, wb)), "depth_front": torch.rand(b, h, w) * 60,
            "light_state": light, "stop_line_x": torch.where(light > 0, torch.rand(b) * 10, torch.full((b,), 1000.0)),
            "stop_sign": (torch.rand(b) < 0.2).float(), "headings": torch.randn(b, 5) * 0.3, "boxes": boxes,
            "boxes_mask": torch.rand(b, 16) < 0.4, "box_futures": boxes[..., None, 1:3] + torch.cumsum(torch.rand(b, 16, 4, 2) * 3, dim=2),
            "box_futures_mask": torch.rand(b, 16, 4) < 0.8}


def _per_frame_ms(fn, frames: int, repeats: int) -> float:
    times = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return round(1000 * statistics.median(times[1:]) / frames, 2)


def lockstep(model, data: dict[str, torch.Tensor], n: int, repeats: int) -> dict:
    """Forward and forward + input gradient per frame, one frame at a time vs ``n`` frames at once."""
    def forward(part: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            model(part, aux=False)

    def input_grad(part: dict[str, torch.Tensor]) -> None:
        rgb = part["rgb"].clone().requires_grad_(True)
        model({**part, "rgb": rgb}, aux=False)["waypoints"].sum().backward()

    out = {}
    for b in (1, n):
        part = {k: v[:b] for k, v in data.items()}
        out[f"forward_ms_b{b}"] = _per_frame_ms(lambda p=part: forward(p), b, repeats)
        out[f"input_grad_ms_b{b}"] = _per_frame_ms(lambda p=part: input_grad(p), b, repeats)
    return out


def build(spec: str, preset: str):
    """The model of ``spec``: a registry name (built with ``preset``) or ``NAME@shipped``."""
    name, _, variant = spec.partition("@")
    if not variant:
        return create_model(name, preset=preset)
    card = read_card(name) if variant == "shipped" else None
    if card is None:
        raise SystemExit(f"{spec}: the only variant is NAME@shipped, for a model with a shipped card")
    return create_model(name, preset=card["preset"], sensors=card["sensors"], **card["config"])


def bench(spec: str, preset: str, batch: int, steps: int) -> dict:
    model = build(spec, preset)
    data = random_batch(model, batch)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    train, train_cpu = [], []
    for _ in range(steps + 1):
        t, c = time.perf_counter(), time.process_time()
        loss = model.loss(model(data), data)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        train.append(time.perf_counter() - t)
        train_cpu.append(time.process_time() - c)
    model.eval()
    one = {k: v[:1] for k, v in data.items()}
    fwd, fgsm = [], []
    with torch.no_grad():
        for _ in range(2 * steps + 1):
            t = time.perf_counter()
            model(one, aux=False)
            fwd.append(time.perf_counter() - t)
    attack = create_attack("fgsm", eps=0.01)
    privileged = {"expert_waypoints": one["waypoints"][0].numpy()}
    for _ in range(2 * steps + 1):
        t = time.perf_counter()
        attack.perturb(model, one, privileged)
        fgsm.append(time.perf_counter() - t)
    step_s = statistics.median(train[1:])
    return {"model": spec, "preset": model.preset, "parameters": model.num_parameters(), "batch": batch,
            "train_step_s": round(step_s, 4), "train_step_cpu_s": round(statistics.median(train_cpu[1:]), 4),
            "train_samples_per_s": round(batch / step_s, 1), "forward_ms": round(1000 * statistics.median(fwd[1:]), 2),
            "fgsm_step_ms": round(1000 * statistics.median(fgsm[1:]), 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = [n for n in learned_models() if "lambda" not in n]
    p.add_argument("--models", default=",".join(default))
    p.add_argument("--preset", default="cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--lockstep", type=int, default=0, help="also time batch-N forward and input gradient (0: off)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    for name in a.models.split(","):
        r = bench(name, a.preset, a.batch, a.steps)
        if a.lockstep:
            model = build(name, a.preset).eval()
            r.update(lockstep(model, random_batch(model, max(a.lockstep, 1)), a.lockstep, 2 * a.steps))
        r.update(threads=a.threads, load_avg_1min=round(os.getloadavg()[0], 2))
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
