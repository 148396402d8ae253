"""The phenocli command line. It only parses arguments and calls the stages and the runner."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from . import __version__
from .errors import EXIT_BAD_INPUT, EXIT_FAILED_FRAMES, PhenoError
from .pipeline import STAGES, shipped

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Batch phenotyping of field-robot stereo frames and ROS bags: stalk count and width, tomato stems.")



def _fatal(exc: PhenoError) -> None:
    typer.echo(f"phenocli: {exc}", err=True)
    raise typer.Exit(EXIT_BAD_INPUT)


def _version(value: bool):
    if value:
        typer.echo(f"phenocli {__version__}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version.")):
    pass


InputArg = typer.Argument(..., help="Folder of stereo frames (left/ + right/, or NAME_left/NAME_right), a folder of "
                          "such folders (one per row), a ROS bag (.bag, .mcap, .db3, ROS 2 bag folder) or a folder "
                          "of bags.")
OutOpt = typer.Option(..., "--out", "-o", help="Output folder (created; reruns skip finished frames).")
CalibOpt = typer.Option(None, "--calib", help="Calibration folder or file (default: INPUT/calibration/).")
DetOpt = typer.Option(None, "--detections", "-d", help="Stalk detections (COCO JSON with boxes/masks, or CSV of "
                      "boxes) instead of the learned detector.")
LabelOpt = typer.Option(None, "--label", help="With a COCO --detections file of several categories: the stalks' "
                        "category, or a shell pattern such as 'stalk*'.")
DetectorOpt = typer.Option(None, "--detector", help="Detector weights file (default: weights/detector.pt).")
SegmenterOpt = typer.Option(None, "--segmenter", help="Segmenter weights file (default: weights/segmenter.pt).")
Rotate90Opt = typer.Option(False, "--rotate90", help="Detect on images turned 90° clockwise (the paper's option).")
ConfigOpt = typer.Option(None, "--config", "-c", help="Pipeline file to use instead of the shipped one.")
SetOpt = typer.Option(None, "--set", help="Override a parameter: STAGE.PARAM=VALUE (repeatable).")
ForceOpt = typer.Option(False, "--force", help="Redo frames whose outputs already exist.")
DryOpt = typer.Option(False, "--dry-run", help="List what would be processed and what is skipped, then stop (exit 1 where frames would fail or inputs be skipped, 2 where none could run).")
OverlayOpt = typer.Option(False, "--overlays", help="Write OUT/overlays/NAME.png showing boxes, masks and widths.")
QuietOpt = typer.Option(False, "--quiet", "-q", help="No progress bar.")
AcceptOpt = typer.Option(False, "--accept-known", help="Exit 0 when every failure is one OUT/failures.csv already "
                         "held from an earlier run (still listed, with first_seen_utc): cron hears of each "
                         "problem once, not every night.")
LeftOpt = typer.Option(None, "--left", help="Bags: left image topic (default: found from the topic names).")
RightOpt = typer.Option(None, "--right", help="Bags: right image topic (default: found from the topic names).")
StartOpt = typer.Option(None, "--start", help="Bags: skip the first SECONDS of the recording.")
EndOpt = typer.Option(None, "--end", help="Bags: stop SECONDS after the recording's start.")
EveryOpt = typer.Option(1, "--every", help="Bags: keep every Nth stereo pair.")
TravelOpt = typer.Option(0.0, "--min-travel-m", help="Bags: keep a pair only once the robot has moved this far (m).")
ToleranceOpt = typer.Option(0.01, "--tolerance", help="Bags: left and right header stamps this close (s) are one pair.")
PositionOpt = typer.Option("auto", "--position", help="Bags: position along the row from auto, navsat, odometry, tf "
                           "or none.")
BaseFrameOpt = typer.Option(None, "--base-frame", help="Bags, tf: the robot's frame (default: base_link).")


def _bag_options(calib, left, right, start, end, every, min_travel_m, quiet, **more):
    from .bags.extract import ExtractOptions
    return ExtractOptions(left=left, right=right, calib=calib, start_s=start, end_s=end, every=every,
                          min_travel_m=min_travel_m, progress=not quiet, **more)


def _run(pipeline_ref: str, input: Path, out: Path, calib, detections, sets, force, dry_run, overlays, quiet,
         extra: list[tuple[str, str, object]] | None = None, bag_opts=None, label: str | None = None,
         accept_known: bool = False) -> None:
    """Run a pipeline on a frame folder, on each frame folder of a drive, or on each bag an input
    stands for (extracted first)."""
    from .bags.batch import BAG_POSITIONS, bag_inputs, check_out, dry_run_lines, prepare_bags
    from .batch import BatchItem, run_batch
    from .inputs import row_folders
    from .pipeline import load_pipeline, parse_override
    err = lambda t: typer.echo(t, err=True)     # noqa: E731
    try:
        from_set = [parse_override(s) for s in (sets or [])]
        for stage, param, value, said in extra or []:
            clash = [v for st, pa, v in from_set if (st, pa) == (stage, param) and not _same_setting(param, v, value)]
            if clash:
                raise PhenoError(None, f"{said} and --set {stage}.{param}={clash[-1]} set the same thing to two "
                                       "values: give one")
        pipeline = load_pipeline(pipeline_ref, from_set + (extra or []))
        left_only = not pipeline.reads_depth
        bags = bag_inputs(input)
        if bags is None:
            rows = row_folders(input, left_only=left_only, out=out)
            if rows is None:
                _run_folder(pipeline, input, out, calib, detections, force, dry_run, overlays, quiet, label=label,
                            accept_known=accept_known)
                return
            items = _row_items(pipeline, input, rows, out, calib, detections, force, dry_run, overlays, quiet, label,
                               accept_known)
            if items is None:       # a dry run: listed
                return
            noun = "folder"
        else:
            if bag_opts is None:
                bag_opts = _bag_options(calib, None, None, None, None, 1, 0.0, quiet)
            single = len(bags) == 1 and bags[0] == input
            if not single:
                try:
                    beside = row_folders(input, left_only=left_only, out=out)
                except PhenoError:      # loose images beside them too: the bags are what is run
                    beside = None
                if beside:
                    err(f"phenocli: note: {len(beside)} frame folder(s) beside the bags in {input} are not run "
                        f"(e.g. {beside[0].name}): give each as INPUT")
            if dry_run:
                check_out(out, single, probe=False)
                plan = dry_run_lines(bags, out, bag_opts, single, needs_calibration=pipeline.reads_depth,
                                     counts=pipeline.params("count") is not None, accept_known=accept_known,
                                     pipeline=pipeline.name)
                typer.echo("\n".join(plan.lines))
                if plan.exit_code:
                    raise typer.Exit(plan.exit_code)
                return
            from .runner import bag_pair_check
            disparity = pipeline.params("disparity")
            runs = prepare_bags(bags, out, bag_opts, single, err, needs_calibration=pipeline.reads_depth,
                                check_pair=bag_pair_check(disparity) if disparity is not None else None)

            def run_bag(r):
                return lambda: _run_folder(pipeline, r.frames, r.out, None, detections, force, False, overlays, quiet,
                                           exit=False, source_problems=[(str(r.bag), r.damage)] if r.damage else [],
                                           label=label, accept_known=accept_known)
            if single:
                code = run_bag(runs[0])()
                # the bag's damage is a row of its run's failures.csv: with --accept-known the run's code says if it is new
                if code or (runs[0].warning and not accept_known):
                    raise typer.Exit(max(code, EXIT_FAILED_FRAMES))
                return
            items = [BatchItem(r.bag, r.out, None if r.frames is None else run_bag(r), r.problem or "no frames",
                               r.warning, positions=BAG_POSITIONS) for r in runs]
            noun = "bag"
    except PhenoError as exc:
        _fatal(exc)
    worst = run_batch(items, out, pipeline.name, noun, typer.echo, err, counts=pipeline.params("count") is not None,
                      source=input, accept_known=accept_known)
    if worst:
        raise typer.Exit(worst)


def _row_items(pipeline, drive: Path, rows: list[Path], out: Path, calib, detections, force, dry_run, overlays,
               quiet, label: str | None, accept_known: bool = False):
    """The batch items of a drive's row folders, each run into ``OUT/NAME`` with the drive's
    ``calibration/`` where it has none of its own and no --calib is given; None for a dry run,
    after listing what it would run (exiting as the batch would: 1 when a row would fail or lose
    frames, 2 when none could be run). PhenoError for an OUT that is the drive or holds frames."""
    from .batch import (BatchItem, Foreseen, begin_batch, check_batch_out, check_drive_out, lacks_traits_beside_others,
                        no_traits_problem, problem_text, row_calibrations, row_positions)
    check_drive_out(drive, out, left_only=not pipeline.reads_depth)
    shared = drive / "calibration"
    calib_of = row_calibrations(drive, rows, calib)
    if dry_run:
        check_batch_out(out, probe=False)
        names = {r.name for r in rows}
        others = sorted(p.name for p in drive.iterdir() if p.is_dir() and not p.name.startswith(".")
                        and p.name not in names and p.resolve() != out.resolve())
        if others:
            typer.echo(f"passed over (no frames): {', '.join(others)}")
        worst = ran = 0
        foreseen = Foreseen(out, pipeline.name, accept_known)
        runnable = []       # rows that would run: only those can lack traits (a skipped row is recorded as such)
        for row in rows:
            typer.echo(f"folder {row} -> {out / row.name}" + (f" (calibration {shared})" if calib_of[row] == shared
                                                              and calib is None else ""))
            try:
                worst = max(worst, _run_folder(pipeline, row, out / row.name, calib_of[row], detections, force, True,
                                               overlays, quiet, exit=False, label=label, accept_known=accept_known))
                ran += 1
                runnable.append(row)
            except PhenoError as exc:
                typer.echo(f"phenocli: {exc} (would be skipped)", err=True)
                foreseen.add(row, problem_text(exc))
        placed = [(row / "frames.csv").is_file() for row in runnable]
        if pipeline.params("count") is not None and lacks_traits_beside_others(placed):
            for row, has in zip(runnable, placed):
                if not has:
                    typer.echo(f"phenocli: {row}: no frames.csv, so no traits where the other rows have them "
                               "(would be recorded in OUT/failures.csv)", err=True)
                    foreseen.add(row, no_traits_problem(row_positions(row), out / row.name))
        if foreseen.problems and ran:
            if foreseen.any_new():
                worst = max(worst, EXIT_FAILED_FRAMES)
            elif not worst:
                typer.echo(f"every problem foreseen is in {out / 'failures.csv'} already: accepted (--accept-known)")
        if not ran:
            worst = EXIT_BAD_INPUT
        if worst:
            raise typer.Exit(worst)
        return None
    begin_batch(out, "folders")

    def run_row(row):
        return lambda: _run_folder(pipeline, row, out / row.name, calib_of[row], detections, force, False, overlays,
                                   quiet, exit=False, label=label, accept_known=accept_known)
    return [BatchItem(row, out / row.name, run_row(row), positions=row_positions(row)) for row in rows]


def _run_folder(pipeline, input: Path, out: Path, calib, detections, force, dry_run, overlays, quiet,
                exit: bool = True, source_problems: list[tuple[str, str]] | None = None, label: str | None = None,
                accept_known: bool = False) -> int:
    """Run ``pipeline`` on one frame folder and print what it did; return (or exit with) its exit code."""
    from .runner import RunOptions, run_pipeline
    opts = RunOptions(input=input, out=out, calib=calib, detections=detections, force=force, overlays=overlays,
                      dry_run=dry_run, progress=not quiet, source_problems=source_problems or [], detections_label=label,
                      accept_known=accept_known)
    if exit:
        try:
            result = run_pipeline(pipeline, opts)
        except PhenoError as exc:
            _fatal(exc)
    else:
        result = run_pipeline(pipeline, opts)
    if dry_run:
        typer.echo("\n".join(result.lines))
        if exit and result.exit_code:
            raise typer.Exit(result.exit_code)
        return result.exit_code
    typer.echo(f"{pipeline.name}: {result.done} frame(s) processed, {result.skipped_done} already done, "
               f"{len(result.failures)} failed → {out}")
    for p in result.outputs:
        typer.echo(f"  wrote {p}")
    if result.exit_code:
        damaged = f", {result.source_problems} damaged source(s)" if result.source_problems else ""
        typer.echo(f"  {len(result.failures)} frame(s) failed, {result.skipped_inputs} input(s) skipped{damaged}: "
                   f"see {out / 'failures.csv'}", err=True)
        if exit:
            raise typer.Exit(EXIT_FAILED_FRAMES)
        return EXIT_FAILED_FRAMES
    if result.problems:      # all seen before, and --accept-known
        from .known_failures import accepted_line
        typer.echo(f"  {accepted_line(result.problems, out / 'failures.csv')}", err=True)
    return 0


@app.command()
def run(pipeline: str = typer.Argument(..., help="Pipeline file, or a shipped pipeline's name (width, count, detect, segment, disparity)."),
        input: Path = InputArg, out: Path = OutOpt, calib: Optional[Path] = CalibOpt,
        detections: Optional[Path] = DetOpt, label: Optional[str] = LabelOpt, set: Optional[list[str]] = SetOpt,
        force: bool = ForceOpt, dry_run: bool = DryOpt, overlays: bool = OverlayOpt, quiet: bool = QuietOpt, accept_known: bool = AcceptOpt,
        left: Optional[str] = LeftOpt, right: Optional[str] = RightOpt, start: Optional[float] = StartOpt,
        end: Optional[float] = EndOpt, every: int = EveryOpt, min_travel_m: float = TravelOpt,
        tolerance: float = ToleranceOpt, position: str = PositionOpt, base_frame: Optional[str] = BaseFrameOpt):
    """Run a pipeline: its stages in order over every frame of INPUT."""
    _run(pipeline, input, out, calib, detections, set, force, dry_run, overlays, quiet, label=label, bag_opts=_bag_options(calib, left, right, start, end, every, min_travel_m, quiet,
                                                   tolerance_s=tolerance, position=position, base_frame=base_frame),
         accept_known=accept_known)


@app.command()
def width(input: Path = InputArg, out: Path = OutOpt, detections: Optional[Path] = DetOpt,
          label: Optional[str] = LabelOpt, calib: Optional[Path] = CalibOpt,
          height_cm: Optional[float] = typer.Option(None, "--height-cm", help="Measure this far above the ground (default: 30.48)."),
          method: Optional[str] = typer.Option(None, "--method", help="tangent (viewing rays) or paper (px·Z/f)."),
          detector: Optional[Path] = DetectorOpt, segmenter: Optional[Path] = SegmenterOpt,
          rotate90: bool = Rotate90Opt, config: Optional[Path] = ConfigOpt, set: Optional[list[str]] = SetOpt, force: bool = ForceOpt,
          dry_run: bool = DryOpt, overlays: bool = OverlayOpt, quiet: bool = QuietOpt, accept_known: bool = AcceptOpt,
        left: Optional[str] = LeftOpt, right: Optional[str] = RightOpt, start: Optional[float] = StartOpt,
        end: Optional[float] = EndOpt, every: int = EveryOpt, min_travel_m: float = TravelOpt,
        tolerance: float = ToleranceOpt, position: str = PositionOpt, base_frame: Optional[str] = BaseFrameOpt):
    """Stalk widths in mm at a set height (pipeline: disparity → detect → segment → width → count)."""
    extra = _model_overrides(detector, segmenter, rotate90)
    if height_cm is not None:
        extra.append(_option_override("--height-cm", "width", "height_cm", height_cm))
    if method is not None:
        extra.append(_option_override("--method", "width", "method", method))
    _run(str(config) if config else str(shipped("width")), input, out, calib, detections, set, force, dry_run, overlays, quiet, extra, label=label, bag_opts=_bag_options(calib, left, right, start, end, every, min_travel_m, quiet,
                                                   tolerance_s=tolerance, position=position, base_frame=base_frame),
         accept_known=accept_known)


@app.command()
def count(input: Path = InputArg, out: Path = OutOpt, detections: Optional[Path] = DetOpt,
          label: Optional[str] = LabelOpt, calib: Optional[Path] = CalibOpt,
          merge_tol_m: Optional[float] = typer.Option(None, "--merge-tol-m", help="Views of one stalk agree this closely along the row (default: 0.03)."),
          detector: Optional[Path] = DetectorOpt, segmenter: Optional[Path] = SegmenterOpt,
          rotate90: bool = Rotate90Opt, config: Optional[Path] = ConfigOpt, set: Optional[list[str]] = SetOpt, force: bool = ForceOpt,
          dry_run: bool = DryOpt, overlays: bool = OverlayOpt, quiet: bool = QuietOpt, accept_known: bool = AcceptOpt,
        left: Optional[str] = LeftOpt, right: Optional[str] = RightOpt, start: Optional[float] = StartOpt,
        end: Optional[float] = EndOpt, every: int = EveryOpt, min_travel_m: float = TravelOpt,
        tolerance: float = ToleranceOpt, position: str = PositionOpt, base_frame: Optional[str] = BaseFrameOpt):
    """Stalks per frame, per metre of row and per plot (pipeline: disparity → detect → segment → width → count, as width's)."""
    extra = _model_overrides(detector, segmenter, rotate90)
    if merge_tol_m is not None:
        extra.append(_option_override("--merge-tol-m", "count", "merge_tol_m", merge_tol_m))
    _run(str(config) if config else str(shipped("count")), input, out, calib, detections, set, force, dry_run, overlays, quiet, extra, label=label, bag_opts=_bag_options(calib, left, right, start, end, every, min_travel_m, quiet,
                                                   tolerance_s=tolerance, position=position, base_frame=base_frame),
         accept_known=accept_known)


def _same_setting(param: str, a, b) -> bool:
    """Whether two values of one setting agree (a weights file named two ways is one file)."""
    return Path(str(a)).resolve() == Path(str(b)).resolve() if param == "weights" else a == b


def _option_override(option: str, stage: str, param: str, value) -> tuple[str, str, object, str]:
    """An option's setting as a pipeline override, checked by the stage's own rules first so that a
    bad value is blamed on the option the user typed (not on --set or the pipeline file)."""
    spec = STAGES[stage]
    problems = [e for e in spec.validate({**spec.defaults, param: value}) if e.startswith(param)]
    if problems:
        _fatal(PhenoError(None, f"{option} {value}: {problems[0]}"))
    return stage, param, value, f"{option} {value}"


def _model_overrides(detector, segmenter, rotate90) -> list[tuple[str, str, object, str]]:
    extra = []
    if detector is not None:
        extra.append(("detect", "weights", str(detector), f"--detector {detector}"))
    if segmenter is not None:
        extra.append(("segment", "weights", str(segmenter), f"--segmenter {segmenter}"))
    if rotate90:
        extra.append(("detect", "rotate90", True, "--rotate90"))
    return extra


@app.command()
def detect(input: Path = InputArg, out: Path = OutOpt, calib: Optional[Path] = CalibOpt,
           detector: Optional[Path] = DetectorOpt, rotate90: bool = Rotate90Opt,
           config: Optional[Path] = ConfigOpt, set: Optional[list[str]] = SetOpt, force: bool = ForceOpt,
           dry_run: bool = DryOpt, quiet: bool = QuietOpt, accept_known: bool = AcceptOpt,
        left: Optional[str] = LeftOpt, right: Optional[str] = RightOpt, start: Optional[float] = StartOpt,
        end: Optional[float] = EndOpt, every: int = EveryOpt, min_travel_m: float = TravelOpt,
        tolerance: float = ToleranceOpt, position: str = PositionOpt, base_frame: Optional[str] = BaseFrameOpt):
    """Learned stalk boxes only: OUT/detections.json (COCO), which width and count read with --detections."""
    _run(str(config) if config else str(shipped("detect")), input, out, calib, None, set, force, dry_run, False, quiet,
         _model_overrides(detector, None, rotate90), bag_opts=_bag_options(calib, left, right, start, end, every, min_travel_m, quiet,
                                                   tolerance_s=tolerance, position=position, base_frame=base_frame),
         accept_known=accept_known)


@app.command()
def segment(input: Path = InputArg, out: Path = OutOpt,
            detections: Path = typer.Option(..., "--detections", "-d", help="Boxes to segment (COCO or CSV)."),
            label: Optional[str] = LabelOpt, calib: Optional[Path] = CalibOpt, segmenter: Optional[Path] = SegmenterOpt,
            config: Optional[Path] = ConfigOpt, set: Optional[list[str]] = SetOpt, force: bool = ForceOpt,
            dry_run: bool = DryOpt, quiet: bool = QuietOpt, accept_known: bool = AcceptOpt,
        left: Optional[str] = LeftOpt, right: Optional[str] = RightOpt, start: Optional[float] = StartOpt,
        end: Optional[float] = EndOpt, every: int = EveryOpt, min_travel_m: float = TravelOpt,
        tolerance: float = ToleranceOpt, position: str = PositionOpt, base_frame: Optional[str] = BaseFrameOpt):
    """Add learned stalk masks to a detections file: OUT/detections.json (COCO with RLE masks)."""
    _run(str(config) if config else str(shipped("segment")), input, out, calib, detections, set, force, dry_run, False,
         quiet, _model_overrides(None, segmenter, False), label=label, bag_opts=_bag_options(calib, left, right, start, end, every, min_travel_m, quiet,
                                                   tolerance_s=tolerance, position=position, base_frame=base_frame),
         accept_known=accept_known)


@app.command()
def disparity(input: Path = InputArg, out: Path = OutOpt, calib: Optional[Path] = CalibOpt,
              config: Optional[Path] = ConfigOpt, set: Optional[list[str]] = SetOpt, force: bool = ForceOpt,
              dry_run: bool = DryOpt, quiet: bool = QuietOpt, accept_known: bool = AcceptOpt,
        left: Optional[str] = LeftOpt, right: Optional[str] = RightOpt, start: Optional[float] = StartOpt,
        end: Optional[float] = EndOpt, every: int = EveryOpt, min_travel_m: float = TravelOpt,
        tolerance: float = ToleranceOpt, position: str = PositionOpt, base_frame: Optional[str] = BaseFrameOpt):
    """Stereo matching only: OUT/disparity/NAME.npy (float32 pixels, NaN invalid)."""
    _run(str(config) if config else str(shipped("disparity")), input, out, calib, None, set, force, dry_run, False, quiet, bag_opts=_bag_options(calib, left, right, start, end, every, min_travel_m, quiet,
                                                   tolerance_s=tolerance, position=position, base_frame=base_frame),
         accept_known=accept_known)


@app.command()
def topics(bag: Path = typer.Argument(..., help="A ROS bag: .bag, .bag.active, .mcap, .db3 or a ROS 2 bag folder."),
           left: Optional[str] = LeftOpt, right: Optional[str] = RightOpt):
    """List a bag's topics, types, message counts and rates, and what phenocli uses."""
    from .bags.camera import first_image_is_colour
    from .bags.reader import Bag
    from .bags.topics import choose_camera, choose_stereo, summary_rows
    try:
        with Bag(bag) as b:
            info = b.info
            try:
                stereo = choose_stereo(info, left, right)
            except PhenoError:
                stereo = None
            try:         # what phenocli stems would take (the first image of each candidate is looked at)
                camera = choose_camera(info, None, lambda t: first_image_is_colour(b, t))
            except PhenoError:
                camera = None
    except PhenoError as exc:
        _fatal(exc)
    span = (info.end_ns - info.start_ns) / 1e9 if info.start_ns is not None and info.end_ns else 0.0
    typer.echo(f"{bag}: {info.kind.upper()} {info.storage}, {info.size_bytes / 1e6:.1f} MB, {span:.1f} s, "
               f"{len(info.topics)} topic(s)")
    for note in info.notes:
        typer.echo(f"  note: {note}")
    rows = summary_rows(info, stereo, camera)
    if rows:
        wt = max(len(r["topic"]) for r in rows)
        wy = max(len(r["type"]) for r in rows)
        # from the index alone: messages over the whole bag's span (a topic recorded for part of
        # the bag reads slower than it ran), so that listing a large bag reads none of it
        typer.echo(f"  {'topic':<{wt}}  {'type':<{wy}}  {'messages':>8}  {'mean_hz':>8}  use")
        for r in rows:
            n = "?" if r["messages"] is None else str(r["messages"])
            hz = "-" if r["rate_hz"] is None else f"{r['rate_hz']:.2f}"
            typer.echo(f"  {r['topic']:<{wt}}  {r['type']:<{wy}}  {n:>8}  {hz:>8}  {r['use']}")
        typer.echo(f"  mean_hz: messages over the bag's {span:.1f} s")
    if stereo is None:
        typer.echo("  no stereo pair found from the topic names: name one with --left/--right")
    if camera:
        typer.echo(f"  phenocli stems would take the camera {camera}")


@app.command()
def extract(bag: Path = typer.Argument(..., help="A ROS bag: .bag, .bag.active, .mcap, .db3 or a ROS 2 bag folder."),
            out: Path = OutOpt, calib: Optional[Path] = typer.Option(None, "--calib", help="Use this calibration "
            "instead of the bag's CameraInfo."),
            left: Optional[str] = LeftOpt, right: Optional[str] = RightOpt, start: Optional[float] = StartOpt,
            end: Optional[float] = EndOpt, every: int = EveryOpt, min_travel_m: float = TravelOpt,
            tolerance: float = typer.Option(0.01, "--tolerance", help="Left and right header stamps this close "
                                            "(seconds) are one pair."),
            position: str = typer.Option("auto", "--position", help="Position along the row from: auto, navsat, "
                                         "odometry, tf or none."),
            base_frame: Optional[str] = typer.Option(None, "--base-frame", help="tf: the robot's frame (default: base_link)."),
            camera: bool = typer.Option(False, "--camera", help="One camera's colour images into OUT/images/ "
                                        "instead (what phenocli stems reads, e.g. to label for training)."),
            topic: Optional[str] = typer.Option(None, "--topic", help="With --camera: its image topic (default: "
                                                "as phenocli stems chooses)."),
            quiet: bool = QuietOpt):
    """Write a bag's stereo pairs, calibration and positions as a frame folder any stage reads (--camera: one
    camera's colour images, the folder phenocli stems reads)."""
    from .bags.camera import extract_camera
    from .bags.extract import extract as run_extract
    try:
        if not camera and topic is not None:
            raise PhenoError(None, "--topic is for --camera; a stereo pair's topics are --left and --right")
        if camera and (left or right or calib or min_travel_m or tolerance != 0.01 or position != "auto" or base_frame):
            raise PhenoError(None, "--left, --right, --calib, --min-travel-m, --tolerance, --position and --base-frame "
                                   "are for stereo pairs, not --camera")
        opts = _bag_options(calib, left, right, start, end, every, min_travel_m, quiet, tolerance_s=tolerance,
                            position=position, base_frame=base_frame)
        res = extract_camera(bag, out, opts, topic, log=typer.echo) if camera else \
            run_extract(bag, out, opts, log=typer.echo)
    except PhenoError as exc:
        _fatal(exc)
    what = "image(s)" if camera else "frame(s)"
    for note in res.notes:
        typer.echo(f"  note: {note}")
    if res.failures:
        typer.echo(f"  {len(res.failures)} {what} could not be {'extracted (grey or undecodable)' if camera else 'decoded'}"
                   f": see {out / 'failures.csv'}", err=True)
    if res.damage:
        typer.echo(f"phenocli: {bag}: {res.damage}; the {res.frames} {what} before it were extracted", err=True)
    if res.frames == 0:
        typer.echo(f"phenocli: {bag}: no {'colour images' if camera else 'stereo pairs'} extracted", err=True)
        raise typer.Exit(EXIT_BAD_INPUT)
    if res.failures or res.damage:
        raise typer.Exit(EXIT_FAILED_FRAMES)


@app.command()
def stems(input: Path = typer.Argument(..., help="Folder of colour images (or its images/ or left/ folder), a ROS "
                                       "bag (.bag, .mcap, .db3, ROS 2 bag folder) or a folder of bags."),
          out: Path = OutOpt,
          method: Optional[list[str]] = typer.Option(None, "--method", help="dem, maskrcnn, cascade or hybrid "
                                                     "(default hybrid); several comma-separated or repeated "
                                                     "(the first one's masks go to OUT/masks/)."),
          truth: Optional[Path] = typer.Option(None, "--truth", help="Folder of binary stem masks NAME.png: "
                                               "writes OUT/metrics.csv (pixel P/R/F1)."),
          overlays: bool = typer.Option(False, "--overlays", help="Write OUT/overlays/NAME.png with the stems painted red."),
          maskrcnn: Optional[Path] = typer.Option(None, "--maskrcnn", help="Stem Mask R-CNN weights "
                                                  "(default: weights/stems_maskrcnn.pt)."),
          cascade: Optional[Path] = typer.Option(None, "--cascade", help="Cascade Mask R-CNN weights "
                                                 "(default: weights/stems_cascade.pt)."),
          min_score: float = typer.Option(0.5, "--min-score", help="Mask R-CNN instances scoring below this are dropped."),
          dem_param: Optional[list[str]] = typer.Option(None, "--dem-param", help="A duality-edge parameter, "
                                                        "KEY=VALUE (repeatable), e.g. t_y=35 or segmentation=otsu."),
          topic: Optional[str] = typer.Option(None, "--topic", help="Bags: the camera's image topic (default: a "
                                              "stereo pair's left camera, else the one colour camera)."),
          start: Optional[float] = StartOpt, end: Optional[float] = EndOpt,
          every: int = typer.Option(1, "--every", help="Bags: keep every Nth image."),
          force: bool = ForceOpt, quiet: bool = QuietOpt, accept_known: bool = AcceptOpt):
    """Tomato main and lateral stems at night: duality-edge method, Mask R-CNN, cascade, hybrid."""
    from .stems.from_bags import run_stems_on_bags, stems_bags
    from .stems.stage import parse_dem_params, parse_methods, prepare_stems, run_prepared
    log = lambda t: typer.echo(t, err=True)   # noqa: E731
    try:
        methods = parse_methods(",".join(method or ["hybrid"]))
        bags = stems_bags(input, log)
        if bags is None and input.exists() and (topic is not None or start is not None or end is not None or every != 1):
            raise PhenoError(input, "--topic, --start, --end and --every are for bags, and this is a folder of images")
        setup = prepare_stems(methods, truth=truth, overlays=overlays, maskrcnn=maskrcnn, cascade=cascade,
                              score_threshold=min_score, dem_params=parse_dem_params(dem_param or []), force=force,
                              progress=not quiet, command=sys.argv)
        if bags is None:
            raise typer.Exit(_stems_summary(run_prepared(setup, input, out), out, accept_known))
        codes = []
        opts = _bag_options(None, None, None, start, end, every, 0.0, quiet)
        batch = run_stems_on_bags(bags, bags == [input], out, opts, topic, setup, log,
                                  done=lambda r: codes.append(_stems_summary(r.result, r.out, accept_known))
                                  if r.result else None)
    except PhenoError as exc:
        _fatal(exc)
    worst = max(codes, default=0)
    if not batch.single:
        typer.echo(f"{batch.processed} of {len(batch.runs)} bag(s) processed → {out}")
        if batch.failures_csv is not None:
            n = sum(r.problem is not None or r.warning is not None for r in batch.runs)
            typer.echo(f"  {n} bag(s) with problems, recorded in {batch.failures_csv}", err=True)
            if not batch.processed or not accept_known or batch.new_problems:
                worst = max(worst, EXIT_FAILED_FRAMES if batch.processed else EXIT_BAD_INPUT)
    raise typer.Exit(worst)


def _stems_summary(res, out: Path, accept_known: bool = False) -> int:
    """Print one stems run's summary; return its exit code (1 when an image failed; with
    ``accept_known`` only when one failed that the failures.csv it replaced did not list)."""
    typer.echo(f"stems: {res.images} image(s), {res.reused} reused, {len(res.failures)} problem(s) → {out}")
    for m, t in res.totals.items():
        typer.echo(f"  {m:<9} pixel precision {t['precision']:.3f}  recall {t['recall']:.3f}  F1 {t['f1']:.3f}")
    if res.failures and accept_known and not res.new_failures:
        from .known_failures import accepted_line
        typer.echo(f"  {accepted_line(len(res.failures), out / 'failures.csv')}", err=True)
        return 0
    if res.failures:
        typer.echo(f"  see {out / 'failures.csv'}", err=True)
        return EXIT_FAILED_FRAMES
    return 0


@app.command("stems-synth")
def stems_synth(out: Path = typer.Argument(..., help="Folder to write the night scenes into."),
                count: int = typer.Option(36, "--count", help="Number of 640x480 images (cycling through both "
                                          "lighting set-ups and 300/450/600 mm)."),
                seed: int = typer.Option(0, "--seed", help="Scene seed.")):
    """Generated night-time tomato images with exact stem masks (images/, masks/, coco.json, scenes.csv)."""
    from .stems.nightsynth import write_night_scenes
    if count < 1:
        _fatal(PhenoError(None, "--count must be >= 1"))
    blocked = next((p for p in (out, *out.parents) if p.exists() and not p.is_dir()), None)
    if blocked is not None:
        _fatal(PhenoError(out, "exists and is not a folder" if blocked == out else f"{blocked} is a file, not a folder"))
    names = write_night_scenes(out, count, seed=seed)
    typer.echo(f"stems-synth: wrote {len(names)} image(s) to {out}")


@app.command()
def synth(out: Path = typer.Argument(..., help="Folder to write the scene into."),
          frames: int = typer.Option(8, "--frames", "-n", min=1, help="Stereo frames along the row."),
          seed: int = typer.Option(0, "--seed", help="Random seed: the same seed gives the same scene."),
          width: int = typer.Option(1280, "--width", min=64), height: int = typer.Option(960, "--height", min=48),
          height_cm: float = typer.Option(30.48, "--height-cm", help="Height of the true diameters, cm."),
          step_m: float = typer.Option(0.25, "--step-m", help="Robot travel between frames, metres."),
          image_format: str = typer.Option("png", "--format", help="png, or jpg (quality 95, ten times smaller)."),
          truth_disparity: bool = typer.Option(True, "--truth-disparity/--no-truth-disparity",
                                               help="Write truth/disparity/NAME.npy (4.9 MB a 1280×960 frame).")):
    """Render a sorghum row under flash with exact ground truth (the test fixture and example data)."""
    from .synth import write_scene
    try:
        summary = write_scene(out, frames=frames, seed=seed, width=width, height=height,
                              measure_height_cm=height_cm, frame_step_m=step_m, image_format=image_format,
                              truth_disparity=truth_disparity)
    except PhenoError as exc:
        _fatal(exc)
    typer.echo(f"synth: wrote {summary.get('frames', frames)} frame(s) to {out}")


@app.command()
def evaluate(run_dir: Path = typer.Argument(..., help="A phenocli output folder (stalks.csv, detections.json, plots.csv)."),
             truth: Path = typer.Option(..., "--truth", help="Ground truth COCO (boxes, masks, diameter_mm per annotation)."),
             row: Optional[Path] = typer.Option(None, "--row", help="The row's true stalks (row.csv: position_m) for counts."),
             out: Optional[Path] = typer.Option(None, "--out", "-o", help="Where to write figures (default: RUN_DIR/evaluation)."),
             label: Optional[str] = typer.Option(None, "--label", help="With truth of several categories: the "
                                                 "stalks' category, or a shell pattern such as 'stalk*'.")):
    """Compare a run with ground truth: detection P/R/F1/AP50, mask IoU, width MAE/RMSE/bias, counts per plot and R²."""
    from .evaluate import evaluate_run
    try:
        metrics = evaluate_run(run_dir, truth, row, out or run_dir / "evaluation", label)
    except PhenoError as exc:
        _fatal(exc)
    for m in metrics.itertuples(index=False):
        typer.echo(f"{m.metric:<24} {m.value:>10.4g} {m.unit}")
    for note in metrics.attrs.get("notes", []):
        typer.echo(f"note: {note}")
    written = metrics.attrs.get("written", ["metrics.csv"])
    typer.echo(f"wrote {', '.join(written)} to {out or run_dir / 'evaluation'}")


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []})
def train(ctx: typer.Context,
          kind: str = typer.Argument(..., help="detector, segmenter, stems or cascade; `phenocli train KIND --help` "
                                               "lists the options")):
    """Train the stalk detector or segmenter (COCO, LabelMe or mask PNGs), or the stem Mask R-CNNs."""
    if kind in ("stems", "cascade"):
        from .stems.train import main as train_main
    else:
        from .training.train import main as train_main
    code = train_main([kind, *ctx.args])
    if code:
        raise typer.Exit(code)


