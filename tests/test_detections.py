"""Reading detections: COCO polygons and RLE, CSV boxes, and files that name unknown images."""

import json

import numpy as np
import pytest

from phenocli.detections import decode_rle, encode_rle, load_detections
from phenocli.errors import PhenoError


def compress_counts(counts):
    """The COCO reference encoder for RLE strings (pycocotools' rleToString), written out for the test."""
    out = []
    for i, x in enumerate(counts):
        if i > 2:
            x -= counts[i - 2]
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def test_rle_round_trips_compressed_and_not():
    rng = np.random.default_rng(0)
    mask = np.zeros((37, 23), bool)
    mask[5:30, 4:9] = True
    mask[rng.random(mask.shape) < 0.05] = True
    rle = encode_rle(mask)
    assert (decode_rle(rle, 37, 23) == mask).all()
    compressed = {"size": [37, 23], "counts": compress_counts(rle["counts"])}
    assert (decode_rle(compressed, 37, 23) == mask).all()


def write_coco(path, images, anns):
    path.write_text(json.dumps({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "stalk"}]}))


def test_coco_polygons_resolved_by_file_name(tmp_path):
    p = tmp_path / "d.json"
    poly = [10, 10, 20, 10, 20, 60, 10, 60]  # COCO pixel edges: columns 10..19, rows 10..59
    write_coco(p, [{"id": 7, "file_name": "left/frame_0001.png"}, {"id": 8, "file_name": "frame_0002_left.jpg"}],
               [{"id": 1, "image_id": 7, "bbox": [10, 10, 10, 50], "segmentation": [poly], "score": 0.9}])
    dets = load_detections(p, {"frame_0001", "frame_0002"})
    assert dets["frame_0002"] == []
    (d,) = dets["frame_0001"]
    assert (d.x1, d.y1, d.x2, d.y2, d.score) == (10, 10, 20, 60, 0.9)
    m = d.mask(100, 100)
    assert m.sum() == 10 * 50  # as pycocotools rasterises it
    ys, xs = np.nonzero(m)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (10, 19, 10, 59)


def test_polygon_rasterisation_follows_pixel_centres():
    from phenocli.detections import rasterize_polygons
    tri = rasterize_polygons([[0, 0, 8, 0, 0, 8]], 10, 10)  # right triangle, legs 8 px
    # pixel (i, j) is in when its centre (i+.5, j+.5) satisfies x + y < 8: 28 pixels
    assert tri.sum() == sum(1 for i in range(10) for j in range(10) if i + j + 1 < 8)
    square = rasterize_polygons([[2, 2, 8, 2, 8, 8, 2, 8]], 10, 10)  # 6×6 px, edges on pixel boundaries
    assert square.sum() == 36 and square[2:8, 2:8].all()


def test_coco_naming_missing_images_is_one_line_error(tmp_path):
    p = tmp_path / "d.json"
    write_coco(p, [{"id": 1, "file_name": "ghost.png"}], [])
    with pytest.raises(PhenoError) as e:
        load_detections(p, {"frame_0001"})
    assert "ghost" in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)
    p.write_text("{not json")
    with pytest.raises(PhenoError, match="not valid JSON"):
        load_detections(p, {"frame_0001"})


def test_csv_boxes(tmp_path):
    p = tmp_path / "boxes.csv"
    p.write_text("frame,x1,y1,x2,y2,score\nf1,1,2,3,4,0.5\nf1,5,6,7,8,0.7\n")
    dets = load_detections(p, {"f1"})
    assert [(d.x1, d.y2, d.score) for d in dets["f1"]] == [(1, 4, 0.5), (5, 8, 0.7)]
    assert not dets["f1"][0].has_mask
    p.write_text("frame,x1,y1\nf1,1,2\n")
    with pytest.raises(PhenoError, match="missing column"):
        load_detections(p, {"f1"})


def _even_odd(x: float, y: float, pts: np.ndarray) -> bool:
    """Ray casting to +x, one point at a time: the plain definition the rasterizer must match."""
    inside = False
    for (xa, ya), (xb, yb) in zip(pts, np.roll(pts, -1, axis=0)):
        if (ya <= y < yb) or (yb <= y < ya):
            if x < xa + (y - ya) * (xb - xa) / (yb - ya):
                inside = not inside
    return inside


