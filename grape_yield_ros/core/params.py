"""One parameter schema for every tunable of every stage.

Each stage's parameters are a frozen dataclass whose fields are declared once with
:func:`param` (type from the annotation, default, description, allowed range or
choices). The CLI (``--params-file``) and the ROS nodes (``declare_parameter``) both
read this schema; a bad value is refused with a :class:`ParameterError` that names
the parameter, the value and what is allowed. Defaults are the paper's values
(Parr, Legg & Alam), cited per field.

Parameter names are ``section.field`` (for example ``depth_filter.confidence_threshold``),
which is also how they appear in a ROS ``--params-file``::

    /**:
      ros__parameters:
        depth_filter:
          confidence_threshold: 0.5
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, get_type_hints

from ..errors import ParameterError


def param(default, description: str, *, lo: float | None = None, hi: float | None = None,
          choices: tuple | None = None, unit: str = ""):
    """Declare one parameter: default, description, inclusive range ``[lo, hi]`` or ``choices``."""
    return field(default=default, metadata={"description": description, "lo": lo, "hi": hi,
                                            "choices": choices, "unit": unit})


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: type
    default: Any
    description: str
    lo: float | None
    hi: float | None
    choices: tuple | None
    unit: str

    def allowed(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.type is bool:
            return "true or false"
        lo = "-inf" if self.lo is None else repr(self.lo)
        hi = "inf" if self.hi is None else repr(self.hi)
        return f"{self.type.__name__} in [{lo}, {hi}]"

    def coerce(self, value):
        """Return ``value`` converted to this parameter's type, or raise ParameterError."""
        t = self.type
        v = value
        if t is bool:
            if not isinstance(v, bool):
                raise ParameterError(self.name, value, self.allowed())
        elif t is int:
            if isinstance(v, bool) or not isinstance(v, int):
                if isinstance(v, float) and v.is_integer():
                    v = int(v)
                else:
                    raise ParameterError(self.name, value, self.allowed())
        elif t is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ParameterError(self.name, value, self.allowed())
            v = float(v)
            if math.isnan(v):
                raise ParameterError(self.name, value, self.allowed())
        elif t is str:
            if not isinstance(v, str):
                raise ParameterError(self.name, value, self.allowed())
        if self.choices is not None and v not in self.choices:
            raise ParameterError(self.name, value, self.allowed())
        if t in (int, float):
            if (self.lo is not None and v < self.lo) or (self.hi is not None and v > self.hi):
                raise ParameterError(self.name, value, self.allowed())
        return v


class StageParams:
    """Base of the per-stage frozen dataclasses; validates every field on creation."""

    SECTION: ClassVar[str] = ""

    def __post_init__(self):
        for spec in self.specs():
            object.__setattr__(self, spec.name.split(".", 1)[1], spec.coerce(getattr(self, spec.name.split(".", 1)[1])))

    @classmethod
    def specs(cls) -> list[ParamSpec]:
        hints = get_type_hints(cls)
        out = []
        for f in fields(cls):  # type: ignore[arg-type]
            md = f.metadata
            if "description" not in md:
                continue
            out.append(ParamSpec(f"{cls.SECTION}.{f.name}", hints[f.name], f.default, md["description"],
                                 md["lo"], md["hi"], md["choices"], md["unit"]))
        return out


# --------------------------------------------------------------------------- stages


@dataclass(frozen=True)
class IngestParams(StageParams):
    SECTION: ClassVar[str] = "ingest"
    pair_tolerance_ms: float = param(20.0, "largest colour/depth stamp difference paired as one frame",
                                     lo=0.0, hi=10000.0, unit="ms")
    live_settle_ms: float = param(30.0, "live nodes: commit the newest colour/depth pair once no message has "
                                        "arrived for this long, instead of waiting for the next frame to rule out "
                                        "a nearer partner; 0 = wait", lo=0.0, hi=10000.0, unit="ms")
    live_commit_ahead: bool = param(True, "live nodes: commit a colour/depth pair as soon as each stream's own "
                                          "frame period (half its shortest recent stamp interval) rules out a "
                                          "nearer partner, without waiting live_settle_ms")
    live_reliable: bool = param(False, "live nodes: subscribe to the camera topics RELIABLE instead of the sensor-data "
                                       "QoS (best effort, which matches every driver); best effort loses whole images "
                                       "over UDP, where a camera publishes from another host or without shared memory, "
                                       "but a reliable subscription hears only reliable publishers")


