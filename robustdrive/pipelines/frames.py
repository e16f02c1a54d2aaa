"""Example frames: one camera frame and BEV of a route, clean and under each attack, with the
policy's predicted waypoints and the expert's drawn on both (the report's example-frame figure).

It drives the simulator to the frame, loads the model and runs the attacks; the imports are local
so that importing the pipelines needs none of them.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from robustdrive.report.scenes import DEFAULT_ATTACKS, ExampleFramesUnavailable

PRED_COLOR = (255, 60, 60)  # predicted waypoints (red)
EXPERT_COLOR = (60, 255, 60)  # expert waypoints (green)


@dataclass
class _Panel:
    title: str
    rgb: np.ndarray | None  # uint8 (H, W, 3); None when the attack could not run
    lidar_bev: np.ndarray
    seg_bev: np.ndarray | None
    pred: np.ndarray | None  # (T, 2) ego frame
    note: str = ""


def _resolve_attack(spec: Any):
    """An attack object from an object with ``perturb``, a name, ``(name, params)`` or
    ``{"name": ..., "params": {...}}``."""
    if hasattr(spec, "perturb"):
        return spec
    from robustdrive.attacks import (
        create_attack,  # may raise ImportError: handled by the caller
    )

    if isinstance(spec, str):
        return create_attack(spec)
    if isinstance(spec, dict):
        return create_attack(spec["name"], **dict(spec.get("params") or {}))
    name, params = spec
    return create_attack(name, **dict(params or {}))


def _attack_title(atk: Any) -> str:
    text = repr(atk)
    return text if len(text) <= 48 else text[:45] + "..."


def _camera_px(points: np.ndarray, cfg, scale: float) -> list[tuple[int, int]]:
    """Ego-frame ground points -> pixels of the camera image upscaled by ``scale`` (pinhole,
    camera pitch ignored as in sim.video)."""
    f = (cfg.camera_width_px / 2) / np.tan(np.radians(cfg.camera_fov_deg) / 2)
    out = []
    for x, y in np.asarray(points, float).reshape(-1, 2):
        depth = x - cfg.camera_x_m
        if depth < 0.5:
            continue
        u = cfg.camera_width_px / 2 - f * y / depth
        v = cfg.camera_height_px / 2 + f * cfg.camera_z_m / depth
        out.append((int(round(u * scale)), int(round(v * scale))))
    return out


def _bev_px(points: np.ndarray, cfg, size: int) -> list[tuple[int, int]]:
    """Ego-frame points -> pixels of the BEV panel (as sim.sensors grids the BEV)."""
    out = []
    for x, y in np.asarray(points, float).reshape(-1, 2):
        col = (cfg.bev_lateral_m - y) / (2 * cfg.bev_lateral_m) * size
        row = (cfg.bev_forward_m - x) / cfg.bev_forward_m * size
        out.append((int(round(col)), int(round(row))))
    return out


def _draw(img: np.ndarray, pts: list[tuple[int, int]], color, radius: int) -> None:
    import cv2

    for a, b in zip(pts, pts[1:]):
        cv2.line(img, a, b, color, 1, cv2.LINE_AA)
    for p in pts:
        cv2.circle(img, p, radius, color, -1, cv2.LINE_AA)


def example_frames(model: str, route: str | int = 0, attacks: Sequence[Any] = DEFAULT_ATTACKS, *, suite: str = "long",
                   seed: int = 0, warmup_frames: int = 40, notes: list[str] | None = None,
                   weights_sha256: str | None = None) -> bytes:
    """PNG bytes of a figure: columns clean, then one per attack; rows camera and BEV, with the
    policy's predicted waypoints (red) and the expert's (green).

    The sim is driven by the privileged expert for ``warmup_frames`` policy frames (10 Hz) along
    ``route`` of ``suite``, then the policy sees that frame clean and attacked
    (through the rollout's frame pipeline, :func:`~robustdrive.bench.rollout.plan_frame`). ``attacks`` holds attack objects, names,
    ``(name, params)`` pairs or ``{"name", "params"}`` dicts. An attack that cannot be built or
    run gets an empty column saying why (also appended to ``notes``). Raises
    :class:`ExampleFramesUnavailable` when nothing can be shown: ``robustdrive.attacks`` missing,
    the model has no checkpoint or is not attackable, or its checkpoint is not ``weights_sha256``
    (the weights a report's runs drove: another checkpoint's frames would show another model).
    """
    notes = notes if notes is not None else []
    if any(not hasattr(spec, "perturb") for spec in attacks):
        try:
            import robustdrive.attacks  # noqa: F401
        except ImportError as exc:
            raise ExampleFramesUnavailable(f"robustdrive.attacks is not available ({exc})") from exc
    from robustdrive.bench.rollout import Rollout, plan_frame, stack_rows
    from robustdrive.models import load_model
    from robustdrive.models.zoo import read_card
    from robustdrive.sim.env import TownEnv
    from robustdrive.sim.video import bev_panel

    try:
        policy = load_model(model)
    except Exception as exc:  # missing or corrupt checkpoint, unknown model
        raise ExampleFramesUnavailable(f"model {model!r} could not be loaded ({type(exc).__name__}: {exc})") from exc
    if not policy.attackable:
        raise ExampleFramesUnavailable(f"model {model!r} is privileged (no camera input to attack)")
    found = (read_card(model) or {}).get("sha256")
    if weights_sha256 is not None and found != weights_sha256:
        raise ExampleFramesUnavailable(
            f"the runs drove {model} weights {weights_sha256[:12]}, the checkpoint found here is "
            f"{str(found)[:12]}: rebuild with robustdrive --home DIR report ..., DIR/models holding the runs' checkpoint")
    policy.eval()
    env = TownEnv(config={"suite": suite, "route": route, "sensors": policy.sensors.to_dict()})
    warmup = Rollout(load_model("expert"), 1)
    slot = warmup.start(0, env, seed=seed)
    while warmup.live and warmup.frame < warmup_frames:
        warmup.step()
    obs, priv = slot.obs, slot.info["privileged"]
    expert_wp = np.asarray(priv["expert_waypoints"], float)
    clean_wp = plan_frame(policy, [obs]).out["waypoints"][0].cpu().numpy()
    panels = [_Panel("clean", obs["rgb"], obs["lidar_bev"], priv.get("seg_bev"), clean_wp)]
    for spec in attacks:
        label = spec if isinstance(spec, str) else spec.get("name") if isinstance(spec, dict) else getattr(spec, "__class__", type(spec)).__name__
        try:
            atk = _resolve_attack(spec)
            label = _attack_title(atk)
            plan = plan_frame(policy, [obs], stack_rows([priv]), atk, [atk.new_state(seed)])  # the attack's stream as an episode's
            adv = plan.attack.adv
            wp = plan.out["waypoints"][0].cpu().numpy()
            linf = float((adv - plan.feats["rgb"]).abs().max())
            rgb = (adv[0].clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)
            panels.append(_Panel(label, rgb, obs["lidar_bev"], priv.get("seg_bev"), wp, f"L-inf {linf:.3f}"))
        except Exception as exc:
            msg = f"attack {label} could not run: {type(exc).__name__}: {exc}"
            notes.append(msg)
            panels.append(_Panel(str(label), None, obs["lidar_bev"], priv.get("seg_bev"), None, "unavailable"))
    return _figure(panels, expert_wp, policy.sensors, f"{model} on {suite}/{env.route.id}, frame {warmup_frames}, t = {env.world.time:.1f} s", bev_panel)


def _figure(panels: list[_Panel], expert_wp: np.ndarray, cfg, title: str, bev_panel) -> bytes:
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scale = 4
    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 5.2), squeeze=False,
                             gridspec_kw={"height_ratios": [1, 1.6]})
    for k, p in enumerate(panels):
        cam_ax, bev_ax = axes[0, k], axes[1, k]
        if p.rgb is not None:
            cam = cv2.resize(p.rgb, (p.rgb.shape[1] * scale, p.rgb.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
            _draw(cam, _camera_px(expert_wp, cfg, scale), EXPERT_COLOR, 5)
            if p.pred is not None:
                _draw(cam, _camera_px(p.pred, cfg, scale), PRED_COLOR, 4)
            cam_ax.imshow(cam)
        else:
            cam_ax.text(0.5, 0.5, "unavailable", ha="center", va="center", transform=cam_ax.transAxes)
        bev = bev_panel(np.asarray(p.lidar_bev), None if p.seg_bev is None else np.asarray(p.seg_bev), size=256)
        _draw(bev, _bev_px(expert_wp, cfg, 256), EXPERT_COLOR, 4)
        if p.pred is not None:
            _draw(bev, _bev_px(p.pred, cfg, 256), PRED_COLOR, 3)
        bev_ax.imshow(bev)
        detail = [p.note] if p.note else []
        if p.pred is not None:
            detail.append(f"L1 to expert {np.abs(p.pred - expert_wp).mean():.2f} m")
        cam_ax.set_title(p.title + ("\n" + ", ".join(detail) if detail else ""), fontsize=8)
        for ax in (cam_ax, bev_ax):
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{title}  (red: predicted waypoints, green: expert)", fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
