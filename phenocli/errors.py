"""Errors that reach the user as one line naming the file and the problem."""

from __future__ import annotations

from pathlib import Path


EXIT_FAILED_FRAMES = 1   # some frames or inputs failed and were recorded; the rest were processed
EXIT_BAD_INPUT = 2       # bad input or config, found before any work starts


class PhenoError(Exception):
    """A problem with the user's input: printed as one line, never as a traceback.

    ``path`` is the file at fault (or None); ``problem`` says what is wrong with it.
    """

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)


class FrameError(PhenoError):
    """A problem confined to one frame: recorded in failures.csv and the batch goes on."""
