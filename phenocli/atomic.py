"""Atomic file writes: a temporary file beside the target, then a rename.

A run killed half-way never leaves a half-written file, and a reader never sees one.
"""

from __future__ import annotations

import os
import re
import tempfile
import time
from pathlib import Path
from typing import BinaryIO, Callable

from .errors import PhenoError


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object]) -> None:
    """Call ``write(binary file)`` on a temporary file in ``path``'s folder, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600; outputs are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


TEMP_NAME = re.compile(r"\.([^/\\\s'\"]+)\.[A-Za-z0-9_]{8}\.tmp\b")   # atomic_write's mkstemp names


def without_temp_names(text: str) -> str:
    """``text`` with atomic_write's temporary file names (``.NAME.XXXXXXXX.tmp``) given as the file
    they stand for (``NAME``): an error while writing names a random file, which would make the
    same failure read as a new one every night (phenocli.known_failures)."""
    return TEMP_NAME.sub(r"\1", text)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    atomic_write(path, lambda fh: fh.write(data))


class Throttled:
    """``action`` run at most every ``seconds`` by :meth:`maybe`, and at once by :meth:`now`: for a
    state file that grows with the batch, which saved after every item would cost writes quadratic
    in the batch's length."""

    def __init__(self, seconds: float, action: Callable[[], object]):
        self.seconds, self.action, self.last = float(seconds), action, time.monotonic()

    def maybe(self) -> None:
        if time.monotonic() - self.last >= self.seconds:
            self.now()

    def now(self) -> None:
        self.action()
        self.last = time.monotonic()


def check_out_folder(out: str | Path, probe: bool = True) -> None:
    """PhenoError naming ``out`` unless it is, or can become, a folder this process can write: an
    existing file, a file where one of its parent folders should be, or (with ``probe``; a dry run
    writes nothing) a folder that cannot be made or written is found before any work rather than
    after it. The probe leaves nothing behind: folders it made are removed again."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise PhenoError(out, "--out exists and is not a folder")
    target = out.resolve()      # made as resolved, so a path through x/.. makes no x
    blocked = next((p for p in target.parents if p.exists() and not p.is_dir()), None)
    if blocked is not None:
        raise PhenoError(out, f"cannot create --out: {blocked} is a file, not a folder")
    if not probe:
        return
    missing, p = [], target
    while not p.exists():
        missing.append(p)
        p = p.parent
    try:
        target.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=target, prefix=".phenocli-probe.", suffix=".tmp")
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise PhenoError(out, f"cannot create or write --out: {exc.strerror or exc}") from None
    finally:
        for d in missing:   # deepest first
            try:
                d.rmdir()
            except OSError:
                break


def refuse_unowned(out: str | Path, marker: str, files, folders, file_problem: str, folder_problem: str) -> None:
    """PhenoError unless ``out`` is a tool's own folder (it holds ``marker``, a path relative to it)
    or holds none of ``files`` and only empty ``folders``: what a run rewrites or removes there is
    then its own, never a user's data. ``file_problem`` / ``folder_problem``: the messages."""
    out = Path(out)
    if (out / marker).is_file():
        return
    for name in files:
        if (out / name).is_file():
            raise PhenoError(out / name, file_problem)
    for name in folders:
        d = out / name
        if d.is_dir() and any(d.iterdir()):
            raise PhenoError(d, folder_problem)
