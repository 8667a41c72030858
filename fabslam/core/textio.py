"""Reading line-oriented text files (pose files, calibration, CSV listings)."""

from __future__ import annotations

from pathlib import Path

from fabslam.core.errors import FabslamError


def data_lines(path: Path, error: type[FabslamError]) -> list[tuple[int, str]]:
    """The non-blank lines of a text file that are not '#' comments, stripped.

    Args:
        path: the file.
        error: the FabslamError subclass to raise when it cannot be read.

    Returns:
        (line number from 1, stripped text) pairs.
    """
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read: {exc}") from exc
    return [
        (lineno, s)
        for lineno, s in enumerate((line.strip() for line in text.splitlines()), start=1)
        if s and not s.startswith("#")
    ]
