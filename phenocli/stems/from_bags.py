"""``phenocli stems`` on a ROS bag or a folder of bags.

A bag's camera images are extracted into ``RUN/frames/images/`` (:func:`..bags.camera.extract_camera`)
and :func:`.stage.run_stems` then runs on that folder with its outputs in ``RUN``. For one bag
``RUN`` is ``OUT``; for a folder of bags it is ``OUT/BAG_NAME`` per bag, and a bag that cannot be
read or run is a row of ``OUT/failures.csv`` (source, stage, problem) and is skipped, as for the
pipeline commands (:mod:`..bags.batch`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..bags.batch import bag_inputs, run_names, write_batch_failures
from ..bags.camera import extract_camera
from ..bags.extract import ExtractOptions
from ..errors import PhenoError
from .stage import StemsResult, _check_ours, find_images, run_stems


def stems_bags(input: Path) -> list[Path] | None:
    """The bags ``input`` stands for (a bag, or a folder of bags that holds no images of its own),
    or None for a folder of images."""
    bags = bag_inputs(input)
    if bags is None or bags == [Path(input)]:
        return bags
    try:
        find_images(input)          # a folder of images with a bag beside them is a folder of images
    except PhenoError:
        return bags
    return None


@dataclass
class BagStems:
    bag: Path
    out: Path
    result: StemsResult | None = None
    problem: str | None = None          # why the bag gave no stems run
    warning: str | None = None          # damage or images not extracted; the rest was run


@dataclass
class BagsStemsResult:
    runs: list[BagStems] = field(default_factory=list)
    single: bool = True
    failures_csv: Path | None = None    # OUT/failures.csv of a folder of bags

    @property
    def processed(self) -> int:
        return sum(r.result is not None for r in self.runs)


def run_stems_on_bags(bags: list[Path], input: Path, out: Path, opts: ExtractOptions, topic: str | None,
                      log: Callable[[str], None], **stems_args) -> BagsStemsResult:
    """Extract each bag's camera images and run stems on them; see the module docstring.

    For one bag (``input`` is the bag) its problems are PhenoErrors; in a folder of bags each is
    recorded and the next bag goes on. ``stems_args`` are :func:`.stage.run_stems`'s keywords.
    """
    single = len(bags) == 1 and Path(bags[0]) == Path(input)
    res = BagsStemsResult(single=single)
    batch_rows: list[tuple[str, str, str]] = []
    for bag, name in zip(bags, run_names(bags)):
        run_out = Path(out) if single else Path(out) / name
        run = BagStems(bag, run_out)
        res.runs.append(run)
        stage = "extract"
        try:
            _check_ours(run_out)            # before the bag is extracted into it
            ext = extract_camera(bag, run_out / "frames", opts, topic, log=log)
            for note in ext.notes:
                log(f"  note: {note}")
            lost = ([ext.damage] if ext.damage else []) + \
                ([f"{len(ext.failures)} image(s) not extracted (see {run_out / 'frames' / 'failures.csv'})"]
                 if ext.failures else [])
            if ext.frames == 0:
                why = f": {ext.failures[0][1]}" if ext.failures else ""
                raise PhenoError(bag, f"no colour images extracted from {ext.left_topic}{why}"
                                 + (f" ({'; '.join(lost)})" if lost else ""))
            if lost:
                run.warning = f"{bag}: {'; '.join(lost)}; the {ext.frames} image(s) extracted were processed"
                log(f"phenocli: {run.warning}")
                batch_rows.append((str(bag), "extract", run.warning))
            source = {"bag": str(Path(bag).resolve()), "topic": ext.left_topic,
                      "extract_json": str((run_out / "frames" / "extract.json").resolve())}
            extra = [(f, p) for f, p in ext.failures] + ([("", ext.damage)] if ext.damage else [])
            stage = "stems"
            run.result = run_stems(run_out / "frames", run_out, source=source, source_failures=extra, **stems_args)
        except PhenoError as exc:
            if single:
                raise
            run.problem = str(exc)
            batch_rows.append((str(bag), stage, str(exc)))
            log(f"phenocli: {exc} (skipped)")
    if not single:
        res.failures_csv = write_batch_failures(Path(out), batch_rows)
    return res
