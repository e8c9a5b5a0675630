"""YOLO training and ONNX export (paper s.4.2): ``grape-yield train-yolo DIR -o model.onnx``.

The training extra only (torch, ultralytics, onnx); the runtime never imports this module.
Fully offline: the model starts from an architecture yaml shipped inside ultralytics (or a
checkpoint this project made), never from downloaded weights; ultralytics' settings live in a
directory of our own (``YOLO_CONFIG_DIR``), its font check finds a local font there, and a
Python audit hook refuses every socket to a non-loopback address while training runs, so a
missed download fails loudly instead of reaching the network.

The exported ONNX carries metadata the runtime detector reads (:mod:`..core.yolo`):
``grape_yield.names`` (JSON list), ``grape_yield.imgsz``, ``grape_yield.dataset_hash``,
``grape_yield.metrics`` (JSON: validation precision, recall, mAP50, mAP50-95 per the trainer)
and ``grape_yield.training`` (JSON: the command, epochs, batch, base model, seconds).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ..errors import GrapeYieldError, ParameterError

log = logging.getLogger("grape_yield_ros.train.yolo")


@dataclass(frozen=True)
class YoloTrainOptions:
    model: str = "yolo11n.yaml"   # architecture yaml (from scratch) or a .pt checkpoint of ours
    epochs: int = 20              # paper s.4.2
    batch: int = 8                # paper s.4.2
    imgsz: int = 640
    hours: float = 0.0            # > 0: stop after this long (ultralytics `time`), whatever epochs says
    workers: int = 2
    device: str = "cpu"
    seed: int = 0
    patience: int = 100
    fraction: float = 1.0         # of the training images to use
    close_mosaic: int = 10        # last epochs without mosaic augmentation (ultralytics' default)
    cache: bool = False           # keep the decoded training images in memory
    # colour augmentation (ultralytics' names and defaults): the hue shift as a fraction of the
    # hue circle (0.5: any hue), the saturation and value gains, the chance of a BGR channel swap
    hsv_h: float = 0.015
    hsv_s: float = 0.7
    hsv_v: float = 0.4
    bgr: float = 0.0

    def __post_init__(self):
        if self.epochs < 1:
            raise ParameterError("epochs", self.epochs, "an integer >= 1")
        if self.batch < 1:
            raise ParameterError("batch", self.batch, "an integer >= 1")
        if self.imgsz < 32 or self.imgsz % 32:
            raise ParameterError("imgsz", self.imgsz, "a multiple of 32, >= 32")
        if self.hours < 0:
            raise ParameterError("hours", self.hours, "a float >= 0")
        if not (0 < self.fraction <= 1):
            raise ParameterError("fraction", self.fraction, "a float in (0, 1]")
        for name, top in (("hsv_h", 0.5), ("hsv_s", 1.0), ("hsv_v", 1.0), ("bgr", 1.0)):
            if not (0 <= getattr(self, name) <= top):
                raise ParameterError(name, getattr(self, name), f"a float in [0, {top}]")


# --------------------------------------------------------------------------- no network


class NetworkRefused(GrapeYieldError):
    """Something tried to reach a non-loopback address during offline training."""


_LOOPBACK = ("127.", "::1", "localhost", "0.0.0.0")


def _is_loopback(host) -> bool:
    if isinstance(host, bytes):
        host = host.decode(errors="replace")
    return host is None or isinstance(host, int) or str(host).startswith(_LOOPBACK) or str(host) == ""


class NetworkGuard:
    """A process-wide audit hook (installed once; audit hooks cannot be removed) that, while a
    guard is active, refuses DNS lookups and socket connections to non-loopback addresses by
    raising :class:`NetworkRefused`, and records each attempt in ``attempts``."""

    _installed = False
    _active: list["NetworkGuard"] = []

    def __init__(self):
        self.attempts: list[tuple[str, str]] = []

    @classmethod
    def _hook(cls, event: str, args) -> None:
        if not cls._active:
            return
        host = None
        if event in ("socket.getaddrinfo", "socket.gethostbyname", "socket.gethostbyname_ex"):
            host = args[0] if args else None
        elif event in ("socket.connect", "socket.sendto", "socket.connect_ex"):
            addr = args[1] if len(args) > 1 else None
            if isinstance(addr, tuple) and addr:
                host = addr[0]
            elif isinstance(addr, (str, bytes)):      # AF_UNIX path: local
                return
        else:
            return
        if _is_loopback(host):
            return
        for g in cls._active:
            g.attempts.append((event, str(host)))
        raise NetworkRefused(f"offline training: {event} to {host!r} refused")

    def __enter__(self):
        if not NetworkGuard._installed:
            sys.addaudithook(NetworkGuard._hook)
            NetworkGuard._installed = True
        NetworkGuard._active.append(self)
        return self

    def __exit__(self, *exc):
        NetworkGuard._active.remove(self)
        return False


@contextlib.contextmanager
def offline_ultralytics(config_dir: Path):
    """Environment for an offline ultralytics: its settings and matplotlib's cache in ``config_dir``
    (not the home directory), ``YOLO_OFFLINE=1``, and a local font for its font check."""
    config_dir.mkdir(parents=True, exist_ok=True)
    old = {k: os.environ.get(k) for k in ("YOLO_CONFIG_DIR", "YOLO_OFFLINE", "YOLO_VERBOSE", "MPLCONFIGDIR")}
    os.environ["YOLO_CONFIG_DIR"] = str(config_dir)
    os.environ["MPLCONFIGDIR"] = str(config_dir / "matplotlib")     # matplotlib's cache, not under $HOME
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ.setdefault("YOLO_VERBOSE", "True")
    patched = []
    try:
        import matplotlib
        font = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
        for name in ("Arial.ttf", "Arial.Unicode.ttf"):
            # ultralytics may put its settings under a sub-folder of YOLO_CONFIG_DIR
            for d in (config_dir, config_dir / "Ultralytics"):
                d.mkdir(exist_ok=True)
                if not (d / name).exists() and font.is_file():
                    shutil.copyfile(font, d / name)
        # where ultralytics was imported before this (its settings directory then fixed elsewhere),
        # its font check would still look up github.com: answer it with the local font
        import importlib

        local = config_dir / "Arial.ttf"
        for modname in ("ultralytics.utils.checks", "ultralytics.data.utils", "ultralytics.utils.plotting"):
            mod = sys.modules.get(modname) or importlib.import_module(modname)
            if hasattr(mod, "check_font"):
                patched.append((mod, mod.check_font))
                mod.check_font = lambda font="Arial.ttf", _f=local: _f
        yield
    finally:
        for mod, fn in patched:
            mod.check_font = fn
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# --------------------------------------------------------------------------- train + export


def _check_dataset(data_dir: Path) -> Path:
    yaml_path = data_dir / "data.yaml"
    if not yaml_path.is_file():
        raise GrapeYieldError(f"{data_dir}: no data.yaml (make one with `grape-yield make-dataset`)")
    import yaml

    data = yaml.safe_load(yaml_path.read_text())
    for split in ("train", "val"):
        d = data_dir / str(data.get(split, ""))
        if not d.is_dir() or not any(d.iterdir()):
            raise GrapeYieldError(f"{yaml_path}: split {split!r} ({d}) is missing or empty")
    return yaml_path


def _local_yaml(data_dir: Path, work: Path) -> Path:
    """A copy of ``data.yaml`` whose ``path`` is the dataset's actual location (the dataset may
    have moved since make-dataset wrote it)."""
    import yaml

    data = yaml.safe_load((data_dir / "data.yaml").read_text())
    data["path"] = str(data_dir.resolve())
    out = work / "data.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def label_box_stats(data_dir, imgsz: int, split: str = "train", max_images: int = 400) -> dict:
    """The ``berry`` boxes' side (sqrt(w h)) in the model's input pixels (each image letterboxed to
    ``imgsz``), over the training labels: ``{"median", "p5", "p95", "n"}``; the runtime picks its
    image scales from it."""
    import cv2
    import numpy as np

    sides = []
    labels = sorted((Path(data_dir) / "labels" / split).glob("*.txt"))[:max_images]
    for lab in labels:
        img = None
        for suf in (".jpg", ".jpeg", ".png"):
            f = Path(data_dir) / "images" / split / (lab.stem + suf)
            if f.is_file():
                img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                break
        if img is None:
            continue
        h, w = img.shape[:2]
        g = imgsz / max(w, h)
        for line in lab.read_text().splitlines():
            parts = line.split()
            if len(parts) == 5 and parts[0] == "0":
                sides.append(np.sqrt(float(parts[3]) * w * float(parts[4]) * h) * g)
    if not sides:
        raise GrapeYieldError(f"{data_dir}: no berry (class 0) label in {split}")
    a = np.asarray(sides)
    return {"median": round(float(np.median(a)), 2), "p5": round(float(np.percentile(a, 5)), 2),
            "p95": round(float(np.percentile(a, 95)), 2), "n": int(a.size)}


def scrub_paths(value, work: Path, dataset: str):
    """``value`` with this run's temporary directory ``work`` replaced: its ``data.yaml`` by the
    dataset's as the user gave it, anything else under it by a relative path (a shipped model
    names no path of the machine it was trained on). Dicts are scrubbed value by value."""
    if isinstance(value, dict):
        return {k: scrub_paths(v, work, dataset) for k, v in value.items()}
    if isinstance(value, str):
        return value.replace(str(work / "data.yaml"), str(Path(dataset) / "data.yaml")).replace(str(work), ".")
    return value


def save_checkpoint(best: Path, dest: Path, work: Path, dataset: str) -> None:
    """Copy the trainer's best checkpoint to ``dest`` with :func:`scrub_paths` applied to its
    training arguments (the checkpoint's and its model's)."""
    import torch

    ck = torch.load(str(best), map_location="cpu", weights_only=False)
    if isinstance(ck.get("train_args"), dict):
        ck["train_args"] = scrub_paths(ck["train_args"], work, dataset)
    for key in ("model", "ema"):
        if isinstance(getattr(ck.get(key), "args", None), dict):
            ck[key].args = scrub_paths(ck[key].args, work, dataset)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp")
    torch.save(ck, str(tmp))
    os.replace(tmp, dest)


def write_onnx(model_proto, output: Path, meta: dict) -> None:
    """Set the metadata ``meta`` (key -> str; a key already there gets the new value) on the ONNX
    ``model_proto`` and save it to ``output``, atomically: nothing is left behind where it fails."""
    import onnx

    have = {p.key: p for p in model_proto.metadata_props}
    for k, v in meta.items():
        p = have.get(k) or model_proto.metadata_props.add()
        p.key, p.value = k, v
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(f".{output.name}.tmp")
    try:
        onnx.save(model_proto, str(tmp))
        os.replace(tmp, output)
    finally:
        tmp.unlink(missing_ok=True)


def train_yolo(data_dir, output, options: YoloTrainOptions = YoloTrainOptions(), command: str = "",
               checkpoint=None) -> dict:
    """Train on the YOLO dataset ``data_dir`` and export ``output`` (.onnx), written atomically;
    ``checkpoint``: also keep the best torch checkpoint there (to fine-tune from later).
    Returns the metadata written into the model."""
    from .dataset import tree_hash

    data_dir = Path(data_dir)
    output = Path(output)
    _check_dataset(data_dir)
    work = Path(tempfile.mkdtemp(prefix="grape-yolo-"))
    t0 = time.time()
    try:
        with offline_ultralytics(work / "config"), NetworkGuard() as guard:
            from ultralytics import YOLO

            data_yaml = _local_yaml(data_dir, work)
            model = YOLO(options.model)
            model.train(data=str(data_yaml), epochs=options.epochs, batch=options.batch, imgsz=options.imgsz,
                        device=options.device, workers=options.workers, seed=options.seed,
                        time=options.hours or None, patience=options.patience, fraction=options.fraction,
                        close_mosaic=options.close_mosaic, cache="ram" if options.cache else False,
                        hsv_h=options.hsv_h, hsv_s=options.hsv_s, hsv_v=options.hsv_v, bgr=options.bgr,
                        # from a yaml: from scratch; from one of our checkpoints: its weights
                        pretrained=not str(options.model).endswith((".yaml", ".yml")), amp=False, plots=False,
                        project=str(work / "runs"), name="train", exist_ok=True, verbose=False)
            trainer = model.trainer
            best = Path(trainer.best) if Path(trainer.best).is_file() else Path(trainer.last)
            metrics = {k: float(v) for k, v in (trainer.metrics or {}).items() if isinstance(v, (int, float))}
            epochs_done = int(getattr(trainer, "epoch", options.epochs - 1)) + 1
            if checkpoint:
                save_checkpoint(best, Path(checkpoint), work, str(data_dir))
            trained = YOLO(str(best))
            onnx_path = Path(trained.export(format="onnx", imgsz=options.imgsz, simplify=False, dynamic=True,
                                            half=False, device="cpu", opset=17))
            if guard.attempts:
                raise NetworkRefused(f"network attempts during training: {guard.attempts}")
        meta = {
            "grape_yield.names": json.dumps(list(trained.names[i] for i in sorted(trained.names))),
            "grape_yield.imgsz": str(options.imgsz),
            "grape_yield.dataset_hash": tree_hash(data_dir),
            "grape_yield.berry_px": json.dumps(label_box_stats(data_dir, options.imgsz)),
            "grape_yield.metrics": json.dumps(metrics),
            "grape_yield.training": json.dumps({"command": command, "options": asdict(options),
                                                "epochs_done": epochs_done, "seconds": round(time.time() - t0, 1),
                                                "dataset": str(data_dir)}),
        }
        import onnx

        m = onnx.load(str(onnx_path))
        for p in m.metadata_props:            # ultralytics' own (description, args) name the temp dir
            p.value = scrub_paths(p.value, work, str(data_dir))
        write_onnx(m, output, meta)
        log.info("wrote %s (%.1f MB) after %d epochs in %.0f s; val %s", output, output.stat().st_size / 1e6,
                 epochs_done, time.time() - t0, {k: round(v, 3) for k, v in metrics.items()})
        return meta
    finally:
        shutil.rmtree(work, ignore_errors=True)
