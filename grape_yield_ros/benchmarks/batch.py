"""``batch_bags_per_min`` (a LocalCluster of one worker per usable core) and
``batch_bags_per_min_1worker`` (not with ``--quick``): ``grape-yield batch`` against ``grape-yield process`` once per bag in
a shell loop, on the same copies of the lab sample bag.

Both are timed from the command's start to its end (the cluster's start-up, and each process's
interpreter and model start-up, are part of what a user waits for)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import cores, figure, machine

NAMES = ("batch_bags_per_min", "batch_bags_per_min_1worker")
SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "note10_lab.mcap"


def figures(quick: bool) -> list[dict]:
    if not SAMPLE.is_file():
        return []
    n = 2 if quick else 8
    workers = max(1, cores())
    args = ["--detector", "peaks", "--no-mcap"]
    with tempfile.TemporaryDirectory(prefix="grape-bench-batch-") as tmp:
        d = Path(tmp) / "bags"
        d.mkdir()
        for i in range(n):
            shutil.copy(SAMPLE, d / f"bag{i:02d}.mcap")
        cli = [sys.executable, "-m", "grape_yield_ros.cli"]
        t_batch = {}
        for w in sorted({workers} if quick else {1, workers}):   # --quick: the 1-worker run left out
            t0 = time.perf_counter()
            subprocess.run(cli + ["batch", str(d), "-o", str(Path(tmp) / f"batch{w}"), "--workers", str(w)] + args,
                           check=True, capture_output=True)
            t_batch[w] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for b in sorted(d.glob("*.mcap")):
            subprocess.run(cli + ["process", str(b), "-o", str(Path(tmp) / "loop" / b.stem)] + args, check=True,
                           capture_output=True)
        t_loop = time.perf_counter() - t0
    note = f"{n} copies of {SAMPLE.name} (6 frames each), detector peaks, no MCAP"
    figs = [figure("batch_bags_per_min", n / t_batch[workers] * 60.0, "bags/min", "process once per bag, shell loop",
                   n / t_loop * 60.0, rate=True, machine=machine(), workers=workers, note=note)]
    if 1 in t_batch:
        figs.append(figure("batch_bags_per_min_1worker", n / t_batch[1] * 60.0, "bags/min",
                           "process once per bag, shell loop", n / t_loop * 60.0, rate=True, machine=machine(),
                           workers=1, note=note))
    return figs
