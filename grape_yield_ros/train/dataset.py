"""Unsupervised YOLO dataset from depth berries (paper s.4.1): ``grape-yield make-dataset``.

No hand labels. For each colour/depth pair of a lab (turntable) bag:

1. the depth is cut at ``max_depth_m`` (paper: 300 mm; the bunch hangs at 200 mm) and the
   depth stage (:class:`~grape_yield_ros.core.depth_berries.DepthBerryDetector`, whatever
   ``peaks.method`` the params give) finds the berries; with ``labels`` ``fused``, the fused
   detector does (a YOLO model made before, joined to the same depth: a second round of
   self-training);
2. each kept berry becomes a ``berry`` box centred on its colour-image projection, of side
   ``2 * prior radius * f / z`` (its depth turns the prior radius into pixels; the paper's
   fixed 50 px at 640x480 where the depth is unknown), and one ``bunch`` box holds them all
   with a ``bunch_margin_px`` margin;
3. the image is written at ``image_width`` wide, plus ``augment_copies`` copies in which the
   bunch, cut out by its registered depth mask, lies over a random background image (a
   vine bag's colour frame, or a photo, whose own labelled objects are painted out), with the
   same labels (paper s.4.1.3); with ``negatives`` > 0, some frames also get an image of a
   background alone, with no labels;
4. every image may also get what a real camera varies (:func:`camera_realism`): white
   balance, exposure, gamma, defocus or motion blur, sensor noise, JPEG quality.

Splits are by bunch (one lab bag is one bunch), so views of one bunch never straddle
train / val / test. The output is a YOLO directory (``images/<split>``, ``labels/<split>``,
``data.yaml``) and ``report.json``, which scores the pseudo-labels against simulator truth
where a bag has its ``.truth.json`` beside it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core.depth_berries import DepthBerryDetector
from ..core.image import largest_reduction
from ..core.params import PipelineParams
from ..core.pipeline import RegistrationCache
from ..core.registration import Registration
from ..core.types import Frame
from ..errors import GrapeYieldError, ParameterError
from ..evaluate_boxes import label_path, yolo_rows

log = logging.getLogger("grape_yield_ros.train.dataset")

CLASS_NAMES = ("berry", "bunch")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class DatasetOptions:
    """What ``make-dataset`` takes besides the pipeline params (the CLI flags)."""

    max_depth_m: float = 0.3          # paper s.4.1.1
    image_width: int = 640            # written image width (height keeps the aspect)
    fallback_box_px: float = 50.0     # paper s.4.1.2: 50x50 at 640x480, where depth is unknown
    bunch_margin_px: float = 40.0     # at image_width
    augment_copies: int = 2           # paper s.4.1.3
    split: tuple[float, float, float] = (0.6, 0.2, 0.2)
    realism: float = 0.8              # probability that an image gets camera_realism
    mask_dilate_px: int = 3           # grow the depth mask over the berry rims the confidence filter drops
    min_coverage: float = 0.6         # drop frames whose labels cover less than this x the median coverage
    negatives: float = 0.0            # probability per frame of one more image: a background alone, no labels
    #: where the berry labels come from: ``depth`` (the depth stage, paper s.4.1) or ``fused`` (the
    #: default detector: a YOLO model made before, each box joined to the depth, plus the depth berries
    #: no box claims; a second round of self-training, still without a hand label)
    labels: str = "depth"
    seed: int = 0

    def __post_init__(self):
        if not (0 < self.max_depth_m <= 20):
            raise ParameterError("max_depth_m", self.max_depth_m, "float in (0, 20] m")
        if not (64 <= self.image_width <= 8192):
            raise ParameterError("image_width", self.image_width, "int in [64, 8192]")
        if not (0 <= self.augment_copies <= 20):
            raise ParameterError("augment_copies", self.augment_copies, "int in [0, 20]")
        if len(self.split) != 3 or min(self.split) < 0 or not np.isclose(sum(self.split), 1.0):
            raise ParameterError("split", self.split, "three fractions >= 0 summing to 1")
        if not (0.0 <= self.realism <= 1.0):
            raise ParameterError("realism", self.realism, "float in [0, 1]")
        if not (0.0 <= self.min_coverage <= 1.0):
            raise ParameterError("min_coverage", self.min_coverage, "float in [0, 1]")
        if not (0.0 <= self.negatives <= 1.0):
            raise ParameterError("negatives", self.negatives, "float in [0, 1]")
        if self.labels not in ("depth", "fused"):
            raise ParameterError("labels", self.labels, "depth or fused")


# --------------------------------------------------------------------------- labels


def berry_boxes(frame: Frame, detector: DepthBerryDetector, reg: Registration, prior_radius_m: float,
                scale: float, fallback_px: float) -> tuple[np.ndarray, object]:
    """Pseudo-label boxes of one frame: ``(boxes (N, 4) float64 cx, cy, w, h in pixels of the colour
    image scaled by ``scale``, peaks)``. One square per kept depth berry, side ``2 R f / z`` with
    ``z`` the berry centre's colour-frame depth (``fallback_px`` where it is unknown)."""
    peaks = detector.detect(frame)
    k = peaks.kept
    uv = peaks.uv_color[k]
    pts = peaks.points_d[k]
    cam = reg.calib.color
    f = 0.5 * (cam.fx + cam.fy)
    # surface point -> centre: pushed back along the colour ray by the prior radius
    zc = (pts @ reg.calib.R.T + reg.calib.T)[:, 2] + prior_radius_m
    side = np.where(np.isfinite(zc) & (zc > 0), 2.0 * prior_radius_m * f / np.maximum(zc, 1e-6) * scale,
                    fallback_px * scale * cam.width / 640.0)
    ok = np.all(np.isfinite(uv), axis=1)
    boxes = np.column_stack([uv[ok] * scale, side[ok], side[ok]])
    return boxes, peaks


