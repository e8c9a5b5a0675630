"""``full_frame_fps``: whole note10 frames through the offline job, as ``process`` runs them.

Reads the bundled sample bag (``bags/note10_field.mcap``, 4032x3024 JPEG + 640x480 depth),
then per frame: pipeline (filter, peaks, SDF, autoencoder, 3D, berries, colour sizing, coloured
cloud from the reduced JPEG decode) and the ``/grape/*`` output messages. Bag reading is outside
the timed loop (it is I/O); the JPEG decode is inside (each frame is a fresh copy).
``full_frame_fps`` runs the detector ``peaks``; ``full_frame_fused_fps`` the default, ``fused``
(YOLO over the colour image as well, snapping and fusion).
"""

from __future__ import annotations

import time
from pathlib import Path

from . import figure, machine

NAMES = ("full_frame_fps", "full_frame_fused_fps")
SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "note10_field.mcap"


def figures(quick: bool) -> list[dict]:
    from ..bag.reader import FrameReader
    from ..core.pipeline import Pipeline
    from ..messages.conversions import rosbags_types
    from ..messages.results import result_messages

    if not SAMPLE.is_file():
        return []
    frames = list(FrameReader(SAMPLE))
    types = rosbags_types()
    reps = 1 if quick else 3
    out = []
    for name, detector in zip(NAMES, ("peaks", "fused")):
        pipe = Pipeline(detector=detector)
        result_messages(types, pipe.process(frames[0].replace()))  # warm-up (numba, onnxruntime)
        t0 = time.perf_counter()
        n = 0
        for _ in range(reps):
            for f in frames:
                result_messages(types, pipe.process(f.replace()))  # replace(): drop the decode cache
                n += 1
        fps = n / (time.perf_counter() - t0)
        out.append(figure(name, fps, "frames/s", "—", rate=True, machine=machine(),
                          note=f"{n} note10 frames of {SAMPLE.name}, detector {detector}, messages built, no bag I/O"))
    return out
