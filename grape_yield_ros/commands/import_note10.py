"""``grape-yield import-note10 DIR -o OUT.mcap --calibration YAML``: a Samsung Note 10+
capture folder to a ``note10`` bag (contract section 1)."""

from __future__ import annotations

import datetime as _dt
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

NAME = "import-note10"
HELP = "convert a Note 10+ phone capture folder (<stem>.jpg + <stem>.depth16 [+ <stem>.txt]) to a note10 bag"

EPILOG = """\
Input folder: one capture = <stem>.jpg (full-resolution colour, copied into the bag
unchanged) + <stem>.depth16 (raw little-endian uint16 Android DEPTH16, --depth-size,
default 640x480: depth mm in the 13 low bits, confidence code in the 3 high bits)
+ optional <stem>.txt. Stems with only one of .jpg/.depth16 are skipped (counted). A
capture whose .depth16 is not the size given or whose .jpg does not decode is left
out with a warning naming the file, and so is the GPS of one whose .txt has no GPS
line (a warning too: no position is invented); the rest go on.

--calibration is required: the phone folder carries no intrinsics or extrinsics of
its own, and the bag's CameraInfo and /tf_static are written from this YAML (the
file `grape-yield calibrate` writes, contract section 6).

Stamps: from the stem when it holds a date and time, e.g. IMG_20210930_152419432
(YYYYMMDD_HHMMSS plus optional milliseconds), read as local phone time shifted by
--utc-offset-hours (default 0, i.e. taken as UTC); otherwise the .jpg's
modification time. Captures are written in stamp order; captures closer than
--min-spacing-ms are spaced out to it (warned) so that colour/depth pairing by
stamp stays unambiguous.

<stem>.txt (optional, lenient): one item per line, `key: values` or `key = values`
or `key values`, numbers separated by spaces or commas, case-insensitive, `#`
comments and unknown keys ignored:
  gps: LAT LON [ALT]          (also: fix, location; degrees, metres)
  lat: LAT / lon: LON / alt: ALT   (also latitude, lng, longitude, altitude)
  accel: X Y Z                (also acc, accelerometer, acceleration; m/s^2)
  gyro: X Y Z                 (also gyroscope, angular_velocity; rad/s)
A GPS position becomes /note10/fix, an accelerometer reading /note10/imu, both
with the capture's stamp.
"""

log = logging.getLogger(__name__)

_STEM_TIME = re.compile(r"(?<!\d)(\d{4})(\d{2})(\d{2})[_\-T ]?(\d{2})(\d{2})(\d{2})(\d{0,3})(?!\d)")
_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_KEYS = {
    "gps": "gps", "fix": "gps", "location": "gps", "position": "gps",
    "lat": "lat", "latitude": "lat",
    "lon": "lon", "lng": "lon", "long": "lon", "longitude": "lon",
    "alt": "alt", "altitude": "alt",
    "accel": "accel", "acc": "accel", "accelerometer": "accel", "acceleration": "accel",
    "linear_acceleration": "accel",
    "gyro": "gyro", "gyroscope": "gyro", "angular_velocity": "gyro",
}


def add_arguments(p):
    import argparse

    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("dir", metavar="DIR", help="phone capture folder")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mcap",
                   help="output bag: a .mcap file, or any other name for a rosbag2 directory")
    p.add_argument("--calibration", required=True, metavar="YAML",
                   help="REQUIRED: calibration YAML (contract section 6) for the phone's colour and depth cameras; "
                        "the capture folder has none of its own")
    p.add_argument("--depth-size", default="640x480", metavar="WxH", help="DEPTH16 image size (default 640x480)")
    p.add_argument("--utc-offset-hours", type=float, default=0.0,
                   help="phone clock's offset from UTC, for stamps parsed from file names (default 0)")
    p.add_argument("--min-spacing-ms", type=float, default=100.0,
                   help="least stamp spacing between captures (default 100 ms)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")


@dataclass
class Capture:
    """One phone capture: files and what was parsed from them."""

    stem: str
    jpg: Path
    depth16: Path
    txt: Path | None = None
    stamp_ns: int = 0
    stamp_source: str = ""
    gps: tuple[float, float, float] | None = None
    accel: tuple[float, float, float] | None = None
    gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)
    notes: list[str] = field(default_factory=list)


def stamp_from_stem(stem: str, utc_offset_hours: float = 0.0) -> int | None:
    """Nanoseconds since the epoch from a name like ``IMG_20210930_152419432``, else None."""
    m = _STEM_TIME.search(stem)
    if not m:
        return None
    y, mo, d, h, mi, s, ms = m.groups()
    try:
        t = _dt.datetime(int(y), int(mo), int(d), int(h), int(mi), int(s), tzinfo=_dt.timezone.utc)
    except ValueError:
        return None
    frac_ns = int(ms.ljust(3, "0")) * 1_000_000 if ms else 0
    epoch = int(t.timestamp()) * 1_000_000_000 + frac_ns
    return epoch - int(round(utc_offset_hours * 3600)) * 1_000_000_000


