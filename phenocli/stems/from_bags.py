"""``phenocli stems`` on a ROS bag or a folder of bags.

A bag's camera images are extracted into ``RUN/frames/images/`` (:func:`..bags.camera.extract_camera`)
and the stems stage then runs on that folder with its outputs in ``RUN`` (:func:`.stage.run_prepared`).
For one bag ``RUN`` is ``OUT``; for a folder of bags it is ``OUT/BAG_NAME`` per bag, and a bag that
cannot be read or run is a row of ``OUT/failures.csv`` (source, stage, problem) and is skipped, as
for the pipeline commands (:mod:`..bags.batch`). Settings and models are checked and loaded once,
before any bag is read.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..bags.batch import bag_inputs, claim_bags_out, extraction_losses, run_names
from ..batch import abs_source, problem_text, write_batch_failures
from ..bags.camera import extract_camera
from ..bags.extract import ExtractOptions
from ..errors import PhenoError
from .stage import StemsResult, StemsSetup, claim_out, find_images, run_prepared


def stems_bags(input: Path, log: Callable[[str], None] = lambda s: None) -> list[Path] | None:
    """The bags ``input`` stands for, as for the pipeline commands (:func:`..bags.batch.bag_inputs`:
    a bag, or a folder of bags without a ``left/``), or None for a folder of images. Images beside
    the bags are not run, and a note says so."""
    bags = bag_inputs(input)
    if bags is not None and bags != [Path(input)]:
        try:
            n = len(find_images(input))
        except PhenoError:
            n = 0
        if n:
            log(f"  note: {input} holds bags, each run on its own; its {n} image(s) are not run "
                f"(give their folder to phenocli stems on its own)")
    return bags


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
    new_problems: int = 0               # its rows the last batch's failures.csv did not hold

    @property
    def processed(self) -> int:
        return sum(r.result is not None for r in self.runs)


def run_stems_on_bags(bags: list[Path], single: bool, out: Path, opts: ExtractOptions, topic: str | None,
                      setup: StemsSetup, log: Callable[[str], None],
                      done: Callable[[BagStems], None] = lambda r: None) -> BagsStemsResult:
    """Extract each bag's camera images and run stems on them; see the module docstring.

    ``single``: the input is the one bag (its problems are PhenoErrors, and OUT is its run); else
    each bag's problem is recorded and the next bag goes on. ``done`` is called with each bag's run
    as it finishes.
    """
    if errs := opts.check():
        raise PhenoError(None, "; ".join(errs))
    claim_bags_out(out, single)
    res = BagsStemsResult(single=single)
    batch_rows: list[tuple[str, str, str]] = []
    for bag, name in zip(bags, run_names(bags)):
        run_out = Path(out) if single else Path(out) / name
        run = BagStems(bag, run_out)
        res.runs.append(run)
        stage = "extract"
        try:
            claim_out(run_out)            # before the bag's images are written into it
            ext = extract_camera(bag, run_out / "frames", opts, topic, log=log)
            for note in ext.notes:
                log(f"  note: {note}")
            lost = extraction_losses(ext, run_out / "frames" / "failures.csv", "image(s)", "grey or undecodable")
            if lost:
                run.warning = f"{abs_source(bag)}: {'; '.join(lost)}; the {ext.frames} image(s) extracted were processed"
                log(f"phenocli: {run.warning}")
                batch_rows.append((abs_source(bag), "extract", run.warning))
            source = {"bag": str(Path(bag).resolve()), "topic": ext.left_topic,
                      "extract_json": str((run_out / "frames" / "extract.json").resolve()),
                      "damage": ext.damage, "not_extracted": len(ext.failures)}
            lost_rows = list(ext.failures) + ([("", ext.damage)] if ext.damage else [])
            stage = "stems"
            run.result = run_prepared(setup, run_out / "frames", run_out, source=source, source_failures=lost_rows)
        except PhenoError as exc:
            if single:
                raise
            run.problem = problem_text(exc)
            batch_rows.append((abs_source(bag), stage, run.problem))
            log(f"phenocli: {exc} (skipped)")
        done(run)
    if not single:
        res.failures_csv, new = write_batch_failures(Path(out), batch_rows)
        res.new_problems = sum(new)
    return res
