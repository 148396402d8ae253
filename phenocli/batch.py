"""Many inputs into one OUT: a drive of row folders, or a folder of bags, each input run into OUT/NAME.

A batch's OUT holds its runs' folders, ``.phenocli/batch.json`` (written before the first run, so a
single run refuses the folder even after a clean batch), ``failures.csv`` (``source, stage,
problem, first_seen_utc``): each input that could not be run, or whose run lost frames, naming that
run's own failures.csv; ``traits.csv``, every run's traits in one long table (``run, plot_id, trait,
value, unit``; run is the run's folder in OUT), and ``batch.json``, the provenance of the runs it
combines (each one's source, run.json sha256, weights and calibration sha256). One bad input is
recorded and the others go on; nothing the batch writes goes anywhere but OUT.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from . import __version__
from .atomic import atomic_write_bytes, check_out_folder
from .errors import EXIT_BAD_INPUT, EXIT_FAILED_FRAMES, PhenoError
from .inputs import holds_frames
from .known_failures import FIRST_SEEN, accepted_line, listed, mark_first_seen, read_previous, utc_now
from .reports import atomic_write_csv, atomic_write_json, provenance
from .traits import BATCH_TRAIT_COLUMNS, combine_traits, read_traits

BATCH_FAILURES = ["source", "stage", "problem"]
BATCH_MARKER = ".phenocli/batch.json"
BATCH_TRAITS = "traits.csv"
BATCH_PROVENANCE = "batch.json"
BATCH_LAST_FAILURES = ".phenocli/failures.last.csv"   # the last batch's failures.csv while this one runs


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
        # (failures.csv without first_seen_utc: a batch of an earlier version)
        if f.is_file() and _header(f) not in (",".join(columns), ",".join(columns + [FIRST_SEEN])):
            raise PhenoError(f, f"is not the {name} of a batch (a folder of bags or of row folders: "
                                f"{', '.join(columns)}), and a run would replace it: give another --out")
    f = Path(out) / BATCH_PROVENANCE
    if f.exists() and not is_batch_out(out):
        raise PhenoError(f, "was not written by a phenocli batch into this folder (no .phenocli/batch.json), and a "
                            "run would replace it: give another --out")


def abs_source(path: Path) -> str:
    """A source as the batch's records give it (failures.csv's ``source``, batch.json): absolute,
    since a cron job's working folder is not recorded, with the links as given."""
    return str(Path(path).absolute())


def problem_text(exc: PhenoError) -> str:
    """A PhenoError as a batch records it: the file at fault as an absolute path, then the problem."""
    return f"{abs_source(exc.path)}: {exc.problem}" if exc.path is not None else exc.problem


def _header(path: Path) -> str:
    try:
        with open(path, errors="replace") as fh:
            return fh.readline().rstrip("\r\n")
    except OSError:
        return ""


def check_drive_out(drive: Path, out: Path, left_only: bool) -> None:
    """PhenoError when ``out`` cannot take a drive's rows: it is the drive, or holds frames itself."""
    if Path(out).resolve() == Path(drive).resolve():
        raise PhenoError(out, "--out is the input folder: give another")
    if holds_frames(out, left_only=left_only):
        raise PhenoError(out, "--out holds frames (a row folder?): give another")


def row_calibrations(drive: Path, rows: list[Path], calib: Path | None) -> dict[Path, Path | None]:
    """Per row, the calibration its run is given: ``calib`` (--calib) when set, else the row's own
    (None: its run reads ROW/calibration/), else the drive's ``calibration/`` when there is one."""
    shared = Path(drive) / "calibration"
    return {row: calib if calib is not None or (row / "calibration").exists() or not shared.exists() else shared
            for row in rows}


def begin_batch(out: Path, kind: str) -> None:
    """Check ``out`` (:func:`check_batch_out`) and mark it as a batch of ``kind`` ("folders", "bags").
    The last batch's traits.csv, batch.json and failures.csv go: its runs are about to be redone,
    and a batch stopped half-way must not leave the night before's beside them. Its failures.csv is
    kept as BATCH_LAST_FAILURES until this batch writes its own (:func:`write_batch_failures`), which
    takes each problem's first_seen_utc from it (a batch stopped before then keeps it for the next)."""
    check_batch_out(out)
    atomic_write_bytes(Path(out) / BATCH_MARKER,
                       json.dumps({"phenocli_version": __version__, "batch_of": kind}).encode())
    if (Path(out) / "failures.csv").is_file():
        os.replace(Path(out) / "failures.csv", Path(out) / BATCH_LAST_FAILURES)
    for name in (BATCH_PROVENANCE, BATCH_TRAITS):
        (Path(out) / name).unlink(missing_ok=True)