def fused_boxes(frame: Frame, pipeline, reg: Registration, prior_radius_m: float, scale: float
                ) -> tuple[np.ndarray, object]:
    """As :func:`berry_boxes`, from the berries of ``pipeline`` (detector ``fused``): one square per
    berry on its colour projection, side ``2 R f / z`` with ``z`` its centre's colour-frame depth."""
    res = pipeline.process(frame)
    b = res.berries
    cam = reg.calib.color
    f = 0.5 * (cam.fx + cam.fy)
    zc = (np.asarray(b.centres_m, np.float64).reshape(-1, 3) @ reg.calib.R.T + reg.calib.T)[:, 2]
    uv = np.asarray(b.uv_color, np.float64).reshape(-1, 2)
    ok = np.all(np.isfinite(uv), axis=1) & np.isfinite(zc) & (zc > 0)
    side = 2.0 * prior_radius_m * f / np.maximum(zc[ok], 1e-6) * scale
    return np.column_stack([uv[ok] * scale, side, side]), res.peaks


def bunch_box(boxes: np.ndarray, margin: float, width: int, height: int) -> np.ndarray | None:
    """The ``bunch`` box (cx, cy, w, h) around all berry boxes plus ``margin`` px, clipped; None if none."""
    if len(boxes) == 0:
        return None
    x0 = max(0.0, float(np.min(boxes[:, 0] - boxes[:, 2] / 2)) - margin)
    y0 = max(0.0, float(np.min(boxes[:, 1] - boxes[:, 3] / 2)) - margin)
    x1 = min(float(width), float(np.max(boxes[:, 0] + boxes[:, 2] / 2)) + margin)
    y1 = min(float(height), float(np.max(boxes[:, 1] + boxes[:, 3] / 2)) + margin)
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0])


def yolo_label_lines(berries: np.ndarray, bunch: np.ndarray | None, width: int, height: int) -> list[str]:
    """YOLO txt lines ``class cx cy w h`` (normalised 0..1), boxes clipped to the image."""
    lines = []
    rows = [(0, b) for b in berries] + ([(1, bunch)] if bunch is not None else [])
    for cls, (cx, cy, w, h) in rows:
        x0, x1 = max(0.0, cx - w / 2), min(float(width), cx + w / 2)
        y0, y1 = max(0.0, cy - h / 2), min(float(height), cy + h / 2)
        if x1 - x0 < 2 or y1 - y0 < 2:
            continue
        lines.append(f"{cls} {(x0 + x1) / 2 / width:.6f} {(y0 + y1) / 2 / height:.6f} "
                     f"{(x1 - x0) / width:.6f} {(y1 - y0) / height:.6f}")
    return lines


