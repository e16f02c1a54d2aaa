"""Run the ``robustdrive`` CLI in-process for tests, and read back the videos it writes."""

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
