"""Run the ``robustdrive`` CLI in-process for tests."""

from __future__ import annotations

from robustdrive.cli import main


def cli(capsys, *args: str) -> tuple[int, str, str]:
    """Run the CLI; returns (exit status, stdout, stderr). argparse errors exit via SystemExit."""
    try:
        code = main(list(args))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err
