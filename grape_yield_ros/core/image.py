"""Image decoding helpers (JPEG / PNG), including a fast reduced-size JPEG decode."""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import ConversionError, GrapeYieldError

#: the photo files ``detect`` and ``quantize-yolo`` take from a folder
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")

_REDUCED_FLAGS = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}


def sniff_format(data: bytes) -> str:
    """'jpeg', 'png' or '' from the magic bytes."""
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    return ""


def decode_compressed(data: bytes, reduction: int = 1, *, where: str = "image") -> np.ndarray:
    """Decode JPEG or PNG bytes to BGR uint8 (H, W, 3).

    ``reduction`` in {1, 2, 4, 8}: for JPEG, libjpeg's DCT-domain scaling gives an
    image of ceil(W / r) x ceil(H / r) several times faster than a full decode.
    Raises :class:`ConversionError` on empty or undecodable data.
    """
    if reduction not in _REDUCED_FLAGS:
        raise ConversionError(f"{where}: reduction must be 1, 2, 4 or 8, got {reduction}",
                              field="reduction", value=reduction)
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.astype(np.uint8).ravel()
    if buf.size == 0:
        raise ConversionError(f"{where}: compressed image data is empty", field="data", value=0)
    try:
        img = cv2.imdecode(buf, _REDUCED_FLAGS[reduction])
    except cv2.error:
        # OpenCV's reduced decode of a PNG narrower or lower than ``reduction`` resizes it to 0 px and
        # fails: decode it whole and shrink it here (ceil size, as for JPEG)
        try:
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        except cv2.error:
            img = None
        if img is not None:
            img = reduce_image(img, reduction)
    if img is None:
        raise ConversionError(f"{where}: could not decode {buf.size} bytes as JPEG/PNG "
                              f"(magic {bytes(buf[:4]).hex()})", field="data", value=buf.size)
    return img


def encode_jpeg(img_bgr: np.ndarray, quality: int = 90) -> bytes:
    """BGR uint8 -> JPEG bytes."""
    ok, buf = cv2.imencode(".jpg", img_bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ConversionError("JPEG encoding failed", field="data", value=img_bgr.shape)
    return buf.tobytes()


def encode_png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ConversionError("PNG encoding failed", field="data", value=img.shape)
    return buf.tobytes()


def largest_reduction(size: float, at_least: float) -> int:
    """The largest of the decode reductions 1, 2, 4, 8 that keeps ``size / r >= at_least`` (1 if none)."""
    return max([r for r in (1, 2, 4, 8) if size / r >= at_least] or [1])


def reduce_image(img: np.ndarray, reduction: int) -> np.ndarray:
    """Shrink a colour image by an integer factor with area averaging (size ceil(W/r))."""
    if reduction == 1:
        return img
    h, w = img.shape[:2]
    return cv2.resize(img, (-(-w // reduction), -(-h // reduction)), interpolation=cv2.INTER_AREA)


def image_files(paths) -> list:
    """The image files among ``paths``: a file as it is, a folder searched recursively for
    :data:`IMAGE_SUFFIXES` (sorted). A folder with none, or a path that does not exist, is refused."""
    from pathlib import Path

    out = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise GrapeYieldError(f"{p}: no image ({', '.join(IMAGE_SUFFIXES)}) in this folder")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise GrapeYieldError(f"{p}: no such image or folder")
    return out