@dataclass(frozen=True)
class RegistrationParams(StageParams):
    SECTION: ClassVar[str] = "registration"
    apply_distortion: bool = param(True, "apply the CameraInfo lens distortion when projecting "
                                         "(the paper ignored it; Azure Kinect needs it)")
    reverse_search_px: int = param(2, "colour->depth reverse mapping: search radius in depth pixels "
                                      "around the first guess for the nearest registered pixel", lo=0, hi=20)
    cloud_color_reduction: int = param(0, "the coloured cloud samples colour from the JPEG decoded at 1/N size "
                                          "(libjpeg DCT scaling); 0 = the largest N that keeps the colour image at "
                                          "least as wide as the depth image (4 for a 12 MP phone image)",
                                       choices=(0, 1, 2, 4, 8))
    occlusion_tolerance_m: float = param(0.005, "colour->depth reverse mapping: a depth pixel is visible from the "
                                                "colour camera when within this of its z-buffer cell's nearest depth",
                                         lo=0.0, hi=0.1, unit="m")
    driver_check_tolerance_m: float = param(0.01, "the check against the driver's depth_to_rgb (azure): a depth "
                                                  "pixel mapped by this calibration is on the surface the driver "
                                                  "registered there when within this, or driver_check_tolerance_rel "
                                                  "x its depth", lo=0.0, hi=0.5, unit="m")
    driver_check_tolerance_rel: float = param(0.02, "the check against the driver's depth_to_rgb: the relative "
                                                    "part of the tolerance (x depth)", lo=0.0, hi=0.5)
    driver_check_max_in_front: float = param(0.02, "the check against the driver's depth_to_rgb: where the two "
                                                   "calibrations agree no pixel lands in front of the nearest surface "
                                                   "the driver saw there (its z-buffer keeps the nearest); above this "
                                                   "share of such pixels the frame's calibration is reported as "
                                                   "disagreeing", lo=0.0, hi=1.0)


@dataclass(frozen=True)
class DepthFilterParams(StageParams):
    SECTION: ClassVar[str] = "depth_filter"
    confidence_threshold: float = param(0.5, "drop depth pixels whose confidence is below this (paper s.3: 50%)",
                                        lo=0.0, hi=1.0)
    max_depth_m: float = param(0.0, "drop depth beyond this range; 0 keeps all (paper s.4.1.1 used 0.3 m for lab scans)",
                               lo=0.0, hi=20.0, unit="m")
    min_depth_m: float = param(0.0, "drop depth nearer than this; 0 keeps all", lo=0.0, hi=20.0, unit="m")
    ir_zero_confidence: float = param(20.0, "Azure Kinect: active-IR amplitude (mono16 counts) that maps to confidence 0; "
                                            "confidence = clip((IR - zero) / (full - zero), 0, 1)", lo=0.0, hi=65535.0)
    ir_full_confidence: float = param(180.0, "Azure Kinect: active-IR amplitude that maps to confidence 1 (with the "
                                             "defaults the 0.5 threshold keeps IR >= 100 counts)", lo=1.0, hi=65535.0)
    ir_reference_percentile: float = param(95.0, "Azure Kinect: confidence relative to the frame's own IR level, this "
                                                 "percentile of the IR over the pixels with depth (the bright, near "
                                                 "returns), so that no absolute count (sensor gain, exposure, the "
                                                 "simulator's scale) matters; 0: the absolute counts "
                                                 "ir_zero_confidence / ir_full_confidence", lo=0.0, hi=100.0)
    ir_zero_fraction: float = param(0.06, "Azure Kinect, relative: IR / reference that maps to confidence 0",
                                    lo=0.0, hi=10.0)
    ir_full_fraction: float = param(0.53, "Azure Kinect, relative: IR / reference that maps to confidence 1 (with "
                                          "the defaults the 0.5 threshold keeps IR >= 0.3 of the reference)",
                                    lo=0.0, hi=10.0)


@dataclass(frozen=True)
class BerryParams(StageParams):
    SECTION: ClassVar[str] = "berry"
    prior_radius_mm: float = param(7.0, "berry radius assumed where no size estimate exists yet: the peak "
                                        "is pushed back along its ray by this (paper eq. 9-10)",
                                   lo=1.0, hi=30.0, unit="mm")


@dataclass(frozen=True)
class YieldParams(StageParams):
    SECTION: ClassVar[str] = "yield"
    berry_density_g_per_ml: float = param(1.08, "berry density used to turn volume into mass", lo=0.5, hi=2.0,
                                          unit="g/ml")


