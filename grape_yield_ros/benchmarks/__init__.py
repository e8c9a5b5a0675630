"""The benchmark suite behind ``grape-yield bench`` (contract section 5).

Each benchmark is a module of this package listed in :data:`MODULES`. A module exposes

* ``NAMES``: tuple of the figure names it produces (lets ``--only`` skip whole modules), and
* ``figures(quick: bool) -> list[dict]``: its figures, each built with :func:`figure`; a module
  may also accept ``only`` (the ``--only`` patterns, or None) to skip figures not asked for.

A figure is ``{"name", "value", "unit", "anchor", "anchor_value", "ratio"}`` plus
informational keys (``"machine"``, ``"note"``...). The anchor is the alternative a user would
otherwise run, measured in the same process on the same input; ``ratio`` is how many times
better the project is (anchor time / project time, or project rate / anchor rate). Where the
anchor's package is not installed, ``anchor_value`` is ``None`` and ``ratio`` is the string
``"anchor not installed: <package>"``.

Timings are medians over repeats after warm-up (:func:`time_calls`, ``time.perf_counter``),
project and anchor taking turns in blocks so that both see the same machine load
(:func:`time_calls_raw` and :func:`spread`: the repeats themselves, for a median with its spread).
Thread pools are capped at the cores this process may run on (:func:`limit_threads`), never
raised above them.
"""

from __future__ import annotations

import fnmatch
import importlib
import inspect
import os
import platform
import statistics
import time
from typing import Any, Callable, Iterable

#: Benchmark modules under grape_yield_ros.benchmarks, in table order. A missing module is skipped.
MODULES: tuple[str, ...] = (
    "registration",
    "peaks",
    "pipeline",
    "yolo",
    "sizing",
    "graph",
    "batch",
    "scaling",
)

NOT_INSTALLED = "anchor not installed: "


def cores() -> int:
    """Cores this process may run on (affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def machine() -> str:
    """One line naming the machine the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"{cpu}, {cores()} cores usable, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}")


def limit_threads(n: int | None = None) -> int:
    """Cap numba's and BLAS/OpenMP thread pools at ``n`` (default: usable cores); returns ``n``.

    Environment variables only take effect before the libraries start their pools, so
    the bench command calls this first. Values already set lower are kept.
    """
    n = cores() if n is None else max(1, min(int(n), cores()))
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        cur = os.environ.get(var)
        if cur is None or not cur.isdigit() or int(cur) > n:
            os.environ[var] = str(n)
    try:
        import numba

        if numba.get_num_threads() > n:
            numba.set_num_threads(n)
    except (ImportError, ValueError):
        pass
    return n


def _timed(fns: list[Callable[[], Any]], repeats: int, warmup: int, max_seconds: float | None,
           block: int) -> list[list[float]]:
    """The timed calls of :func:`time_calls`: every call's wall time (s) per callable, in call order."""
    for fn in fns:
        for _ in range(max(0, warmup)):
            fn()
    times: list[list[float]] = [[] for _ in fns]
    repeats = max(3, repeats)
    t_start = time.perf_counter()
    while len(times[0]) < repeats:
        for fn, ts in zip(fns, times):
            for _ in range(min(block, repeats - len(ts))):
                t0 = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t0)
        if max_seconds is not None and len(times[0]) >= 3 and time.perf_counter() - t_start > max_seconds:
            break
    return times


def time_calls(fns: list[Callable[[], Any]], repeats: int = 20, warmup: int = 3,
               max_seconds: float | None = None, block: int = 5) -> list[float]:
    """Median wall times (ms) of several callables over ``repeats`` timed calls each.

    The callables take turns in blocks of ``block`` consecutive calls, so that project and
    anchor see the same machine load while each block runs with warm caches and without
    the previous callable's thread pool still spinning. ``warmup`` untimed calls of each
    first; with ``max_seconds`` the turns stop early once that much time has been spent
    (at least 3 timed calls of each are always made).
    """
    return [1000.0 * statistics.median(ts) for ts in _timed(fns, repeats, warmup, max_seconds, block)]


