"""``sizing_ms``: the sizes of 150 berries of one 12 MP note10 frame (:mod:`..core.sizing`,
``sizing.method = colour``: one ray cast over the image at the reduction the berries need, a
Hough reading of each on a small crop, the weighing), beside the paper's method done per crop
at full resolution (per berry a crop scaled with distance, Sobel magnitude and Hough circles:
``sizing.method = hough`` at reduction 1, crops unscaled). Both start from the image already
decoded, as the pipeline has it (the JPEG decode is the frame's, shared with YOLO).

The berries are the depth berries of the first frame of ``bags/note10_field.mcap``, repeated
with a few pixels of offset until there are 150 (the issue's count).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import figure, machine, time_calls

NAMES = ("sizing_ms",)
SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "note10_field.mcap"
N_BERRIES = 150


def figures(quick: bool) -> list[dict]:
    from ..bag.reader import FrameReader
    from ..core.berries import Berries
    from ..core.depth_berries import berries_from_peaks
    from ..core.params import PipelineParams
    from ..core.pipeline import Pipeline
    from ..core.sizing import size_berries

    if not SAMPLE.is_file():
        return []
    params = PipelineParams.defaults()
    pipe = Pipeline(params, detector="peaks", cloud=False)
    frame = next(iter(FrameReader(SAMPLE)))
    b = berries_from_peaks(pipe.depth.detect(frame), params.berry.prior_radius_mm * 1e-3)
    if len(b) == 0:
        return []
    reps = int(np.ceil(N_BERRIES / len(b)))
    rng = np.random.default_rng(0)
    idx = np.tile(np.arange(len(b)), reps)[:N_BERRIES]
    uv = b.uv_color[idx] + rng.uniform(-3, 3, (N_BERRIES, 2)) * (np.arange(N_BERRIES) >= len(b))[:, None]
    berries = Berries(b.centres_m[idx], b.radius_m[idx], uv, b.score[idx], b.source[idx])
    hough = params.replace(**{"sizing.method": "hough", "sizing.min_radius_px": 1e3,
                              "sizing.hough_max_radius_px": 1e3})
    ours_frame, paper_frame = frame.replace(), frame.replace()
    size_berries(berries, ours_frame, params)             # decode once, at the reduction each needs
    size_berries(berries, paper_frame, hough)

    def ours():
        return size_berries(berries, ours_frame, params)

    def paper():
        return size_berries(berries, paper_frame, hough)

    ms, ams = time_calls([ours, paper], repeats=3 if quick else 10, warmup=0 if quick else 1)  # both ran once above
    info = ours()[1]
    n_hough = int(np.sum(np.isfinite(paper()[0].radius_rgb_m)))
    w, h = frame.calibration.color.width, frame.calibration.color.height
    return [figure("sizing_ms", ms, "ms", "the paper's Hough per crop at full resolution", ams, machine=machine(),
                   note=f"{N_BERRIES} berries of a {w}x{h} JPEG, decoded beforehand; ours at 1/{info.reduction}, "
                        f"sizes from colour for {info.sources.get('colour', 0)}; Hough found circles for {n_hough}")]