@dataclass(frozen=True)
class PeakParams(StageParams):
    SECTION: ClassVar[str] = "peaks"
    min_persistence_mm: float = param(
        1.0, "keep depth peaks whose persistence (peak height over the saddle that joins it to an older peak, on "
             "the smoothed depth) is at least this. Not given by the paper: ToF noise is about 1 mm at 0.3 m "
             "(integer mm on the phone), about 0.2 mm after the 5x5 mean, so 1 mm is 5 sigma of the smoothed "
             "noise, while a fully visible berry's cap rises 2-10 mm over the saddles around it",
        lo=0.0, hi=1000.0, unit="mm")
    noise_ref_depth_m: float = param(0.3, "beyond this depth the persistence threshold grows as (z / ref)^2, as ToF "
                                          "noise does (the return falls as 1/z^2); 0 = one threshold for all depths",
                                     lo=0.0, hi=20.0, unit="m")
    smooth_px: int = param(5, "NaN-aware box mean (this many px square) of the filtered depth before the peaks, "
                              "as findpeaks denoises by default; the paper's 5x5 window (s.4.4). 1 = off",
                           lo=1, hi=31, unit="px")
    method: str = param("convexity", "berry candidates: 'persistence' (the paper's peaks + SDF edge filter), 'convexity' "
                                "(berry-convex regions of the depth, core/convexity.py: also finds berries whose apex "
                                "is hidden) or 'both' (persistence peaks that are berry-convex at their pixel, plus "
                                "convex regions no peak explains)", choices=("persistence", "convexity", "both"))
    convex_sigma_radii: float = param(0.2, "convexity: smoothing scale as a fraction of the expected berry radius in "
                                            "px at each pixel's depth (r_px = berry.prior_radius_mm * f / z)",
                                      lo=0.05, hi=2.0)
    convex_min_sigma_px: float = param(1.4, "convexity: the smoothing is at least this many px (a second difference "
                                            "needs a few pixels of support, however small the berry)", lo=0.5, hi=20.0,
                                       unit="px")
    convex_min_radius_px: float = param(4.5, "convexity: berries are looked for only where the expected berry radius is "
                                             "at least this many px (r_px = prior radius * f / z): below about two "
                                             "widths of the smallest smoothing (box passes of width 5: sigma 2 px) a "
                                             "berry's curvature cannot be measured (Azure NFOV: nearer than 0.78 m)",
                                        lo=0.0, hi=100.0, unit="px")
    convex_step_sigmas: float = param(0.5, "convexity: second differences with a step of this x sigma px, on the "
                                           "depth smoothed by this x sigma (1 px steps on the sigma-smoothed map where "
                                           "the step rounds to 1): the same scale, half the biased band along "
                                           "silhouettes and occlusions", lo=0.05, hi=1.0)
    convex_min_curvature: float = param(0.3, "convexity: a pixel is berry-convex when its smaller principal "
                                             "curvature is at least this / prior radius (a sphere of the prior "
                                             "radius: 1; a leaf or a cane: ~0)", lo=0.0, hi=10.0)
    convex_max_curvature: float = param(12.0, "convexity: ... and its mean curvature at most this / prior radius "
                                              "(ToF scattering sharpens berry caps, paper Fig. 6)", lo=0.1, hi=100.0)
    convex_min_area: float = param(0.08, "convexity: smallest convex region, as a fraction of the expected berry disk "
                                         "pi r_px^2", lo=0.0, hi=10.0)
    convex_min_area_occluded: float = param(0.02, "convexity: a region smaller than convex_min_area but at least this "
                                                  "(fraction of pi r_px^2) is still a berry when its sphere is hidden "
                                                  "behind something nearer (convex_occluded_fraction)", lo=0.0, hi=10.0)
    convex_occluded_fraction: float = param(0.35, "convexity: ... at least this fraction of the sphere's projected disk "
                                                 "is nearer than the sphere by more than convex_occluder_radii",
                                            lo=0.0, hi=1.0)
    convex_occluder_radii: float = param(0.5, "convexity: ... prior radii in front of the sphere's surface to count as "
                                              "an occluder", lo=0.0, hi=10.0)
    convex_min_evidence: float = param(5.0, "convexity, in frames whose noise is spatially correlated "
                                            "(convex_evidence_min_ratio): a candidate is kept only when the depth over "
                                            "its whole berry shows a sphere's relief by at least this many noise stds, "
                                            "the noise measured in the frame at that scale (core/depth_evidence.py); "
                                            "0: no such test", lo=0.0, hi=100.0)
    convex_min_evidence_occluded: float = param(2.5, "convexity: ... this many for a candidate whose sphere is hidden "
                                                     "behind something nearer (convex_occluded_fraction of its disk): "
                                                     "its own pixels are few, and the occluder is evidence of its own",
                                                lo=0.0, hi=100.0)
    convex_evidence_min_ratio: float = param(1.4, "convexity: the berry-scale evidence is asked for in frames whose "
                                                  "depth noise is spatially correlated, which the fine-scale tests "
                                                  "(independent pixels) understate: Immerkaer's operator dilated to 3 px "
                                                  "reads at least this x the undilated one (1 on white noise, 1.9 for "
                                                  "a correlation of 0.5 px; convexity.correlation_ratio), or where too few "
                                                  "pixels tell; 0: always",
                                             lo=0.0, hi=100.0)
    convex_fragment_area: float = param(0.04, "convexity: where the berry-scale evidence is asked for, a convex "
                                              "region down to this fraction of pi r_px^2 (below convex_min_area) is a "
                                              "candidate too: a berry's region that correlated noise broke up; it "
                                              "needs the evidence and a berry found whole beside it; 0 = off",
                                        lo=0.0, hi=10.0)
    convex_fragment_neighbour_radii: float = param(2.5, "convexity: ... within this many prior radii (3D centres; "
                                                        "touching berries: 2)", lo=0.0, hi=100.0)
    convex_evidence_behind_radii: float = param(1.0, "convexity: in that fit, disk pixels farther than the sphere's "
                                                     "centre by this many prior radii are background, not the berry",
                                                lo=0.1, hi=10.0)
    convex_max_area: float = param(2.0, "convexity: largest convex region, fraction of pi r_px^2 (larger: not one "
                                        "berry)", lo=0.1, hi=100.0)
    convex_jump_radii: float = param(0.5, "convexity: a step between 4-neighbours larger than this many prior radii "
                                          "(and than convex_jump_slope pixel pitches) cuts the surface (occlusions, "
                                          "strings in front of leaves)", lo=0.05, hi=10.0)
    convex_jump_slope: float = param(7.0, "convexity: ... the step a surface at this slope (dz/dx; 7 = 82 deg) gives "
                                          "over one pixel pitch z / f; keeps steep berry rims, and follows the pitch "
                                          "at range", lo=0.0, hi=100.0)
    convex_jump_sigmas: float = param(4.0, "convexity: ... and than this many standard deviations of the difference "
                                           "of two pixels' depth noise (robust local estimate): noise is no occlusion",
                                      lo=0.0, hi=100.0)
    convex_noise_sigmas: float = param(0.5, "convexity: a pixel's curvature counts only where it is at least this many "
                                            "standard deviations of the curvature its local depth noise gives (range- "
                                            "and amplitude-aware: ToF noise grows with range, falls with amplitude)",
                                       lo=0.0, hi=100.0)
    convex_min_significance: float = param(0.8, "convexity: a region's mean curvature over its noise standard deviation "
                                                "(given its number of independent samples) must be at least this",
                                           lo=0.0, hi=1000.0)
    convex_min_isotropy: float = param(0.3, "convexity: a region's mean smaller over mean larger principal curvature "
                                            "must be at least this (a sphere: 1; a cane or a leaf fold, convex one way "
                                            "only: ~0)", lo=0.0, hi=1.0)
    convex_levels: int = param(2, "convexity: regions are taken at thresholds convex_min_curvature * 2^k, k < this "
                                  "(touching berries joined at the lowest come apart higher)", lo=1, hi=6)
    ir_domes: bool = param(True, "where the frame carries an active-IR image (Azure Kinect), also find berries as "
                                 "shaded domes in IR * range^2 (core/ir_domes.py): a diffuse sphere lit from the "
                                 "camera is bright at its centre and dark at its silhouette, half-hidden or not. Added "
                                 "to the convexity berries ('convexity' and 'both' only)")
    ir_min_response: float = param(0.18, "IR domes: smallest centre-surround contrast of a candidate ((centre - "
                                         "surround) / surround of IR * range^2 at the expected berry radius)",
                                   lo=0.0, hi=10.0)
    ir_min_ncc: float = param(0.6, "IR domes: smallest correlation of the candidate's own pixels with the Lambert dome "
                                   "sqrt(1 - rho^2)", lo=-1.0, hi=1.0)
    ir_max_residual: float = param(0.22, "IR domes: largest RMS residual of the dome fit, as a fraction of its peak",
                                   lo=0.0, hi=10.0)
    ir_min_valid: float = param(0.85, "IR domes: smallest fraction of the dome's disk with valid depth (a berry is "
                                      "solid; netting and cane edges are not)", lo=0.0, hi=1.0)
    ir_max_behind: float = param(0.3, "IR domes: largest fraction of the disk more than 1.5 prior radii behind the "
                                      "candidate's surface (background seen past it: not one berry's disk)",
                                 lo=0.0, hi=1.0)
    ir_search_radii: float = param(0.6, "IR domes: the dome's centre is searched this many radii around the contrast "
                                        "peak (on a partly hidden berry the peak sits on the visible part)",
                                   lo=0.0, hi=2.0)
    ir_min_radius_px: float = param(4.0, "IR domes: looked for only where the dome's radius is at least this many px",
                                    lo=0.0, hi=100.0, unit="px")
    ir_small_radius: float = param(0.7, "IR domes: after the domes of the prior radius, domes of this fraction of it "
                                        "(small berries, and the visible part of half-hidden ones); 0 = none",
                                   lo=0.0, hi=1.0)
    saturation_voids: bool = param(True, "also find berries whose centre reads no depth (core/voids.py): a near "
                                         "berry's centre returns more light than the sensor measures, leaving a "
                                         "void ringed by its shoulders; a prior-radius sphere fitted to the ring "
                                         "('convexity' and 'both' only)")
    void_max_ratio: float = param(0.8, "saturated voids: largest robust residual sum of the sphere fit over that of a "
                                       "plane on the same ring pixels", lo=0.0, hi=10.0)
    void_min_fill: float = param(0.35, "saturated voids: smallest fraction of the berry's disk outside the void "
                                      "that its surface fills", lo=0.0, hi=1.0)
    void_confidence_quantile: float = param(0.9, "saturated voids: the void's boundary must be at least this "
                                                  "quantile of the frame's valid confidence (a void for want of "
                                                  "signal is ringed by weak returns)", lo=0.0, hi=1.0)
    merge_radii: float = param(1.0, "candidates whose sphere centres are closer than this many prior radii are one "
                                    "berry", lo=0.0, hi=5.0)
    max_peaks: int = param(2000, "keep at most this many peaks (the most persistent) after the edge filter, which "
                                 "bounds the autoencoder's work on pathological maps", lo=1, hi=1000000)