def parse_txt(text: str, where: str = "txt") -> dict:
    """Lenient parse of a capture's ``.txt``: ``{"gps": (lat, lon, alt), "accel": (x, y, z), "gyro": ...}``."""
    vals: dict[str, list[float]] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.match(r"([A-Za-z_][A-Za-z_ ]*?)\s*[:=]\s*(.*)$", line) or re.match(r"([A-Za-z_]+)\s+(.*)$", line)
        if not m:
            log.debug("%s:%d: no key, ignored: %r", where, lineno, line)
            continue
        key = _KEYS.get(m.group(1).strip().lower().replace(" ", "_"))
        rest = m.group(2)
        if key is None:  # e.g. "acc x=0.1 y=9.8 z=0.2": the first word is the key
            first = re.match(r"[A-Za-z_]+", line).group(0)
            key, rest = _KEYS.get(first.lower()), line[len(first):]
        nums = [float(x) for x in _NUM.findall(rest)]
        if key is None or not nums:
            log.debug("%s:%d: ignored: %r", where, lineno, line)
            continue
        vals[key] = nums
    out: dict = {}
    gps = vals.get("gps")
    if gps is not None and len(gps) >= 2:
        out["gps"] = (gps[0], gps[1], gps[2] if len(gps) > 2 else 0.0)
    elif "lat" in vals and "lon" in vals:
        out["gps"] = (vals["lat"][0], vals["lon"][0], vals.get("alt", [0.0])[0])
    if "gps" in out and "alt" in vals and (gps is None or len(gps) < 3):
        out["gps"] = (out["gps"][0], out["gps"][1], vals["alt"][0])
    for k in ("accel", "gyro"):
        if k in vals:
            if len(vals[k]) >= 3:
                out[k] = tuple(vals[k][:3])
            else:
                log.warning("%s: %s needs 3 numbers, got %s; ignored", where, k, vals[k])
    if "gps" in out:
        lat, lon, _ = out["gps"]
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            log.warning("%s: GPS %s out of range; ignored", where, out["gps"])
            del out["gps"]
    return out


def scan_folder(folder: Path, utc_offset_hours: float = 0.0) -> tuple[list[Capture], list[str]]:
    """Captures in ``folder`` (sorted by stamp) and the stems skipped (one of the pair missing)."""
    from ..errors import BagError

    if not folder.is_dir():
        raise BagError("capture folder does not exist or is not a directory", path=folder)
    by_stem: dict[str, dict[str, Path]] = {}
    for p in folder.iterdir():
        ext = p.suffix.lower()
        if p.is_file() and ext in (".jpg", ".jpeg", ".depth16", ".txt"):
            by_stem.setdefault(p.stem, {})[".jpg" if ext == ".jpeg" else ext] = p
    caps, skipped = [], []
    for stem, files in sorted(by_stem.items()):
        if ".jpg" not in files or ".depth16" not in files:
            if ".jpg" in files or ".depth16" in files:
                skipped.append(stem)
            continue
        c = Capture(stem, files[".jpg"], files[".depth16"], files.get(".txt"))
        s = stamp_from_stem(stem, utc_offset_hours)
        if s is not None:
            c.stamp_ns, c.stamp_source = s, "name"
        else:
            c.stamp_ns, c.stamp_source = c.jpg.stat().st_mtime_ns, "mtime"
        if c.txt is not None:
            info = parse_txt(c.txt.read_text(errors="replace"), where=str(c.txt))
            c.gps, c.accel = info.get("gps"), info.get("accel")
            c.gyro = info.get("gyro", (0.0, 0.0, 0.0))
        caps.append(c)
    caps.sort(key=lambda c: (c.stamp_ns, c.stem))
    return caps, skipped


def read_depth16(path, width: int, height: int):
    """A raw little-endian DEPTH16 file -> (height, width) native uint16 samples.

    Raises ConversionError (field ``depth16``) naming the file when its length is not
    ``2 x width x height`` bytes or the size is not positive.
    """
    import numpy as np

    from ..errors import ConversionError

    w, h = int(width), int(height)
    if w <= 0 or h <= 0:
        raise ConversionError(f"{path}: DEPTH16 image size {w}x{h} must be positive", field="depth16",
                              value=(w, h))
    raw = Path(path).read_bytes()
    if len(raw) != 2 * w * h:
        raise ConversionError(f"{path}: {len(raw)} bytes, expected {2 * w * h} for a {w}x{h} "
                              f"DEPTH16 image", field="depth16", value=len(raw))
    return np.frombuffer(raw, dtype="<u2").reshape(h, w).astype(np.uint16)


