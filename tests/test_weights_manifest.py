"""weights/manifest.json describes the weights files that are actually shipped."""

from __future__ import annotations

import hashlib
import json
import shlex
from pathlib import Path

from phenocli.models.weights import read_weights

WEIGHTS = Path(__file__).resolve().parents[1] / "weights"


def test_manifest_matches_the_shipped_files():
    manifest = json.loads((WEIGHTS / "manifest.json").read_text())
    listed = {w["file"] for w in manifest["weights"]}
    assert listed == {p.name for p in WEIGHTS.glob("*.pt")}      # every file listed, nothing stale
    for w in manifest["weights"]:
        path = WEIGHTS / w["file"]
        data = path.read_bytes()
        assert hashlib.sha256(data).hexdigest() == w["sha256"], w["file"]
        assert len(data) == w["bytes"], w["file"]
        assert read_weights(path)["kind"] == w["kind"], w["file"]


def test_manifest_commands_are_the_files_own_and_paste_back_into_a_shell():
    # the JSON passed to --config must survive: the manifest's command splits back into the argv
    manifest = json.loads((WEIGHTS / "manifest.json").read_text())
    for w in manifest["weights"]:
        argv = read_weights(WEIGHTS / w["file"])["meta"].get("command")
        if argv is None:
            continue
        assert shlex.split(w["command"]) == [str(a) for a in argv], w["file"]