@dataclass(frozen=True)
class EdgeParams(StageParams):
    SECTION: ClassVar[str] = "edges"
    min_edge_distance_px: float = param(7.0, "drop peaks closer than this to an edge of the valid-depth mask, by its "
                                             "signed distance field (paper s.3: 7 px)", lo=0.0, hi=200.0, unit="px")
    min_edge_distance_mm: float = param(0.0, "if > 0, replaces min_edge_distance_px by a distance on the object, "
                                             "turned into pixels by each peak's depth (px = mm * f / z; the paper's "
                                             "future work)", lo=0.0, hi=200.0, unit="mm")
    image_border_is_edge: bool = param(True, "treat the image border as an edge (a surface cut by the border makes "
                                             "false peaks there)")
    depth_jump_mm: float = param(0.0, "if > 0, a step of more than this between 4-neighbours also counts as an edge "
                                      "(occlusion boundaries in front of a valid background); 0 = the paper's mask only",
                                 lo=0.0, hi=1000.0, unit="mm")


@dataclass(frozen=True)
class AutoencoderParams(StageParams):
    SECTION: ClassVar[str] = "autoencoder"
    enabled: bool = param(False, "reject candidates whose autoencoder reconstruction error is an outlier (paper "
                                 "s.4.1.2). It raises the precision of peaks.method=persistence (the paper's "
                                 "method: 0.975 -> 0.992 on note10 and 0.202 -> 0.969 on Azure simulator field "
                                 "frames) but with the default convexity method, whose precision is already ~1.0, it "
                                 "only costs recall (note10 0.864 -> 0.632), so it is off by default")
    model_path: str = param("", "ONNX autoencoder; empty = the model shipped in grape_yield_ros/models/autoencoder.onnx")
    mad_factor: float = param(2.0, "outlier if MSE > median + mad_factor * MAD of the training MSEs (paper: 2)",
                              lo=0.0, hi=100.0)
    submap_radii: float = param(1.4, "training: side of the sub-map around each candidate in expected berry radii "
                                     "(r_px = berry.prior_radius_mm * f / z), sampled at 32x32: the paper's 20 px at its "
                                     "geometry (Note 10+, f ~ 512 px, 0.25 m: r_px = 14.3). 0 = the paper's fixed "
                                     "submap_px window; at run time the model's metadata wins", lo=0.0, hi=20.0)
    depth_range_radii: float = param(2.86, "training: sub-map depths behind the candidate are scaled by this many "
                                           "prior radii to 0..1 (the paper's 20 mm range is 2.86 x 7 mm); at run time "
                                           "the model's metadata wins", lo=0.1, hi=100.0)
    submap_px: int = param(20, "training: side of the depth sub-map around each peak (paper: 20); at run time the "
                               "model's metadata wins", lo=4, hi=128, unit="px")
    depth_range_mm: float = param(20.0, "training: sub-map depths behind the peak are scaled by this to 0..1 "
                                        "(clipped; invalid = 1); at run time the model's metadata wins",
                                  lo=1.0, hi=500.0, unit="mm")