@app.command()
def config(template: bool = typer.Option(False, "--template", help="Write a commented starter pipeline."),
           check: Optional[Path] = typer.Option(None, "--check", help="Validate a pipeline file and report every problem."),
           path: Optional[Path] = typer.Argument(None, help="Where to write the template (default: stdout).")):
    """Write a starter pipeline file, or check one."""
    from .pipeline import load_pipeline, template_text
    if check is not None:
        try:
            p = load_pipeline(check)
        except PhenoError as exc:
            _fatal(exc)
        typer.echo(f"{check}: ok ({' → '.join(n for n, _ in p.stages)})")
        return
    if not template:
        typer.echo("give --template [PATH] or --check FILE", err=True)
        raise typer.Exit(EXIT_BAD_INPUT)
    text = template_text()
    if path is None:
        sys.stdout.write(text)
    else:
        if path.exists():
            typer.echo(f"phenocli: {path}: already exists; not overwritten", err=True)
            raise typer.Exit(EXIT_BAD_INPUT)
        from .atomic import atomic_write_bytes
        atomic_write_bytes(path, text.encode())
        typer.echo(f"wrote {path}")


def exit_on_sigterm() -> None:
    """Make SIGTERM (cron's and ``timeout``'s stop, a shutdown) end the run as Ctrl-C does: Python's
    default would end the process on the spot, skipping the saves that a stopped run makes on its
    way out (state.json, temporary files removed). Exit status 143, as the shell reports a SIGTERM."""
    import signal

    def stop(signum, frame):
        raise SystemExit(128 + signum)
    signal.signal(signal.SIGTERM, stop)


