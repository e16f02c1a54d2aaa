"""Data collection, the dataset and the trainer (DESIGN §1: ``robustdrive collect`` / ``train``)."""

from __future__ import annotations

from robustdrive.training.collect import CollectConfig, Collection, collect
from robustdrive.training.dataset import DrivingDataset, ShardGroupedSampler, split_routes
from robustdrive.training.shards import FRAME_KEYS, DataDirError, read_manifest
from robustdrive.training.trainer import TrainConfig, TrainResult, evaluate_policy, train

__all__ = ["FRAME_KEYS", "CollectConfig", "Collection", "DataDirError", "DrivingDataset", "ShardGroupedSampler", "TrainConfig",
           "TrainResult", "collect", "evaluate_policy", "read_manifest", "split_routes", "train"]
