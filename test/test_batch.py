"""batch on a LocalCluster of 2 workers: one worker killed mid-run, outputs equal process's, resumable."""

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ARGS = ["--detector", "peaks", "--no-mcap"]


def _cli(*args, **kw):
    return [sys.executable, "-m", "grape_yield_ros.cli", *map(str, args)]


@pytest.fixture
def season_bags(tmp_path):
    d = tmp_path / "bags"
    d.mkdir()
    shutil.copy(REPO / "bags" / "note10_field.mcap", d / "a.mcap")
    shutil.copy(REPO / "bags" / "note10_lab.mcap", d / "b.mcap")
    shutil.copy(REPO / "bags" / "azure_kinect_field.mcap", d / "c.mcap")
    raw = (REPO / "bags" / "note10_field.mcap").read_bytes()
    (d / "d_truncated.mcap").write_bytes(raw[: len(raw) // 2])       # fails part way
    (tmp_path / "blocks.csv").write_text("bag,block\na,north\nb,north\nc,south\n")
    return d


def test_batch_survives_a_killed_worker_equals_process_and_resumes(tmp_path, season_bags):
    out = tmp_path / "season"
    proc = subprocess.Popen(_cli("batch", season_bags, "-o", out, "--workers", 2, "--blocks", tmp_path / "blocks.csv",
                                 *ARGS), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    t_end = time.monotonic() + 120
    while killed is None and proc.poll() is None and time.monotonic() < t_end:
        for p in out.glob(".*.partial-*") if out.is_dir() else []:
            pid = int(re.search(r"partial-(\d+)$", p.name).group(1))
            os.kill(pid, signal.SIGKILL)      # the worker running that bag
            killed = (p.name, pid)
            break
        time.sleep(0.05)
    log, _ = proc.communicate(timeout=300)
    assert killed, "no bag was seen in progress"
    assert proc.returncode == 1, log                 # the truncated bag failed; the others did not
    doc = json.loads((out / "season.json").read_text())
    status = {b["name"]: b["status"] for b in doc["bags"]}
    assert status == {"a": "done", "b": "done", "c": "done", "d_truncated": "failed"}, (status, log)
    assert "d_truncated" in [b["name"] for b in doc["bags"] if b["error"]]
    assert not list(out.glob(".*partial*"))           # nothing half-written left behind

    # every bag's outputs are what process writes for it
    for name in ("a", "b", "c"):
        ref = tmp_path / f"ref_{name}"
        r = subprocess.run(_cli("process", season_bags / f"{name}.mcap", "-o", ref, *ARGS), capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert (out / name / "berries.csv").read_text() == (ref / "berries.csv").read_text(), name
        got, want = (json.loads((d / "summary.json").read_text()) for d in (out / name, ref))
        assert got["totals"] == want["totals"] and len(got["frames"]) == len(want["frames"])
    # the season's totals are the sum of the bags', per block and in all
    bags = {b["name"]: b for b in doc["bags"]}
    for key in ("berry_count", "frames"):
        assert doc["totals"][key] == sum(b[key] for b in doc["bags"])
    assert doc["blocks"]["north"]["berry_count"] == bags["a"]["berry_count"] + bags["b"]["berry_count"]
    assert doc["blocks"]["south"]["mass_g"] == pytest.approx(bags["c"]["mass_g"])
    rows = list(csv.DictReader(open(out / "season.csv")))
    assert len(rows) == sum(b["frames"] for b in doc["bags"] if b["status"] == "done") + bags["d_truncated"]["frames"]
    geo = json.loads((out / "season.geojson").read_text())
    assert geo["type"] == "FeatureCollection"
    for f in geo["features"]:                          # RFC 7946: longitude first
        lon, lat = f["geometry"]["coordinates"][:2]
        assert -180 <= lon <= 180 and -90 <= lat <= 90 and abs(lat) < abs(lon)

    # a rerun skips every finished bag (and tries the failed one again)
    before = {n: (out / n / "berries.csv").stat().st_mtime_ns for n in ("a", "b", "c")}
    r = subprocess.run(_cli("batch", season_bags, "-o", out, "--workers", 1, *ARGS), capture_output=True,
                       text=True, timeout=300)
    assert "4 bags: 1 to do, 3 done before" in r.stderr, r.stderr
    assert {n: (out / n / "berries.csv").stat().st_mtime_ns for n in ("a", "b", "c")} == before
    doc2 = json.loads((out / "season.json").read_text())
    assert {b["name"]: b["status"] for b in doc2["bags"]} == {**status, "a": "skipped", "b": "skipped",
                                                              "c": "skipped"}
    assert doc2["totals"]["berry_count"] == doc["totals"]["berry_count"]


def test_blocks_from_polygons_and_points_in_them(tmp_path):
    from grape_yield_ros.batch import block_of_point, read_block_polygons

    square = [[174.0, -37.0], [175.0, -37.0], [175.0, -36.0], [174.0, -36.0], [174.0, -37.0]]
    (tmp_path / "b.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"name": "B1"}, "geometry": {"type": "Polygon", "coordinates": [square]}}]}))
    polys = read_block_polygons(tmp_path / "b.geojson")
    assert block_of_point(174.808, -36.9868, polys) == "B1"
    assert block_of_point(173.9, -36.5, polys) is None


def test_batch_refuses_inputs_it_cannot_use(tmp_path):
    r = subprocess.run(_cli("batch", tmp_path / "nothing", "-o", tmp_path / "o"), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "no such file" in r.stderr
    (tmp_path / "empty").mkdir()
    r = subprocess.run(_cli("batch", tmp_path / "empty", "-o", tmp_path / "o"), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "no bags" in r.stderr


def test_batch_on_an_existing_scheduler(tmp_path, season_bags):
    """`dask scheduler` + `dask worker` as the README says, on this machine, then `batch --scheduler`."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dask = Path(sys.executable).parent / "dask"
    addr = f"tcp://127.0.0.1:{port}"
    sched = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([dask, "worker", addr, "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"],
                              env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        r = subprocess.run(_cli("batch", season_bags / "b.mcap", "-o", tmp_path / "o", "--scheduler", addr, *ARGS),
                           capture_output=True, text=True, timeout=180)
    finally:
        for p in (worker, sched):
            p.terminate()
            p.wait(timeout=30)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "o" / "season.json").read_text())
    assert doc["engine"]["scheduler"] == addr and doc["bags"][0]["status"] == "done"
    assert doc["totals"]["berry_count"] > 0
