"""``grape-yield batch``: a season of bags through ``process`` on Dask, resumable, with one yield table.

Each bag is one Dask task that runs ``grape-yield process BAG -o OUT/<name>`` in a worker (the
same command, so a bag's outputs are what ``process`` writes for it), into a hidden partial
folder that is moved into place once complete. A bag whose ``summary.json`` is there and carries
no error is skipped on a rerun (``force`` redoes it). A bag that fails is recorded with its error
and the others go on; a worker that dies takes its task with it, and the scheduler runs that task
again on another worker. The season's files (``season.csv``, ``season.geojson``, ``season.json``)
are then made from the bags' own ``summary.json`` files and written atomically.

Engines: a LocalCluster on 127.0.0.1 (``workers`` processes, one thread each, the thread pools of
OpenCV, numba, OpenMP and onnxruntime capped at one thread per worker (:func:`worker_params`), no
dashboard unless asked)
or an existing cluster (``scheduler``, e.g. ``tcp://host:8786``; the bags must then be readable
at the same path from every worker).
"""

from __future__ import annotations

import collections
import csv
import io
import json
import logging
import os
import shutil
import time
from pathlib import Path

from .errors import GrapeYieldError

log = logging.getLogger("grape-yield.batch")

#: environment of each LocalCluster worker: one thread per pool (workers do not fight over cores)
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
SEASON_CSV_COLUMNS = ["bag", "block", "frame", "stamp_ns", "latitude", "longitude", "berry_count", "mass_g"]


# ----------------------------------------------------------------------------------------------- inputs
def find_bags(inputs) -> list[Path]:
    """Bags among ``inputs``: bare ``.mcap`` files and rosbag2 directories (``metadata.yaml``); a
    directory that is neither is searched (sorted, not into bag directories). Raises for an input
    that does not exist, and when no bag is found."""
    out: list[Path] = []
    for x in inputs:
        p = Path(x)
        if not p.exists():
            raise GrapeYieldError(f"{p}: no such file or directory")
        if p.is_file() or (p / "metadata.yaml").is_file():
            out.append(p)
            continue
        for root, dirs, files in os.walk(p):
            dirs.sort()
            r = Path(root)
            if (r / "metadata.yaml").is_file():
                out.append(r)
                dirs[:] = []
                continue
            out += [r / f for f in sorted(files) if f.endswith(".mcap")]
    seen, uniq = set(), []
    for b in out:
        key = b.resolve()
        if key not in seen:
            seen.add(key)
            uniq.append(b)
    if not uniq:
        raise GrapeYieldError(f"no bags (.mcap files or rosbag2 directories) in {', '.join(map(str, inputs))}")
    return uniq


def bag_names(bags: list[Path]) -> list[str]:
    """One output folder name per bag: its stem, made unique with ``-2``, ``-3``... in input order."""
    names, count = [], collections.Counter()
    for b in bags:
        stem = b.name[:-5] if b.name.endswith(".mcap") else b.name
        count[stem] += 1
        names.append(stem if count[stem] == 1 else f"{stem}-{count[stem]}")
    return names


def is_complete(folder: Path) -> bool:
    """A bag's outputs are complete: its summary.json is there, parses, and records no error."""
    try:
        s = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return "error" not in s and (folder / "berries.csv").is_file()


# ----------------------------------------------------------------------------------------------- worker
def worker_params(params_file, out: Path) -> Path:
    """The params file the workers run ``process`` with: the user's (or the defaults), with
    ``yolo.threads`` 1 where it was 0 (onnxruntime's own default is a thread per core, and the
    workers would fight over them). Written to ``OUT/batch_params.yaml``, atomically."""
    from .core.params import PipelineParams, dump_params_file, load_params_file

    params = load_params_file(params_file) if params_file else PipelineParams.defaults()
    if params.yolo.threads == 0:
        params = params.replace(**{"yolo.threads": 1})
    path = out / "batch_params.yaml"
    _write_atomic(path, "# the parameters of every bag of this batch (grape-yield batch)\n" + dump_params_file(params))
    return path


def cap_threads() -> None:
    """One thread for OpenCV and numba in this process (a batch worker)."""
    try:
        import cv2
        cv2.setNumThreads(1)
    except Exception:   # noqa: BLE001 - best effort
        pass
    try:
        import numba
        numba.set_num_threads(1)
    except Exception:   # noqa: BLE001
        pass


def run_bag(bag: str, out_dir: str, process_args: list[str]) -> dict:
    """``grape-yield process BAG -o OUT_DIR PROCESS_ARGS`` into a partial folder, moved onto
    ``out_dir`` when done (also after a bag error: its summary.json then says so). Returns
    ``{"bag", "out", "status": "done"|"failed", "error", "frames", "seconds"}``."""
    from .cli import main

    cap_threads()
    out = Path(out_dir)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    rc = main(["process", str(bag), "-o", str(tmp), *process_args])
    summary = {}
    try:
        summary = json.loads((tmp / "summary.json").read_text())
    except (OSError, ValueError):
        pass
    error = summary.get("error") or (None if rc == 0 else f"process exited with status {rc}")
    if (tmp / "summary.json").is_file():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        if out.exists():
            os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"bag": str(bag), "out": str(out), "status": "failed" if error else "done", "error": error,
            "frames": len(summary.get("frames", [])), "seconds": round(time.perf_counter() - t0, 3)}