@dataclass(frozen=True)
class YoloParams(StageParams):
    SECTION: ClassVar[str] = "yolo"
    model_path: str = param("", "ONNX YOLO berry/bunch model (from train-yolo); empty = the model shipped in "
                                "grape_yield_ros/models/yolo_berries.onnx")
    conf_threshold: float = param(0.25, "keep boxes whose class score is at least this", lo=0.0, hi=1.0)
    iou_threshold: float = param(0.5, "class-aware NMS: drop a box overlapping a better one of its class by more "
                                      "than this intersection over union", lo=0.0, hi=1.0)
    max_detections: int = param(3000, "at most this many boxes per image", lo=1, hi=100000)
    provider: str = param("auto", "onnxruntime execution provider: auto (CUDA where this onnxruntime has it, else "
                                  "CPU), cpu or cuda", choices=("auto", "cpu", "cuda"))
    threads: int = param(0, "onnxruntime intra-op threads; 0 = its default (one per core)", lo=0, hi=256)
    precision: str = param("auto", "the shipped model's copy to run: int8 (yolo_berries_int8.onnx, made by "
                                   "quantize-yolo from the float one), float, or auto (int8 on the CPU provider, float "
                                   "on CUDA); a model_path of your own runs as it is",
                           choices=("auto", "int8", "float"))
    tile_overlap: float = param(0.25, "overlap of neighbouring tiles, as a fraction of the tile (the model's input "
                                      "size); more than the largest berry at that scale", lo=0.0, hi=0.9)
    max_upscale: float = param(2.0, "the finest image scale looked at: small berries (a far Kinect frame) are "
                                    "enlarged up to this factor to reach the size the model learnt", lo=1.0, hi=8.0)
    near_depth_percentile: float = param(5.0, "process: the bunch of interest is the nearest thing in view; its front "
                                              "is this percentile of the frame's valid depth", lo=0.0, hi=100.0)
    depth_range_factor: float = param(1.5, "process: its berries lie up to this many times that depth, which sets "
                                           "the finest image scale looked at (the smallest berry expected)",
                                      lo=1.0, hi=10.0)
    min_size_fraction: float = param(0.6, "the finest scale enlarges the smallest expected berry to at least this "
                                          "fraction of the berry size the model learnt (its metadata)", lo=0.1, hi=2.0)


