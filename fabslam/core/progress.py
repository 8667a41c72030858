"""Progress reporting without I/O in library code.

Long-running library functions take an optional ``progress`` callback, called as
``progress(done, total, message)``; the CLI turns it into a progress bar.
"""

from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    def __call__(self, done: int, total: int, message: str = "") -> None: ...


def no_progress(done: int, total: int, message: str = "") -> None:
    """A progress callback that does nothing."""