# ----------------------------------------------------------------------------------------------- blocks
def read_blocks_csv(path) -> dict[str, str]:
    """``bag,block`` rows (a header row naming those columns) -> {bag name or path: block}."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or not {"bag", "block"} <= set(rows[0]):
        raise GrapeYieldError(f"{path}: a blocks CSV needs the columns bag,block")
    return {r["bag"].strip(): r["block"].strip() for r in rows if r.get("bag")}


def read_block_polygons(path) -> list[tuple[str, list]]:
    """A GeoJSON FeatureCollection of Polygon / MultiPolygon features, each named by its ``name``
    (or ``block``) property -> [(block, [rings of (lon, lat)])]."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise GrapeYieldError(f"{path}: cannot read the block polygons: {exc}") from None
    out = []
    for i, f in enumerate(d.get("features", [])):
        g, props = f.get("geometry") or {}, f.get("properties") or {}
        name = props.get("name") or props.get("block") or f"block {i + 1}"
        if g.get("type") == "Polygon":
            out.append((str(name), [g["coordinates"][0]]))
        elif g.get("type") == "MultiPolygon":
            out.append((str(name), [p[0] for p in g["coordinates"]]))
    if not out:
        raise GrapeYieldError(f"{path}: no Polygon or MultiPolygon features")
    return out


