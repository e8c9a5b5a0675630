"""The bad-input corpus: every kind of broken input a user can hand the pipeline, in one place.

Each kind is a small generator (a bag rewritten from a valid one, a damaged file, a bad
parameter) and the outcome the project promises for it: a clear error that names what is
wrong (exit status 1 or 2, no traceback), or the frame skipped and counted. In every case
no output file is left half-written: every file under OUT is complete and parses, and no
temporary file remains.

``test_corpus_size`` holds the count of kinds at no fewer than the issue's 25.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synthbag import render_depth, small_calibration, sphere_grid, write_note10_bag

from grape_yield_ros import cli
from grape_yield_ros.messages import profiles as P

KINDS: dict[str, tuple[str, object]] = {}
T0 = 1_700_000_000_000_000_000


def kind(category: str):
    """Register a corpus kind: ``fn(tmp_path)`` builds the input and checks the outcome."""
    def deco(fn):
        KINDS[fn.__name__.removeprefix("k_")] = (category, fn)
        return fn
    return deco


# ---------------------------------------------------------------------------------------------
# generators and checks
# ---------------------------------------------------------------------------------------------

def good_bag(tmp_path, frames=2) -> Path:
    path = tmp_path / "good.mcap"
    if not path.exists():
        write_note10_bag(path, frames=frames)
    return path


def rewrite(src: Path, dst: Path, edit) -> Path:
    """Copy bag ``src`` to ``dst`` through ``edit(topic, msg, n) -> msg | None`` (None drops it;
    ``n`` counts that topic's messages)."""
    from mcap.reader import make_reader

    from grape_yield_ros.bag.writer import _BagWriterBase
    from grape_yield_ros.messages.typestore import get_typestore

    ts = get_typestore()
    seen: dict[str, int] = {}
    w = _BagWriterBase(dst, overwrite=True, compression=None)
    with open(src, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            msg = ts.deserialize_cdr(message.data, schema.name)
            n = seen.get(channel.topic, 0)
            seen[channel.topic] = n + 1
            out = edit(channel.topic, msg, n)
            if out is not None:
                w.write(channel.topic, schema.name, out, message.log_time,
                        transient_local=channel.topic == P.TF_STATIC_TOPIC)
    w.close()
    return dst


def with_fields(msg, **kw):
    import dataclasses

    return dataclasses.replace(msg, **kw)


def depth_image(msg, depth_mm: np.ndarray):
    """``msg`` (a 16UC1 depth Image) carrying ``depth_mm`` instead."""
    d = np.ascontiguousarray(depth_mm, dtype="<u2")
    return with_fields(msg, data=d.view(np.uint8).ravel().copy(), step=d.shape[1] * 2)


def process(capsys, *argv) -> tuple[int, str]:
    """``grape-yield process`` in this process; (exit status, everything it logged)."""
    import logging

    root = logging.getLogger()
    old = list(root.handlers)
    for h in old:      # cli.main's basicConfig attaches to a root without handlers
        root.removeHandler(h)
    try:
        rc = cli.main(["process", *map(str, argv)])
    finally:
        for h in list(root.handlers):
            root.removeHandler(h)
        for h in old:
            root.addHandler(h)
    cap = capsys.readouterr()
    return rc, cap.out + cap.err


def assert_outputs_whole(out: Path) -> dict | None:
    """Every file under ``out`` is complete and parses; no temporary leftovers. Returns the summary."""
    if not out.exists():
        return None
    names = sorted(p.name for p in out.rglob("*"))
    leftovers = [n for n in names if n.endswith((".partial", ".tmp")) or n.startswith(".")]
    assert not leftovers, f"temporary files left in {out}: {leftovers}"
    summary = None
    if (out / "summary.json").exists():
        summary = json.loads((out / "summary.json").read_text())
        assert "totals" in summary
    if (out / "berries.csv").exists():
        head = (out / "berries.csv").read_text().splitlines()[0]
        assert head.startswith("frame,stamp_ns,berry_id")
    if (out / "output.mcap").exists():
        from mcap.reader import make_reader

        with open(out / "output.mcap", "rb") as fh:
            make_reader(fh).get_summary()       # raises on a truncated file
            fh.seek(0)
            n = sum(1 for _ in make_reader(fh).iter_messages())
        if summary is not None:
            assert (n > 0) == (len(summary["frames"]) > 0)
    return summary


def expect_error(capsys, tmp_path, argv, *fragments, rc=(1, 2)) -> tuple[str, dict | None]:
    """``process`` fails with a message holding every fragment and no traceback."""
    out = tmp_path / "out"
    code, text = process(capsys, *argv, "-o", out)
    assert code in rc, f"exit status {code}; log:\n{text}"
    for frag in fragments:
        assert frag in text, f"{frag!r} not in the log:\n{text}"
    assert "Traceback" not in text
    return text, assert_outputs_whole(out)


def expect_skipped(capsys, tmp_path, argv, stat: str, *, frames: int, counted: int = 1) -> dict:
    """``process`` succeeds, skips the bad frames and counts them in summary.json's bag stats."""
    out = tmp_path / "out"
    code, text = process(capsys, *argv, "-o", out)
    assert code == 0, text
    summary = assert_outputs_whole(out)
    assert len(summary["frames"]) == frames, text
    stats = summary["bags"][0]
    assert stats.get(stat, 0) >= counted, f"{stat} not counted: {stats}"
    return summary


def one_frame_berries(capsys, tmp_path, bag, *extra) -> dict:
    out = tmp_path / "out"
    code, text = process(capsys, bag, "-o", out, "--detector", "peaks", *extra)
    assert code == 0, text
    return assert_outputs_whole(out)


# ---------------------------------------------------------------------------------------------
# bag damage
# ---------------------------------------------------------------------------------------------

@kind("bag")
def k_truncated_mcap(tmp_path, capsys):
    good = good_bag(tmp_path, frames=4)
    data = good.read_bytes()
    bad = tmp_path / "truncated.mcap"
    bad.write_bytes(data[: int(len(data) * 0.7)])
    text, summary = expect_error(capsys, tmp_path, [bad, "--detector", "peaks"], "truncated.mcap", rc=(1,))
    assert 1 <= len(summary["frames"]) < 4 and "error" in summary


@kind("bag")
def k_corrupted_mcap(tmp_path, capsys):
    good = good_bag(tmp_path, frames=4)
    data = bytearray(good.read_bytes())
    mid = len(data) // 2
    data[mid: mid + 4096] = os.urandom(4096)
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    out = tmp_path / "out"
    code, text = process(capsys, bad, "--detector", "peaks", "-o", out)
    assert "Traceback" not in text
    summary = assert_outputs_whole(out)
    if code == 0:     # the damage fell in image payload bytes: decoded frames, nothing lost
        assert len(summary["frames"]) >= 3
    else:
        assert "corrupt.mcap" in text and ("error" in summary if summary else True)


@kind("bag")
def k_not_a_bag(tmp_path, capsys):
    bad = tmp_path / "notes.mcap"
    bad.write_text("these are my field notes, not a bag\n")
    expect_error(capsys, tmp_path, [bad], "notes.mcap", rc=(2,))


@kind("bag")
def k_empty_file(tmp_path, capsys):
    bad = tmp_path / "empty.mcap"
    bad.write_bytes(b"")
    expect_error(capsys, tmp_path, [bad], "empty.mcap", rc=(2,))


@kind("bag")
def k_missing_bag(tmp_path, capsys):
    expect_error(capsys, tmp_path, [tmp_path / "nowhere.mcap"], "nowhere.mcap", "does not exist", rc=(2,))


@kind("bag")
def k_no_depth_topic(tmp_path, capsys):
    bad = rewrite(good_bag(tmp_path), tmp_path / "nodepth.mcap",
                  lambda t, m, n: None if t.startswith("/note10/depth") else m)
    expect_error(capsys, tmp_path, [bad], "nodepth.mcap", rc=(2,))


@kind("bag")
def k_no_colour_topic(tmp_path, capsys):
    bad = rewrite(good_bag(tmp_path), tmp_path / "nocolour.mcap",
                  lambda t, m, n: None if t.startswith("/note10/color/image") else m)
    text, summary = expect_error(capsys, tmp_path, [bad], "nocolour.mcap", "colour", rc=(1, 2))


@kind("bag")
def k_unsynchronised_stamps(tmp_path, capsys):
    def shift(t, m, n):
        if t.startswith("/note10/color"):
            st = m.header.stamp
            return with_fields(m, header=with_fields(m.header, stamp=with_fields(st, sec=st.sec + 7)))
        return m
    bad = rewrite(good_bag(tmp_path), tmp_path / "unsync.mcap", shift)
    summary = expect_skipped(capsys, tmp_path, [bad, "--detector", "peaks"], "unpaired_depth", frames=0, counted=2)
    assert summary["bags"][0]["unpaired_color"] == 2


# ---------------------------------------------------------------------------------------------
# encodings
# ---------------------------------------------------------------------------------------------

def _edit_depth(tmp_path, name, fn, frames=(0,)):
    """The good bag with ``fn`` applied to the depth image of the given frames."""
    return rewrite(good_bag(tmp_path), tmp_path / name,
                   lambda t, m, n: fn(m) if t == P.NOTE10.depth and n in frames else m)


@kind("encoding")
def k_unknown_depth_encoding(tmp_path, capsys):
    bad = _edit_depth(tmp_path, "enc.mcap", lambda m: with_fields(m, encoding="yuv422_yuy2_10bit"))
    expect_skipped(capsys, tmp_path, [bad, "--detector", "peaks"], "dropped_bad", frames=1)


@kind("encoding")
def k_mismatched_depth_encoding(tmp_path, capsys):
    # 16UC1 data labelled 32FC1: two bytes a pixel where four are declared
    bad = _edit_depth(tmp_path, "mismatch.mcap", lambda m: with_fields(m, encoding="32FC1"))
    expect_skipped(capsys, tmp_path, [bad, "--detector", "peaks"], "dropped_bad", frames=1)


@kind("encoding")
def k_colour_encoding_in_depth(tmp_path, capsys):
    bad = _edit_depth(tmp_path, "rgb.mcap", lambda m: with_fields(m, encoding="rgb8", step=m.width * 3))
    expect_skipped(capsys, tmp_path, [bad, "--detector", "peaks"], "dropped_bad", frames=1)


@kind("encoding")
def k_step_padding(tmp_path, capsys):
    """A row stride with padding is valid: the frame is decoded exactly as the unpadded one."""
    def pad(m):
        rows = np.frombuffer(bytes(m.data), np.uint8).reshape(m.height, m.step)
        padded = np.concatenate([rows, np.full((m.height, 64), 0xAB, np.uint8)], axis=1)
        return with_fields(m, data=padded.ravel().copy(), step=m.step + 64)
    good = good_bag(tmp_path)
    padded = _edit_depth(tmp_path, "padded.mcap", pad, frames=(0, 1))
    a = one_frame_berries(capsys, tmp_path / "a", good)
    b = one_frame_berries(capsys, tmp_path / "b", padded)
    assert [f["berry_count"] for f in a["frames"]] == [f["berry_count"] for f in b["frames"]] == [30, 30]


@kind("encoding")
def k_step_too_small(tmp_path, capsys):
    bad = _edit_depth(tmp_path, "step.mcap", lambda m: with_fields(m, step=m.step - 2))
    expect_skipped(capsys, tmp_path, [bad, "--detector", "peaks"], "dropped_bad", frames=1)


@kind("encoding")
def k_size_does_not_match_data(tmp_path, capsys):
    bad = _edit_depth(tmp_path, "size.mcap", lambda m: with_fields(m, height=m.height + 10))
    expect_skipped(capsys, tmp_path, [bad, "--detector", "peaks"], "dropped_bad", frames=1)


@kind("encoding")
def k_big_endian_depth(tmp_path, capsys):
    """is_bigendian set and the bytes swapped to match: decoded exactly as the little-endian one."""
    def swap(m):
        d = np.frombuffer(bytes(m.data), "<u2").astype(">u2")
        return with_fields(m, data=d.view(np.uint8).copy(), is_bigendian=1)
    b = one_frame_berries(capsys, tmp_path, _edit_depth(tmp_path, "be.mcap", swap, frames=(0, 1)))
    assert [f["berry_count"] for f in b["frames"]] == [30, 30]


@kind("encoding")
def k_corrupt_jpeg(tmp_path, capsys):
    def garble(t, m, n):
        if t == P.NOTE10.color_compressed and n == 0:
            data = bytes(m.data)
            return with_fields(m, data=np.frombuffer(data[:200] + os.urandom(len(data) - 200), np.uint8).copy())
        return m
    bad = rewrite(good_bag(tmp_path), tmp_path / "jpeg.mcap", garble)
    out = tmp_path / "out"
    code, text = process(capsys, bad, "-o", out)      # fused: YOLO must read the colour image
    assert code == 0, text
    assert "Traceback" not in text and "colour" in text.lower()
    summary = assert_outputs_whole(out)
    assert len(summary["frames"]) == 2 and summary["frame_warnings"] >= 1


@kind("encoding")
def k_not_an_image_format(tmp_path, capsys):
    def fmt(t, m, n):
        return with_fields(m, format="h264", data=np.frombuffer(b"\x00\x00\x00\x01" * 100, np.uint8).copy()) \
            if t == P.NOTE10.color_compressed and n == 0 else m
    bad = rewrite(good_bag(tmp_path), tmp_path / "h264.mcap", fmt)
    out = tmp_path / "out"
    code, text = process(capsys, bad, "-o", out)
    assert code == 0 and "Traceback" not in text, text
    summary = assert_outputs_whole(out)
    assert len(summary["frames"]) in (1, 2)
    if len(summary["frames"]) == 1:
        assert summary["bags"][0]["dropped_bad"] >= 1
    else:
        assert summary["frame_warnings"] >= 1


@kind("encoding")
def k_live_ingest_bad_messages(tmp_path):
    """The live ingest node's assembler (the same as the bag reader's): a bad image on a camera topic
    is dropped and counted, and the next good pair still makes its frame."""
    from mcap.reader import make_reader

    from grape_yield_ros.messages.assembler import FrameAssembler
    from grape_yield_ros.messages.typestore import get_typestore

    ts = get_typestore()
    asm = FrameAssembler("note10", where="corpus")
    frames, seen = [], {}
    with open(good_bag(tmp_path), "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            msg = ts.deserialize_cdr(message.data, schema.name)
            n = seen[channel.topic] = seen.get(channel.topic, -1) + 1
            if channel.topic == P.NOTE10.depth and n == 0:
                msg = with_fields(msg, encoding="bgr8", step=msg.width * 3)
            frames += asm.push(channel.topic, msg, message.log_time)
    frames += asm.finish()
    assert asm.stats["dropped_bad"] == 1 and len(frames) == 1
    assert frames[0].depth_m.shape == (480, 640)


# ---------------------------------------------------------------------------------------------
# depth values
# ---------------------------------------------------------------------------------------------

def _azure_bag(tmp_path, name, depth_m, ir=None, frames=1) -> Path:
    """An azure_kinect bag (32FC1 depth: NaN, Inf and negative values can be written)."""
    import cv2

    from grape_yield_ros.bag.writer import InputBagWriter

    calib = small_calibration()
    img = np.full((calib.color.height, calib.color.width, 3), (40, 160, 120), np.uint8)
    cv2.circle(img, (500, 380), 200, (60, 200, 170), -1)
    ir = np.full(depth_m.shape, 800, np.uint16) if ir is None else ir
    path = tmp_path / name
    with InputBagWriter(path, "azure_kinect", calib, depth_encoding="32FC1", color_encoding="jpeg") as w:
        for i in range(frames):
            t = T0 + i * 200_000_000
            w.write_depth(t, depth_m, ir=ir)
            w.write_color(t + 1_000_000, img)
    return path


def _spheres_depth():
    calib = small_calibration()
    centres, r = sphere_grid()
    return render_depth(centres, r, calib.depth)


@kind("depth")
def k_nan_depth(tmp_path, capsys):
    d = _spheres_depth()
    d[:, :320] = np.nan                                      # half the image NaN: the other half still counts
    s = one_frame_berries(capsys, tmp_path, _azure_bag(tmp_path, "nan.mcap", d))
    assert 0 < s["frames"][0]["berry_count"] < 30


@kind("depth")
def k_inf_depth(tmp_path, capsys):
    d = _spheres_depth()
    d[np.isnan(d)] = np.inf
    d[:40] = -np.inf
    s = one_frame_berries(capsys, tmp_path, _azure_bag(tmp_path, "inf.mcap", d))
    assert s["frames"][0]["berry_count"] >= 20


@kind("depth")
def k_negative_depth(tmp_path, capsys):
    d = _spheres_depth()
    d[np.isnan(d)] = -0.25
    s = one_frame_berries(capsys, tmp_path, _azure_bag(tmp_path, "neg.mcap", d))
    assert s["frames"][0]["berry_count"] >= 20
    assert all(float(r.split(",")[5]) > 0 for r in (tmp_path / "out" / "berries.csv").read_text().splitlines()[1:])


@kind("depth")
def k_zero_confidence(tmp_path, capsys):
    bad = rewrite(good_bag(tmp_path), tmp_path / "conf0.mcap",
                  lambda t, m, n: with_fields(m, data=np.zeros_like(np.asarray(m.data)))
                  if t == P.NOTE10.confidence else m)
    s = one_frame_berries(capsys, tmp_path, bad)
    assert [f["berry_count"] for f in s["frames"]] == [0, 0]


@kind("depth")
def k_empty_scene(tmp_path, capsys):
    d = np.full((480, 640), np.nan, np.float32)
    s = one_frame_berries(capsys, tmp_path, _azure_bag(tmp_path, "empty_scene.mcap", d, frames=2))
    assert [f["berry_count"] for f in s["frames"]] == [0, 0]
    assert s["totals"]["berry_count"] == 0 and s["totals"]["mass_g"] == 0


@kind("depth")
def k_ten_thousand_spurious_peaks(tmp_path, capsys):
    """A depth map of white noise: over 10,000 local maxima. Bounded time, few or no berries."""
    import time

    rng = np.random.default_rng(3)
    d = (0.4 + 0.02 * rng.standard_normal((480, 640))).astype(np.float32)
    from scipy import ndimage

    n_max = int(np.sum(d == ndimage.minimum_filter(d, size=3)))   # nearest points = depth peaks
    assert n_max >= 10_000
    t0 = time.perf_counter()
    s = one_frame_berries(capsys, tmp_path, _azure_bag(tmp_path, "noise.mcap", d))
    assert time.perf_counter() - t0 < 60
    assert s["frames"][0]["berry_count"] < 100


# ---------------------------------------------------------------------------------------------
# missing pieces
# ---------------------------------------------------------------------------------------------

@kind("missing")
def k_no_camera_info(tmp_path, capsys):
    bad = rewrite(good_bag(tmp_path), tmp_path / "noinfo.mcap",
                  lambda t, m, n: None if t == P.NOTE10.depth_info else m)
    expect_error(capsys, tmp_path, [bad], "noinfo.mcap", "camera_info")


@kind("missing")
def k_no_tf_static(tmp_path, capsys):
    bad = rewrite(good_bag(tmp_path), tmp_path / "notf.mcap", lambda t, m, n: None if t == P.TF_STATIC_TOPIC else m)
    expect_error(capsys, tmp_path, [bad], "notf.mcap", "tf_static")


@kind("missing")
def k_no_tf_static_but_calibration_yaml(tmp_path, capsys):
    """Without /tf_static, a calibration YAML gives the extrinsics and every frame is processed."""
    bad = rewrite(good_bag(tmp_path), tmp_path / "notf.mcap", lambda t, m, n: None if t == P.TF_STATIC_TOPIC else m)
    y = tmp_path / "calib.yaml"
    small_calibration().to_yaml(y)
    s = one_frame_berries(capsys, tmp_path, bad, "--calibration", y)
    assert [f["berry_count"] for f in s["frames"]] == [30, 30]


@kind("missing")
def k_calibration_yaml_wrong_shapes(tmp_path, capsys):
    import yaml

    y = tmp_path / "calib.yaml"
    small_calibration().to_yaml(y)
    doc = yaml.safe_load(y.read_text())
    bad = json.loads(json.dumps(doc))
    _replace_matrix(bad, "R", [[1.0, 0.0], [0.0, 1.0]])
    y.write_text(yaml.safe_dump(bad))
    expect_error(capsys, tmp_path, [good_bag(tmp_path), "--calibration", y], "calib.yaml", rc=(2,))


def _replace_matrix(doc, key, value):
    """Set every mapping entry named ``key`` in the YAML tree to ``value``."""
    if isinstance(doc, dict):
        for k in list(doc):
            if k == key:
                doc[k] = value
            else:
                _replace_matrix(doc[k], key, value)
    elif isinstance(doc, list):
        for v in doc:
            _replace_matrix(v, key, value)


@kind("missing")
def k_calibration_yaml_not_yaml(tmp_path, capsys):
    y = tmp_path / "calib.yaml"
    y.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00{{{: [")
    expect_error(capsys, tmp_path, [good_bag(tmp_path), "--calibration", y], "calib.yaml", rc=(2,))


@kind("missing")
def k_corrupt_yolo_onnx(tmp_path, capsys):
    m = tmp_path / "yolo.onnx"
    m.write_bytes(b"\x08\x07\x12\x04onnx" + os.urandom(300))
    expect_error(capsys, tmp_path, [good_bag(tmp_path), "--yolo-model", m, "--detector", "yolo"], "yolo.onnx",
                 rc=(2,))


@kind("missing")
def k_corrupt_autoencoder_onnx(tmp_path, capsys):
    m = tmp_path / "ae.onnx"
    m.write_bytes(os.urandom(500))
    expect_error(capsys, tmp_path, [good_bag(tmp_path), "--autoencoder", m, "--detector", "peaks"], "ae.onnx",
                 rc=(2,))


@kind("missing")
def k_bad_parameter_value(tmp_path, capsys):
    p = tmp_path / "params.yaml"
    p.write_text("/**:\n  ros__parameters:\n    depth_filter:\n      confidence_threshold: 1.5\n")
    expect_error(capsys, tmp_path, [good_bag(tmp_path), "--params-file", p], "depth_filter.confidence_threshold",
                 "1.5", rc=(2,))


# ---------------------------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------------------------

@kind("output")
def k_output_under_a_file(tmp_path, capsys):
    blocker = tmp_path / "results"
    blocker.write_text("a file where the output directory should go")
    code, text = process(capsys, good_bag(tmp_path), "-o", blocker / "out", "--detector", "peaks")
    assert code == 2 and "results" in text and "Traceback" not in text, text


@kind("output")
def k_unwritable_output_directory(tmp_path, capsys):
    """A read-only output directory: chmod as a user; as root (which ignores modes) a read-only
    bind mount in a private mount namespace."""
    out = tmp_path / "ro"
    out.mkdir()
    good = good_bag(tmp_path)
    if os.geteuid() != 0:
        out.chmod(0o555)
        try:
            code, text = process(capsys, good, "-o", out, "--detector", "peaks")
        finally:
            out.chmod(0o755)
        assert code == 2 and "ro" in text and "Traceback" not in text, text
        assert list(out.iterdir()) == []
        return
    res = _in_private_mount([["mount", "--bind", str(out), str(out)],
                             ["mount", "-o", "remount,bind,ro", str(out)]], good, out, out)
    assert res["rc"] == 2 and "Read-only file system" in res["log"] and "Traceback" not in res["log"], res["log"]
    assert res["files"] == {}


@kind("output")
def k_full_disk(tmp_path):
    """OUT on a 24 KiB tmpfs: the run stops with a clear message and leaves no temporary file;
    the files it finished are whole."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    good = good_bag(tmp_path, frames=4)
    res = _in_private_mount([["mount", "-t", "tmpfs", "-o", "size=24k", "tmpfs", str(mnt)]], good, mnt / "out", mnt)
    assert res["rc"] == 2, res["log"]
    assert "No space left" in res["log"] and "Traceback" not in res["log"], res["log"]
    names = [Path(n).name for n in res["files"]]
    assert not [n for n in names if n.endswith((".partial", ".tmp")) or n.startswith(".")], res["files"]
    assert all(res["whole"].values()), res


@kind("output")
def k_interrupted_run(tmp_path):
    """Ctrl-C after the first frame: exit status 130, the frames done are kept in whole files and
    summary.json says the run was stopped."""
    import signal

    bag = Path(__file__).resolve().parents[1] / "bags" / "note10_field.mcap"
    out = tmp_path / "out"
    # Ctrl-C's default action in the child, whatever this process inherited: a shell that starts
    # a job in the background (``make test &``) leaves SIGINT ignored, and Python keeps it so
    p = subprocess.Popen([sys.executable, "-m", "grape_yield_ros.cli", "process", str(bag), "-o", str(out)],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    log = []
    try:
        for line in p.stderr:
            log.append(line)
            if "1/5 frames" in line:
                p.send_signal(signal.SIGINT)
                break
        log += p.stderr.readlines()
        code = p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert code == 130, "".join(log)
    summary = assert_outputs_whole(out)
    assert 1 <= len(summary["frames"]) < 5 and "KeyboardInterrupt" in summary["error"], summary.get("error")


def _in_private_mount(mounts: list[list[str]], bag: Path, out: Path, root: Path) -> dict:
    """``process BAG -o OUT`` after ``mounts`` in a private mount namespace (gone when it ends):
    its exit status, log, the files under ``root`` and whether each JSON among them parses.
    Skips where no such namespace can be made (needs root, or unprivileged user namespaces)."""
    if shutil.which("unshare") is None:
        pytest.skip("no unshare")
    script = (
        "import json, subprocess, sys\n"
        "from pathlib import Path\n"
        f"for m in {mounts!r}:\n"
        "    subprocess.run(m, check=True)\n"
        f"out = Path({str(out)!r})\n"
        f"r = subprocess.run([sys.executable, '-m', 'grape_yield_ros.cli', 'process', {str(bag)!r}, '-o', str(out),"
        " '--detector', 'peaks'], capture_output=True, text=True)\n"
        f"root = Path({str(root)!r})\n"
        "files = {str(p.relative_to(root)): p.stat().st_size for p in root.rglob('*') if p.is_file()}\n"
        "whole = {}\n"
        "for name in files:\n"
        "    if name.endswith('.json'):\n"
        "        try:\n"
        "            json.loads((root / name).read_text()); whole[name] = True\n"
        "        except ValueError:\n"
        "            whole[name] = False\n"
        "print(json.dumps({'rc': r.returncode, 'log': r.stdout + r.stderr, 'files': files, 'whole': whole}))\n")
    cmd = ["unshare", "-m"] if os.geteuid() == 0 else ["unshare", "-rm"]
    try:
        r = subprocess.run(cmd + [sys.executable, "-c", script], capture_output=True, text=True, timeout=240,
                           env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    except subprocess.TimeoutExpired:
        pytest.fail("the run hung")
    if r.returncode != 0:
        pytest.skip(f"cannot mount in a private namespace here: {r.stderr.strip()[-300:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(KINDS))
def test_corpus(name, tmp_path, capsys):
    category, fn = KINDS[name]
    import inspect

    if "capsys" in inspect.signature(fn).parameters:
        fn(tmp_path, capsys)
    else:
        fn(tmp_path)


def test_corpus_size():
    """At least 25 kinds, over every category the issue names."""
    assert len(KINDS) >= 25, len(KINDS)
    assert {c for c, _ in KINDS.values()} == {"bag", "encoding", "depth", "missing", "output"}
