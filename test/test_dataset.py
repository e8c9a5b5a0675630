"""make-dataset (paper s.4.1): pseudo-labels from depth berries, background copies, splits by bunch."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from grape_yield_ros.cli import main
from grape_yield_ros.errors import GrapeYieldError, ParameterError
from grape_yield_ros.train.dataset import (DatasetOptions, assign_splits, bunch_box, camera_realism, composite,
                                           label_coverage, load_backgrounds, make_dataset, yolo_label_lines)

BAGS = Path(__file__).resolve().parent.parent / "bags"
LAB = BAGS / "note10_lab.mcap"


def _background(path: Path) -> Path:
    rng = np.random.default_rng(0)
    img = (rng.uniform(0, 1, (300, 400, 3)) * np.array([40, 160, 60])).astype(np.uint8)   # leafy green noise
    cv2.imwrite(str(path), img)
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ds")
    bg = _background(tmp / "bg.png")
    # two copies of the lab bag under two names: two "bunches", so that the split has something to do
    a, b = tmp / "bunch_a.mcap", tmp / "bunch_b.mcap"
    for p in (a, b):
        shutil.copyfile(LAB, p)
    shutil.copyfile(BAGS / "note10_lab.truth.json", tmp / "bunch_a.truth.json")
    out = tmp / "yolo"
    report = make_dataset([a, b], [bg], out, options=DatasetOptions(split=(0.5, 0.5, 0.0), min_coverage=0.0))
    return out, report


def test_dataset_layout_labels_and_report(dataset):
    out, report = dataset
    data = (out / "data.yaml").read_text()
    assert "train: images/train" in data and "0: berry" in data and "1: bunch" in data
    # 6 lab frames per bag, each written plainly plus 2 background copies; one bag per split
    assert report["images"] == {"train": 18, "val": 18, "test": 0}
    splits = {b["bunch"]: b["split"] for b in report["bags"]}
    assert sorted(splits.values()) == ["train", "val"]
    for split in ("train", "val"):
        imgs = sorted((out / "images" / split).glob("*.jpg"))
        assert len(imgs) == 18
        assert all(p.stem.startswith(next(k for k, v in splits.items() if v == split)) for p in imgs)
        for p in imgs:
            lines = (out / "labels" / split / f"{p.stem}.txt").read_text().splitlines()
            vals = np.array([list(map(float, ln.split())) for ln in lines])
            assert set(vals[:, 0]) == {0.0, 1.0} and np.sum(vals[:, 0] == 1) == 1   # berries + one bunch box
            assert np.all((vals[:, 1:] >= 0) & (vals[:, 1:] <= 1))
            im = cv2.imread(str(p))
            assert im.shape == (480, 640, 3)
            # berry boxes: a 7 mm berry at ~0.2 m on this 640 px image is about 30 px
            side = np.sqrt(vals[vals[:, 0] == 0, 3] * 640 * vals[vals[:, 0] == 0, 4] * 480)
            assert 15 < np.median(side) < 60
    # scored against the truth of the one bag that has it: the depth stage's labels are precise
    pl = report["pseudo_labels_vs_truth"]
    assert pl["counted"] > 100 and pl["precision"] >= 0.9 and pl["recall"] >= 0.6
    assert json.loads((out / "report.json").read_text())["hash"] == report["hash"]


def test_augmented_copies_keep_the_bunch_and_change_the_background(dataset):
    out, report = dataset
    split = next(b["split"] for b in report["bags"] if b["bunch"] == "bunch_a")
    d = out / "images" / split
    a0 = cv2.imread(str(d / "bunch_a_f0000_a0.jpg")).astype(float)
    a1 = cv2.imread(str(d / "bunch_a_f0000_a1.jpg")).astype(float)
    lab = [ln.split() for ln in (out / "labels" / split / "bunch_a_f0000_a0.txt").read_text().splitlines()]
    assert (out / "labels" / split / "bunch_a_f0000_a1.txt").read_text() == \
        (out / "labels" / split / "bunch_a_f0000_a0.txt").read_text()
    # the image corners (far from the bunch) differ: a new background
    corner = (slice(0, 40), slice(0, 40))
    assert np.abs(a0[corner] - a1[corner]).mean() > 10
    # at the berry centres the pixels agree up to the camera-realism changes (gain, gamma, noise)
    berries = np.array([list(map(float, x[1:3])) for x in lab if x[0] == "0"]) * [640, 480]
    v0 = np.array([a0[int(y), int(x)] for x, y in berries]).mean(axis=1)
    v1 = np.array([a1[int(y), int(x)] for x, y in berries]).mean(axis=1)
    assert np.corrcoef(v0, v1)[0, 1] > 0.5


def test_existing_output_and_bad_background_are_refused(tmp_path, dataset):
    out, _ = dataset
    with pytest.raises(GrapeYieldError, match="not empty"):
        make_dataset([LAB], [_background(tmp_path / "bg.png")], out)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    target = tmp_path / "new"
    with pytest.raises(GrapeYieldError, match="cannot be read"):
        make_dataset([LAB], [bad], target)
    assert not target.exists() and not list(tmp_path.glob(".new.*"))    # nothing half-written


def test_split_by_bunch_fractions():
    names = [f"b{i}" for i in range(10)]
    s = assign_splits(names, (0.6, 0.2, 0.2), seed=1)
    assert sorted(s) == sorted(names)
    assert [list(s.values()).count(k) for k in ("train", "val", "test")] == [6, 2, 2]
    assert assign_splits(names, (0.6, 0.2, 0.2), seed=1) == s
    three = assign_splits(["a", "b", "c"], (0.6, 0.2, 0.2), seed=0)
    assert sorted(three.values()) == ["test", "train", "val"]


def test_bunch_box_labels_and_coverage():
    boxes = np.array([[100.0, 100, 20, 20], [160, 130, 30, 30]])
    bb = bunch_box(boxes, 40, 640, 480)
    np.testing.assert_allclose(bb, [(50 + 215) / 2, (50 + 185) / 2, 165, 135])
    lines = yolo_label_lines(boxes, bb, 640, 480)
    assert len(lines) == 3 and lines[0].startswith("0 ") and lines[2].startswith("1 ")
    assert bunch_box(np.zeros((0, 4)), 40, 640, 480) is None
    # a box running off the image is clipped, one left with no area is dropped
    assert yolo_label_lines(np.array([[-30.0, 10, 20, 20]]), None, 640, 480) == []
    mask = np.zeros((480, 640), np.float32)
    mask[80:150, 80:190] = 1
    full = label_coverage(boxes, mask)
    half = label_coverage(boxes[:1], mask)
    assert 0 < half < full <= 1
    assert np.isnan(label_coverage(boxes, np.zeros_like(mask)))


def test_composite_and_camera_realism():
    rng = np.random.default_rng(3)
    img = np.full((60, 80, 3), 200, np.uint8)
    bg = np.zeros_like(img)
    mask = np.zeros((60, 80), np.float32)
    mask[20:40, 30:50] = 1
    c = composite(img, mask, bg)
    assert c[30, 40].tolist() == [200, 200, 200] and c[5, 5].tolist() == [0, 0, 0]
    grad = np.tile(np.linspace(0, 255, 80, dtype=np.uint8)[None, :, None], (60, 1, 3))
    outs = [camera_realism(grad, rng) for _ in range(6)]
    assert all(o.shape == grad.shape and o.dtype == np.uint8 for o in outs)
    assert all(np.abs(o.astype(float) - grad).mean() > 1 for o in outs)       # each one changed something
    assert len({round(float(o.mean()), 1) for o in outs}) == 6                 # and each differently


def test_make_dataset_command(tmp_path, capsys):
    bg = _background(tmp_path / "bg.png")
    out = tmp_path / "ds"
    rc = main(["make-dataset", str(LAB), "--backgrounds", str(bg), "-o", str(out), "--augment", "0",
               "--realism", "0"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert sum(summary["images"].values()) == 6 and summary["pseudo_labels_vs_truth"]["precision"] > 0.9


def test_real_training_images_join_the_training_split_only(tmp_path):
    real = tmp_path / "real" / "train"
    (real / "images").mkdir(parents=True)
    (real / "labels").mkdir()
    cv2.imwrite(str(real / "images" / "p1.jpg"), np.full((320, 320, 3), 90, np.uint8))
    (real / "labels" / "p1.txt").write_text("0 0.5 0.5 0.1 0.1\n0 0.25 0.25 0.1 0.1\n")
    out = tmp_path / "ds"
    report = make_dataset([LAB], [_background(tmp_path / "bg.png")], out, real_train=[real],
                          options=DatasetOptions(augment_copies=0, realism=0.0, min_coverage=0.0))
    assert report["real_training"]["images"] == 1 and report["images"]["train"] == 7
    lines = (out / "labels" / "train" / "real_real_train_00000.txt").read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == ["0", "0", "1"]       # two berries and the bunch around them
    assert not list((out / "images" / "val").glob("real_*")) and not list((out / "images" / "test").glob("real_*"))


def test_a_labelled_photo_as_background_has_its_labelled_objects_painted_out(tmp_path):
    # a real labelled split used as backgrounds (soil, bark, leaves): its berries must not stay in it,
    # or the detector learns that berries are background
    split = tmp_path / "real" / "train"
    (split / "images").mkdir(parents=True)
    (split / "labels").mkdir()
    rng = np.random.default_rng(1)
    img = (rng.uniform(0, 1, (320, 480, 3)) * np.array([40, 160, 60])).astype(np.uint8)
    berries = [(120, 100), (300, 220), (400, 60)]
    for x, y in berries:
        cv2.circle(img, (x, y), 18, (60, 40, 230), -1)            # red berries on leafy green
    cv2.imwrite(str(split / "images" / "p1.png"), img)
    (split / "labels" / "p1.txt").write_text(
        "".join(f"0 {x / 480:.5f} {y / 320:.5f} {36 / 480:.5f} {36 / 320:.5f}\n" for x, y in berries))
    cv2.imwrite(str(tmp_path / "plain.png"), img)                   # the same photo with no label file
    labelled, plain = load_backgrounds([split / "images", tmp_path / "plain.png"], 480, None)
    red = lambda im: int(np.count_nonzero((im[:, :, 2] > 180) & (im[:, :, 1] < 100)))   # noqa: E731
    assert red(plain) > 0.9 * len(berries) * np.pi * 18 ** 2
    assert red(labelled) == 0
    # what lies outside the boxes is untouched
    far = np.ones(img.shape[:2], bool)
    for x, y in berries:
        far[max(0, y - 30):y + 30, max(0, x - 30):x + 30] = False
    assert np.array_equal(labelled[far], plain[far])


def test_negatives_are_backgrounds_alone_with_empty_labels(tmp_path):
    out = tmp_path / "ds"
    report = make_dataset([LAB], [_background(tmp_path / "bg.png")], out,
                          options=DatasetOptions(augment_copies=1, realism=0.0, min_coverage=0.0, negatives=1.0,
                                                 split=(1.0, 0.0, 0.0)))
    assert report["background_only_images"] == {"train": 6, "val": 0, "test": 0}
    assert report["images"]["train"] == 6 * 2 + 6
    negs = sorted((out / "images" / "train").glob("*_neg.jpg"))
    assert len(negs) == 6
    for p in negs:
        assert (out / "labels" / "train" / f"{p.stem}.txt").read_text() == ""
        im = cv2.imread(str(p))
        assert im.shape[:2] == cv2.imread(str(negs[0])).shape[:2] and im[:, :, 1].mean() > im[:, :, 2].mean()
    assert DatasetOptions().negatives == 0.0
    with pytest.raises(ParameterError, match="negatives"):
        DatasetOptions(negatives=1.5)


def test_yolo_training_options_refuse_out_of_range_colour_augmentation():
    from grape_yield_ros.train.yolo import YoloTrainOptions    # no torch needed to build the options

    assert YoloTrainOptions(hsv_h=0.5, bgr=1.0).hsv_h == 0.5
    for bad in ({"hsv_h": 0.6}, {"hsv_s": -0.1}, {"hsv_v": 1.5}, {"bgr": 2.0}):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            YoloTrainOptions(**bad)


def test_labels_from_the_fused_detector(tmp_path):
    """A second round of self-training: the labels of the fused detector (the shipped YOLO joined
    to the depth) for the same frames, scored against the truth as the depth stage's are."""
    bg = _background(tmp_path / "bg.png")
    opts = dict(augment_copies=0, realism=0.0, min_coverage=0.0)
    depth = make_dataset([LAB], [bg], tmp_path / "d", options=DatasetOptions(**opts))
    fused = make_dataset([LAB], [bg], tmp_path / "f", options=DatasetOptions(labels="fused", **opts))
    assert fused["options"]["labels"] == "fused" and depth["options"]["labels"] == "depth"
    d, f = depth["pseudo_labels_vs_truth"], fused["pseudo_labels_vs_truth"]
    assert f["precision"] >= 0.95 and f["recall"] >= 0.6
    assert f["tp"] != d["tp"] or f["fp"] != d["fp"]              # the labels came from another detector
    lines = sorted((tmp_path / "f" / "labels").rglob("*.txt"))
    assert lines and all(ln.split()[0] in ("0", "1") for p in lines for ln in p.read_text().splitlines())
    with pytest.raises(ParameterError, match="labels"):
        DatasetOptions(labels="hand")