def import_folder(folder, output, calibration, *, depth_size=(640, 480), utc_offset_hours: float = 0.0,
                  min_spacing_ms: float = 100.0, overwrite: bool = False) -> dict:
    """Convert a capture folder to a note10 bag; returns counts. See the command help for formats."""
    import numpy as np

    from ..bag.writer import InputBagWriter
    from ..messages.conversions import compressed_size
    from ..core.image import decode_compressed
    from ..core.types import Calibration
    from ..core.units import decode_depth16
    from ..errors import BagError, CalibrationError, ConversionError

    folder = Path(folder)
    cal = calibration if isinstance(calibration, Calibration) else Calibration.from_yaml(calibration)
    w, h = depth_size
    if (cal.depth.width, cal.depth.height) != (w, h):
        raise CalibrationError(f"calibration depth camera is {cal.depth.width}x{cal.depth.height} but the DEPTH16 "
                               f"images are {w}x{h} (--depth-size)")
    caps, skipped = scan_folder(folder, utc_offset_hours)
    for stem in skipped:
        log.warning("%s: capture %r lacks its .jpg or .depth16; skipped", folder, stem)
    if not caps:
        raise BagError("no capture found (need <stem>.jpg and <stem>.depth16)", path=folder)
    spacing = int(round(min_spacing_ms * 1e6))
    for prev, c in zip(caps, caps[1:]):
        if c.stamp_ns < prev.stamp_ns + spacing:
            log.warning("%s: stamp %d is within %.0f ms of %s's; moved to %d", c.stem, c.stamp_ns, min_spacing_ms,
                        prev.stem, prev.stamp_ns + spacing)
            c.stamp_ns = prev.stamp_ns + spacing
    counts = {"captures": 0, "skipped": len(skipped), "unreadable": 0, "fix": 0, "imu": 0, "no_gps": 0,
              "stamps_from_name": 0, "stamps_from_mtime": 0}
    with InputBagWriter(output, "note10", cal, overwrite=overwrite) as bag:
        for c in caps:
            # a capture whose files do not read is left out, named, and the rest goes on
            try:
                samples = read_depth16(c.depth16, w, h)
                jpeg = c.jpg.read_bytes()
                size = compressed_size(jpeg)
                if size is None:
                    raise ConversionError(f"{c.jpg}: not a JPEG (no frame header found)", field="jpg",
                                          value=len(jpeg))
                if size != (cal.color.width, cal.color.height):
                    raise CalibrationError(f"{c.jpg} is {size[0]}x{size[1]} but the calibration's colour camera is "
                                           f"{cal.color.width}x{cal.color.height}")
                decode_compressed(jpeg, 8, where=str(c.jpg))     # the JPEG's data decodes (1/8 size: cheap)
            except (ConversionError, CalibrationError, OSError) as exc:
                log.warning("capture %s left out: %s", c.stem, exc)
                counts["unreadable"] += 1
                continue
            if c.gps is None:
                counts["no_gps"] += 1
                log.warning("capture %s: no GPS position (%s); it gets none", c.stem,
                            f"no GPS line in {c.txt}" if c.txt is not None else f"no {c.stem}.txt")
            _, confidence = decode_depth16(samples)
            bag.write_color(c.stamp_ns, jpeg=jpeg)
            bag.write_depth(c.stamp_ns, samples & np.uint16(0x1FFF), confidence=confidence)
            if c.gps is not None:
                bag.write_fix(c.stamp_ns, *c.gps)
                counts["fix"] += 1
            if c.accel is not None:
                bag.write_imu(c.stamp_ns, c.accel, c.gyro)
                counts["imu"] += 1
            counts["captures"] += 1
            counts[f"stamps_from_{c.stamp_source}"] += 1
        if not counts["captures"]:
            raise BagError(f"none of the {len(caps)} capture(s) could be read (see the warnings above)", path=folder)
    return counts


def run(args) -> int:
    from ..errors import ParameterError

    try:
        w, h = (int(v) for v in args.depth_size.lower().split("x"))
    except ValueError:
        raise ParameterError("--depth-size", args.depth_size, "WxH, e.g. 640x480") from None
    counts = import_folder(args.dir, args.output, args.calibration, depth_size=(w, h),
                           utc_offset_hours=args.utc_offset_hours, min_spacing_ms=args.min_spacing_ms,
                           overwrite=args.overwrite)
    print(f"{args.output}: {counts['captures']} capture(s) written ({counts['skipped']} incomplete skipped, "
          f"{counts['unreadable']} unreadable left out; {counts['fix']} GPS fix(es), {counts['no_gps']} without, "
          f"{counts['imu']} IMU sample(s); stamps: {counts['stamps_from_name']} from "
          f"file names, {counts['stamps_from_mtime']} from file times)")
    return 0
