"""Pipelines: a YAML file naming stages in order with their parameters, validated before any work.

A pipeline file looks like::

    name: width
    stages:
      - disparity: {num_disparities: 208}
      - width: {height_cm: 30.48}
      - count: {}

Parameters left out take the stage's defaults; the resolved config (every parameter) goes into run.json.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import yaml

from .errors import PhenoError
from .stages import count as count_stage
from .stages import detect as detect_stage
from .stages import disparity as disparity_stage
from .stages import segment as segment_stage
from .stages import width as width_stage

PIPELINES_DIR = Path(__file__).resolve().parent.parent / "pipelines"


@dataclass(frozen=True)
class StageSpec:
    defaults: dict
    validate: Callable[[dict], list[str]]
    per_frame: bool
    summary: str
    words: dict | None = None  # numeric parameters that also take a word, e.g. {'row_offset': {'auto'}}


STAGES: dict[str, StageSpec] = {
    "disparity": StageSpec(disparity_stage.DEFAULTS, disparity_stage.validate_params, True,
                           "stereo matching → OUT/disparity/NAME.npy (float32 px, NaN invalid)",
                           {"row_offset": {"auto"}}),
    "detect": StageSpec(detect_stage.DEFAULTS, detect_stage.validate_params, True,
                        "learned Faster R-CNN stalk boxes → OUT/detections.json (skipped with --detections)"),
    "segment": StageSpec(segment_stage.DEFAULTS, segment_stage.validate_params, True,
                         "learned FCN stalk mask in each box → OUT/detections.json"),
    "width": StageSpec(width_stage.DEFAULTS, width_stage.validate_params, True,
                       "stalk widths at a set height from detections + disparity → OUT/stalks.csv"),
    "count": StageSpec(count_stage.DEFAULTS, count_stage.validate_params, False,
                       "counts per frame, per metre and per plot → OUT/frames.csv, OUT/plots.csv"),
}


@dataclass
class Pipeline:
    name: str
    stages: list[tuple[str, dict]]  # (stage name, fully resolved parameters), in order
    source: str

    def to_dict(self) -> dict:
        return {"name": self.name, "source": self.source, "stages": [{n: p} for n, p in self.stages]}

    @property
    def reads_depth(self) -> bool:
        """Whether the pipeline reads disparity (its disparity or width stage): one that does not
        (detect, segment) takes left images alone and needs no calibration."""
        return self.params("disparity") is not None or self.params("width") is not None

    def params(self, stage: str) -> dict | None:
        for n, p in self.stages:
            if n == stage:
                return p
        return None

    def stage_key(self, stage: str, extra: str = "", _extras: dict | None = None) -> str:
        """A hash of this stage's parameters and of the stages whose outputs it reads (STAGE_INPUTS),
        with ``extra`` (the hashes of the files it reads: weights, calibration): outputs made under
        another key are stale. A change to a stage it does not read (disparity settings, for the
        detector) keeps its outputs. Another phenocli version makes another key: run.json names one
        version for every output in the folder.
        """
        from . import __version__
        h = hashlib.sha256(f"phenocli {__version__}|{extra}".encode())
        keyed = {k: v for k, v in (self.params(stage) or {}).items() if k not in SPEED_ONLY | FRAME_KEYED}
        h.update(json.dumps([stage, keyed], sort_keys=True, default=str).encode())
        for dep in STAGE_INPUTS.get(stage, ()):
            if self.params(dep) is not None:
                h.update(self.stage_key(dep, (_extras or {}).get(dep, ""), _extras).encode())
        return h.hexdigest()[:16]

    def stage_keys(self, extras: dict[str, str]) -> dict[str, str]:
        """{stage: stage_key} for every stage, ``extras`` giving each stage's file hashes."""
        return {n: self.stage_key(n, extras.get(n, ""), extras) for n, _ in self.stages}


# Settings that change how fast a stage runs, not what it finds (torch's thread count: the same
# boxes and masks to float rounding), so changing them does not make earlier outputs stale.
SPEED_ONLY = frozenset({"threads"})

# Settings that apply to some frames only, so the runner keys them into those frames' outputs
# (Runner._done_key) instead of the stage key: the unit of a depth PNG changes nothing for a frame
# whose disparity is computed from its pair, nor for the widths read on that disparity.
FRAME_KEYED = frozenset({"depth_png_unit_mm"})

# Which earlier stages' outputs each stage reads. The detector sees only the images; the segmenter
# the boxes; widths the disparity, boxes and masks; counts the widths (and through them the rest).
STAGE_INPUTS = {
    "disparity": (),
    "detect": (),
    "segment": ("detect",),
    "width": ("disparity", "detect", "segment"),
    "count": ("width", "disparity", "detect", "segment"),
}


def _type_name(v) -> str:
    return {bool: "true/false", int: "a number", float: "a number", str: "text", dict: "a mapping"}.get(type(v), type(v).__name__)


_EXPONENT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _yaml11_number(text: str) -> float | None:
    """The number a YAML 1.2 reader sees in ``text`` that PyYAML (YAML 1.1) leaves as text: an
    exponent without a dot (1e-2, 5E3); None for anything else."""
    return float(text) if _EXPONENT.fullmatch(text.strip()) else None


