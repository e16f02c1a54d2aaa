"""robustdrive.bench.evaluate: run directory names."""

from __future__ import annotations

from pathlib import Path

from robustdrive.bench.evaluate import default_run_dir, run_config


def test_run_dirs_keep_the_whole_model_name():
    lambda_row = default_run_dir(run_config("pcsg_lambda1_0.3", "long", ["long_00"], 0, "lb1"))
    assert lambda_row.name.startswith("pcsg_lambda1_0.3-clean-long-"), "a registry name's dot is not a file suffix"
    other = default_run_dir(run_config("pcsg_lambda1_0.7", "long", ["long_00"], 0, "lb1"))
    assert other.name.startswith("pcsg_lambda1_0.7-clean-long-")
    path = default_run_dir(run_config("/tmp/zoo/pcsg.safetensors", "smoke", ["smoke_00"], 0, "lb1"))
    assert path.parent == Path("runs") and path.name.startswith("pcsg-clean-smoke-"), "a checkpoint path: its file stem"
