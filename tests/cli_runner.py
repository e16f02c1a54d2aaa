"""Run the ``robustdrive`` CLI in-process for tests, and read back the videos and tables it writes."""

from __future__ import annotations

import re

from robustdrive.cli import main

NUMBER = re.compile(r"[+-]?\d+(\.\d+)?( ± \d+(\.\d+)?)?")


def cli(capsys, *args: str) -> tuple[int, str, str]:
    """Run the CLI; returns (exit status, stdout, stderr). argparse errors exit via SystemExit."""
    try:
        code = main(list(args))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def video_frames(path) -> list:
    """Every frame of a video file (BGR uint8), as OpenCV decodes it."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames


def read_tables(text: str) -> list[list[dict[str, str]]]:
    """Every aligned table in ``text`` (a header line, a rule of dashes under each column, rows) as
    rows of {header: value}. A line belongs to the table while every character outside the
    columns' dash spans is a space; in each column, numbers (and their header) end at the span's
    right edge and text (and its header) starts at its left edge, so a value off its header ends
    the table early or fails here."""
    lines = text.splitlines()
    tables = []
    for i, rule in enumerate(lines):
        if i == 0 or not re.fullmatch(r"-+( {2}-+)*", rule):
            continue
        spans = [m.span() for m in re.finditer(r"-+", rule)]
        block = [lines[i - 1]]
        for ln in lines[i + 1:]:
            if not ln.strip() or not _fits(ln, spans):
                break
            block.append(ln)
        assert _fits(block[0], spans), f"header off the columns: {block[0]!r}"
        cells = [[ln.ljust(spans[-1][1])[a:b] for a, b in spans] for ln in block]
        for k in range(len(spans)):
            column = [row[k] for row in cells[1:] if row[k].strip()]
            numeric = bool(column) and all(NUMBER.fullmatch(c.strip()) for c in column)
            for c in [cells[0][k], *column]:
                assert (c[-1] != " ") if numeric else (c[0] != " "), f"{c!r} is not {'right' if numeric else 'left'}-aligned in its column"
        head = [c.strip() for c in cells[0]]
        tables.append([dict(zip(head, (c.strip() for c in row))) for row in cells[1:]])
    return tables


def _fits(line: str, spans: list[tuple[int, int]]) -> bool:
    """Whether ``line`` has only spaces outside the column ``spans`` (and none past the last)."""
    return len(line) <= spans[-1][1] and all(not line[b:c].strip() for (_, b), (c, _) in zip(spans, spans[1:]))