# --------------------------------------------------------------------------- images


def bunch_mask(depth_m: np.ndarray, reg: Registration, width: int, height: int, dilate_px: int) -> np.ndarray:
    """(height, width) float32 0..1: where the filtered depth (the bunch, after the range cut) lands
    in the colour image of that size, holes closed, grown by ``dilate_px`` and feathered by 1 px."""
    uv = reg.depth_to_color(depth_m).reshape(-1, 2)
    sx, sy = width / reg.calib.color.width, height / reg.calib.color.height
    ok = np.all(np.isfinite(uv), axis=1)
    u = np.round(uv[ok, 0] * sx).astype(np.int64)
    v = np.round(uv[ok, 1] * sy).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    m = np.zeros((height, width), np.uint8)
    m[v[inside], u[inside]] = 255
    # one depth pixel's footprint in this image: close the gaps between the splatted pixels
    step = max(1, int(np.ceil(max(width / depth_m.shape[1], height / depth_m.shape[0]) * 1.5)))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * step + 1, 2 * step + 1))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k)
    if dilate_px > 0:
        m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1,) * 2))
    return cv2.GaussianBlur(m.astype(np.float32) / 255.0, (3, 3), 0)


def label_coverage(boxes: np.ndarray, mask: np.ndarray) -> float:
    """The fraction of the bunch mask (> 0.5) that the berry labels' inscribed discs cover: low
    where the depth stage found few of the berries in view (then the unlabelled berries would
    teach the detector that berries are background). NaN for an empty mask."""
    m = mask > 0.5
    if not np.any(m):
        return float("nan")
    discs = np.zeros(m.shape, np.uint8)
    for cx, cy, w, h in boxes:
        cv2.circle(discs, (int(round(cx)), int(round(cy))), max(1, int(round(0.25 * (w + h)))), 1, -1)
    return float(np.count_nonzero(discs.astype(bool) & m) / np.count_nonzero(m))


