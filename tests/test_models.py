"""The learned models: EfficientNet-Lite0 with its ImageNet weights, the detector, the segmenter, weights files.

Kept small for CPU: tiny images, a few training steps, no downloads.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from phenocli.errors import PhenoError
from phenocli.models import (
    DETECTOR_DEFAULTS,
    FEATURE_CHANNELS,
    SEGMENTER_DEFAULTS,
    EfficientNetLite0,
    build_detector,
    build_segmenter,
    detect,
    imagenet_weights_path,
    load_imagenet,
    load_weights,
    normalise,
    save_weights,
    segment,
    sha256_file,
)
from phenocli.models.backbone import Conv2dSame, build_backbone
from phenocli.models.detector import rotate_cw, unrotate_boxes
from phenocli.models.weights import state_checksum


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: on a shared, busy CPU, 2+ OpenMP threads wait on each other up to 20x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# a small detector: the architecture (and so the weights) of the default one, tiny images and proposal counts
TINY_DET = {"min_size": 96, "max_size": 128, "rpn_pre_nms_top_n_train": 200, "rpn_post_nms_top_n_train": 100,
            "rpn_pre_nms_top_n_test": 200, "rpn_post_nms_top_n_test": 100}


# ---------------------------------------------------------------- backbone


@pytest.mark.parametrize("n, k, s, expect", [
    (224, 3, 2, (0, 1)), (225, 3, 2, (1, 1)), (112, 5, 2, (1, 2)), (113, 5, 2, (2, 2)), (1, 3, 2, (1, 1)),
])
def test_same_padding_is_tensorflow_same(n, k, s, expect):
    assert Conv2dSame.same_pad(n, k, s) == expect
    conv = Conv2dSame(1, 1, k, stride=s)
    assert conv(torch.zeros(1, 1, n, n + 1)).shape[-2:] == (-(-n // s), -(-(n + 1) // s))


def test_feature_maps_strides_and_channels():
    model = build_backbone(pretrained=False).eval()
    with torch.no_grad():
        feats = model.forward_features(torch.zeros(1, 3, 96, 130))
    assert list(feats) == ["0", "1", "2"]
    assert [f.shape[1] for f in feats.values()] == list(FEATURE_CHANNELS)
    assert [tuple(f.shape[-2:]) for f in feats.values()] == [(12, 17), (6, 9), (3, 5)]


def _imagenet_input(img: np.ndarray) -> torch.Tensor:
    """Resize the short side to 256 (antialiased), centre-crop 224, normalise."""
    t = torch.from_numpy(img).permute(2, 0, 1)[None].float()
    h, w = t.shape[-2:]
    s = 256 / min(h, w)
    t = F.interpolate(t, size=(round(h * s), round(w * s)), mode="bilinear", align_corners=False, antialias=True)
    h, w = t.shape[-2:]
    t = t[..., (h - 224) // 2:(h - 224) // 2 + 224, (w - 224) // 2:(w - 224) // 2 + 224]
    return normalise(t.clamp(0, 255))


def _classifies_photos(model: EfficientNetLite0, photos: dict) -> bool:
    """Chelsea is an Egyptian cat (285) in the top 2, the coffee an espresso or cup (967/968) in the top 5."""
    with torch.no_grad():
        cat = model(photos["chelsea"])[0].topk(2).indices.tolist()
        coffee = model(photos["coffee"])[0].topk(5).indices.tolist()
    return 285 in cat and bool({967, 968} & set(coffee))


def test_imagenet_weights_classify_real_photographs():
    skdata = pytest.importorskip("skimage.data")
    photos = {"chelsea": _imagenet_input(skdata.chelsea()), "coffee": _imagenet_input(skdata.coffee())}
    assert imagenet_weights_path().is_file()
    model = EfficientNetLite0(classifier=True)
    load_imagenet(model)
    assert _classifies_photos(model.eval(), photos)
    torch.manual_seed(0)
    assert not _classifies_photos(EfficientNetLite0(classifier=True).eval(), photos)   # the test can fail


def test_imagenet_load_is_strict():
    model = EfficientNetLite0(classifier=True)
    model._fc = torch.nn.Linear(1280, 10)
    with pytest.raises(RuntimeError, match="shape mismatch"):
        load_imagenet(model)
    model = EfficientNetLite0(classifier=True)
    model._blocks.append(torch.nn.Conv2d(320, 320, 1))
    with pytest.raises(RuntimeError, match="missing"):
        load_imagenet(model)
    load_imagenet(EfficientNetLite0(classifier=False))   # only the head and classifier may go unused


def test_frozen_batchnorm_stays_in_eval_mode():
    model = build_backbone(pretrained=False, frozen_bn=True).train()
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bns and not any(m.training for m in bns)
    assert not any(p.requires_grad for m in bns for p in m.parameters())
    det = build_detector(TINY_DET, pretrained_backbone=False).train()
    assert not any(m.training for m in det.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert det.roi_heads.training


def test_folded_batchnorm_computes_the_same_function():
    from phenocli.models.backbone import fold_batchnorm
    torch.manual_seed(1)
    model = build_backbone(pretrained=True, frozen_bn=True).eval()
    for m in model.modules():          # statistics far from 0 / 1, so a wrong fold shows
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.3, 0.3)
    x = normalise(torch.randint(0, 256, (1, 3, 96, 70)).float())
    with torch.no_grad():
        before = model.forward_levels(x)
        assert fold_batchnorm(model) == 1 + 16 * 2 + 15      # stem, every depthwise and project, 15 expands
        after = model.forward_levels(x)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    assert fold_batchnorm(model) == 0                          # folding twice changes nothing
    for s, a in before.items():
        assert torch.allclose(after[s], a, rtol=1e-4, atol=1e-4 * float(a.abs().max())), s


# ---------------------------------------------------------------- detector


def test_detector_defaults_and_transform():
    assert DETECTOR_DEFAULTS["box_nms_thresh"] == 0.2
    model = build_detector(pretrained_backbone=False)
    assert model.transform.min_size == (480,) and model.transform.max_size == 640
    x = torch.tensor([0.0, 127 / 255, 1.0]).view(3, 1, 1).expand(3, 4, 4)
    normed = model.transform.normalize(x)
    assert torch.allclose(normed[:, 0, 0], (torch.tensor([0.0, 127.0, 255.0]) - 127) / 128, atol=1e-6)
    with pytest.raises(ValueError, match="unknown detector setting"):
        build_detector({"nms": 0.3}, pretrained_backbone=False)


def test_box_head_sample_thresholds():
    # proposals at IoU 0.3, 0.55 and 0.7 with one true box 10 px wide and 100 px tall
    gt = [torch.tensor([[0.0, 0.0, 10.0, 100.0]])]
    proposals = [torch.tensor([[0.0, 0.0, 10.0, 30.0], [0.0, 0.0, 10.0, 55.0], [0.0, 0.0, 10.0, 70.0]])]
    labels = [torch.tensor([1])]
    _, default = build_detector(pretrained_backbone=False).roi_heads.assign_targets_to_proposals(proposals, gt, labels)
    assert default[0].tolist() == [0, 1, 1]                     # background below 0.5, stalk from 0.5
    strict = build_detector({"box_fg_iou_thresh": 0.6}, pretrained_backbone=False)
    _, got = strict.roi_heads.assign_targets_to_proposals(proposals, gt, labels)
    assert got[0].tolist() == [0, -1, 1]                        # 0.55 lies between bg 0.5 and fg 0.6: not sampled
    with pytest.raises(ValueError, match="must satisfy 0 < bg <= fg <= 1"):
        build_detector({"box_fg_iou_thresh": 0.4}, pretrained_backbone=False)


def test_fg_margin_makes_a_box_across_two_stalks_background():
    # two side-by-side stalk boxes 6 px apart (IoU 0.54); proposals on each, one midway, one elsewhere
    gt = [torch.tensor([[0.0, 0.0, 20.0, 100.0], [6.0, 0.0, 26.0, 100.0]])]
    proposals = [torch.tensor([[0.0, 0.0, 20.0, 100.0], [3.0, 0.0, 23.0, 100.0], [6.0, 0.0, 26.0, 100.0],
                               [40.0, 0.0, 60.0, 100.0]])]
    labels = [torch.tensor([1, 2])]
    lean = {"lean_classes": True}
    _, plain = build_detector(lean, pretrained_backbone=False).roi_heads.assign_targets_to_proposals(proposals, gt, labels)
    assert plain[0].tolist() == [1, 1, 2, 0]                    # the midway box (IoU 0.74 with both) is a stalk
    model = build_detector({**lean, "box_fg_margin": 0.1, "cascade_fg_iou": [0.6]}, pretrained_backbone=False)
    _, got = model.roi_heads.assign_targets_to_proposals(proposals, gt, labels)
    assert got[0].tolist() == [1, 0, 2, 0]                      # ... and background with the margin
    one = [torch.tensor([[0.0, 0.0, 20.0, 100.0]])]             # a lone stalk: nothing changes
    _, alone = model.roi_heads.assign_targets_to_proposals(proposals, one, [torch.tensor([1])])
    assert alone[0].tolist() == [1, 1, 1, 0]
    with pytest.raises(ValueError, match="box_fg_margin needs lean_classes"):
        build_detector({"box_fg_margin": 0.1}, pretrained_backbone=False)


def test_fpn_strides_add_a_finer_level_and_bad_ones_are_refused():
    default = build_detector(pretrained_backbone=False)
    fine = build_detector({"fpn_strides": [4, 8, 16, 32], "anchor_sizes": [[16], [32], [64], [128], [256]]},
                          pretrained_backbone=False)
    # the default keeps the shipped weights' layout: three lateral convs on the 40/112/320-channel maps
    assert [m[0].in_channels for m in default.backbone.fpn.inner_blocks] == [40, 112, 320]
    assert [m[0].in_channels for m in fine.backbone.fpn.inner_blocks] == [24, 40, 112, 320]
    feats = fine.backbone(torch.zeros(1, 3, 96, 128))
    assert [tuple(v.shape[-2:]) for v in feats.values()] == [(24, 32), (12, 16), (6, 8), (3, 4), (2, 2)]
    assert fine.roi_heads.box_roi_pool.featmap_names == ["0", "1", "2", "3"]
    with pytest.raises(ValueError, match="anchor_sizes needs one entry per FPN level \\(5\\)"):
        build_detector({"fpn_strides": [4, 8, 16, 32]}, pretrained_backbone=False)
    for bad in ([8, 4, 16], [2, 8], [8, 12], []):
        with pytest.raises(ValueError, match="fpn_strides must be increasing"):
            build_detector({"fpn_strides": bad}, pretrained_backbone=False)


def test_detect_runs_and_boxes_are_in_image_pixels():
    torch.manual_seed(0)
    model = build_detector({**TINY_DET, "box_score_thresh": 0.0}, pretrained_backbone=False)
    img = np.random.default_rng(0).integers(0, 255, (96, 130, 3), dtype=np.uint8)
    for rot in (False, True):
        boxes = detect(model, img, rotate90=rot)
        assert boxes and len(boxes) <= DETECTOR_DEFAULTS["box_detections_per_img"]
        arr = np.array(boxes)
        assert arr.shape[1] == 5 and np.all(np.diff(arr[:, 4]) <= 0)
        assert arr[:, [0, 2]].min() >= 0 and arr[:, [0, 2]].max() <= 130
        assert arr[:, [1, 3]].min() >= 0 and arr[:, [1, 3]].max() <= 96


def test_proposals_cap_what_the_rpn_passes_on_and_the_setting_comes_back():
    from phenocli.models.detector import proposals_limited
    torch.manual_seed(0)
    model = build_detector({**TINY_DET, "box_score_thresh": 0.0}, pretrained_backbone=False).eval()
    passed = []
    hook = model.rpn.register_forward_hook(lambda m, i, out: passed.append(len(out[0][0])))
    img = np.random.default_rng(0).integers(0, 255, (96, 130, 3), dtype=np.uint8)
    detect(model, img, proposals=7)
    detect(model, img)
    hook.remove()
    assert passed[0] == 7 and passed[1] > 7          # the weights' own 100 (fewer only after the RPN's NMS)
    assert model.rpn._post_nms_top_n["testing"] == 100
    with pytest.raises(RuntimeError), proposals_limited(model, 3):
        assert model.rpn._post_nms_top_n["testing"] == 3
        raise RuntimeError("inside")
    assert model.rpn._post_nms_top_n["testing"] == 100


def test_image_size_resizes_inside_and_the_sizes_come_back():
    from phenocli.models.detector import resized_input
    torch.manual_seed(0)
    model = build_detector({**TINY_DET, "box_score_thresh": 0.0}, pretrained_backbone=False).eval()
    seen = []
    hook = model.backbone.register_forward_hook(lambda m, i, out: seen.append(tuple(i[0].shape[-2:])))
    img = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    boxes = detect(model, img, image_size=48)
    detect(model, img)
    hook.remove()
    # 96x128 resized to shorter side 48 is 48x64 (padded to the FPN's stride 32: 64x64); at the
    # weights' own 96 it stays 96x128
    assert seen == [(64, 64), (96, 128)]
    assert np.asarray([b[:4] for b in boxes]).max(initial=0) <= 128    # boxes in the image's own pixels
    assert model.transform.min_size == (96,) and model.transform.max_size == 128
    with pytest.raises(RuntimeError), resized_input(model, 72):
        assert model.transform.min_size == (72,) and model.transform.max_size == 96   # the cap scales too
        raise RuntimeError("inside")
    assert model.transform.min_size == (96,) and model.transform.max_size == 128


def _bright_box(t: torch.Tensor) -> list[float]:
    """Edge-coordinate box (x1, y1, x2, y2) of the pixels brighter than 0.5 in a 3×H×W tensor."""
    ys, xs = torch.nonzero(t[0] > 0.5, as_tuple=True)
    return [xs.min().item(), ys.min().item(), xs.max().item() + 1.0, ys.max().item() + 1.0]


class _BrightBoxModel(torch.nn.Module):
    """A stand-in detector: one box around the bright pixels of the image it is given."""

    def __init__(self):
        super().__init__()
        self.p = torch.nn.Parameter(torch.zeros(1))
        self.seen = []

    def forward(self, images):
        self.seen.append(tuple(images[0].shape))
        return [{"boxes": torch.tensor([_bright_box(images[0])]), "scores": torch.tensor([0.9]),
                 "labels": torch.tensor([1])}]


def test_rotate90_maps_boxes_back_exactly():
    h, w = 50, 80
    img = np.zeros((h, w, 3), dtype=np.uint8)
    x1, y1, x2, y2 = 11, 3, 17, 42             # pixels 11..16 × 3..41
    img[y1:y2, x1:x2] = 255
    rot = rotate_cw(img)
    assert rot.shape == (w, h, 3)
    assert rot[x1, h - 1 - y1].all() and rot[x2 - 1, h - y2].all()   # pixel (x, y) -> (H-1-y, x)
    found = _bright_box(torch.from_numpy(rot).permute(2, 0, 1).float() / 255)
    assert unrotate_boxes(np.array([found + [0.7]]), h).tolist() == [[x1, y1, x2, y2, 0.7]]
    model = _BrightBoxModel()
    assert detect(model, img, rotate90=True) == [(x1, y1, x2, y2, pytest.approx(0.9))]
    assert detect(model, img, rotate90=False) == [(x1, y1, x2, y2, pytest.approx(0.9))]
    assert model.seen == [(3, w, h), (3, h, w)]
    assert unrotate_boxes(np.zeros((0, 5)), h).shape == (0, 5)


def test_detector_training_step_overfits_one_example():
    torch.manual_seed(0)
    model = build_detector(TINY_DET, pretrained_backbone=True).train()
    img = torch.full((3, 96, 128), 0.3)
    img[:, 10:90, 50:62] = 0.9                                  # one tall thin "stalk"
    target = [{"boxes": torch.tensor([[50.0, 10.0, 62.0, 90.0]]), "labels": torch.tensor([1])}]
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.01, momentum=0.9)
    losses = []
    for _ in range(5):
        parts = model([img], target)
        loss = sum(parts.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.75 * losses[0], losses


# ---------------------------------------------------------------- segmenter


@pytest.mark.parametrize("shape", [(37, 211), (300, 45), (1, 1)])
def test_segmenter_output_matches_any_input_size(shape):
    model = build_segmenter(pretrained_backbone=False).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, *shape))
    assert out.shape == (2, 1, *shape)
    mask = segment(model, np.zeros((*shape, 3), dtype=np.uint8))
    assert mask.shape == shape and mask.dtype == bool


def test_segmenter_trains_and_bad_config_is_refused():
    torch.manual_seed(0)
    model = build_segmenter(pretrained_backbone=True).train()
    x = torch.full((1, 3, 70, 20), 0.3)
    x[..., 7:13] = 0.9
    y = torch.zeros(1, 1, 70, 20)
    y[..., 7:13] = 1.0
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    losses = []
    for _ in range(5):
        loss = F.binary_cross_entropy_with_logits(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(np.isfinite(losses)) and losses[-1] < losses[0], losses
    assert segment(model, np.zeros((0, 5, 3), dtype=np.uint8)).shape == (0, 5)
    with pytest.raises(ValueError, match="decoder_channels"):
        build_segmenter({"decoder_strides": [32, 16]}, pretrained_backbone=False)
    with pytest.raises(ValueError, match="unknown segmenter setting"):
        build_segmenter({"width": 3}, pretrained_backbone=False)


# ---------------------------------------------------------------- weights files


def _head_outputs(model, x: torch.Tensor, proposals: torch.Tensor):
    """RPN objectness on every anchor, box logits and decoded boxes for fixed proposals: no NMS, no threshold."""
    with torch.no_grad():
        images, _ = model.transform([x])
        feats = model.backbone(images.tensors)
        objectness, _ = model.rpn.head(list(feats.values()))
        pooled = model.roi_heads.box_roi_pool(feats, [proposals], images.image_sizes)
        logits, regression = model.roi_heads.box_predictor(model.roi_heads.box_head(pooled))
        boxes = model.roi_heads.box_coder.decode(regression, [proposals])
    return torch.cat([o.flatten() for o in objectness]), logits, boxes


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("weights")
    det = build_detector(TINY_DET, pretrained_backbone=True).eval()
    seg = build_segmenter(pretrained_backbone=True).eval()
    det_sha = save_weights(d / "det.pt", det, "detector", TINY_DET, {"trained_on": "nothing", "epochs": 0})
    seg_sha = save_weights(d / "seg.pt", seg, "segmenter", None, {})
    return {"dir": d, "det": det, "seg": seg, "det_sha": det_sha, "seg_sha": seg_sha}


def test_weights_round_trip_in_fp16(saved):
    d = saved["dir"]
    assert saved["det_sha"] == sha256_file(d / "det.pt")
    for name in ("det.pt", "seg.pt"):
        assert (d / name).stat().st_size < 20e6
    raw = torch.load(d / "det.pt", weights_only=True)
    assert raw["format"] == "phenocli-weights/1" and raw["kind"] == "detector"
    assert {v.dtype for v in raw["state_dict"].values() if v.is_floating_point()} == {torch.float16}
    assert raw["config"]["min_size"] == 96 and raw["config"]["box_nms_thresh"] == 0.2   # defaults filled in

    det, info = load_weights(d / "det.pt", "detector")
    assert info["meta"] == {"trained_on": "nothing", "epochs": 0} and info["sha256"] == saved["det_sha"]
    assert not det.training and all(v.dtype == torch.float32 for v in det.state_dict().values() if v.is_floating_point())
    torch.manual_seed(1)
    x = torch.rand(3, 96, 128)
    proposals = torch.tensor([[10.0, 5, 30, 90], [50, 0, 62, 96], [0, 0, 128, 96], [80, 20, 120, 60]])
    a, b = _head_outputs(saved["det"], x, proposals), _head_outputs(det, x, proposals)
    # measured: objectness 2e-3, class logits 5e-3, boxes 0.14 px
    assert (a[0] - b[0]).abs().max() < 1e-2
    assert (a[1] - b[1]).abs().max() < 2e-2
    assert (a[2] - b[2]).abs().max() < 0.5

    seg, info = load_weights(d / "seg.pt", "segmenter")
    assert info["config"] == {**SEGMENTER_DEFAULTS}
    xs = torch.rand(1, 3, 70, 25)
    with torch.no_grad():
        assert (saved["seg"](xs) - seg(xs)).abs().max() < 1e-2   # measured 1.4e-3


class _NotPlainData:
    """A class a weights_only load must refuse to unpickle."""


def test_stages_load_folded_models_that_detect_as_the_saved_ones(saved, tmp_path):
    from phenocli.stages.detect import load_model
    model, _ = load_model(str(saved["dir"] / "det.pt"), "detector")
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    plain, _ = load_weights(saved["dir"] / "det.pt", "detector")
    x = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        a, b = plain.eval().backbone(x), model.backbone(x)
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-4 * float(a[k].abs().max())), k
    img = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    detect(model, img)                                           # runs on the folded model
    with pytest.raises(ValueError, match="does not match"):    # a folded model is not a weights file
        save_weights(tmp_path / "folded.pt", model, "detector", TINY_DET, {})

    seg, _ = load_model(str(saved["dir"] / "seg.pt"), "segmenter")
    assert not any(isinstance(m, torch.nn.Conv2d) and m.kernel_size == (1, 1) and m.groups == 1
                   for m in seg.modules())                       # every 1x1 conv is a matrix product now
    plain_seg, _ = load_weights(saved["dir"] / "seg.pt", "segmenter")
    xs = torch.rand(1, 3, 83, 29, generator=torch.Generator().manual_seed(3))   # odd sizes: padding paths
    with torch.no_grad():
        a, b = plain_seg.eval()(xs), seg(xs)
    assert b.shape == a.shape and torch.allclose(a, b, rtol=1e-4, atol=1e-4 * float(a.abs().max()))


@pytest.mark.parametrize("bias", [True, False])
def test_pointwise_linear_is_the_1x1_conv(bias):
    from phenocli.models.inference import PointwiseLinear, pointwise_as_linear
    torch.manual_seed(4)
    conv = torch.nn.Conv2d(24, 40, 1, bias=bias)
    x = torch.randn(2, 24, 13, 7)
    with torch.no_grad():
        want = conv(x)
        pw = PointwiseLinear(conv)
        for inp in (x, x.contiguous(memory_format=torch.channels_last)):
            got = pw(inp)
            assert got.shape == want.shape and torch.allclose(got, want, atol=1e-5)
    # only plain 1x1 stride-1 ungrouped convs are replaced
    net = torch.nn.Sequential(torch.nn.Conv2d(8, 8, 1), torch.nn.Conv2d(8, 8, 3, padding=1),
                              torch.nn.Conv2d(8, 8, 1, stride=2), torch.nn.Conv2d(8, 8, 1, groups=2),
                              torch.nn.Sequential(Conv2dSame(8, 8, 1)))
    assert pointwise_as_linear(net) == 2
    assert [type(m).__name__ for m in net] == ["PointwiseLinear", "Conv2d", "Conv2d", "Conv2d", "Sequential"]
    assert isinstance(net[4][0], PointwiseLinear)


def test_weights_file_errors_name_the_file(saved, tmp_path):
    d = saved["dir"]

    def fails(path, kind, match):
        with pytest.raises(PhenoError, match=match) as e:
            load_weights(path, kind)
        assert e.value.path == path and str(path) in str(e.value)
        assert "\n" not in str(e.value)

    fails(tmp_path / "none.pt", "detector", "not found")
    data = (d / "det.pt").read_bytes()
    for n in (0, 10, len(data) // 2, len(data) - 1):
        (tmp_path / "cut.pt").write_bytes(data[:n])
        fails(tmp_path / "cut.pt", "detector", "truncated or corrupt")
    mid = len(data) // 2                                  # damage inside a tensor: torch does not notice
    (tmp_path / "damaged.pt").write_bytes(data[:mid] + bytes(1000) + data[mid + 1000:])
    fails(tmp_path / "damaged.pt", "detector", "checksum")
    (tmp_path / "junk.pt").write_bytes(b"\x00not a model" * 100)
    fails(tmp_path / "junk.pt", "detector", "cannot read weights file")
    torch.save({"format": "phenocli-weights/1", "kind": "detector", "x": _NotPlainData()}, tmp_path / "code.pt")
    fails(tmp_path / "code.pt", "detector", "refused")     # weights_only: unpickling never runs code
    torch.save({"a": torch.zeros(2)}, tmp_path / "other.pt")
    fails(tmp_path / "other.pt", "detector", "not a phenocli weights file")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    fails(tmp_path / "tensor.pt", "detector", "not a phenocli weights file")
    fails(d / "seg.pt", "detector", "segmenter weights file, not a detector")

    raw = torch.load(d / "det.pt", weights_only=True)
    bad = {**raw, "state_dict": dict(raw["state_dict"])}
    bad["state_dict"].pop(next(iter(bad["state_dict"])))
    torch.save(bad, tmp_path / "edited.pt")
    fails(tmp_path / "edited.pt", "detector", "checksum")
    bad["checksum"] = state_checksum(bad["state_dict"])
    torch.save(bad, tmp_path / "missing_key.pt")
    fails(tmp_path / "missing_key.pt", "detector", "do not match the detector architecture")
    bad = {**raw, "config": {**raw["config"], "representation_size": 128}}
    torch.save(bad, tmp_path / "shape.pt")
    fails(tmp_path / "shape.pt", "detector", "do not match the detector architecture")
    bad = {**raw, "config": {**raw["config"], "bogus": 1}}
    torch.save(bad, tmp_path / "config.pt")
    fails(tmp_path / "config.pt", "detector", "does not build")
    bad = {**raw, "state_dict": None}
    torch.save(bad, tmp_path / "nostate.pt")
    fails(tmp_path / "nostate.pt", "detector", "damaged")


def test_save_weights_refuses_bad_arguments(saved, tmp_path):
    with pytest.raises(ValueError, match="kind"):
        save_weights(tmp_path / "x.pt", saved["seg"], "classifier", None, {})
    with pytest.raises(ValueError, match="plain data"):
        save_weights(tmp_path / "x.pt", saved["seg"], "segmenter", None, {"when": object()})
    with pytest.raises(ValueError, match="does not match"):
        save_weights(tmp_path / "x.pt", saved["det"], "detector", {"representation_size": 128}, {})
    with pytest.raises(ValueError, match="does not match"):
        save_weights(tmp_path / "x.pt", saved["seg"], "detector", None, {})
    assert not (tmp_path / "x.pt").exists()


def test_segment_resizes_snips_as_the_weights_were_trained(tmp_path):
    """A segmenter trained with ``--image-size 48`` sees 48-row snips at run time too (as in its
    validation, engine.predict_snip), and the stage cuts snips with the pad it was trained with."""
    from phenocli.detections import Detection, decode_rle
    from phenocli.stages.segment import DEFAULTS as SEG_DEFAULTS, segment_frame
    from phenocli.training.engine import predict_snip
    torch.manual_seed(5)
    settings = {"snip_height": 48, "snip_max_width": None, "snip_pad": 8, "snip_max_side": 1024}
    save_weights(tmp_path / "s48.pt", build_segmenter(pretrained_backbone=False).eval(), "segmenter", None,
                 {"settings": settings})
    model, _ = load_weights(tmp_path / "s48.pt", "segmenter")
    assert model.snip_size == {"height": 48, "max_width": None, "max_side": 1024, "pad": 8}
    seen = []
    model.register_forward_pre_hook(lambda m, args: seen.append(tuple(args[0].shape[-2:])))
    rng = np.random.default_rng(0)
    snip = rng.integers(0, 256, (200, 30, 3), dtype=np.uint8)
    mask = segment(model, snip, threshold=0.5)
    assert mask.shape == (200, 30) and seen[-1] == (48, 7)          # 30 · 48/200 = 7.2 columns
    # the same pixels as the training's validation marks (it takes RGB; logit > 0 is probability > 0.5)
    with torch.no_grad():
        np.testing.assert_array_equal(mask, predict_snip(model, snip[..., ::-1].copy(), "cpu", 48, None) > 0)
    # the stage pads each box by the weights' 8 px, not a fixed 4
    image = rng.integers(0, 256, (300, 200, 3), dtype=np.uint8)
    det = Detection(0, 50.0, 40.0, 70.0, 240.0, 0.9)
    segment_frame(model, image, [det], dict(SEG_DEFAULTS, keep_existing=False, lean_corridor=False, threads=1))
    assert seen[-1] == (48, round(36 * 48 / 216))
    full = decode_rle(det.rle, 300, 200)
    assert not full[:40].any() and not full[240:].any() and not full[:, :50].any() and not full[:, 70:].any()
    segment_frame(model, image, [det], dict(SEG_DEFAULTS, pad_px=0, keep_existing=False, threads=1))
    assert seen[-1] == (48, round(20 * 48 / 200))                    # a pad set in the pipeline wins
    # weights that record no snip size: each snip at its own size, the longest side capped at 1024
    plain = build_segmenter(pretrained_backbone=False).eval()
    plain.register_forward_pre_hook(lambda m, args: seen.append(tuple(args[0].shape[-2:])))
    assert segment(plain, snip).shape == (200, 30) and seen[-1] == (200, 30)
    assert segment(plain, np.zeros((2048, 20, 3), np.uint8)).shape == (2048, 20) and seen[-1] == (1024, 10)
