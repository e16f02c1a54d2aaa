"""The README's Python example, pasted into a script and run as a user would (process executor included)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_python_example_runs_as_a_script(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    example = next(b for b in blocks if "rd.evaluate(" in b)
    script = tmp_path / "example.py"
    script.write_text(example)
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "fgsm@0.01" in done.stdout and (tmp_path / "runs" / "pcsg-fgsm" / "simulation_results.json").is_file()
    assert any(p.name.startswith("expert-clean-smoke-") for p in (tmp_path / "runs").iterdir())
