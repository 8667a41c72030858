"""Progress reporting without I/O in library code.

Long-running library functions take an optional ``progress`` callback, called as
``progress(done, total, message)``; the CLI turns it into a progress bar.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol


class Progress(Protocol):
    def __call__(self, done: int, total: int, message: str = "") -> None: ...


def no_progress(done: int, total: int, message: str = "") -> None:
    """A progress callback that does nothing."""


# A function that gives the progress callback of one named stage of a longer job (each stage
# its own bar in the CLI): `progress("features")(done, total, message)`.
ProgressFactory = Callable[[str], Progress]


def no_progress_factory(stage: str) -> Progress:
    """A progress factory whose callbacks do nothing."""
    return no_progress
