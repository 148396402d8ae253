"""phenocli weights files: a trained detector or segmenter with what is needed to rebuild it.

A weights file is a ``torch.save``'d dict::

    {"format": "phenocli-weights/1", "kind": "detector" | "segmenter",
     "config": {...},       # the full architecture config (defaults filled in): rebuilds the model
     "meta": {...},         # free-form provenance: training data, epochs, scores …
     "state_dict": {...},   # floating tensors stored as float16 (half the size), the rest as they are
     "checksum": "…"}       # sha256 of the stored tensors (torch does not check its zip CRCs)

It holds only tensors, strings, numbers, lists and dicts, so it loads with
``torch.load(weights_only=True)``: opening a weights file never runs code from it. Every problem
loading one is a PhenoError naming the file.
"""

from __future__ import annotations

import hashlib
import json
import shlex
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..atomic import atomic_write
from ..errors import PhenoError
from .detector import DETECTOR_DEFAULTS, build_detector, resolve_config
from .maskrcnn import MASKRCNN_DEFAULTS, build_stem_maskrcnn
from .segmenter import SEGMENTER_DEFAULTS, build_segmenter

FORMAT = "phenocli-weights/1"
FP16_MAX = float(torch.finfo(torch.float16).max)

_KINDS: dict[str, tuple[dict, Callable[..., nn.Module]]] = {
    "detector": (DETECTOR_DEFAULTS, build_detector),
    "segmenter": (SEGMENTER_DEFAULTS, build_segmenter),
    "stem_maskrcnn": (MASKRCNN_DEFAULTS, build_stem_maskrcnn),
}


def _plain(obj: Any, what: str) -> Any:
    """``obj`` as JSON-plain data (tuples become lists); anything else is a ValueError."""
    try:
        return json.loads(json.dumps(obj, allow_nan=True))
    except (TypeError, ValueError) as e:
        raise ValueError(f"weights {what} must be plain data (str, numbers, lists, dicts): {e}") from None


def _check_kind(kind: str) -> None:
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {', '.join(_KINDS)}, got {kind!r}")


def _to_storage(t: torch.Tensor) -> torch.Tensor:
    """Floating tensors as float16, unless a value would overflow float16 (then kept as float32)."""
    t = t.detach().to("cpu")
    if t.is_floating_point():
        finite = t[torch.isfinite(t)]
        if finite.numel() == 0 or float(finite.abs().max()) <= FP16_MAX:
            return t.to(torch.float16).clone()
        return t.to(torch.float32).clone()
    return t.clone()


