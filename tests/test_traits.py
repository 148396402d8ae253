"""traits.csv: a run's plots in long format with units, and a batch's runs in one table."""

import json
import math
import shutil
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from constructed import write_input_folder
from phenocli.cli import app
from phenocli.reports import sha256_file
from phenocli.traits import PLOT_TRAITS, combine_traits, plot_traits, read_traits

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_plot_traits_is_the_plots_table_in_long_form_with_units():
    plots = pd.DataFrame([
        {"plot_id": "007", "start_m": 0.0, "end_m": 2.0, "covered_from_m": 0.0, "covered_to_m": 2.0, "length_m": 2.0,
         "stalks": 18, "stalks_per_m": 9.0, "n_measured": 12, "width_mm_mean": 21.5, "width_mm_median": 21.0,
         "width_mm_std": 2.5},
        {"plot_id": "008", "start_m": 2.0, "end_m": 4.0, "covered_from_m": 2.0, "covered_to_m": 2.5, "length_m": 0.5,
         "stalks": 0, "stalks_per_m": 0.0, "n_measured": 0, "width_mm_mean": math.nan, "width_mm_median": math.nan,
         "width_mm_std": math.nan},
        # never reached by the robot: plots.csv says 0 stalks over 0 m, the long form no count at all
        {"plot_id": "009", "start_m": 4.0, "end_m": 6.0, "covered_from_m": math.nan, "covered_to_m": math.nan,
         "length_m": 0.0, "stalks": 0, "stalks_per_m": math.nan, "n_measured": 0, "width_mm_mean": math.nan,
         "width_mm_median": math.nan, "width_mm_std": math.nan},
    ])
    t = plot_traits(plots)
    assert list(t.columns) == ["plot_id", "trait", "value", "unit"]
    assert len(t) == 3 * len(PLOT_TRAITS)
    v = t.set_index(["plot_id", "trait"])
    assert v.loc[("007", "stalks_per_m"), "value"] == 9.0 and v.loc[("007", "stalks_per_m"), "unit"] == "stalks/m"
    assert v.loc[("007", "width_mm_median"), "value"] == 21.0 and v.loc[("007", "width_mm_median"), "unit"] == "mm"
    assert v.loc[("008", "length_m"), "value"] == 0.5 and v.loc[("008", "length_m"), "unit"] == "m"
    assert v.loc[("008", "plot_length_m"), "value"] == 2.0       # a quarter of the plot was covered
    assert v.loc[("009", "plot_length_m"), "value"] == 2.0
    assert v.loc[("008", "stalks"), "value"] == 0 and math.isnan(v.loc[("008", "width_mm_mean"), "value"])
    assert v.loc[("009", "length_m"), "value"] == 0
    assert all(math.isnan(v.loc[("009", k), "value"]) for k in PLOT_TRAITS if not k.endswith("length_m"))
    # geometry stays in plots.csv
    assert "start_m" not in set(t["trait"]) and "covered_from_m" not in set(t["trait"])
    t = t[t["plot_id"] != "009"]
    both = combine_traits([("row_2", t), ("empty", t.iloc[:0]), ("row_1", t)])
    assert list(both.columns) == ["run", "plot_id", "trait", "value", "unit"]
    assert list(both["run"].unique()) == ["row_2", "row_1"] and len(both) == 2 * len(t)


