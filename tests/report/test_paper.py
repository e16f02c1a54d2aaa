"""robustdrive.report.paper holds the paper's numbers as printed in p-csg.tex."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from robustdrive.report import paper

TEX = Path("/work/shared/paper/p-csg.tex")
ROW = re.compile(r"^\s*(?:&\s*)?(.+?)\s*&\s*\$(.+?)\$\s*&\s*\$(.+?)\$\s*&\s*\$(.+?)\$\s*\\\\", re.M)


def _cells(tex: str, start: str) -> list[tuple[float, float]]:
    cells = []
    for m in ROW.finditer(tex[tex.index(start):]):
        for cell in m.groups()[1:]:
            mean, std = re.sub(r"\\(textbf|mathbf)\{([^}]*)\}", r"\2", cell).split(r"\pm")
            cells.append((float(mean), float(std)))
        if len(cells) >= 60:
            break
    return cells


@pytest.mark.skipif(not TEX.exists(), reason="the paper source is not in this checkout")
@pytest.mark.parametrize(("label", "rows"), [
    ("tab:town_05_long_benchmark", paper.TOWN05_LONG),
    ("tab:longest6_benchmark", paper.LONGEST6),
    ("tab:ablation", paper.ABLATION),
])
def test_table_rows_match_the_paper_source(label, rows):
    tex = TEX.read_text()
    # each table's tabular ends just before its \label; find the tabular that precedes the label
    end = tex.index(f"\\label{{{label}}}")
    begin = tex.rindex("\\begin{tabular}", 0, end)
    cells = _cells(tex[begin:end], "\\midrule")
    ours = [row[m] for row in rows.values() for m in ("DS", "RC", "IS")]
    assert cells[: len(ours)] == ours


@pytest.mark.skipif(not TEX.exists(), reason="the paper source is not in this checkout")
def test_attack_rows_match_the_paper_source():
    tex = TEX.read_text()
    end = tex.index("\\label{tab:attack_results}")
    begin = tex.rindex("\\begin{tabular}", 0, end)
    cells = _cells(tex[begin:end], "\\midrule")
    ours = [row[m] for name in ("fgsm", "dot") for row in paper.ATTACKS[name].values() for m in ("DS", "RC", "IS")]
    assert cells == ours