@dataclass(frozen=True)
class SnapParams(StageParams):
    SECTION: ClassVar[str] = "snapping"
    enabled: bool = param(True, "move each YOLO berry from its box centre to the depth peak it sits on (paper s.4.4); "
                                "off: the depth under the box centre")
    alpha: float = param(0.5, "gradient descent step: pixels per mm/px of depth gradient (paper eq. 5-8: 0.5)",
                         lo=0.0, hi=10.0)
    iterations: int = param(50, "gradient descent iterations (paper: 50)", lo=0, hi=1000)
    max_travel_px: float = param(15.0, "a point that travels further than this (depth px), or further than half "
                                       "its box, keeps its start: it walked off its berry (paper: 15 px)", lo=0.0, hi=200.0, unit="px")
    min_box_radius_mm: float = param(2.0, "a YOLO berry whose box, at the depth it lands on, is a berry smaller "
                                          "than this radius is no berry (netting, a bud); half-hidden berries have "
                                          "small boxes, so keep it low", lo=0.0, hi=100.0, unit="mm")
    min_depth_fill: float = param(0.3, "a YOLO berry needs registered valid depth at this fraction of a 7x7 grid over "
                                       "the inner 60 % of its box (a berry is an opaque solid; netting against the sky, "
                                       "a gap between leaves are not)", lo=0.0, hi=1.0)
    max_box_radius_mm: float = param(16.0, "... or larger than this radius (a leaf, a far bunch seen as one berry)",
                                     lo=0.0, hi=1000.0, unit="mm")


@dataclass(frozen=True)
class FusionParams(StageParams):
    SECTION: ClassVar[str] = "fusion"
    merge_radii: float = param(0.6, "--detector fused/yolo: snapped YOLO berries closer than this many berry "
                                    "radii (3D) converged on one berry and are merged", lo=0.0, hi=10.0)
    claim_radii: float = param(1.0, "--detector fused: a YOLO berry and a depth berry within this many radii "
                                    "(3D) are one berry (source fused)", lo=0.0, hi=10.0)
    ray_claim_radii: float = param(0.5, "--detector fused: then an unpaired YOLO berry claims an unclaimed depth "
                                        "berry whose centre lies within this many radii of its line of sight (a box "
                                        "on a half-hidden berry snaps onto the berry in front); 0 = off", lo=0.0,
                                   hi=10.0)
    ray_claim_front_radii: float = param(3.0, "--detector fused: ... with the YOLO berry's centre in front of the "
                                              "depth berry's by at most this many radii", lo=0.0, hi=100.0)
    image_claim_radii: float = param(0.5, "--detector fused: then an unpaired YOLO box claims an unclaimed depth "
                                          "berry whose centre projects within this fraction of the berry's image "
                                          "radius of the box's centre (colour image); 0 = off", lo=0.0, hi=2.0)
    support_radii: float = param(4.0, "--detector fused: a YOLO berry that no depth berry confirms is kept only "
                                      "where a depth berry lies within this many radii (it is in a bunch); 0 = "
                                      "keep them all", lo=0.0, hi=1000.0)
    patch_radii: float = param(3.0, "--detector fused: ... or where other boxes within this many radii spread over "
                                    "a surface, as a bunch's berries do (not in a row along a cane)", lo=0.0,
                               hi=100.0)
    patch_min_neighbours: int = param(3, "--detector fused: ... at least this many of them", lo=1, hi=100)
    patch_min_spread: float = param(0.15, "--detector fused: ... their second principal axis at least this fraction "
                                          "of the first (1 = round, 0 = a line)", lo=0.0, hi=1.0)
    knn_k: int = param(3, "--detector fused: drop berries whose k nearest neighbours are far (isolated false "
                          "berries); 0 = off", lo=0, hi=50)
    knn_max_radii: float = param(8.0, "--detector fused: ... further than this many radii (their median)",
                                 lo=0.0, hi=1000.0)
    bunch_link_radii: float = param(2.5, "every detector: berries whose centres lie within this many radii are "
                                         "one bunch (touching berries: 2; a little more for berries larger than "
                                         "the prior)", lo=0.0, hi=100.0)
    background_behind_m: float = param(0.10, "every detector: a bunch whose median depth lies further than this "
                                             "behind the largest bunch's is a background bunch, and its berries "
                                             "are dropped (a bunch's visible berries lie within a few cm of its "
                                             "median depth); 0 = keep every bunch (a rover that counts a whole "
                                             "canopy)", lo=0.0, hi=100.0, unit="m")