def state_checksum(state: dict) -> str:
    """sha256 over the stored state dict (names, dtypes, shapes and bytes, in key order).

    torch's zip reader does not check its CRCs, so bytes damaged inside a tensor would load
    silently; this checksum, stored in the file, catches them.
    """
    h = hashlib.sha256()
    for k, t in state.items():
        t = t.detach().to("cpu").contiguous()
        h.update(f"{k}|{t.dtype}|{list(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_weights(path: str | Path, model: nn.Module, kind: str, config: dict | None, meta: dict | None) -> str:
    """Write ``model``'s weights with its ``config`` and ``meta`` to ``path`` atomically; return the file's sha256.

    ``config`` is the config the model was built from (None: the defaults); it is stored with the
    defaults filled in, so the file rebuilds the same architecture even if defaults change later.
    A model that the config does not rebuild (other keys or shapes) is a ValueError, before writing.
    """
    _check_kind(kind)
    defaults, build = _KINDS[kind]
    full = _plain(resolve_config(defaults, config, kind), "config")
    state = model.state_dict()
    # the file must rebuild this model: check now rather than when someone loads it
    expect = {k: tuple(v.shape) for k, v in build(full, pretrained_backbone=False).state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    if expect != got:
        diff = sorted(set(expect.items()) ^ set(got.items()))[:3]
        raise ValueError(f"model does not match the {kind} config it is saved with (first differences: {diff})")
    obj = {
        "format": FORMAT,
        "kind": kind,
        "config": full,
        "meta": _plain(meta or {}, "meta"),
        "state_dict": {k: _to_storage(v) for k, v in state.items()},
    }
    obj["checksum"] = state_checksum(obj["state_dict"])
    atomic_write(path, lambda fh: torch.save(obj, fh))
    return sha256_file(path)


def _load_problem(e: Exception) -> str:
    """torch.load's exception, as a short phrase for the user."""
    text = str(e)
    if isinstance(e, OSError) and e.errno == 22:   # EINVAL: torch's zip reader on a file cut short
        return "truncated or corrupt (incomplete archive)"
    if isinstance(e, OSError) and e.strerror:      # permission denied, I/O error …
        return e.strerror.lower()
    if "central directory" in text or "PytorchStreamReader" in text or isinstance(e, EOFError):
        return "truncated or corrupt (incomplete archive)"
    if "Weights only load failed" in text:
        return "it holds objects other than tensors and plain data, refused (a phenocli weights file never does)"
    first = text.strip().splitlines()[0][:120] if text.strip() else ""
    return f"not a torch file ({type(e).__name__}{': ' + first if first else ''})"


def _mismatch(expected: dict, found: dict) -> str | None:
    """None if the two state dicts have the same keys and shapes, else a short account of the difference."""
    missing = [k for k in expected if k not in found]
    unexpected = [k for k in found if k not in expected]
    shapes = [f"{k}: file {list(found[k].shape)}, model {list(expected[k].shape)}"
              for k in expected if k in found and found[k].shape != expected[k].shape]
    if not (missing or unexpected or shapes):
        return None
    parts = []
    for what, items in (("missing", missing), ("unexpected", unexpected), ("of another shape", shapes)):
        if items:
            parts.append(f"{len(items)} tensor(s) {what} ({items[0]}{', …' if len(items) > 1 else ''})")
    return "; ".join(parts)


def read_weights(path: str | Path) -> dict:
    """The checked contents of a weights file (state dict as stored), or a PhenoError naming it."""
    path = Path(path)
    if not path.is_file():
        raise PhenoError(path, "weights file not found" if not path.exists() else "weights path is not a file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001  (truncated zip, not a torch file, refused pickle …)
        raise PhenoError(path, f"cannot read weights file: {_load_problem(e)}") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        found = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise PhenoError(path, f"not a phenocli weights file (format {found!r}, expected {FORMAT!r})")
    for key, typ in (("kind", str), ("config", dict), ("meta", dict), ("state_dict", dict)):
        if not isinstance(obj.get(key), typ):
            raise PhenoError(path, f"damaged phenocli weights file: {key!r} missing or not a {typ.__name__}")
    if not all(isinstance(v, torch.Tensor) for v in obj["state_dict"].values()):
        raise PhenoError(path, "damaged phenocli weights file: state_dict holds non-tensors")
    if obj.get("checksum") != state_checksum(obj["state_dict"]):
        raise PhenoError(path, "corrupt weights file: the tensors do not match the checksum stored with them")
    return obj


def load_weights(path: str | Path, kind: str, device: str | torch.device = "cpu") -> tuple[nn.Module, dict]:
    """Rebuild the model from the file at ``path`` and load its weights (strict), in eval mode on ``device``.

    ``kind`` is what the caller expects ('detector' or 'segmenter'); a file of the other kind is an
    error. Returns ``(model, info)``, info = {path, sha256, kind, config, meta}.
    """
    _check_kind(kind)
    path = Path(path)
    obj = read_weights(path)
    if obj["kind"] != kind:
        raise PhenoError(path, f"this is a {obj['kind']} weights file, not a {kind}")
    _, build = _KINDS[kind]
    try:
        model = build(obj["config"], pretrained_backbone=False)
    except (ValueError, TypeError, KeyError) as e:
        raise PhenoError(path, f"{kind} config in weights file does not build: {e}") from None
    state = {k: (v.to(torch.float32) if v.is_floating_point() else v) for k, v in obj["state_dict"].items()}
    problem = _mismatch(model.state_dict(), state)
    if problem:
        raise PhenoError(path, f"weights do not match the {kind} architecture in the file's config: {problem}")
    model.load_state_dict(state, strict=True)
    model.to(device).eval()
    if kind == "segmenter":   # run-time snips are resized as its training resized them
        from .segmenter import snip_size_of
        model.snip_size = snip_size_of(obj["meta"])
    info = {"path": str(path), "sha256": sha256_file(path), "kind": kind,
            "config": obj["config"], "meta": obj["meta"]}
    return model, info


def manifest_entry(path: str | Path) -> dict:
    """What weights/manifest.json records of one weights file: hash, size, the exact training command,
    the data it was trained on and its validation figures (all read back from the file itself)."""
    path = Path(path)
    obj = read_weights(path)
    meta = obj["meta"]
    return {
        "file": path.name,
        "kind": obj["kind"],
        "sha256": sha256_file(path),
        "bytes": path.stat().st_size,
        "storage": "fp16 (fp32 where a value would overflow)",
        # shlex quoting, so the recorded command can be pasted back into a shell as it is
        "command": shlex.join(str(a) for a in meta.get("command", [])),
        "data": [{k: s.get(k) for k in ("path", "format", "images", "objects")} for s in meta.get("sources", [])],
        "images": meta.get("images"),
        "epochs_run": meta.get("epochs_run"),
        "best_epoch": meta.get("best_epoch"),
        "validation": meta.get("validation") or meta.get("best"),
        "phenocli": meta.get("phenocli"),
        "torch": meta.get("torch"),
    }
