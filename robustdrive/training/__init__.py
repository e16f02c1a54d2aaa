"""Data collection and the dataset (DESIGN §1: ``robustdrive collect``)."""

from __future__ import annotations

from robustdrive.training.collect import CollectConfig, Collection, collect
from robustdrive.training.dataset import DrivingDataset, ShardGroupedSampler, split_routes
from robustdrive.training.shards import FRAME_KEYS, DataDirError, read_manifest

__all__ = ["FRAME_KEYS", "CollectConfig", "Collection", "DataDirError", "DrivingDataset", "ShardGroupedSampler", "collect",
           "read_manifest", "split_routes"]