def _merge_checked(defaults: dict, given: dict, where: str, errors: list[str], words: dict | None = None) -> dict:
    out = copy.deepcopy(defaults)
    for key, val in given.items():
        if key not in defaults:
            close = difflib.get_close_matches(str(key), defaults.keys(), n=1)
            errors.append(f"{where}: unknown parameter '{key}'" + (f" (did you mean '{close[0]}'?)" if close else ""))
            continue
        dv = defaults[key]
        if words and isinstance(val, str) and val in words.get(key, ()):
            out[key] = val
        elif isinstance(dv, dict):
            if not isinstance(val, dict):
                errors.append(f"{where}.{key}: must be a mapping")
            else:
                out[key] = _merge_checked(dv, val, f"{where}.{key}", errors)
        elif isinstance(dv, bool):
            if not isinstance(val, bool):
                errors.append(f"{where}.{key}: must be true/false, not {val!r}")
            else:
                out[key] = val
        elif isinstance(dv, (int, float)):
            number = _yaml11_number(val) if isinstance(val, str) else None   # PyYAML reads YAML 1.1: 1e-2 is text
            if number is not None:
                val = int(number) if isinstance(dv, int) and number.is_integer() else number
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                errors.append(f"{where}.{key}: must be a number, not {val!r}")
            else:
                # 0 and 0.0 are one setting (and one stage key); whole-number checks are the stage's own
                out[key] = float(val) if isinstance(dv, float) else val
        elif dv is None or isinstance(val, type(dv)):
            out[key] = val
        else:
            errors.append(f"{where}.{key}: must be {_type_name(dv)}, not {val!r}")
    return out


def shipped(name: str) -> Path:
    """The path of a shipped pipeline (``pipelines/NAME.yaml``)."""
    return PIPELINES_DIR / f"{name}.yaml"


def resolve_path(name_or_path: str | Path) -> Path:
    """A pipeline file, or a shipped pipeline's name ('width', 'count', 'disparity')."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.exists():
        raise PhenoError(p, "is a folder, not a pipeline file")
    if p.suffix not in (".yaml", ".yml") and shipped(str(name_or_path)).is_file():
        return shipped(str(name_or_path))
    if p.suffix in (".yaml", ".yml"):
        raise PhenoError(p, "pipeline file does not exist")
    names = ", ".join(sorted(x.stem for x in PIPELINES_DIR.glob("*.yaml")))
    raise PhenoError(p, f"no such pipeline file or shipped pipeline (shipped: {names})")


def parse_override(text: str) -> tuple[str, str, object]:
    """'width.height_cm=25' → ('width', 'height_cm', 25). Values are read as YAML scalars."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise PhenoError(None, f"--set {text!r}: expected STAGE.PARAM=VALUE, e.g. width.height_cm=25")
    key, raw = text.split("=", 1)
    stage, param = key.split(".", 1)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        raise PhenoError(None, f"--set {text!r}: the value is not valid YAML") from None
    return stage, param, value