def test_polygons_of_many_vertices_rasterize_as_ray_casting_says():
    from phenocli.detections import rasterize_polygons
    t = np.linspace(0, 2 * np.pi, 301)[:-1]
    wavy = np.stack([50 + (20 + 6 * np.sin(7 * t)) * np.cos(t), 40 + (30 + 6 * np.sin(7 * t)) * np.sin(t)], 1)
    star = np.array([[5, 5], [45, 70], [10, 60], [60, 20], [2, 50]], float)      # self-crossing
    off = np.array([[-30, 70], [30, 66], [35, 95], [-10, 99]], float)           # partly outside the image
    for shape in (wavy, star, off):
        got = rasterize_polygons([shape.ravel().tolist()], 80, 100)
        want = np.array([[_even_odd(i + 0.5, j + 0.5, shape) for i in range(100)] for j in range(80)])
        assert got.sum() > 100 and (got == want).all()


def test_polygons_of_one_object_are_united_as_pycocotools_merges_them():
    from phenocli.detections import rasterize_polygons
    # two 20×35 and 20×30 rectangles overlapping over 10×20 px: 700 + 600 − 200 = 1100 px
    m = rasterize_polygons([[10, 5, 30, 5, 30, 40, 10, 40], [20, 20, 40, 20, 40, 50, 20, 50]], 60, 80)
    assert m.sum() == 1100 and m[25, 25]                    # the overlap is not a hole


def test_csv_as_people_write_it(tmp_path):
    p = tmp_path / "boxes.csv"
    p.write_text("frame, x1, y1, x2, y2, score\nf1, 1, 2, 3, 4, 0.5\n")       # spaces after the commas
    assert [(d.x1, d.y2, d.score) for d in load_detections(p, {"f1"})["f1"]] == [(1, 4, 0.5)]
    p.write_text("frame,x1,y1,x2,y2\nf1,1,2,3,4,\n")                        # a trailing comma
    assert [(d.x1, d.y2) for d in load_detections(p, {"f1"})["f1"]] == [(1, 4)]
    p.write_text("frame,x1,y1,x2,y2,lean\nf1,1,2,3,4,inf\n")
    with pytest.raises(PhenoError, match="lean must be -1, 0 or 1"):
        load_detections(p, {"f1"})


def test_an_image_id_that_is_not_an_id_is_one_line_error(tmp_path):
    p = tmp_path / "d.json"
    write_coco(p, [{"id": 1, "file_name": "f1.png"}], [{"id": 1, "image_id": [1], "bbox": [1, 2, 3, 4]}])
    with pytest.raises(PhenoError, match="refers to image_id"):
        load_detections(p, {"f1"})


def test_area_of_a_compressed_rle_mask(tmp_path):
    from phenocli.detections import Detection, to_annotation
    m = np.zeros((20, 30), bool)
    m[3:9, 4:11] = True
    counts = compress_counts(encode_rle(m)["counts"])
    det = Detection(1, 4, 3, 11, 9, 1.0, rle={"size": [20, 30], "counts": counts})
    assert to_annotation(det, 1, 1)["area"] == 42


def test_a_boxes_csv_as_excel_writes_it_in_europe(tmp_path):
    p = tmp_path / "boxes.csv"
    p.write_text("frame;x1;y1;x2;y2;score\nf1;1,5;2;10;40;0,75\n\nf1;20;2;30;40;\n")
    dets = load_detections(p, {"f1"})["f1"]
    assert [(d.x1, d.y1, d.x2, d.y2, d.score) for d in dets] == [(1.5, 2, 10, 40, 0.75), (20, 2, 30, 40, 1.0)]
    p.write_text("frame,x1,y1,x2,y2\nf1,1,2,10,40\nf1,1,2,10,40,7\n")
    with pytest.raises(PhenoError, match="line 3 \\(frame f1\\) has 6 fields but the header has 5"):
        load_detections(p, {"f1"})