def last_failures(out: Path, single: bool = False) -> pd.DataFrame | None:
    """What a dry run with --accept-known compares its foreseen problems with: OUT's failures.csv
    as text, a batch's (or the last batch's, kept while a batch runs: BATCH_LAST_FAILURES) or,
    ``single``, one run's; None when there is none."""
    out = Path(out)
    table = read_previous(out / "failures.csv")
    if table is None and not single:
        table = read_previous(out / BATCH_LAST_FAILURES)
    return table


class Foreseen:
    """The problems a batch's dry run foresees for its failures.csv, and whether the batch would
    exit 1 for them: always, or with ``accept_known`` only when one is not in OUT's failures.csv
    yet (:func:`last_failures`; the same source, stage and problem, or its start where only that
    can be foreseen)."""

    def __init__(self, out: Path, stage: str, accept_known: bool, single: bool = False):
        self.stage, self.accept_known, self.single = stage, accept_known, single
        self.table = last_failures(out, single) if accept_known else None
        self.problems: list[tuple[str, str, str, bool]] = []

    def add(self, source: Path, problem: str, stage: str | None = None, exact: bool = True) -> None:
        self.problems.append((abs_source(source), stage or self.stage, problem, exact))

    def any_new(self) -> bool:
        where = "file" if self.single else "source"
        return not self.accept_known or not all(
            listed(self.table, problem, exact, stage=stage, **{where: source})
            for source, stage, problem, exact in self.problems)


def row_positions(row: Path) -> str:
    """Where a drive's row gets its positions along the row, as its no-traits problem says."""
    return f"{(Path(row) / 'frames.csv').absolute()} is missing or gives none"


def no_traits_problem(positions: str, run_out: Path) -> str:
    """The batch's failures.csv problem for a counting run that gave no traits beside runs that did."""
    return (f"no traits: no positions along the row ({positions}), or no stalk with a depth "
            f"(see {abs_source(Path(run_out) / 'frames.csv')})")


def write_batch_failures(out: Path, rows: list[tuple[str, str, str]]) -> tuple[Path | None, list[bool]]:
    """OUT/failures.csv (source, stage, problem, first_seen_utc) of a batch, or None (and no stale
    file) when nothing failed; and for each row whether it is new: not in the last batch's
    failures.csv (BATCH_LAST_FAILURES, see :func:`begin_batch`), whose first_seen_utc it keeps."""
    path, last = Path(out) / "failures.csv", Path(out) / BATCH_LAST_FAILURES
    if not rows:
        path.unlink(missing_ok=True)
        last.unlink(missing_ok=True)
        return None, []
    table, new = mark_first_seen(pd.DataFrame(rows, columns=BATCH_FAILURES), read_previous(last), utc_now(),
                                 same=_same_problem)
    atomic_write_csv(table, path)
    last.unlink(missing_ok=True)
    return path, list(new)


def lacks_traits_beside_others(has: list[bool]) -> bool:
    """Whether some of a counting batch's runs give traits (or would: they have positions) and
    others do not: a row whose frames.csv was forgotten would drop out of OUT/traits.csv unnoticed,
    so it is recorded. When none do (widths measured without positions), nothing is amiss."""
    return any(has) and not all(has)


def write_batch_reports(out: Path, items: list[BatchItem], config: dict,
                        err: Callable[[str], None]) -> tuple[Path | None, list[BatchItem]]:
    """OUT/traits.csv: the traits.csv of each item this batch ran (``BatchItem.ran``; in order), with
    the run's folder name as ``run``; then OUT/batch.json, the provenance of every item
    (``config``: what the batch ran): for one that ran, its run.json's sha256, settings, weights and
    calibration; for one that did not, why. Returns (traits.csv's path, or None and no stale file
    when no run wrote traits; the items that ran without traits). A run's traits.csv that cannot
    be read is said on ``err`` and counts as none."""
    runs, prov, without = [], [], []
    for it in items:
        entry = {"source": abs_source(it.source), "out": it.out.name}
        if not it.ran:
            prov.append({**entry, "ran": False, "problem": it.problem})
            continue
        path = Path(it.out) / "traits.csv"
        table = None
        if path.is_file():
            try:
                table = read_traits(path)
                runs.append((it.out.name, table))
            except (OSError, ValueError) as exc:
                err(f"phenocli: {path}: cannot be read ({exc}): left out of {Path(out) / BATCH_TRAITS}")
        prov.append({**entry, "ran": True, **_run_provenance(Path(it.out).absolute()), "traits": table is not None})
        if table is None:
            without.append(it)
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
    return (target if runs else None), without


def _run_provenance(run_out: Path) -> dict:
    """What a batch records of one run it combined: its run.json and that file's sha256, when it
    was made, the phenocli version, the pipeline and its settings, and the sha256 of the weights
    and calibration files it used (empty where run.json cannot be read)."""
    path = Path(run_out) / "run.json"
    try:
        data = path.read_bytes()
        run = json.loads(data)
    except (OSError, ValueError):
        return {}
    cal = run.get("calibration") or {}
    return {
        "run_json": str(path),
        "run_json_sha256": hashlib.sha256(data).hexdigest(),
        "phenocli_version": run.get("phenocli_version"),
        "created_utc": run.get("created_utc"),
        "pipeline": (run.get("config") or {}).get("name"),
        "stages": (run.get("config") or {}).get("stages"),   # the settings: tell a 25 cm run from a 30.48 one
        "weights_sha256": {k: v.get("sha256") for k, v in (run.get("weights") or {}).items()},
        "calibration_sha256": cal.get("sha256"),
    }


