"""Many inputs into one OUT: a drive of row folders, or a folder of bags, each input run into OUT/NAME.

A batch's OUT holds its runs' folders, ``.phenocli/batch.json`` (written before the first run, so a
single run refuses the folder even after a clean batch) and ``failures.csv`` (``source, stage,
problem``): each input that could not be run, or whose run lost frames, naming that run's own
failures.csv. One bad input is recorded and the others go on; nothing the batch writes goes
anywhere but OUT.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from . import __version__
from .atomic import atomic_write_bytes, check_out_folder
from .errors import EXIT_BAD_INPUT, EXIT_FAILED_FRAMES, PhenoError

BATCH_FAILURES = ["source", "stage", "problem"]
BATCH_MARKER = ".phenocli/batch.json"
# an input's run goes to OUT/NAME: these names are the batch's own
RESERVED_NAMES = frozenset({"failures.csv", ".phenocli"})


def is_batch_out(out: Path) -> bool:
    """Whether ``out`` is a batch's OUT (its marker is there)."""
    return (Path(out) / BATCH_MARKER).is_file()


def refuse_batch_out(out: Path) -> None:
    """PhenoError when ``out`` is a batch's OUT, which a single run must not write into."""
    if is_batch_out(out):
        raise PhenoError(out, "holds a batch's runs (OUT/NAME for each folder or bag): give one of those, or "
                              "another --out")


def check_batch_out(out: Path, probe: bool = True) -> None:
    """PhenoError naming ``out`` when it cannot be a batch's OUT: a file, or a folder whose
    failures.csv a batch did not write (a batch replaces it, or removes it when nothing fails).
    ``probe``: also make sure the folder can be written (not for a dry run, which writes nothing)."""
    check_out_folder(out, probe=probe)
    f = Path(out) / "failures.csv"
    if f.is_file():
        try:
            with open(f, errors="replace") as fh:
                header = fh.readline().rstrip("\r\n")
        except OSError:
            header = ""
        if header != ",".join(BATCH_FAILURES):
            raise PhenoError(f, "is not the failures.csv of a batch (a folder of bags or of row folders: source, "
                                "stage, problem), and a run would replace it: give another --out")


def begin_batch(out: Path, kind: str) -> None:
    """Check ``out`` (:func:`check_batch_out`) and mark it as a batch of ``kind`` ("folders", "bags")."""
    check_batch_out(out)
    atomic_write_bytes(Path(out) / BATCH_MARKER,
                       json.dumps({"phenocli_version": __version__, "batch_of": kind}).encode())


def write_batch_failures(out: Path, rows: list[tuple[str, str, str]]) -> Path | None:
    """OUT/failures.csv (source, stage, problem) of a batch; None (and no stale file) when nothing failed."""
    from .reports import atomic_write_csv
    path = Path(out) / "failures.csv"
    if not rows:
        if path.exists():
            path.unlink()
        return None
    atomic_write_csv(pd.DataFrame(rows, columns=BATCH_FAILURES), path)
    return path


def lost_frames(run_out: Path) -> str | None:
    """The batch's failures.csv problem for one run that recorded failed or skipped frames; None when
    its failures.csv holds only its source's own damage (a bag's, a line of the batch's already)."""
    try:
        fails = pd.read_csv(Path(run_out) / "failures.csv")
        n = int((fails["stage"] != "extract").sum()) if "stage" in fails.columns else len(fails)
    except (OSError, ValueError):
        n = "some"
    return f"{n} frame(s) or file(s) failed or were skipped: see {Path(run_out) / 'failures.csv'}" if n else None


@dataclass
class BatchItem:
    """One input of a batch: ``run`` runs it into ``out`` and returns its exit code (0, or 1 for
    failed frames; PhenoError when it cannot be run); None with ``problem`` when it cannot be run
    at all. ``warning``, recorded under ``stage``, is something lost before the run (a bag's damage)."""

    source: Path
    out: Path
    run: Callable[[], int] | None
    problem: str | None = None
    warning: str | None = None
    stage: str = "extract"


def run_batch(items: list[BatchItem], out: Path, stage: str, noun: str,
              echo: Callable[[str], None], err: Callable[[str], None]) -> int:
    """Run every item, recording in OUT/failures.csv each that could not be run (its problem) or
    lost frames; return the batch's exit code: 0, 1 when something was recorded and an item ran,
    2 when none ran (bad input, as for one). ``stage`` names the pipeline in the records, ``noun``
    the items in the summary line."""
    failed: list[tuple[str, str, str]] = []
    worst = processed = 0
    for it in items:
        if it.run is None:
            failed.append((str(it.source), it.stage, it.problem or "not run"))
            continue
        if it.warning:
            failed.append((str(it.source), it.stage, it.warning))
            worst = max(worst, EXIT_FAILED_FRAMES)
        try:
            code = it.run()
        except PhenoError as exc:
            failed.append((str(it.source), stage, str(exc)))
            err(f"phenocli: {exc} (skipped)")
            continue
        worst = max(worst, code)
        processed += 1
        if code and (lost := lost_frames(it.out)):
            failed.append((str(it.source), stage, lost))
    path = write_batch_failures(out, failed)
    echo(f"{processed} of {len(items)} {noun}(s) processed → {out}")
    if path is not None:
        err(f"  {len(failed)} problem(s) recorded in {path}")
        worst = max(worst, EXIT_FAILED_FRAMES if processed else EXIT_BAD_INPUT)
    return worst
