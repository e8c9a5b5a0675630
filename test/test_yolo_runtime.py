"""The onnxruntime YOLO detector's own logic: letterbox, decode, class-aware NMS, scales and tiles,
and the box scoring of `evaluate --boxes`. The shipped model itself: test_yolo_model.py."""

from __future__ import annotations

import numpy as np
import pytest

from grape_yield_ros.core.params import YoloParams
from grape_yield_ros.core.yolo import Detections, YoloDetector, letterbox, nms
from grape_yield_ros.evaluate_boxes import average_precision, match_image


def test_letterbox_square_and_rect():
    img = np.zeros((480, 640, 3), np.uint8)
    out, g, (px, py) = letterbox(img, 640)
    assert out.shape == (640, 640, 3) and g == 1.0 and (px, py) == (0, 80)
    assert out[0, 0].tolist() == [114, 114, 114] and out[100, 0].tolist() == [0, 0, 0]
    out, g, pad = letterbox(img, 640, stride=32)       # a dynamic-input model: no padding needed
    assert out.shape == (480, 640, 3) and pad == (0, 0)
    out, g, (px, py) = letterbox(np.zeros((300, 500, 3), np.uint8), 640, stride=32)
    assert out.shape == (384, 640, 3) and g == pytest.approx(1.28) and (px, py) == (0, 0)


def test_nms_is_class_aware():
    xyxy = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [0, 0, 10, 10], [50, 50, 60, 60]], float)
    score = np.array([0.9, 0.8, 0.7, 0.6])
    cls = np.array([0, 0, 1, 0])
    keep = nms(xyxy, score, cls, 0.5, 100)
    assert sorted(keep.tolist()) == [0, 2, 3]          # box 1 overlaps box 0 (same class); box 2 is a bunch
    assert nms(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int), 0.5, 10).size == 0


class FakeModel(YoloDetector):
    """The detector's decoding, scales and tiles over a fake network: it 'sees' discs of a known
    colour in each tile at any size, and says so as a raw YOLO output (1, 6, A)."""

    def __init__(self, params=None, imgsz=128, berry_px=20.0):
        self.params = params or YoloParams()
        self.imgsz, self.stride, self.dynamic = imgsz, 0, False
        self.names = ("berry", "bunch")
        self.berry_px = berry_px
        self.calls = []

    def run(self, img):
        import cv2

        from grape_yield_ros.core.yolo import letterbox as lb

        self.calls.append(img.shape[:2])
        h, w = img.shape[:2]
        im, g, (px, py) = lb(img, self.imgsz, self.stride)
        mask = (im[:, :, 2] > 200).astype(np.uint8)
        n, lab, stats, cent = cv2.connectedComponentsWithStats(mask)
        rows = []
        for i in range(1, n):
            x, y, bw, bh, _ = stats[i]
            rows.append([x + bw / 2, y + bh / 2, bw, bh, 0.9, 0.0])
        rows.append([self.imgsz / 2, self.imgsz / 2, self.imgsz, self.imgsz, 0.0, 0.8])   # a whole-tile "bunch"
        out = np.array(rows, np.float32).T
        return self._decode(out, g, px, py, w, h)


def _discs(shape, centres, r):
    import cv2

    img = np.zeros(shape + (3,), np.uint8)
    for c in centres:
        cv2.circle(img, (int(c[0]), int(c[1])), int(r), (0, 0, 255), -1)
    return img


def test_decode_maps_boxes_back_to_the_image():
    det = FakeModel(imgsz=128)
    img = _discs((200, 400), [(100, 100)], 10)          # 400 wide -> gain 0.32, padded in y
    d = det.run(img).of_class("berry")
    assert len(d) == 1
    np.testing.assert_allclose(d.centres[0], [100, 100], atol=2.5)
    np.testing.assert_allclose(d.sizes[0], [21, 21], atol=4)


def test_pyramid_scales():
    det = FakeModel(imgsz=640, berry_px=32.0)
    assert det.pyramid_scales(640, 640) == [1.0]
    assert det.pyramid_scales(4032, 3024) == [1.0, 0.5, 0.25, 0.125]      # native down to one tile
    # a 12 MP phone frame whose smallest berry is 100 px: 0.6 x 32 px needs 1/4 at the finest
    assert det.pyramid_scales(4032, 3024, 100.0) == [0.25, 0.125]
    # a Kinect frame with 12 px berries: enlarged, at most yolo.max_upscale = 2
    assert det.pyramid_scales(1280, 720, 12.0) == [2.0, 1.0, 0.5]


def test_pyramid_tiles_find_small_and_large_berries_once():
    det = FakeModel(YoloParams(tile_overlap=0.25), imgsz=128, berry_px=20.0)
    rng = np.random.default_rng(0)
    small = [(x, y) for x in range(40, 1000, 80) for y in range(40, 700, 80)]
    img = _discs((720, 1040), small, 10)                # 20 px berries: the native scale sees them
    d = det.detect_pyramid(img)
    b = d.of_class("berry")
    assert len(b) == len(small)                        # each once, none lost at tile edges
    got = b.centres[np.lexsort((b.centres[:, 1], b.centres[:, 0]))]
    np.testing.assert_allclose(got, np.array(sorted(small)), atol=2.5)
    assert len(d.of_class("bunch")) >= 1               # bunches from the coarsest scale
    # 80 px berries are found at 1/4, where they are 20 px
    big = [(200 + 300 * i, 300 + rng.integers(-20, 20)) for i in range(3)]
    b = det.detect_pyramid(_discs((720, 1040), big, 40)).of_class("berry")
    assert len(b) == 3
    np.testing.assert_allclose(np.sort(b.sizes[:, 0]), [81] * 3, atol=6)


def test_detections_helpers():
    d = Detections(np.array([[0, 0, 10, 20], [5, 5, 7, 9]], float), np.array([0.9, 0.5]), np.array([0, 1]),
                   ("berry", "bunch"))
    np.testing.assert_allclose(d.centres, [[5, 10], [6, 7]])
    assert len(d.of_class("bunch")) == 1 and len(d.of_class("leaf")) == 0
    assert len(Detections.concat([d, Detections.empty(d.names)], d.names)) == 2


def test_box_matching_and_average_precision():
    truth = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], float)
    det = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 0, 30, 10], [50, 50, 60, 60]], float)
    score = np.array([0.9, 0.8, 0.7, 0.6])
    tp = match_image(det, score, truth, 0.5)
    assert tp.tolist() == [True, False, True, False]   # the second box on berry 0 is a false positive
    # ranked TP, FP, TP, FP over 2 truths: AP = 0.5 * 1 + 0.5 * 2/3
    assert average_precision(tp, score, 2) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision(np.array([True, True]), np.array([0.9, 0.8]), 2) == pytest.approx(1.0)
    assert np.isnan(average_precision(tp, score, 0))
