"""The committed Markdown documents link only to files that exist (READMEs, reports, model and
sticker docs): a moved report, zoo or figure must not leave a dead link behind."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted(ROOT / f for f in subprocess.run(["git", "ls-files", "*.md"], cwd=ROOT, capture_output=True, text=True,
                                               check=True).stdout.split())
LINK = re.compile(r"\]\(([^)\s]+)\)")  # [text](target) and ![alt](target)


def test_there_are_documents():
    assert ROOT / "README.md" in DOCS


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(doc):
    targets = [m.group(1).split("#")[0] for m in LINK.finditer(doc.read_text())]
    dead = [t for t in targets if t and not re.match(r"[a-z][a-z0-9+.-]*:", t) and not (doc.parent / t).exists()]
    assert not dead, f"{doc.relative_to(ROOT)} links to missing files: {dead}"