def random_background(backgrounds: list[np.ndarray], rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random crop (scale 1-1.6), flip and brightness of a random background image, at (height, width)."""
    bg = backgrounds[int(rng.integers(len(backgrounds)))]
    h, w = bg.shape[:2]
    s = rng.uniform(1.0, 1.6)
    cw, ch = min(w, int(w / s)), min(h, int(h / s))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    out = cv2.resize(bg[y0:y0 + ch, x0:x0 + cw], (width, height), interpolation=cv2.INTER_AREA)
    if rng.random() < 0.5:
        out = out[:, ::-1]
    return np.clip(out.astype(np.float32) * rng.uniform(0.7, 1.3), 0, 255).astype(np.uint8)


def composite(image: np.ndarray, mask: np.ndarray, background: np.ndarray) -> np.ndarray:
    """``mask * image + (1 - mask) * background``, uint8."""
    a = mask[:, :, None]
    return np.clip(image.astype(np.float32) * a + background.astype(np.float32) * (1 - a) + 0.5, 0, 255
                   ).astype(np.uint8)


def camera_realism(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a real camera varies, drawn at random: white balance (per-channel gain 0.8-1.2),
    exposure (0.6-1.5) and gamma (0.75-1.35), defocus (disc up to 2.5 px) or motion blur (up to
    9 px, any direction), sensor noise (std 0-6 levels, signal-dependent) and JPEG quality 35-95.
    ``img`` BGR uint8; returns a new BGR uint8 image of the same size."""
    x = img.astype(np.float32) / 255.0
    x = x ** rng.uniform(0.75, 1.35)
    x = x * rng.uniform(0.8, 1.2, size=3)[None, None, :] * rng.uniform(0.6, 1.5)
    x = np.clip(x, 0, 1) * 255.0
    r = rng.random()
    if r < 0.3:                                     # defocus: a disc kernel
        rad = rng.uniform(0.8, 2.5)
        n = int(np.ceil(rad)) * 2 + 1
        yy, xx = np.mgrid[:n, :n] - n // 2
        k = (xx ** 2 + yy ** 2 <= rad ** 2).astype(np.float32)
        x = cv2.filter2D(x, -1, k / k.sum())
    elif r < 0.5:                                   # motion: a line kernel
        n = int(rng.integers(3, 10)) | 1
        k = np.zeros((n, n), np.float32)
        k[n // 2, :] = 1.0
        rot = cv2.getRotationMatrix2D((n / 2 - 0.5, n / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
        k = cv2.warpAffine(k, rot, (n, n))
        x = cv2.filter2D(x, -1, k / max(k.sum(), 1e-6))
    sigma = rng.uniform(0, 6.0)
    if sigma > 0.5:
        x = x + rng.normal(0, 1, x.shape).astype(np.float32) * sigma * np.sqrt(np.maximum(x, 1.0) / 128.0)
    x = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", x, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 96))])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def frame_image(frame: Frame, width: int) -> np.ndarray:
    """The frame's colour image at ``width`` wide (aspect kept), BGR uint8, INTER_AREA."""
    w = frame.calibration.color.width
    img = frame.color_image(largest_reduction(w, width))
    h = int(round(width * img.shape[0] / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA) if img.shape[1] != width else img


def paint_out_labels(img: np.ndarray, label_file: Path, grow: float = 0.15) -> tuple[np.ndarray, int]:
    """``img`` with every box of its YOLO ``label_file`` (grown by ``grow`` of its size on each side)
    filled from its surroundings (``cv2.inpaint``, Telea): a labelled photo made a background, with
    no labelled object left in it to teach the detector that berries are background. Returns
    (image, boxes painted out)."""
    H, W = img.shape[:2]
    mask = np.zeros((H, W), np.uint8)
    n = 0
    for x, y, w, h in yolo_rows(label_file):
        w, h = w * (1 + 2 * grow) * W, h * (1 + 2 * grow) * H
        x0, y0 = int(np.floor(x * W - w / 2)), int(np.floor(y * H - h / 2))
        cv2.rectangle(mask, (max(0, x0), max(0, y0)), (min(W - 1, int(np.ceil(x0 + w))),
                                                        min(H - 1, int(np.ceil(y0 + h)))), 255, -1)
        n += 1
    if n == 0:
        return img, 0
    # inpainting works at a reduced size (its cost grows with the area filled); the fill is smooth anyway
    s = max(1, int(max(H, W) // 160))
    small = cv2.resize(img, (W // s, H // s), interpolation=cv2.INTER_AREA) if s > 1 else img
    msmall = cv2.resize(mask, (small.shape[1], small.shape[0]), interpolation=cv2.INTER_NEAREST) if s > 1 else mask
    fill = cv2.inpaint(small, msmall, 5, cv2.INPAINT_TELEA)
    if s > 1:
        fill = cv2.resize(fill, (W, H), interpolation=cv2.INTER_LINEAR)
    out = img.copy()
    out[mask > 0] = fill[mask > 0]
    return out, n


def load_backgrounds(paths, width: int, ingest_params, max_per_bag: int = 50) -> list[np.ndarray]:
    """Background images at ``width`` wide: the colour frames of bags, and image files (or folders of
    them). An image with a YOLO label file (``.../images/X.jpg`` and ``.../labels/X.txt``, e.g. a
    hand-labelled training split of real photos) has its labelled objects painted out
    (:func:`paint_out_labels`), so that a real photo's soil, bark, leaves and sky can be background."""
    from ..bag.reader import FrameReader

    out = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            files = sorted(f for f in p.rglob("*") if f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise GrapeYieldError(f"background folder {p} holds no .jpg/.png image")
        elif p.suffix.lower() in IMAGE_SUFFIXES:
            files = [p]
        else:
            files = None
        if files is not None:
            painted = 0
            for f in files:
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    raise GrapeYieldError(f"background image {f} cannot be read")
                lab = label_path(f)       # .../images/X.jpg -> .../labels/X.txt
                if "images" in f.parts and lab.is_file():
                    img, k = paint_out_labels(img, lab)
                    painted += k
                h = int(round(width * img.shape[0] / img.shape[1]))
                out.append(cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA))
            if painted:
                log.info("%s: painted out the %d labelled objects of its YOLO label files", p, painted)
            continue
        n = 0
        for frame in FrameReader(p, params=ingest_params):
            if frame.color is None and frame.color_compressed is None:
                continue
            out.append(frame_image(frame, width))
            n += 1
            if n >= max_per_bag:
                break
    if not out:
        raise GrapeYieldError("no background image found in " + " ".join(map(str, paths)))
    return out


# --------------------------------------------------------------------------- the dataset


def assign_splits(names: list[str], fractions, seed: int) -> dict[str, str]:
    """``{bunch: "train"|"val"|"test"}``: shuffled by ``seed``, 60/20/20 by count; with 3 or more
    bunches val and test get at least one each (where their fraction is > 0)."""
    rng = np.random.default_rng(seed)
    order = [names[i] for i in rng.permutation(len(names))]
    n = len(order)
    n_val = int(round(fractions[1] * n))
    n_test = int(round(fractions[2] * n))
    if n >= 3:
        n_val = max(n_val, 1 if fractions[1] > 0 else 0)
        n_test = max(n_test, 1 if fractions[2] > 0 else 0)
    n_train = max(n - n_val - n_test, 1 if n else 0)
    out = {}
    for i, b in enumerate(order):
        out[b] = "train" if i < n_train else ("val" if i < n_train + n_val else "test")
    return out


def _truth_for(bag: Path) -> dict | None:
    stem = bag.with_suffix("") if bag.suffix == ".mcap" else bag
    t = Path(str(stem) + ".truth.json")
    return json.loads(t.read_text()) if t.is_file() else None


def add_real_training(split_dirs, dest: Path, margin_px: float) -> int:
    """Copy hand-labelled YOLO images (``DIR/images/*`` with ``DIR/labels/*.txt``, e.g. the IAGI
    train split) into the training split ``dest`` (``images/train``, ``labels/train``), their one
    class as ``berry`` and a ``bunch`` box around all of each image's berries as make-dataset's own.
    Only ever for training: give no split you evaluate on. Returns the images added."""
    n = 0
    for d in map(Path, split_dirs):
        imgs = sorted(f for f in (d / "images").glob("*") if f.suffix.lower() in IMAGE_SUFFIXES)
        if not imgs:
            raise GrapeYieldError(f"{d}: no images/ with .jpg/.png files (a YOLO split directory)")
        for f in imgs:
            lab = d / "labels" / (f.stem + ".txt")
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None or not lab.is_file():
                raise GrapeYieldError(f"{f}: unreadable image or no label file {lab}")
            H, W = img.shape[:2]
            rows = [list(map(float, ln.split()[1:5])) for ln in lab.read_text().splitlines() if len(ln.split()) >= 5]
            boxes = np.asarray(rows, float).reshape(-1, 4) * [W, H, W, H]
            stem = f"real_{d.parent.name}_{d.name}_{n:05d}"
            cv2.imwrite(str(dest / "images" / "train" / f"{stem}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            lines = yolo_label_lines(boxes, bunch_box(boxes, margin_px * W / 640.0, W, H), W, H)
            (dest / "labels" / "train" / f"{stem}.txt").write_text("".join(ln + "\n" for ln in lines))
            n += 1
    return n


def make_dataset(lab_bags, backgrounds, out_dir, params: PipelineParams | None = None,
                 options: DatasetOptions = DatasetOptions(), progress=None, real_train=()) -> dict:
    """Write the YOLO dataset to ``out_dir`` (built in a temporary sibling, renamed at the end, so a
    failure leaves nothing half-written). ``real_train``: hand-labelled YOLO split directories to
    add to the training split (:func:`add_real_training`). Returns the report (also
    ``out_dir/report.json``)."""
    from ..bag.reader import FrameReader
    from ..evaluate import match_frame

    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise GrapeYieldError(f"{out_dir} exists and is not empty; give a new directory")
    params = (params or PipelineParams.defaults()).replace(**{"depth_filter.max_depth_m": options.max_depth_m})
    detector = DepthBerryDetector(params)
    if options.labels == "fused":
        from ..core.pipeline import Pipeline

        # the labels need no size: every box takes the prior radius at its depth
        fused = Pipeline(params.replace(**{"sizing.method": "prior"}), detector="fused", cloud=False)
    bags = [Path(b) for b in lab_bags]
    names = []
    for b in bags:
        if not b.exists():
            raise GrapeYieldError(f"lab bag {b} does not exist")
        name = b.stem if b.suffix == ".mcap" else b.name
        if name in names:
            raise GrapeYieldError(f"two lab bags named {name!r}: a bag is one bunch, give each its own name")
        names.append(name)
    splits = assign_splits(names, options.split, options.seed)
    bgs = load_backgrounds(backgrounds, options.image_width, params.ingest) if options.augment_copies else []
    rng = np.random.default_rng(options.seed)
    registrations = RegistrationCache()      # one per calibration: a bag's frames share theirs
    R = params.berry.prior_radius_mm / 1000.0
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        for s in ("train", "val", "test"):
            (tmp / "images" / s).mkdir(parents=True)
            (tmp / "labels" / s).mkdir(parents=True)
        per_bag, frames = [], []
        negatives = {"train": 0, "val": 0, "test": 0}
        for bag, name in zip(bags, names):
            split = splits[name]
            truth = _truth_for(bag)
            tframes = {int(f["frame"]): f for f in truth["frames"]} if truth else {}
            bag_frames, bag_boxes = 0, 0
            for i, frame in enumerate(FrameReader(bag, params=params.ingest)):
                if frame.color is None and frame.color_compressed is None:
                    continue
                img = frame_image(frame, options.image_width)
                H, W = img.shape[:2]
                scale = W / frame.calibration.color.width
                reg = registrations.get(frame.calibration, params.registration)
                if options.labels == "fused":
                    boxes, peaks = fused_boxes(frame, fused, reg, R, scale)
                else:
                    boxes, peaks = berry_boxes(frame, detector, reg, R, scale, options.fallback_box_px)
                bunch = bunch_box(boxes, options.bunch_margin_px, W, H)
                lines = yolo_label_lines(boxes, bunch, W, H)
                frame_truth = None
                if i in tframes:
                    m, cnt, _ = match_frame(boxes[:, :2] / scale, tframes[i])
                    frame_truth = (sum(1 for j in m.values() if cnt[j]), len(boxes) - len(m), int(cnt.sum()))
                images = [img]
                mask = bunch_mask(peaks.filtered_depth, reg, W, H, options.mask_dilate_px)
                if options.augment_copies:
                    images += [composite(img, mask, random_background(bgs, rng, W, H))
                               for _ in range(options.augment_copies)]
                written = []
                for a, im in enumerate(images):
                    if rng.random() < options.realism:
                        im = camera_realism(im, rng)
                    stem = f"{name}_f{i:04d}_a{a}"
                    cv2.imwrite(str(tmp / "images" / split / f"{stem}.jpg"), im, [cv2.IMWRITE_JPEG_QUALITY, 95])
                    (tmp / "labels" / split / f"{stem}.txt").write_text("".join(line + "\n" for line in lines))
                    written.append((split, stem))
                frames.append({"bunch": name, "frame": i, "coverage": label_coverage(boxes, mask), "boxes": len(boxes),
                               "files": written, "truth": frame_truth})
                if options.negatives > 0 and bgs and rng.random() < options.negatives:
                    # a background alone (soil, bark, leaves, sky) with an empty label file: no berry there
                    im = random_background(bgs, rng, W, H)
                    if rng.random() < options.realism:
                        im = camera_realism(im, rng)
                    stem = f"{name}_f{i:04d}_neg"
                    cv2.imwrite(str(tmp / "images" / split / f"{stem}.jpg"), im, [cv2.IMWRITE_JPEG_QUALITY, 95])
                    (tmp / "labels" / split / f"{stem}.txt").write_text("")
                    negatives[split] += 1
                bag_frames += 1
                bag_boxes += len(boxes)
                if progress is not None:
                    progress.step(f"{name}: {len(boxes)} berries")
            if bag_frames == 0:
                raise GrapeYieldError(f"lab bag {bag} has no colour/depth pair")
            per_bag.append({"bag": str(bag), "bunch": name, "split": split, "frames": bag_frames,
                            "berry_boxes": bag_boxes})
        dropped = drop_poorly_covered(tmp, frames, options.min_coverage)
        dropped_ids = {id(f) for f in dropped}
        n_img = {"train": 0, "val": 0, "test": 0}
        tp = fp = counted = n_box = 0
        for f in frames:
            if id(f) in dropped_ids:
                continue
            n_box += f["boxes"]
            for split, _ in f["files"]:
                n_img[split] += 1
            if f["truth"]:
                tp, fp, counted = tp + f["truth"][0], fp + f["truth"][1], counted + f["truth"][2]
        (tmp / "data.yaml").write_text(
            f"# written by grape-yield make-dataset (unsupervised: labels from the {options.labels} detector)\n"
            f"path: {out_dir.resolve()}\ntrain: images/train\nval: images/val\ntest: images/test\n"
            f"nc: {len(CLASS_NAMES)}\nnames:\n" + "".join(f"  {i}: {n}\n" for i, n in enumerate(CLASS_NAMES)))
        for split, k in negatives.items():
            n_img[split] += k
        n_real = add_real_training(real_train, tmp, options.bunch_margin_px) if real_train else 0
        n_img["train"] += n_real
        cov = np.array([f["coverage"] for f in frames], float)
        report = {
            "images": n_img, "background_only_images": negatives, "berry_boxes": n_box, "bags": per_bag,
            "real_training": {"dirs": [str(d) for d in real_train], "images": n_real},
            "label_coverage": {"median": float(np.nanmedian(cov)) if np.any(np.isfinite(cov)) else None,
                               "dropped_frames": [f"{f['bunch']}:{f['frame']}" for f in dropped]},
            "options": {**asdict(options), "split": list(options.split)},
            "peaks_method": params.peaks.method, "prior_radius_mm": params.berry.prior_radius_mm,
            "pseudo_labels_vs_truth": None if counted == 0 and tp + fp == 0 else {
                "tp": tp, "fp": fp, "counted": counted,
                "precision": tp / (tp + fp) if tp + fp else float("nan"),
                "recall": tp / counted if counted else float("nan"),
                "note": "counted: truth berries of the bunch >= 30 % visible in colour"},
            "hash": tree_hash(tmp),
        }
        (tmp / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        if out_dir.exists():
            out_dir.rmdir()
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def drop_poorly_covered(root: Path, frames: list[dict], min_coverage: float) -> list[dict]:
    """Delete the images and labels of frames whose label coverage is below ``min_coverage`` x the
    median over all frames (a frame where the depth stage found few berries); returns them."""
    cov = np.array([f["coverage"] for f in frames], float)
    if not np.any(np.isfinite(cov)) or min_coverage <= 0:
        return []
    limit = min_coverage * float(np.nanmedian(cov))
    dropped = [f for f, c in zip(frames, cov) if not (c >= limit)]
    for f in dropped:
        for split, stem in f["files"]:
            (root / "images" / split / f"{stem}.jpg").unlink()
            (root / "labels" / split / f"{stem}.txt").unlink()
    if dropped:
        log.info("dropped %d of %d frames whose labels cover < %.2f of the bunch (%.2f x the median)",
                 len(dropped), len(frames), limit, min_coverage)
    return dropped


def tree_hash(root) -> str:
    """sha256 over the dataset's images and label files (relative paths and bytes), for model
    metadata; not the ``labels/*.cache`` files a trainer leaves there."""
    root = Path(root)
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if (p.is_file() and p.parts[len(root.parts)] in ("images", "labels")
                and p.suffix.lower() in IMAGE_SUFFIXES + (".txt",)):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()
