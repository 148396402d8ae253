"""Pipeline files: shipped ones load, every problem is reported at once, overrides apply."""

import pytest

from phenocli.errors import PhenoError
from phenocli.pipeline import STAGES, load_pipeline, parse_override, pipeline_from_dict, template_text


@pytest.mark.parametrize("name", ["width", "count", "disparity"])
def test_shipped_pipelines_load(name):
    p = load_pipeline(name)
    assert p.name == name
    assert [n for n, _ in p.stages][0] == "disparity"


def test_template_lists_every_parameter_as_the_width_pipeline_runs_and_is_itself_valid(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text(template_text())
    p = load_pipeline(path)
    assert [n for n, _ in p.stages] == list(STAGES)
    shipped = dict(load_pipeline("width").stages)
    for name, params in p.stages:
        assert params == shipped[name] and set(params) == set(STAGES[name].defaults)
    assert p.params("width")["min_score"] == 0.95 != STAGES["width"].defaults["min_score"]   # the score gate
    text = template_text()
    assert "# smallest disparity searched" in text
    seg = text[text.index("- segment:"):text.index("- width:")]
    assert "segmenter weights file" in seg and "detector weights" not in seg   # each stage's own comments
    # a comment continued on the next source line comes whole, not cut mid-sentence
    p2 = next(line for line in text.splitlines() if line.strip().startswith("p2:"))
    assert p2.endswith("(OpenCV-sample 8/32; higher smooths more but also rounds off stalk edges)")


def test_all_errors_reported_at_once():
    doc = {"stages": [{"disparty": {}}, {"width": {"heigth_cm": 30, "method": "guess", "max_axis_angle_deg": "x"}},
                      {"detect": {"proposals": -3, "threads": -1, "image_size": 8}}, {"segment": {"threads": 1.5}},
                      {"count": {"merge_tol_m": -1, "same_frame_tol_m": -0.01}}], "colour": 1}
    with pytest.raises(PhenoError) as e:
        pipeline_from_dict(doc, "bad.yaml")
    msg = str(e.value)
    for part in ("unknown stage 'disparty' (did you mean 'disparity'?)",
                 "unknown parameter 'heigth_cm' (did you mean 'height_cm'?)",
                 "method must be 'tangent' or 'paper'",
                 "max_axis_angle_deg: must be a number",
                 "merge_tol_m must be > 0",
                 "same_frame_tol_m must be >= 0",
                 "proposals must be a whole number >= 0",
                 "image_size must be 0 (the weights file's own) or a whole number of px in 32..4096",
                 "threads must be a whole number >= 0 (0: one per core)",
                 "unknown top-level key 'colour'"):
        assert part in msg
    assert msg.startswith("bad.yaml: invalid pipeline")
    assert msg.count("threads must be") == 2                   # detect's and segment's
    pipeline_from_dict({"stages": [{"detect": {"threads": 0, "image_size": 480}}, {"segment": {"threads": 2}}]}, "ok.yaml")
    with pytest.raises(PhenoError, match="image_size must be"):
        pipeline_from_dict({"stages": [{"detect": {"image_size": 5000}}]}, "big.yaml")   # training's limit too


def test_overrides_and_stage_order():
    p = load_pipeline("width", [parse_override("width.height_cm=25"), parse_override("width.ground.inlier_m=0.02")])
    assert p.params("width")["height_cm"] == 25
    assert p.params("width")["ground"]["inlier_m"] == 0.02
    with pytest.raises(PhenoError, match="no stage 'count'"):
        load_pipeline("disparity", [parse_override("count.merge_tol_m=0.1")])
    with pytest.raises(PhenoError, match="needs 'width' before it"):
        pipeline_from_dict({"stages": ["count", "width"]}, "x.yaml")
    with pytest.raises(PhenoError, match="needs 'width' before it"):
        pipeline_from_dict({"stages": ["disparity", "count"]}, "x.yaml")
    with pytest.raises(PhenoError, match="'height_cm' is not a group"):
        load_pipeline("width", [parse_override("width.height_cm.x=1")])
    with pytest.raises(PhenoError, match="not valid YAML"):
        parse_override("width.height_cm=[1")
    with pytest.raises(PhenoError, match="STAGE.PARAM=VALUE"):
        parse_override("height_cm=3")


def test_stage_key_changes_with_the_parameters_of_the_stages_it_reads():
    a = load_pipeline("width")
    b = load_pipeline("width", [parse_override("count.merge_tol_m=0.05")])
    c = load_pipeline("width", [parse_override("disparity.block_size=7")])
    d = load_pipeline("width", [parse_override("detect.proposals=300")])
    assert a.stage_key("width") == b.stage_key("width")   # a later stage's change keeps earlier outputs
    assert a.stage_key("count") != b.stage_key("count")
    assert a.stage_key("width") != c.stage_key("width")   # a change to what it reads makes them stale
    assert a.stage_key("count") != c.stage_key("count")
    # the detector and segmenter do not read the disparity: their outputs survive its change
    assert a.stage_key("detect") == c.stage_key("detect") and a.stage_key("segment") == c.stage_key("segment")
    assert a.stage_key("segment") != d.stage_key("segment") and a.stage_key("disparity") == d.stage_key("disparity")
    # boxes made by `phenocli detect` are the width pipeline's boxes: the same key in both
    assert load_pipeline("detect").stage_key("detect") == a.stage_key("detect")
    # a thread count changes the speed, not the boxes: no stage's outputs go stale with it
    t = load_pipeline("width", [parse_override("detect.threads=1"), parse_override("segment.threads=1")])
    assert t.stage_keys({}) == a.stage_keys({}) and t.params("detect")["threads"] == 1


def test_bad_yaml_names_the_line(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("stages:\n  - width: {height_cm: 30\n")
    with pytest.raises(PhenoError, match=r"p.yaml: not valid YAML at line"):
        load_pipeline(p)


def test_a_bad_set_is_blamed_on_the_command_line_not_the_shipped_file():
    with pytest.raises(PhenoError) as exc:
        load_pipeline("width", [parse_override("width.height_cm=abc")])
    assert exc.value.path is None and "invalid --set: width.height_cm: must be a number" in str(exc.value)


def test_exponents_without_a_dot_are_numbers():
    """PyYAML reads YAML 1.1, where 1e-2 is text; a setting takes it as the number it means."""
    p = load_pipeline("width", [parse_override("width.ground.inlier_m=1e-2"), parse_override("disparity.p2=2E2")])
    assert p.params("width")["ground"]["inlier_m"] == 0.01 and p.params("disparity")["p2"] == 200
    assert isinstance(p.params("disparity")["p2"], int)
    with pytest.raises(PhenoError, match="must be a number, not '1e'"):
        load_pipeline("width", [parse_override("width.ground.inlier_m=1e")])


@pytest.mark.parametrize("setting, expected", [
    ("width.ground.inlier_m=-0.01", "ground.inlier_m must be > 0, not -0.01"),
    ("width.ground.inlier_m=.nan", "ground.inlier_m must be a finite number"),
    ("width.ground.max_tilt_deg=200", "ground.max_tilt_deg must be between 0 and 90, not 200"),
    ("width.ground.max_depth_m=-1", "ground.max_depth_m must be > 0"),
    ("width.ground.min_inliers=0", "ground.min_inliers must be a whole number >= 3, not 0"),
    ("width.ground.max_points=2", "ground.max_points must be a whole number >= 3, not 2"),
    ("width.ground.iterations=0", "ground.iterations must be a whole number >= 1"),
    ("width.min_score=.nan", "min_score must be a finite number"),
    ("width.min_score=95", "min_score is a detection score, between 0 and 1, not 95.0"),
    ("count.min_score=-1", "min_score is a detection score, between 0 and 1, not -1"),
    ("width.occlusion_margin_px=-5", "occlusion_margin_px must be >= 0, not -5"),
])
def test_ground_and_width_settings_out_of_range_are_refused(setting, expected):
    with pytest.raises(PhenoError) as exc:
        load_pipeline("width", [parse_override(setting)])
    assert expected in str(exc.value) and "\n" not in str(exc.value)


def test_a_pipeline_files_own_order_is_blamed_on_the_file_with_its_own_indices(tmp_path):
    p = tmp_path / "order.yaml"
    p.write_text("stages:\n  - width: {}\n  - disparity: {}\n")
    with pytest.raises(PhenoError) as e:
        load_pipeline(p)
    assert str(p) in str(e.value) and "--set" not in str(e.value) and "order disparity → width" in str(e.value)
    p.write_text("stages:\n  - disparty: {}\n  - width: {height_cm: -3}\n  - disparity: {block_size: 4}\n")
    with pytest.raises(PhenoError) as e:
        load_pipeline(p)
    msg = str(e.value)
    assert "stages[1].width: height_cm" in msg and "stages[2].disparity:" in msg and "(from --set)" not in msg
