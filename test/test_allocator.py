"""The C allocator's settings (grape_yield_ros.allocator): a stream of frames reuses its memory."""

import subprocess
import sys
from pathlib import Path

import pytest

BAG = Path(__file__).resolve().parents[1] / "bags" / "azure_kinect_field.mcap"

# the depth stage over the Azure sample's frames, then again: page faults per frame of the second pass
PROBE = r"""
import resource, sys
from grape_yield_ros.allocator import keep_frame_buffers
if sys.argv[1] == "set" and not keep_frame_buffers():
    print("unsupported"); sys.exit(0)
from grape_yield_ros.bag.reader import FrameReader
from grape_yield_ros.core.depth_berries import DepthBerryDetector
from grape_yield_ros.core.params import profile_defaults
r = FrameReader(sys.argv[2])
frames = [f.replace(color=None, color_compressed=None) for f in r]
det = DepthBerryDetector(profile_defaults(r.profile), None)
for f in frames + frames:
    det.detect(f)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for f in frames + frames:
    det.detect(f)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / (2 * len(frames)))
"""


def test_frames_reuse_their_memory_once_the_thresholds_are_set():
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's mallopt only")
    out = subprocess.run([sys.executable, "-c", PROBE, "set", str(BAG)], capture_output=True, text=True,
                         timeout=300, check=True).stdout.split()[-1]
    if out == "unsupported":
        pytest.skip("this C library has no mallopt")
    # a 640x576 frame's arrays are some 10 MB (2500 pages): at most a few new pages a frame
    assert float(out) < 100, out
