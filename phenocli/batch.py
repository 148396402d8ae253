"""Many inputs into one OUT: a drive of row folders, or a folder of bags, each input run into OUT/NAME.

A batch's OUT holds its runs' folders, ``.phenocli/batch.json`` (written before the first run, so a
single run refuses the folder even after a clean batch), ``failures.csv`` (``source, stage,
problem``): each input that could not be run, or whose run lost frames, naming that run's own
failures.csv; ``traits.csv``, every run's traits in one long table (``run, plot_id, trait,
value, unit``; run is the run's folder in OUT), and ``batch.json``, the provenance of the runs it
combines (each one's source, run.json sha256, weights and calibration sha256). One bad input is
recorded and the others go on; nothing the batch writes goes anywhere but OUT.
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
from .reports import atomic_write_csv, atomic_write_json, provenance
from .traits import BATCH_TRAIT_COLUMNS, combine_traits, read_traits, run_provenance

BATCH_FAILURES = ["source", "stage", "problem"]
BATCH_MARKER = ".phenocli/batch.json"
BATCH_TRAITS = "traits.csv"
BATCH_PROVENANCE = "batch.json"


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
    for name, columns in (("failures.csv", BATCH_FAILURES), (BATCH_TRAITS, BATCH_TRAIT_COLUMNS)):
        f = Path(out) / name
        if f.is_file() and _header(f) != ",".join(columns):
            raise PhenoError(f, f"is not the {name} of a batch (a folder of bags or of row folders: "
                                f"{', '.join(columns)}), and a run would replace it: give another --out")
    f = Path(out) / BATCH_PROVENANCE
    if f.exists() and not is_batch_out(out):
        raise PhenoError(f, "was not written by a phenocli batch into this folder (no .phenocli/batch.json), and a "
                            "run would replace it: give another --out")


def _header(path: Path) -> str:
    try:
        with open(path, errors="replace") as fh:
            return fh.readline().rstrip("\r\n")
    except OSError:
        return ""


def begin_batch(out: Path, kind: str) -> None:
    """Check ``out`` (:func:`check_batch_out`) and mark it as a batch of ``kind`` ("folders", "bags").
    The last batch's traits.csv and batch.json go: its runs are about to be redone, and a batch
    stopped half-way must not leave a table of the night before beside them."""
    check_batch_out(out)
    atomic_write_bytes(Path(out) / BATCH_MARKER,
                       json.dumps({"phenocli_version": __version__, "batch_of": kind}).encode())
    for name in (BATCH_PROVENANCE, BATCH_TRAITS):
        (Path(out) / name).unlink(missing_ok=True)


def write_batch_failures(out: Path, rows: list[tuple[str, str, str]]) -> Path | None:
    """OUT/failures.csv (source, stage, problem) of a batch; None (and no stale file) when nothing failed."""
    path = Path(out) / "failures.csv"
    if not rows:
        if path.exists():
            path.unlink()
        return None
    atomic_write_csv(pd.DataFrame(rows, columns=BATCH_FAILURES), path)
    return path


def write_batch_traits(out: Path, ran: list[BatchItem], config: dict, err: Callable[[str], None],
                       counts: bool = False) -> Path | None:
    """OUT/traits.csv: the traits.csv of each run in ``ran`` (those this batch ran; in order), with
    the run's folder name as ``run``; then OUT/batch.json, their provenance (``config``: what the
    batch ran). Returns traits.csv's path, None (and no stale traits.csv) when no run wrote traits
    (a detect batch, or no positions). With ``counts`` (the pipeline counts), a run without traits
    (no positions, or no stalk with a depth) is said on ``err``, as is one whose traits.csv cannot
    be read; either is left out of the table, and its own folder says why."""
    runs, prov = [], []
    for it in ran:
        path = Path(it.out) / "traits.csv"
        prov.append({"source": str(Path(it.source).resolve()), "out": it.out.name,
                     **run_provenance(Path(it.out).resolve()), "traits": path.is_file()})
        if not path.is_file():
            if counts:
                err(f"phenocli: note: {it.source}: no traits (no frame positions, or no stalk with a depth: see "
                    f"{Path(it.out) / 'frames.csv'}), so it is not in {Path(out) / BATCH_TRAITS}")
            continue
        try:
            runs.append((it.out.name, read_traits(path)))
        except (OSError, ValueError) as exc:
            err(f"phenocli: {path}: cannot be read ({exc}): left out of {Path(out) / BATCH_TRAITS}")
            prov[-1]["traits"] = False
    target = Path(out) / BATCH_TRAITS
    if runs:
        atomic_write_csv(combine_traits(runs), target)
    else:
        target.unlink(missing_ok=True)
    record = provenance(config=config, calibration=None, inputs={"runs": prov})
    for key in ("calibration", "weights"):     # each run's own are in its entry: the batch used none
        record.pop(key)
    # written last: a batch.json names a finished batch, and its traits.csv is that batch's
    atomic_write_json(record, Path(out) / BATCH_PROVENANCE)
    return target if runs else None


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
              echo: Callable[[str], None], err: Callable[[str], None], counts: bool = False) -> int:
    """Run every item, recording in OUT/failures.csv each that could not be run (its problem) or
    lost frames; return the batch's exit code: 0, 1 when something was recorded and an item ran,
    2 when none ran (bad input, as for one). ``stage`` names the pipeline in the records, ``noun``
    the items in the summary line; ``counts``: the pipeline counts, so each run should give traits."""
    failed: list[tuple[str, str, str]] = []
    ran: list[BatchItem] = []
    worst = 0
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
        ran.append(it)
        if code and (lost := lost_frames(it.out)):
            failed.append((str(it.source), stage, lost))
    path = write_batch_failures(out, failed)
    traits = write_batch_traits(out, ran, {"batch_of": f"{noun}s", "pipeline": stage}, err, counts)
    echo(f"{len(ran)} of {len(items)} {noun}(s) processed → {out}")
    if traits is not None:
        echo(f"  wrote {traits}")
    if path is not None:
        err(f"  {len(failed)} problem(s) recorded in {path}")
        worst = max(worst, EXIT_FAILED_FRAMES if ran else EXIT_BAD_INPUT)
    return worst