@dataclass(frozen=True)
class SizingParams(StageParams):
    SECTION: ClassVar[str] = "sizing"
    method: str = param("colour", "each berry's radius: colour (its silhouette edge in the colour image, weighed "
                                  "against the frame's other berries by its own measurement error), hough (paper "
                                  "s.5.1: Hough circles on a crop), grown (paper s.5.2: sphere growing), prior "
                                  "(berry.prior_radius_mm for every berry)",
                        choices=("colour", "hough", "depth", "grown", "prior"))
    min_radius_px: float = param(20.0, "decode the colour image at the largest reduction (1, 2, 4, 8) that keeps "
                                       "a prior-sized berry of the frame at least this many pixels in radius",
                                 lo=1.0, hi=1000.0, unit="px")
    search_lo: float = param(0.5, "look for a berry's edge from this fraction of the prior's projected radius...",
                             lo=0.05, hi=1.0)
    search_hi: float = param(1.3, "... to this multiple of it (beyond it lies the next berry's edge)", lo=1.0, hi=3.0)
    rays: int = param(48, "rays cast from each berry's centre to find its edge", lo=8, hi=360)
    keep_rays: float = param(0.5, "the share of rays, those with the strongest edge, that the circle is fitted to "
                                  "(the others cross a neighbour that hides the edge)", lo=0.1, hi=1.0)
    fit_centre_min_px: float = param(12.0, "fit each berry's centre along with its edge where its prior radius "
                                           "is at least this many pixels of the image sized in (below it, three "
                                           "unknowns on a few-pixel circle are ill-posed: the detection's centre is "
                                           "kept)", lo=0.0, hi=1000.0, unit="px")
    min_rays: int = param(8, "a berry with fewer rays consistent with its circle has no colour size", lo=3, hi=360)
    shape: str = param("circle", "colour: the silhouette's shape. circle; or ellipse (paper s.5.1's option): an "
                                 "ellipse through the circle's edges, the berry a spheroid whose unseen axis is the "
                                 "shorter seen one, its radius the volume-equivalent (a b^2)^(1/3) of the semi-axes "
                                 "a >= b; where the centre is not fitted (small berries), the circle",
                       choices=("circle", "ellipse"))
    edge_outer_fraction: float = param(0.5, "colour: a ray's edge is its outermost fall at least this fraction "
                                            "as steep as its steepest (a highlight's fall and the limb's shading "
                                            "lie inside the silhouette); 1: the steepest fall", lo=0.05, hi=1.0)
    rescale_min_px: float = param(12.0, "colour: look again for the edges over the frame's own berry scale "
                                        "(the first pass's median size) where that is larger than the prior, or "
                                        "where the prior radius is at least this many pixels of the image sized "
                                        "in (on fewer an edge reads inside the silhouette)", lo=0.0, hi=1000.0,
                                  unit="px")
    relative_floor: float = param(0.05, "the least relative error of one colour size: a berry is no sphere, and "
                                         "its silhouette shows two of its three axes (a prolate berry 1.15 times "
                                         "as long as wide looks 2 % larger side-on, 5 % smaller end-on, than its "
                                         "volume's radius)", lo=0.0, hi=1.0)
    edge_floor_px: float = param(1.0, "the least error of an edge's position, full-resolution pixels (blur, "
                                      "demosaicing and JPEG blocks): small berries in pixels lean on the frame's "
                                      "size", lo=0.0, hi=10.0, unit="px")
    min_berries: int = param(5, "the frame's own berry size (the centre colour sizes are weighed towards) needs "
                                "this many colour sizes; fewer: berry.prior_radius_mm", lo=1, hi=1000)
    with_hough: bool = param(True, "colour: also read each silhouette with the paper's Hough circle and take "
                                    "the mean of the two where they agree")
    hough_agree: float = param(0.15, "colour with_hough: the two readings agree within this fraction", lo=0.0,
                               hi=1.0)
    hough_max_radius_px: float = param(24.0, "hough: crops are scaled so that the prior radius is at most this "
                                             "many pixels", lo=4.0, hi=1000.0, unit="px")
    hough_crop_radii: float = param(2.0, "hough: the crop's half side, in prior projected radii (the paper's "
                                          "480x480 crop at 4032x3024 scaled with distance)", lo=1.0, hi=10.0)
    depth_fit_radii: float = param(0.7, "depth: fit the berry's depth within this many prior radii of its apex "
                                        "(beyond it the cap meets its neighbours)", lo=0.1, hi=2.0)
    depth_min_pixels: int = param(12, "depth: a berry needs this many valid depth samples to be sized",
                                  lo=4, hi=1000)
    r_max_mm: float = param(10.0, "grown: the largest radius a sphere may reach (paper: 10 mm)", lo=1.0, hi=50.0,
                            unit="mm")
    grow_step_mm: float = param(0.2, "grown: growth per iteration (paper: 0.2 mm)", lo=0.001, hi=5.0, unit="mm")
    grow_overlap: float = param(0.5, "grown: a sphere shrinks once it overlaps a neighbour by more than this "
                                     "fraction of its radius (paper: 50 %)", lo=0.0, hi=2.0)
    grow_shrink: float = param(0.1, "grown: a shrinking sphere loses this fraction of its overlap per iteration "
                                    "(paper: 10 %)", lo=0.0, hi=1.0)
    grow_iterations: int = param(60, "grown: iterations (fixed, paper s.5.2)", lo=1, hi=10000)
    grow_start_mm: float = param(4.0, "grown: every sphere's starting radius", lo=0.1, hi=50.0, unit="mm")


@dataclass(frozen=True)
class ViewsParams(StageParams):
    SECTION: ClassVar[str] = "views"
    enabled: bool = param(True, "per-bag totals count a berry seen in several frames once (frames registered "
                                "onto each other by their berries, :mod:`core.views`); off: the frames' sum")
    match_radii: float = param(0.6, "after registration, a berry within this many radii (the berries' median) of "
                                    "a known one is that berry again", lo=0.05, hi=5.0)
    max_rotation_deg: float = param(15.0, "... and the registration turns the bunch by at most this much (a "
                                          "turntable step, a rover's turn between frames); unrelated bunches align "
                                          "at any angle", lo=0.0, hi=180.0, unit="deg")
    min_overlap: float = param(0.45, "a frame shows the bunch of the frame before when this share of the smaller "
                                     "berry set lands on the other's berries (by chance alone a disc of 0.6 radii "
                                     "around each berry covers 28 % of a packed bunch's face)", lo=0.0, hi=1.0)
    min_berries: int = param(8, "fewer berries than this cannot be registered: such frames in the same place as "
                                "the frame before overlap it unresolved (its group keeps its largest frame)",
                             lo=3, hi=1000)


