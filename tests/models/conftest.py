"""Random batches built to the data contract of robustdrive.models.policy, for the model tests."""

from __future__ import annotations

import pytest
import torch


def random_batch(model, b: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """Features and labels with the contract's keys, dtypes and shapes for ``model``'s sensors."""
    g = torch.Generator().manual_seed(seed)
    s = model.sensors
    h, w, hb, wb = s.camera_height_px, s.camera_width_px, s.bev_height_px, s.bev_width_px

    def r(*shape):
        return torch.rand(*shape, generator=g)

    boxes = torch.zeros(b, 16, 7)
    boxes[..., 0] = torch.randint(0, 3, (b, 16), generator=g).float()
    boxes[..., 1] = r(b, 16) * 30
    boxes[..., 2] = (r(b, 16) - 0.5) * 30
    boxes[..., 3] = (r(b, 16) - 0.5) * 6
    boxes[..., 4] = 4.6
    boxes[..., 5] = 2.0
    boxes[..., 6] = r(b, 16) * 6
    light = torch.randint(0, 4, (b,), generator=g)
    batch = {
        "rgb": r(b, 3, h, w),
        "lidar_bev": r(b, 2, hb, wb),
        "speed": r(b) * 6,
        "target_point": torch.randn(b, 2, generator=g) * 5,
        "command": torch.nn.functional.one_hot(torch.randint(0, 4, (b,), generator=g), 4).float(),
        "prev_control": r(b, 3),
        "waypoints": torch.cumsum(r(b, 4, 2) * 3, dim=1),
        "seg_front": torch.randint(0, 4, (b, h, w), generator=g),
        "seg_bev": torch.randint(0, 4, (b, hb, wb), generator=g),
        "depth_front": r(b, h, w) * 60,
        "light_state": light,
        "stop_line_x": torch.where(light > 0, r(b) * 10, torch.full((b,), 1000.0)),
        "stop_sign": (r(b) < 0.5).float(),
        "headings": torch.randn(b, 5, generator=g) * 0.3,
        "boxes": boxes,
        "boxes_mask": r(b, 16) < 0.5,
        "box_futures": boxes[..., None, 1:3] + torch.cumsum(r(b, 16, 4, 2) * 3, dim=2),
        "box_futures_mask": r(b, 16, 4) < 0.8,
    }
    if hasattr(model, "q_shape"):  # wor's action values (robustdrive.training.rails)
        batch["q_values"] = torch.randn(b, *model.q_shape, generator=g)
    return batch


@pytest.fixture
def batch_for():
    """``batch_for(model, b=2, seed=0)`` -> a random batch to the data contract."""
    return random_batch
