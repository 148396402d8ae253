"""Fine-tuning on a few real labelled images beats the untrained model (cherry trunks, real field photos).

Runs only where ../shared/data/trunks/cherry exists. The segmenter is kept to 24 images at 256 px
and ten short epochs (about 15 s on one core), the detector to 32 photos at 256 px and six epochs
(about a minute), so they stay tests, not training runs. Both segmenters start from the same seeded
initialisation, so the margin is the training's and not the luck of a random head: over seeds 0-2
the untrained IoU on the 12 held-out images is 0.11-0.24 and the tuned one 0.62-0.63. The untrained
detector finds no trunk (AP50 0.00 on 13 held-out photos); fine-tuned, 0.38.
"""

from pathlib import Path

import pytest
import torch

EPOCHS_DET = 6       # detector epochs in the test (32 photos at 256 px)
AP_FLOOR = 0.25      # held-out AP50 the fine-tuned detector must reach (measured 0.38; untrained 0.00)
CHERRY = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "trunks" / "cherry"
pytestmark = pytest.mark.skipif(not CHERRY.is_dir(), reason="../shared/data/trunks/cherry is absent")


def subset(tmp_path: Path, names: list[str]) -> Path:
    """A mask-PNG folder of a few cherry images, as links (the data itself stays in shared/)."""
    for sub in ("images", "masks"):
        (tmp_path / sub).mkdir(parents=True)
    for n in names:
        (tmp_path / "images" / f"{n}.jpg").symlink_to(CHERRY / "images" / f"{n}.jpg")
        (tmp_path / "masks" / f"{n}.png").symlink_to(CHERRY / "masks" / f"{n}.png")
    return tmp_path


def test_segmenter_fine_tuned_on_a_few_trunks_beats_the_untrained_one(tmp_path):
    from phenocli.models.segmenter import build_segmenter
    from phenocli.models.weights import load_weights
    from phenocli.training.datasets import cut_snip, find_records
    from phenocli.training.engine import evaluate_segmenter
    from phenocli.training.train import train_segmenter

    torch.set_num_threads(1)
    names = sorted(p.stem for p in (CHERRY / "images").glob("*.jpg"))
    train_dir = subset(tmp_path / "train", names[:24])
    test_dir = subset(tmp_path / "test", names[-12:])
    snips = []
    for rec in find_records(test_dir, colour=(128, 0, 0)).records:
        s = rec.load(masks=True)
        for box, mask in zip(s["boxes"], s["masks"]):
            snips.append(cut_snip(s["image"], box, 4, mask))
    assert snips, "the held-out images have trunks"
    torch.manual_seed(0)   # the same initialisation train_segmenter(seed=0) starts from
    untrained = evaluate_segmenter(build_segmenter(pretrained_backbone=True).eval(), snips, "cpu", height=256)
    out = tmp_path / "seg.pt"
    train_segmenter(train_dir, out, epochs=10, batch_size=2, lr=1e-3, val_fraction=0.2, colour=(128, 0, 0),
                    device="cpu", progress=False, workers=0, image_size=256, seed=0)
    tuned, _ = load_weights(out, "segmenter")
    fine = evaluate_segmenter(tuned.eval(), snips, "cpu", height=256)
    assert fine["iou"] > 0.45, fine
    assert fine["iou"] > untrained["iou"] + 0.2, (untrained, fine)


def test_detector_fine_tuned_on_a_few_trunks_finds_trunks_the_untrained_one_does_not(tmp_path):
    from phenocli.models.detector import build_detector
    from phenocli.models.weights import load_weights
    from phenocli.training.datasets import find_records
    from phenocli.training.engine import evaluate_detector
    from phenocli.training.train import train_detector

    torch.set_num_threads(1)
    names = sorted(p.stem for p in (CHERRY / "images").glob("*.jpg"))
    train_dir = subset(tmp_path / "train", names[::6][:32])
    test_dir = subset(tmp_path / "test", names[3::20])
    # branch lines drawn across a trunk cut its mask into pieces: 15 px makes each photo one trunk again
    held_out = [r.load(masks=False) for r in find_records(test_dir, colour=(128, 0, 0), merge_gap=15).records]
    assert all(len(s["boxes"]) == 1 for s in held_out)
    config = {"min_size": 256, "max_size": 512}
    torch.manual_seed(0)
    untrained = evaluate_detector(build_detector(config, pretrained_backbone=True).eval(), held_out, "cpu")
    out = tmp_path / "det.pt"
    train_detector(train_dir, out, epochs=EPOCHS_DET, batch_size=2, val_fraction=0.1, colour=(128, 0, 0),
                   merge_gap=15, config=config, device="cpu", progress=False, workers=0, seed=0)
    tuned, _ = load_weights(out, "detector")
    fine = evaluate_detector(tuned.eval(), held_out, "cpu")
    assert fine["ap50"] > AP_FLOOR, fine
    assert fine["ap50"] > untrained["ap50"] + 0.2, (untrained, fine)