def test_a_run_writes_traits_from_its_plots_and_a_plot_id_stays_text(tmp_path):
    coco = write_input_folder(tmp_path / "in")
    (tmp_path / "in" / "plots.csv").write_text("plot_id,start_m,end_m\n007,-1,0.1\n008,0.1,1\n")
    out = tmp_path / "out"
    r = invoke("width", tmp_path / "in", "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0, r.output
    t = read_traits(out / "traits.csv")
    plots = pd.read_csv(out / "plots.csv", dtype={"plot_id": str})
    assert list(t["plot_id"].unique()) == ["007", "008"]
    for pl in plots.itertuples(index=False):
        got = t[t["plot_id"] == pl.plot_id].set_index("trait")["value"]
        for trait in PLOT_TRAITS:
            want = pl.end_m - pl.start_m if trait == "plot_length_m" else getattr(pl, trait)
            assert (math.isnan(got[trait]) and math.isnan(want)) or got[trait] == pytest.approx(want, rel=1e-5)
    # by construction: two stalks, one at 0.0 m and one at 0.15 m along the row, both 20 mm thick
    w = t.set_index(["plot_id", "trait"])["value"]
    assert w[("007", "stalks")] == 1 and w[("008", "stalks")] == 1
    assert w[("007", "width_mm_median")] == pytest.approx(20.0, abs=1.0)
    assert w[("008", "width_mm_median")] == pytest.approx(20.0, abs=1.0)
    # without positions there are no plots, and an earlier run's traits go with them
    (tmp_path / "in" / "frames.csv").unlink()
    (tmp_path / "in" / "plots.csv").unlink()
    assert invoke("width", tmp_path / "in", "-d", coco, "-o", out, "-q").exit_code == 0
    assert not (out / "traits.csv").exists() and not (out / "plots.csv").exists()


def test_a_batch_gathers_its_rows_traits_in_one_table_with_their_provenance(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)          # a cron job's relative paths: batch.json records absolute ones
    drive, out = Path("drive"), Path("out")
    coco = write_input_folder(drive / "row_a")
    write_input_folder(drive / "row_b")
    # frames a metre apart: three stalks, none seen twice (one boxes file fits both rows' images)
    (drive / "row_b" / "frames.csv").write_text("frame,position_m\nf0,0\nf1,1\nf2,2\n")
    (drive / "row_c" / "left").mkdir(parents=True)                     # no images yet
    r = invoke("width", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1, r.output
    assert f"wrote {out / 'traits.csv'}" in r.output
    t = pd.read_csv(out / "traits.csv", dtype={"run": str, "plot_id": str})
    assert list(t.columns) == ["run", "plot_id", "trait", "value", "unit"]
    assert list(t["run"].unique()) == ["row_a", "row_b"]
    stalks = t[t["trait"] == "stalks"].set_index("run")["value"]
    assert stalks["row_a"] == 2 and stalks["row_b"] == 3
    widths = t[t["trait"] == "width_mm_median"]
    assert (widths["unit"] == "mm").all() and widths["value"].to_numpy() == pytest.approx(20.0, abs=1.0)
    # each run's rows are that run's own traits.csv
    for run in ("row_a", "row_b"):
        own = read_traits(out / run / "traits.csv")
        assert own["value"].tolist() == pytest.approx(t.loc[t["run"] == run, "value"].tolist())
    prov = json.loads((out / "batch.json").read_text())
    runs = {e["out"]: e for e in prov["inputs"]["runs"]}
    assert set(runs) == {"row_a", "row_b", "row_c"}
    assert prov["config"] == {"batch_of": "folders", "pipeline": "width", "input": str(tmp_path / "drive")}
    assert not runs["row_c"]["ran"] and "no stereo pairs found" in runs["row_c"]["problem"]
    # the file at fault is named absolutely, though the command named the drive relatively
    assert runs["row_c"]["problem"].startswith(f"{tmp_path / 'drive' / 'row_c'}: ")
    assert pd.read_csv(out / "failures.csv")["problem"].iloc[0].startswith(f"{tmp_path / 'drive' / 'row_c'}: ")
    stages = {k: v for st in runs["row_a"]["stages"] for k, v in st.items()}
    assert stages["width"]["height_cm"] == 30.48 and runs["row_a"]["created_utc"]
    assert runs["row_b"]["run_json_sha256"] == sha256_file(out / "row_b" / "run.json")
    assert runs["row_b"]["run_json"] == str(tmp_path / "out" / "row_b" / "run.json")
    assert runs["row_b"]["calibration_sha256"] == sha256_file(drive / "row_b" / "calibration" / "calib.yaml")
    assert runs["row_a"]["source"] == str(tmp_path / "drive" / "row_a") and prov["phenocli_version"]
    # the row arrives: it joins the table; the others are not redone
    shutil.rmtree(drive / "row_c")
    write_input_folder(drive / "row_c")
    r = invoke("width", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0 and r.output.count("0 frame(s) processed, 3 already done") == 2, r.output
    t = pd.read_csv(out / "traits.csv", dtype={"run": str})
    assert list(t["run"].unique()) == ["row_a", "row_b", "row_c"]
    for name in ("traits.csv", "batch.json"):
        assert f"wrote {out / name}" in r.output
    # a row that runs but has no positions, while the others have: its frames.csv was forgotten,
    # and its row would be missing from the table unnoticed, so it is recorded
    (drive / "row_c" / "frames.csv").unlink()
    dry = invoke("width", drive, "-d", coco, "-o", out, "-q", "--dry-run")
    assert dry.exit_code == 1 and f"{drive / 'row_c'}: no frames.csv, so no traits" in dry.output, dry.output
    r = invoke("width", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1, r.output
    fail = pd.read_csv(out / "failures.csv")
    assert fail["source"].tolist() == [str(tmp_path / "drive" / "row_c")]
    assert (f"no traits: no positions along the row ({tmp_path / 'drive' / 'row_c' / 'frames.csv'} is missing"
            in fail.loc[0, "problem"])
    assert list(pd.read_csv(out / "traits.csv", dtype={"run": str})["run"].unique()) == ["row_a", "row_b"]
    # rows measured for widths alone, none with positions: said, not held against the night
    for row in ("row_a", "row_b"):
        (drive / row / "frames.csv").unlink()
    assert invoke("width", drive, "-d", coco, "-o", out, "-q", "--dry-run").exit_code == 0
    r = invoke("width", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0 and "no run gave traits" in r.output, r.output
    assert not (out / "traits.csv").exists() and not (out / "failures.csv").exists()
    # a batch that measures no traits leaves no table from before
    r = invoke("run", "detect", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0, r.output
    assert not (out / "traits.csv").exists() and not (out / "row_a" / "traits.csv").exists()


def test_a_batch_refuses_an_out_whose_traits_or_batch_json_it_did_not_write(tmp_path):
    drive = tmp_path / "drive"
    coco = write_input_folder(drive / "row_a")
    other = tmp_path / "other"
    other.mkdir()
    (other / "traits.csv").write_text("sample,trait,value,label\n")    # PlantCV's, say
    r = invoke("width", drive, "-d", coco, "-o", other, "-q")
    assert r.exit_code == 2 and "traits.csv: is not the traits.csv of a batch" in r.output, r.output
    (other / "traits.csv").unlink()
    (other / "batch.json").write_text("{}")
    r = invoke("width", drive, "-d", coco, "-o", other, "-q")
    assert r.exit_code == 2 and "batch.json: was not written by a phenocli batch" in r.output, r.output
    assert (other / "batch.json").read_text() == "{}" and not (other / "row_a").exists()


def test_a_batch_that_starts_removes_the_last_ones_table_so_a_stopped_one_leaves_none(tmp_path):
    from phenocli.batch import begin_batch, is_batch_out
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 0
    assert (out / "traits.csv").is_file() and (out / "batch.json").is_file()
    (drive / "row_b" / "left").mkdir(parents=True)
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 1
    assert (out / "failures.csv").is_file()
    begin_batch(out, "folders")          # what a batch does before its first run
    assert is_batch_out(out)
    assert not any((out / n).exists() for n in ("traits.csv", "batch.json", "failures.csv"))