LOST = "frame(s) or file(s) failed or were skipped: see "   # a batch's row for a run that lost frames: "N " + LOST + path


def _same_problem(key: tuple[str, ...]) -> tuple[str, ...]:
    """A batch failures.csv row (source, stage, problem) as first_seen_utc matches it: a run that
    lost frames is one problem however many it lost (one of two broken frames mended keeps its time)."""
    source, stage, problem = key
    head, sep, tail = problem.partition(" " + LOST)
    return (source, stage, LOST + tail) if sep and (head.isdigit() or head == "some") else key


def lost_frames(run_out: Path) -> str | None:
    """The batch's failures.csv problem for one run that recorded failed or skipped frames; None when
    its failures.csv holds only its source's own damage (a bag's, a line of the batch's already)."""
    try:
        fails = pd.read_csv(Path(run_out) / "failures.csv")
        n = int((fails["stage"] != "extract").sum()) if "stage" in fails.columns else len(fails)
    except (OSError, ValueError):
        n = "some"
    return f"{n} {LOST}{abs_source(Path(run_out) / 'failures.csv')}" if n else None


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
    positions: str = "its frames.csv"     # where its positions along the row come from, for a message
    ran: bool = False                     # set by run_batch once its run returned


def run_batch(items: list[BatchItem], out: Path, stage: str, noun: str,
              echo: Callable[[str], None], err: Callable[[str], None], counts: bool = False,
              source: Path | None = None, accept_known: bool = False) -> int:
    """Run every item, recording in OUT/failures.csv each that could not be run (its problem) or
    lost frames; return the batch's exit code: 0, 1 when something was recorded and an item ran,
    2 when none ran (bad input, as for one). ``stage`` names the pipeline in the records, ``noun``
    the items in the summary line, ``source`` the batch's input in batch.json. With ``counts`` (the
    pipeline counts) a run that gives no traits while others do (a row whose frames.csv was
    forgotten) is recorded too: its row would be missing from OUT/traits.csv. When no run gives
    traits (rows without positions, measured for widths alone) that is said, not recorded.
    ``accept_known`` (the runs were given it too): what was recorded raises the exit code only
    where it is new, a row of failures.csv the last batch did not have, or a run's new failures."""
    failed: list[tuple[str, str, str]] = []
    by_run: set[int] = set()     # rows saying a run lost frames: that run's exit code says whether any is new
    worst = 0
    for it in items:
        if it.run is None:
            failed.append((abs_source(it.source), it.stage, it.problem or "not run"))
            continue
        if it.warning:
            failed.append((abs_source(it.source), it.stage, it.warning))
            if not accept_known:
                worst = max(worst, EXIT_FAILED_FRAMES)
        try:
            code = it.run()
        except PhenoError as exc:
            it.problem = problem_text(exc)
            failed.append((abs_source(it.source), stage, it.problem))
            err(f"phenocli: {exc} (skipped)")
            continue
        worst = max(worst, code)
        it.ran = True
        if lost := lost_frames(it.out):     # (a run exits 0 on known failures with accept_known)
            by_run.add(len(failed))
            failed.append((abs_source(it.source), stage, lost))
    config = {"batch_of": f"{noun}s", "pipeline": stage,
              "input": abs_source(source) if source is not None else None}
    traits, without = write_batch_reports(out, items, config, err)
    if counts and without:
        if traits is not None:      # others gave traits: lacks_traits_beside_others, as the dry runs foresee it
            failed += [(abs_source(it.source), stage, no_traits_problem(it.positions, it.out)) for it in without]
        else:
            err(f"phenocli: note: no run gave traits, so there is no {Path(out) / BATCH_TRAITS}: "
                f"{without[0].source}: {no_traits_problem(without[0].positions, without[0].out)}")
    path, new = write_batch_failures(out, failed)
    ran = sum(it.ran for it in items)
    echo(f"{ran} of {len(items)} {noun}(s) processed → {out}")
    for p in (traits, path, Path(out) / BATCH_PROVENANCE):
        if p is not None:
            echo(f"  wrote {p}")
    if path is not None:
        err(f"  {len(failed)} problem(s) recorded in {path}")
        fresh = any(n and i not in by_run for i, n in enumerate(new))
        if not ran or not accept_known or fresh:
            worst = max(worst, EXIT_FAILED_FRAMES if ran else EXIT_BAD_INPUT)
        elif not worst:
            err(f"  {accepted_line(len(failed), path)}")
    return worst