STOPPED = {130: "Ctrl-C (SIGINT)", 143: "SIGTERM"}   # exit status -> what stopped the run
# the commands whose rerun skips the work a stopped run finished
RESUMABLE = {"width", "count", "detect", "segment", "disparity", "run", "stems", "extract"}


def _after_stop(argv: list[str]) -> str:
    """What a stopped command leaves to go on from, for its 'stopped by' line."""
    command = next((a for a in argv if not a.startswith("-")), None)
    if command in RESUMABLE:
        return ": what was finished is kept, and a rerun goes on from there"
    out = next((a.split("=", 1)[1] for a in argv if a.startswith("--out=")), None)
    if out is None and "--out" in argv[:-1]:
        out = argv[argv.index("--out") + 1]
    if command == "train" and out and argv[1:2] in (["detector"], ["segmenter"]):
        return (f": {out}.ckpt is written after each epoch, and the same command with --resume {out}.ckpt goes on "
                "from the last one finished")
    return ""


def main_entry() -> None:
    """The console script: unexpected errors become one line (PHENOCLI_DEBUG=1 shows the traceback)."""
    import os
    exit_on_sigterm()
    try:
        app()
    except SystemExit as stop:
        if stop.code in STOPPED:    # a cron log must show that the run was cut short, not finished
            typer.echo(f"phenocli: stopped by {STOPPED[stop.code]}{_after_stop(sys.argv[1:])}", err=True)
        raise
    except Exception as exc:  # a bug or an unforeseen input: still one line, and a distinct exit code
        if os.environ.get("PHENOCLI_DEBUG"):
            raise
        typer.echo(f"phenocli: unexpected error: {type(exc).__name__}: {exc} (set PHENOCLI_DEBUG=1 for details)", err=True)
        raise SystemExit(3) from None


if __name__ == "__main__":
    main_entry()