def _inside(lon: float, lat: float, ring) -> bool:
    """Point in a polygon ring (even-odd rule), coordinates (lon, lat)."""
    inside = False
    n = len(ring)
    for i in range(n):
        x1, y1 = ring[i][:2]
        x2, y2 = ring[(i + 1) % n][:2]
        if (y1 > lat) != (y2 > lat) and lon < x1 + (lat - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def block_of_point(lon: float, lat: float, polygons) -> str | None:
    for name, rings in polygons:
        if any(_inside(lon, lat, r) for r in rings):
            return name
    return None


# ----------------------------------------------------------------------------------------------- season
def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


def season(out: Path, entries: list[dict], blocks_csv: dict | None = None, polygons=None, extra: dict | None = None
           ) -> dict:
    """``season.csv``, ``season.geojson`` and ``season.json`` from the bags' own outputs.

    ``entries``: one per bag, ``{"bag", "name", "status", "error"}``. A bag's block: from the CSV
    (by name, file name or path), else the polygon holding most of its captures, else
    ``unassigned``. Totals per bag are its ``summary.json`` totals (each berry once); per block and
    for the season, their sums."""
    from .bag.outputs import capture_features, feature_collection

    rows, features, bags = [], [], []
    no_fix = 0
    for e in entries:
        folder = out / e["name"]
        summary = None
        if e["status"] in ("done", "skipped") or (folder / "summary.json").is_file():
            try:
                summary = json.loads((folder / "summary.json").read_text())
            except (OSError, ValueError):
                summary = None
        frames = summary.get("frames", []) if summary else []
        block = None
        if blocks_csv:
            b = Path(e["bag"])
            block = blocks_csv.get(e["name"]) or blocks_csv.get(b.name) or blocks_csv.get(str(b))
        if block is None and polygons:
            votes = collections.Counter(
                block_of_point(f["gps"]["longitude"], f["gps"]["latitude"], polygons) for f in frames if f.get("gps"))
            votes.pop(None, None)
            block = votes.most_common(1)[0][0] if votes else None
        block = block or "unassigned"
        for f in frames:
            gps = f.get("gps")
            rows.append({"bag": e["name"], "block": block, "frame": f["frame"], "stamp_ns": f["stamp_ns"],
                         "latitude": "" if not gps else gps["latitude"], "longitude": "" if not gps else gps["longitude"],
                         "berry_count": f["berry_count"], "mass_g": f["mass_g"]})
            no_fix += not gps
        features += capture_features(frames, bag=e["name"], block=block)
        tot = (summary or {}).get("totals", {})
        bags.append({"bag": e["bag"], "name": e["name"], "block": block, "status": e["status"],
                     "error": e.get("error") or (summary or {}).get("error"), "frames": len(frames),
                     "berry_count": int(tot.get("berry_count", 0)), "volume_ml": float(tot.get("volume_ml", 0.0)),
                     "mass_g": float(tot.get("mass_g", 0.0))})
    blocks: dict[str, dict] = {}
    for b in bags:
        k = blocks.setdefault(b["block"], {"bags": 0, "frames": 0, "berry_count": 0, "volume_ml": 0.0, "mass_g": 0.0})
        k["bags"] += 1
        for key in ("frames", "berry_count", "volume_ml", "mass_g"):
            k[key] += b[key]
    for k in blocks.values():
        k["volume_ml"], k["mass_g"] = round(k["volume_ml"], 4), round(k["mass_g"], 4)
    totals = {key: sum(b[key] for b in bags) for key in ("frames", "berry_count")}
    totals.update({key: round(sum(b[key] for b in bags), 4) for key in ("volume_ml", "mass_g")})
    totals.update({"bags": len(bags), "failed": sum(b["status"] == "failed" for b in bags),
                   "captures_without_fix": no_fix})
    doc = {"totals": totals, "blocks": blocks, "bags": bags,
           "counting": "per bag: distinct berries (process's totals); per block and season: the sum of its bags",
           **(extra or {})}
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SEASON_CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    _write_atomic(out / "season.csv", buf.getvalue())
    _write_atomic(out / "season.geojson", feature_collection(features))
    _write_atomic(out / "season.json", json.dumps(doc, indent=2) + "\n")
    return doc


# ----------------------------------------------------------------------------------------------- engine
def local_cluster(workers: int, dashboard: str | None = None):
    """A LocalCluster bound to 127.0.0.1: ``workers`` processes of one thread each, thread pools capped,
    no dashboard unless ``dashboard`` gives its address (``127.0.0.1:8787``)."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=dashboard, env=dict(WORKER_ENV), silence_logs=logging.WARNING)


def run_batch(inputs, out, *, workers: int = 2, scheduler: str | None = None, force: bool = False,
              params_file=None, process_args: list[str] = (), blocks_csv=None, block_polygons=None,
              dashboard: str | None = None, progress=None) -> dict:
    """Every bag of ``inputs`` through ``process`` (see the module docstring) with ``params_file``
    (:func:`worker_params`) and ``process_args``; returns season.json's content. ``progress``: a
    :class:`~grape_yield_ros.commands.progress.Progress` over the bags."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GrapeYieldError(f"{out}: cannot make the output directory: {exc}") from None
    if not os.access(out, os.W_OK):
        raise GrapeYieldError(f"{out}: output directory is not writable")
    bags = find_bags(inputs)
    names = bag_names(bags)
    csv_blocks = read_blocks_csv(blocks_csv) if blocks_csv else None
    polygons = read_block_polygons(block_polygons) if block_polygons else None
    entries, todo = [], []
    for b, n in zip(bags, names):
        e = {"bag": str(b), "name": n, "status": "pending", "error": None}
        entries.append(e)
        if not force and is_complete(out / n):
            e["status"] = "skipped"
            if progress is not None:
                progress.step(f"{n} already done")
        else:
            todo.append(e)
    log.info("%d bags: %d to do, %d done before", len(entries), len(todo), len(entries) - len(todo))
    process_args = ["--params-file", str(worker_params(params_file, out).resolve()), *process_args]
    t0 = time.perf_counter()
    frames = 0
    engine = {"scheduler": scheduler or f"LocalCluster, {workers} workers x 1 thread, 127.0.0.1"}
    if todo:
        from distributed import Client, as_completed

        logging.getLogger("distributed").setLevel(logging.WARNING)   # its INFO lines would drown ours
        cluster = None if scheduler else local_cluster(workers, dashboard)
        try:
            with Client(scheduler or cluster) as client:
                futures = {client.submit(run_bag, e["bag"], str(out / e["name"]), list(process_args),
                                         key=f"process-{e['name']}-{time.time_ns()}", pure=False): e for e in todo}
                for fut in as_completed(futures):
                    e = futures[fut]
                    try:
                        res = fut.result()
                        e.update(status=res["status"], error=res["error"], seconds=res["seconds"])
                        frames += res["frames"]
                    except Exception as exc:   # noqa: BLE001 - the task's own error, or a worker lost too often
                        e.update(status="failed", error=f"{type(exc).__name__}: {exc}")
                    if e["status"] == "failed":
                        log.error("%s: %s", e["bag"], e["error"])
                    if progress is not None:
                        done = sum(x["status"] in ("done", "failed") for x in todo)
                        rate = done / max(time.perf_counter() - t0, 1e-9) * 60.0
                        progress.step(f"{e['name']} {e['status']}; {frames} frames, {rate:.1f} bags/min")
        finally:
            if cluster is not None:
                cluster.close()
    for e in entries:   # what workers that died left behind
        for left in out.glob(f".{e['name']}.partial-*"):
            shutil.rmtree(left, ignore_errors=True)
    dt = time.perf_counter() - t0
    done = sum(e["status"] == "done" for e in entries)
    engine.update({"seconds": round(dt, 3), "bags_processed": done,
                   "bags_per_min": round(done / dt * 60.0, 3) if done and dt > 0 else None})
    return season(out, entries, csv_blocks, polygons, {"engine": engine, "process_args": list(process_args)})
