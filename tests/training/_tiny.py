"""A tiny test-local policy with the DrivingPolicy training interface (forward, loss, describe), so the
trainer tests do not depend on the model zoo: waypoints, light and stop-sign logits, BEV semantics."""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class TinyPolicy(nn.Module):
    """A few hundred parameters: a strided conv over the camera plus the measurements -> heads."""

    name = "tiny_test"

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 4, kernel_size=8, stride=8)
        self.mlp = nn.Sequential(nn.Linear(4 + 2 + 1 + 4 + 3, 32), nn.ReLU(), nn.Linear(32, 8 + 4 + 1))
        self.seg = nn.Conv2d(2, 4, kernel_size=1)

    def forward(self, feats: Mapping[str, Tensor]) -> dict[str, Tensor]:
        img = self.conv(feats["rgb"]).mean(dim=(2, 3))
        x = torch.cat([img, feats["target_point"] / 10.0, feats["speed"][:, None] / 5.0, feats["command"], feats["prev_control"]], dim=1)
        h = self.mlp(x)
        return {"waypoints": h[:, :8].reshape(-1, 4, 2) * 4.0, "light": h[:, 8:12], "stop_sign": h[:, 12],
                "seg_bev": self.seg(F.avg_pool2d(feats["lidar_bev"], 4))}

    def describe(self) -> dict[str, object]:
        return {"name": self.name, "family": "test", "parameters": sum(p.numel() for p in self.parameters())}

    def loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        seg_gt = F.interpolate(batch["seg_bev"][:, None].float(), size=tuple(out["seg_bev"].shape[-2:]), mode="nearest")[:, 0].long()
        terms = {
            "wp": (out["waypoints"] - batch["waypoints"]).abs().mean(),
            "light": 0.1 * F.cross_entropy(out["light"], batch["light_state"]),
            "stop_sign": 0.1 * F.binary_cross_entropy_with_logits(out["stop_sign"], batch["stop_sign"]),
            "seg_bev": 0.1 * F.cross_entropy(out["seg_bev"], seg_gt),
        }
        return {**terms, "total": sum(terms.values())}


def make_tiny(name: str) -> TinyPolicy:
    """A model_fn for the trainer: builds the tiny policy whatever the name."""
    return TinyPolicy()
