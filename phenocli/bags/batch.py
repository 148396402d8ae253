"""Bags as the input of any pipeline command: one bag, or a folder of bags from a day's drives.

A bag is extracted into ``RUN/frames/`` (see :mod:`.extract`) and the pipeline then runs on that
folder with its outputs in ``RUN``. For one bag ``RUN`` is ``OUT``; for a folder of bags it is
``OUT/BAG_NAME`` per bag, and a bag that cannot be read is recorded in ``OUT/failures.csv`` and
skipped, so one bad drive does not stop the batch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING


from ..atomic import check_out_folder
from ..batch import (Foreseen, abs_source, begin_batch, check_batch_out, lacks_traits_beside_others, no_traits_problem,
                     problem_text, refuse_batch_out)
from ..errors import EXIT_BAD_INPUT, EXIT_FAILED_FRAMES, PhenoError
from ..reports import check_out_is_a_runs
from .extract import ExtractOptions, ExtractResult, extract
from .reader import BAG_SUFFIXES, is_bag

if TYPE_CHECKING:
    from ..runner import DryRun


BAG_POSITIONS = "the bag has no usable position topic: NavSatFix, Odometry or tf"


def has_position_topic(info, opts: ExtractOptions) -> bool:
    """Whether the bag has a topic its positions along the row could come from, as ``--position``
    allows (whether it gives two usable samples is known only by reading it)."""
    from .topics import position_topics
    found = position_topics(info)
    if opts.position == "auto":
        return any(found.values())
    return bool(found.get(opts.position))


def bag_inputs(path: Path) -> list[Path] | None:
    """The bags an input stands for: [path] for a bag, the bags inside a folder that holds no
    stereo frames itself, or None when the input is an ordinary frame folder."""
    path = Path(path)
    if not path.exists():
        return None
    if is_bag(path):
        return [path]
    if not path.is_dir() or (path / "left").is_dir():
        return None
    bags = sorted(p for p in path.iterdir() if is_bag(p) and not p.name.startswith("."))
    return bags or None


def run_name(bag: Path) -> str:
    """A bag's output folder name: its file name without the bag suffixes."""
    name = bag.name
    for suffix in BAG_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


@dataclass
class BagRun:
    bag: Path
    out: Path                        # where the pipeline's outputs go
    frames: Path | None              # the extracted folder, None when extraction failed
    extraction: ExtractResult | None
    problem: str | None = None       # why nothing could be run on it
    warning: str | None = None       # damage or undecodable frames: the rest was extracted
    damage: str | None = None        # the warning without the bag's name, for the run's failures.csv


def run_names(bags: list[Path]) -> list[str]:
    """Output folder names, unique: ``row1.bag`` and ``row1.bag.active`` do not share one."""
    names = [run_name(b) for b in bags]
    return [n if names.count(n) == 1 else b.name for n, b in zip(names, bags)]


def extraction_losses(res: ExtractResult, failures_csv: Path, what: str = "frame(s)",
                      why: str = "not decoded") -> list[str]:
    """What an extraction could not give: the bag's damage and the number of ``what`` left out ``why``."""
    return ([res.damage] if res.damage else []) + \
        ([f"{len(res.failures)} {what} {why} (see {failures_csv})"] if res.failures else [])


def check_out(out: Path, single: bool, probe: bool = True) -> None:
    """PhenoError when ``out`` cannot take one bag's run (``single``) or a folder of bags' runs
    (:func:`check_batch_out`); ``probe``: also make sure it can be written (not for a dry run)."""
    if single:
        check_out_folder(out, probe=probe)
        refuse_batch_out(out)
    else:
        check_batch_out(out, probe=probe)


def claim_bags_out(out: Path, single: bool) -> None:
    """:func:`check_out` before a run writes: a folder of bags' OUT is also marked as a batch's."""
    if single:
        check_out(out, True)
    else:
        begin_batch(out, "bags")