def time_calls_raw(fns: list[Callable[[], Any]], repeats: int = 20, warmup: int = 3,
                   max_seconds: float | None = None, block: int = 5) -> list[list[float]]:
    """As :func:`time_calls`, but every timed call's wall time (ms) per callable, in call order
    (for medians with their spread: :func:`spread`)."""
    return [[1000.0 * t for t in ts] for ts in _timed(fns, repeats, warmup, max_seconds, block)]


def spread(times_ms: Iterable[float]) -> dict[str, float]:
    """Median and spread of repeated timings (ms): ``median``, ``q1``, ``q3`` (quartiles, inclusive
    method: within min..max even for 3 repeats), ``iqr`` (q3 - q1), ``min``, ``max``, ``n``."""
    ts = sorted(float(t) for t in times_ms)
    if not ts:
        raise ValueError("spread of no timings")
    q1, _, q3 = statistics.quantiles(ts, n=4, method="inclusive") if len(ts) > 1 else (ts[0],) * 3
    return {"median": statistics.median(ts), "q1": q1, "q3": q3, "iqr": q3 - q1, "min": ts[0], "max": ts[-1],
            "n": len(ts)}


def time_call(fn: Callable[[], Any], repeats: int = 20, warmup: int = 3, max_seconds: float | None = None) -> float:
    """Median wall time of ``fn()`` in milliseconds over ``repeats`` calls after ``warmup`` calls."""
    return time_calls([fn], repeats, warmup, max_seconds)[0]


def figure(name: str, value: float, unit: str, anchor: str, anchor_value: float | None = None, *,
           missing: str | None = None, rate: bool = False, **extra) -> dict[str, Any]:
    """One figure dict; ``ratio`` computed from the two values.

    ``rate``: the unit is a rate (higher is better), so ratio = value / anchor_value;
    otherwise a time (ratio = anchor_value / value). ``missing``: the anchor's package
    that is not installed (then ``anchor_value`` is None and ``ratio`` says so).
    ``anchor`` "—" with no value: a figure without an anchor (ratio None).
    """
    fig: dict[str, Any] = {"name": name, "value": _num(value), "unit": unit, "anchor": anchor,
                           "anchor_value": None, "ratio": None}
    if missing is not None:
        fig["ratio"] = NOT_INSTALLED + missing
    elif anchor_value is not None:
        fig["anchor_value"] = _num(anchor_value)
        if rate:
            fig["ratio"] = _num(value / anchor_value) if anchor_value > 0 else None
        else:
            fig["ratio"] = _num(anchor_value / value) if value > 0 else None
    fig.update(extra)
    return fig


def _num(x: float) -> float:
    return float(f"{float(x):.4g}")


def selected(name: str, only: Iterable[str] | None) -> bool:
    """Whether figure ``name`` is selected by ``--only`` (exact names or fnmatch patterns)."""
    if not only:
        return True
    return any(name == pat or fnmatch.fnmatchcase(name, pat) for pat in only)


def run(quick: bool = False, only: Iterable[str] | None = None,
        log: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Run every benchmark module (or those producing a name in ``only``); return the figures."""
    only = list(only or [])
    figs: list[dict[str, Any]] = []
    where = machine()
    for modname in MODULES:
        try:
            mod = importlib.import_module(f".{modname}", __name__)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.endswith(f"benchmarks.{modname}"):
                continue  # benchmark not written yet
            raise
        names = getattr(mod, "NAMES", None)
        if only and names is not None and not any(selected(n, only) for n in names):
            continue
        if log:
            log(f"running {modname} ...")
        takes_only = "only" in inspect.signature(mod.figures).parameters
        for fig in (mod.figures(quick, only=only or None) if takes_only else mod.figures(quick)):
            if selected(fig["name"], only):
                fig.setdefault("machine", where)
                figs.append(fig)
    return figs


def format_table(figs: list[dict[str, Any]]) -> str:
    """The figures as a fixed-width text table."""
    cols = ("name", "value", "unit", "anchor", "anchor_value", "ratio")
    rows = [[_cell(f.get(c)) for c in cols] for f in figs]
    widths = [max([len(c)] + [len(r[i]) for r in rows]) for i, c in enumerate(cols)]
    out = ["  ".join(c.ljust(w) for c, w in zip(cols, widths)),
           "  ".join("-" * w for w in widths)]
    out += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in rows]
    return "\n".join(out)


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