#: Every stage section, in pipeline order. Later stages append theirs here.
SECTIONS: tuple[type[StageParams], ...] = (
    IngestParams, RegistrationParams, DepthFilterParams, PeakParams, EdgeParams, AutoencoderParams, YoloParams,
    SnapParams, FusionParams, SizingParams, BerryParams, YieldParams, ViewsParams,
)


#: Per sensor profile, the values that differ from the defaults (config/<profile>.yaml).
PROFILE_OVERRIDES: dict[str, dict[str, Any]] = {
    "note10": {},
    "azure_kinect": {},
}


def profile_defaults(profile: str) -> "PipelineParams":
    """The defaults for one sensor profile (what ``config/<profile>.yaml`` ships)."""
    if profile not in PROFILE_OVERRIDES:
        raise ParameterError("profile", profile, "one of " + ", ".join(PROFILE_OVERRIDES))
    return PipelineParams.defaults().replace(**PROFILE_OVERRIDES[profile])


def all_specs() -> dict[str, ParamSpec]:
    """``{"section.name": ParamSpec}`` for every parameter of every stage."""
    return {s.name: s for cls in SECTIONS for s in cls.specs()}


@dataclass(frozen=True)
class PipelineParams:
    """All stages' parameters; ``params.section_name`` gives that stage's frozen dataclass."""

    sections: dict

    def __getattr__(self, name):
        try:
            return self.__dict__["sections"][name]
        except KeyError:
            raise AttributeError(name) from None

    @classmethod
    def defaults(cls) -> "PipelineParams":
        return cls({c.SECTION: c() for c in SECTIONS})

    @classmethod
    def from_flat(cls, values: dict[str, Any], base: "PipelineParams | None" = None) -> "PipelineParams":
        """Build from ``{"section.name": value}``; unknown names are refused."""
        specs = all_specs()
        base = base or cls.defaults()
        per: dict[str, dict[str, Any]] = {}
        for name, value in values.items():
            if name not in specs:
                raise ParameterError(name, value, "a known parameter (see `grape-yield params`)")
            sec, key = name.split(".", 1)
            per.setdefault(sec, {})[key] = value
        secs = dict(base.sections)
        for c in SECTIONS:
            if c.SECTION in per:
                secs[c.SECTION] = dataclasses.replace(secs[c.SECTION], **per[c.SECTION])
        return cls(secs)

    def to_flat(self) -> dict[str, Any]:
        out = {}
        for c in SECTIONS:
            sec = self.sections[c.SECTION]
            for spec in c.specs():
                out[spec.name] = getattr(sec, spec.name.split(".", 1)[1])
        return out

    def replace(self, **flat) -> "PipelineParams":
        """``params.replace(**{"peaks.min_persistence_mm": 3.0})``."""
        return PipelineParams.from_flat(flat, base=self)


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def load_params_file(path, node_name: str | None = None) -> PipelineParams:
    """Read a ROS 2 ``--params-file`` YAML into :class:`PipelineParams`.

    Entries under ``/**`` (or ``**``) apply to every node; with ``node_name`` the
    entries under that node's name (with or without leading ``/``) apply on top.
    Parameters not in the schema (node-local ones such as ``use_sim_time``) are
    ignored only if their section is not a stage section.
    """
    import yaml

    try:
        with open(path) as fh:
            doc = yaml.safe_load(fh) or {}
    except OSError as exc:
        raise ParameterError("--params-file", str(path), f"a readable file ({exc.strerror})") from exc
    except yaml.YAMLError as exc:
        raise ParameterError("--params-file", str(path), f"valid YAML ({exc})") from exc
    if not isinstance(doc, dict):
        raise ParameterError("--params-file", str(path), "a mapping of node names to ros__parameters")
    merged: dict[str, Any] = {}
    keys = ["/**", "**"] + ([node_name, "/" + node_name.lstrip("/")] if node_name else [])
    for key in keys:
        entry = doc.get(key)
        if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict):
            merged.update(flatten(entry["ros__parameters"]))
    section_names = {c.SECTION for c in SECTIONS}
    stage_values = {k: v for k, v in merged.items() if k.split(".", 1)[0] in section_names}
    return PipelineParams.from_flat(stage_values)


def dump_params_file(params: PipelineParams, node_name: str = "/**", extra: dict | None = None) -> str:
    """The params-file YAML text for ``params`` (nested per section); ``extra``: node-level
    parameters written first (``profile``)."""
    import yaml

    nested: dict[str, Any] = dict(extra or {})
    for name, value in params.to_flat().items():
        sec, key = name.split(".", 1)
        nested.setdefault(sec, {})[key] = value
    return yaml.safe_dump({node_name: {"ros__parameters": nested}}, sort_keys=False)