def load_pipeline(name_or_path: str | Path, overrides: list[tuple[str, str, object]] | None = None) -> Pipeline:
    """Read, merge with defaults, apply overrides and validate. Raises PhenoError listing every problem."""
    path = resolve_path(name_or_path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise PhenoError(path, f"cannot read pipeline file: {exc.strerror if isinstance(exc, OSError) else exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise PhenoError(path, f"not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    return pipeline_from_dict(doc, str(path), overrides)


def pipeline_from_dict(doc, source: str, overrides=None) -> Pipeline:
    errors: list[str] = []
    if not isinstance(doc, dict) or not isinstance(doc.get("stages"), list) or not doc["stages"]:
        raise PhenoError(source, "a pipeline needs a 'stages:' list, e.g. '- disparity: {}'")
    unknown_top = set(doc) - {"name", "description", "stages"}
    for k in sorted(unknown_top):
        errors.append(f"unknown top-level key '{k}' (expected name, description, stages)")
    raw: list[tuple[str, dict]] = []
    index: list[int] = []     # each kept stage's place in the file's list, for messages
    for i, entry in enumerate(doc["stages"]):
        if isinstance(entry, str):
            entry = {entry: {}}
        if not isinstance(entry, dict) or len(entry) != 1:
            errors.append(f"stages[{i}]: each stage is one 'name: {{params}}' entry")
            continue
        (name, params), = entry.items()
        if name not in STAGES:
            close = difflib.get_close_matches(str(name), STAGES, n=1)
            errors.append(f"stages[{i}]: unknown stage '{name}'" + (f" (did you mean '{close[0]}'?)" if close else "")
                          + f"; stages are {', '.join(STAGES)}")
            continue
        if params is None:
            params = {}
        if not isinstance(params, dict):
            errors.append(f"stages[{i}].{name}: parameters must be a mapping")
            continue
        raw.append((name, dict(params)))
        index.append(i)
    names = [n for n, _ in raw]
    for n in set(names):
        if names.count(n) > 1:
            errors.append(f"stage '{n}' appears {names.count(n)} times")
    # the stages' order is the file's, whatever --set says
    if "count" in names and ("width" not in names or names.index("count") < names.index("width")):
        errors.append("stage 'count' needs 'width' before it (it counts the stalks that 'width' locates)")
    order = [n for n in ("disparity", "detect", "segment", "width", "count") if n in names]
    if [n for n in names if n in order] != order:
        errors.append(f"stages must run in the order {' → '.join(order)}")
    file_errors = list(errors)
    for i, (name, params) in zip(index, copy.deepcopy(raw)):   # the file's own problems, before any --set
        merged = _merge_checked(STAGES[name].defaults, params, f"stages[{i}].{name}", file_errors, STAGES[name].words)
        file_errors.extend(f"stages[{i}].{name}: {e}" for e in STAGES[name].validate(merged))
    for stage, param, value, *origin in overrides or []:
        # an override from a command option (--height-cm 25) carries that option's words, to blame it
        said = origin[0] if origin else f"--set {stage}.{param}"
        if stage not in names:
            errors.append(f"{said}: this pipeline has no stage '{stage}' (it has {', '.join(names)})")
            continue
        target = raw[names.index(stage)][1]
        parts = param.split(".")
        for part in parts[:-1]:
            target = target.setdefault(part, {})
            if not isinstance(target, dict):
                errors.append(f"--set {stage}.{param}: '{part}' is not a group of parameters")
                break
        else:
            target[parts[-1]] = value
    resolved = []
    for i, (name, params) in zip(index, raw):
        merged = _merge_checked(STAGES[name].defaults, params, f"stages[{i}].{name}", errors, STAGES[name].words)
        errors.extend(f"stages[{i}].{name}: {e}" for e in STAGES[name].validate(merged))
        resolved.append((name, merged))
    if errors:
        # a problem only a --set brought is the command line's, not the pipeline file's
        from_set = [e for e in errors if e not in file_errors]
        if from_set and len(from_set) == len(errors):
            if all(e.startswith("--") and not e.startswith("--set ") for e in from_set):   # a command option's
                raise PhenoError(None, "; ".join(from_set))
            raise PhenoError(None, "invalid --set: " + "; ".join(re.sub(r"^(--set |stages\[\d+\]\.)", "", e)
                                                                 for e in from_set))
        raise PhenoError(source, "invalid pipeline:\n  " + "\n  ".join(
            e + (" (from --set)" if e in from_set and not e.startswith("--set") else "") for e in errors))
    return Pipeline(str(doc.get("name", Path(source).stem)), resolved, source)


def _param_comments(module) -> dict[str, str]:
    """The comments written beside each parameter in a stage module's DEFAULTS, keyed by name (per
    module: two stages' parameters of one name mean different things). A comment continued on the
    comment-only lines below it is joined into one, so the template never stops mid-sentence."""
    import inspect
    found: dict[str, str] = {}
    key = None
    for line in inspect.getsource(module).splitlines():
        m = re.match(r'^\s*"(\w+)":[^#]*#\s*(.+)$', line)
        if m:
            key = m.group(1) if m.group(1) not in found else None
            if key:
                found[key] = m.group(2).strip()
            continue
        more = re.match(r"^\s+#\s*(.+)$", line)
        if key and more:
            found[key] += " " + more.group(1).strip()
        else:
            key = None
    return found


STAGE_MODULES = {"disparity": disparity_stage, "detect": detect_stage, "segment": segment_stage,
                 "width": width_stage, "count": count_stage}


def template_text() -> str:
    """A commented starter pipeline listing every stage and parameter, with the values the shipped
    ``width`` pipeline runs with (the stage's default where that file sets none), so that running
    it does what ``phenocli width`` does.

    Built from the stages' own defaults and comments, so it can never drift from the code.
    """
    from .stages import ground as ground_stage
    shipped_values = dict(load_pipeline("width").stages)
    lines = ["# phenocli pipeline: every stage and parameter, as the shipped width pipeline sets them",
             "# (the stage's default elsewhere). Keep the stages you need, in this order; delete",
             "# parameters you do not change.",
             "# Run it with:  phenocli run THIS.yaml INPUT --out OUT [--detections DETS]",
             "name: my-pipeline", "stages:"]

    def emit(params: dict, indent: int, comments: dict) -> None:
        for key, val in params.items():
            if isinstance(val, dict):
                lines.append(" " * indent + f"{key}:")
                emit(val, indent + 2, _param_comments(ground_stage) if key == "ground" else {})
                continue
            text = yaml.safe_dump(val, default_flow_style=True).strip().removesuffix("...").strip()
            entry = " " * indent + f"{key}: {text}"
            note = comments.get(key)
            lines.append(f"{entry:<40} # {note}" if note else entry)

    for name, spec in STAGES.items():
        lines.append(f"  # {name}: {spec.summary}")
        lines.append(f"  - {name}:")
        emit(shipped_values.get(name, spec.defaults), 6, _param_comments(STAGE_MODULES[name]))
    return "\n".join(lines) + "\n"