def prepare_bags(bags: list[Path], out: Path, opts: ExtractOptions, single: bool,
                 log: Callable[[str], None], needs_calibration: bool = True,
                 check_pair: Callable[[Path, Path, Path], None] | None = None) -> list[BagRun]:
    """Extract every bag; a bag that fails is kept with its problem (PhenoError when it is the only one).

    A bag without a usable calibration (no CameraInfo and no --calib) is a problem too for a
    pipeline that reads depth (``needs_calibration``); detect and segment take its frames as they are.
    ``check_pair`` goes to :func:`extract` (a pipeline that matches stereo checks the first pair).
    """
    runs = []
    claim_bags_out(out, single)
    for bag, name in zip(bags, run_names(bags)):
        run_out = out if single else out / name
        try:
            check_out_is_a_runs(run_out)       # before the bag is extracted into it
            res = extract(bag, run_out / "frames", opts, log=log, check_pair=check_pair)
            if res.frames == 0:
                raise PhenoError(bag, f"no stereo pairs extracted ({res.unmatched_left} left and "
                                      f"{res.unmatched_right} right images without a partner)")
            if needs_calibration and not (run_out / "frames" / "calibration").is_dir():
                raise PhenoError(bag, "the bag has no usable CameraInfo for both cameras: pass --calib")
        except PhenoError as exc:
            if single:
                raise
            runs.append(BagRun(bag, run_out, None, None, problem_text(exc)))
            log(f"phenocli: {exc} (skipped)")
            continue
        for note in res.notes:
            log(f"  note: {note}")
        warning = damage = None
        parts = extraction_losses(res, run_out / "frames" / "failures.csv")
        if parts:
            damage = f"{'; '.join(parts)}; the {res.frames} frame(s) extracted were processed"
            warning = f"{abs_source(bag)}: {damage}"
            log(f"phenocli: {warning}")
        runs.append(BagRun(bag, run_out, run_out / "frames", res, None, warning, damage))
    return runs


def dry_run_lines(bags: list[Path], out: Path, opts: ExtractOptions, single: bool,
                  needs_calibration: bool = True, counts: bool = False, accept_known: bool = False,
                  pipeline: str = "") -> DryRun:
    """What a run would extract from each bag, without extracting anything, and the exit code the
    run would have as far as opening the bags tells: 2 when no bag could be run, 1 when some could
    not or one is damaged (its frames up to the damage would be run), else 0. The checks are those
    the run makes before it decodes an image: the options, an OUT a bag's run may not write into,
    the topics, ``--start`` against the bag's span, and (for a pipeline that reads depth and no
    ``--calib``) a CameraInfo topic for each camera; for a pipeline that ``counts``, a folder of
    bags where some have a position topic and some not (those would give no traits, and be
    recorded under ``pipeline``). With ``accept_known`` a problem that OUT's failures.csv holds
    already (:class:`Foreseen`) does not raise the code. PhenoError for bad options."""
    from ..runner import DryRun
    from .extract import check_start
    from .reader import Bag
    from .topics import camera_info_for, choose_stereo
    if errs := opts.check():
        raise PhenoError(None, "; ".join(errs))
    lines, skipped, placed, opened = [], 0, [], []
    foreseen = Foreseen(out, pipeline, accept_known, single)
    for bag, name in zip(bags, run_names(bags)):
        run_out = out if single else out / name
        try:
            check_out_is_a_runs(run_out)
            with Bag(bag) as b:
                left, right = choose_stereo(b.info, opts.left, opts.right)
                check_start(b, opts)
                if needs_calibration and opts.calib is None and not (
                        camera_info_for(b.info, left) and camera_info_for(b.info, right)):
                    raise PhenoError(bag, "the bag has no CameraInfo topic for both cameras: pass --calib")
                n = b.info.topics[left].count
                line = (f"bag {bag}: {b.info.kind} {b.info.storage}; stereo {left} + {right} "
                        f"({'?' if n is None else n} left images) -> would extract into {run_out / 'frames'}")
                placed.append(has_position_topic(b.info, opts))
                opened.append((bag, run_out))
                if counts and not placed[-1]:
                    line += " (no position topic: no traits)"
                damage = b.damage or next((x for x in b.info.notes if x.startswith("damaged")), None)
                if damage:      # recorded as prepare_bags words it, after what it extracts
                    foreseen.add(bag, damage if single else f"{abs_source(bag)}: {damage}", "extract", exact=False)
                    line += f" (up to the damage: {damage})"
                lines.append(line)
        except PhenoError as exc:
            lines.append(f"bag {bag}: skipped: {exc}")
            skipped += 1
            foreseen.add(bag, problem_text(exc), "extract")
    if counts and not single and lacks_traits_beside_others(placed):
        for (bag, run_out), has in zip(opened, placed):
            if not has:
                foreseen.add(bag, no_traits_problem(BAG_POSITIONS, run_out))
    code = 0
    if skipped == len(bags):
        code = EXIT_BAD_INPUT
    elif foreseen.problems and foreseen.any_new():
        code = EXIT_FAILED_FRAMES
    elif foreseen.problems:
        lines.append(f"every problem foreseen is in {out / 'failures.csv'} already: accepted (--accept-known)")
    return DryRun(lines, code)
