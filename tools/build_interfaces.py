#!/usr/bin/env python3
"""Build the project's ROS 2 interface packages into this Python environment with CMake.

Run it with the interpreter of the environment to install into (the venv)::

    .venv/bin/python tools/build_interfaces.py [--force] [--jobs N] [--verbose]

What it does, in order (each step prints one line; a failure names its step and exits non-zero):

1. ``check``: the ROS 2 Kilted wheels (rosidl generators, ament_cmake) and cmake are importable/runnable
   from this interpreter's prefix, and a C/C++ compiler is there.
2. ``fix-exports``: the wheels were built on another machine (``/opt/python/cp311-cp311``) and some
   ``share/*/cmake/*Export.cmake`` files name that machine's Python and numpy include directories; CMake
   refuses imported targets with missing include paths, so each such path is rewritten to this
   interpreter's own (``sysconfig`` include dir, ``numpy.get_include()``). Idempotent: only paths that do
   not exist are rewritten, and a file is written only when it changes.
3. For each package: ``msg_defs/grape_yield_msgs`` always; ``msg_defs/tf2_msgs`` (a wire-compatible
   stand-in holding only ``TFMessage``) only where ``import tf2_msgs.msg`` fails or the importable one is
   the stand-in this script installed earlier (tf2_msgs is not on PyPI; a real one, e.g. from a sourced
   ROS 2 install, is never shadowed):
   ``configure`` (cmake), ``build`` (cmake --build), ``install`` (cmake --install into ``sys.prefix``),
   ``verify`` (a fresh interpreter imports every message, loads its C type support and round-trips one
   through CDR serialisation).

   Skipped quickly when a stamp (SHA-256 of the package sources, this script, the interpreter and the
   prefix) in ``<prefix>/share/<pkg>/grape_yield_build.stamp`` matches and the installed files exist.

Where things go (the layout of the PyPI wheels, so no environment needs sourcing):
``<prefix>/lib/lib<pkg>__*.so`` (the wheels' ``ros_wheels_bootstrapper`` puts ``<prefix>/lib`` on
``LD_LIBRARY_PATH`` at interpreter start, which is also where ``rosidl_typesupport_c`` looks when it
``dlopen``s a type support by name), ``<prefix>/lib/python3.X/site-packages/<pkg>/`` (Python module and
its extension modules), ``<prefix>/share/<pkg>/`` (package.xml, .msg/.idl, CMake config), and the
ament index marker ``<prefix>/share/ament_index/resource_index/packages/<pkg>``. The libraries also get
an ``$ORIGIN``-relative RUNPATH so that their direct links resolve without ``LD_LIBRARY_PATH``.

Build trees live in ``<prefix>/var/cache/grape_yield_ros/interfaces/<pkg>`` (reused for incremental
rebuilds; wiped when the source dir, prefix or interpreter changed).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MSG_DEFS = REPO / "msg_defs"
STAMP_NAME = "grape_yield_build.stamp"
# Written into the stand-in's share dir so that a later run knows the importable tf2_msgs is its own.
STANDIN_MARKER = "grape_yield_tf2_msgs_standin"


class StepError(RuntimeError):
    """A build step failed; ``step`` names it."""

    def __init__(self, step: str, message: str):
        super().__init__(f"[build_interfaces] step '{step}' failed: {message}")
        self.step = step


def log(msg: str) -> None:
    print(f"[build_interfaces] {msg}", flush=True)


def prefix() -> Path:
    return Path(sys.prefix)


def python_exe() -> str:
    """This environment's interpreter under one stable name (``python`` / ``python3`` / a pytest shebang)."""
    for name in ("python", "python3"):
        cand = prefix() / "bin" / name
        if cand.is_file() and os.access(cand, os.X_OK):
            return str(cand)
    return sys.executable


def site_packages() -> Path:
    return Path(sysconfig.get_paths(vars={"base": sys.prefix, "platbase": sys.prefix})["platlib"])


def python_include_dir() -> Path:
    return Path(sysconfig.get_paths()["include"])


def cmake_exe() -> str:
    cand = Path(python_exe()).parent / "cmake"
    if cand.is_file() and os.access(cand, os.X_OK):
        return str(cand)
    found = shutil.which("cmake")
    if found:
        return found
    raise StepError("check", "cmake not found: `pip install cmake` into this environment (or put cmake on PATH)")


def build_env() -> dict[str, str]:
    """Environment for cmake: this prefix first on AMENT_PREFIX_PATH / CMAKE_PREFIX_PATH / PATH."""
    env = dict(os.environ)
    p = str(prefix())

    def prepend(var: str) -> None:
        parts = [x for x in env.get(var, "").split(os.pathsep) if x and x != p]
        env[var] = os.pathsep.join([p] + parts)

    prepend("AMENT_PREFIX_PATH")
    prepend("CMAKE_PREFIX_PATH")
    env["PATH"] = os.pathsep.join([str(Path(python_exe()).parent), env.get("PATH", "")])
    lib = str(prefix() / "lib")
    if lib not in env.get("LD_LIBRARY_PATH", "").split(os.pathsep):
        env["LD_LIBRARY_PATH"] = os.pathsep.join(x for x in [lib, env.get("LD_LIBRARY_PATH", "")] if x)
    return env


def run(step: str, cmd: list[str], *, verbose: bool, cwd: Path | None = None, env: dict | None = None) -> str:
    """Run ``cmd``; on failure raise StepError with the tail of its output."""
    if verbose:
        log("  $ " + " ".join(cmd))
    try:
        proc = subprocess.run(cmd, cwd=cwd, env=env or build_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    except OSError as e:
        raise StepError(step, f"cannot run {cmd[0]}: {e}") from e
    if verbose and proc.stdout:
        sys.stdout.write(proc.stdout)
    if proc.returncode != 0:
        tail = "\n".join(proc.stdout.splitlines()[-40:])
        raise StepError(step, f"`{' '.join(cmd)}` exited with {proc.returncode}; last output:\n{tail}")
    return proc.stdout


# ----------------------------------------------------------------------------------------------- check
# CMake packages the interface build needs; their exported dependencies are followed from here.
CMAKE_ROOTS = ("ament_cmake", "rosidl_default_generators", "rosidl_default_runtime", "std_msgs", "geometry_msgs",
               "sensor_msgs")
_NOT_ROS = {"Python3", "PythonExtra", "Threads", "PkgConfig", "OpenSSL", "TinyXML2", "tinyxml2", "yaml"}


def missing_cmake_packages() -> list[str]:
    """CMake packages reachable from CMAKE_ROOTS (exported dependencies, REQUIRED find_package) not in the prefix.

    The PyPI wheels' own requirements miss some (ament_package, ament_cmake_include_directories,
    rosidl_core_generators, ament_cmake_ros_core at the time of writing); this names them before CMake does.
    """
    share, libcmake = prefix() / "share", prefix() / "lib" / "cmake"
    seen, missing, stack = set(), [], list(CMAKE_ROOTS)
    while stack:
        dep = stack.pop()
        if dep in seen:
            continue
        seen.add(dep)
        dirs = [d for d in (share / dep / "cmake", libcmake / dep) if d.is_dir()]
        if not dirs:
            missing.append(dep)
            continue
        for d in dirs:
            for f in d.glob("*.cmake"):
                text = f.read_text(errors="replace")
                for m in re.finditer(r'set\(_exported_dependencies "([^"]*)"\)', text):
                    stack += [x for x in m.group(1).split(";") if x]
                for m in re.finditer(r"find_package\(\s*([A-Za-z0-9_]+)([^)]*)\)", text):
                    if "REQUIRED" in m.group(2):
                        stack.append(m.group(1))
    return sorted(x for x in missing if x not in _NOT_ROS and not x.startswith("$"))


# Python modules the CMake build runs, with the PyPI distribution that provides each.
PY_MODULES = {
    "rosidl_generator_py": "ros-kilted-rosidl-default-generators",
    "rosidl_parser": "ros-kilted-rosidl-default-generators",
    "ament_package": "ros-kilted-ament-package",
    "catkin_pkg": "catkin-pkg",
    "em": "empy",
    "numpy": "numpy",
}


def check_tools() -> None:
    missing = {}
    for mod, dist in PY_MODULES.items():
        try:
            __import__(mod)
        except Exception as e:  # noqa: BLE001 - report any import failure
            missing[f"{mod} ({type(e).__name__}: {e})"] = dist
    if missing:
        raise StepError("check", "Python modules missing: " + "; ".join(missing) + "; install them with: pip install "
                        + " ".join(dict.fromkeys(missing.values())))
    cm = missing_cmake_packages()
    if cm:
        raise StepError("check", f"CMake packages missing from {prefix()}: " + ", ".join(cm)
                        + "; install them with: pip install "
                        + " ".join("ros-kilted-" + x.replace("_", "-") for x in cm))
    if not (python_include_dir() / "Python.h").is_file():
        raise StepError("check", f"Python.h not found in {python_include_dir()} (Python development headers)")
    for var, names in (("CC", ("cc", "gcc")), ("CXX", ("c++", "g++"))):
        cands = ([os.environ[var]] if os.environ.get(var) else []) + list(names)
        if not any(shutil.which(c) for c in cands):
            raise StepError("check", f"no {names[1]} compiler ({' or '.join(cands)}) on PATH: install gcc and g++")
    cmake_exe()


# ----------------------------------------------------------------------------------------- fix-exports
_INCLUDE_LINE = re.compile(r'(INTERFACE_INCLUDE_DIRECTORIES\s+")([^"]*)(")')


def _replacement(path: str, py_inc: str, np_inc: str) -> str:
    """This machine's equivalent of a missing include path, or the path itself when unknown."""
    if os.path.exists(path) or "${" in path:
        return path
    p = path.replace("\\", "/")
    if re.search(r"/numpy(/_core|/core)?/include/?$", p):
        return np_inc
    if re.search(r"/include/python3\.\d+[a-z]*/?$", p):
        return py_inc
    return path


def fix_exports(verbose: bool) -> int:
    """Rewrite foreign Python/numpy include paths in ``share/*/cmake/*Export*.cmake``; return files changed."""
    import numpy

    py_inc = str(python_include_dir())
    np_inc = numpy.get_include()
    changed, unknown = 0, set()
    for f in sorted((prefix() / "share").glob("*/cmake/*Export*.cmake")):
        text = f.read_text()
        if "INTERFACE_INCLUDE_DIRECTORIES" not in text:
            continue

        def fix(m: re.Match) -> str:
            parts = [x for x in m.group(2).split(";")]
            new = [_replacement(x, py_inc, np_inc) if x else x for x in parts]
            for x in new:
                if x and not os.path.exists(x) and "${" not in x:
                    unknown.add(x)
            return m.group(1) + ";".join(new) + m.group(3)

        new_text = _INCLUDE_LINE.sub(fix, text)
        if new_text != text:
            tmp = f.with_suffix(f.suffix + ".tmp")
            tmp.write_text(new_text)
            os.replace(tmp, f)
            changed += 1
            if verbose:
                log(f"  rewrote include paths in {f.relative_to(prefix())}")
    if unknown:
        log("  warning: include paths still missing (not Python/numpy, left as they are): "
            + ", ".join(sorted(unknown)))
    return changed


# -------------------------------------------------------------------------------------------- packages
def source_hash(src: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(p for p in src.rglob("*") if p.is_file() and p.name != "COLCON_IGNORE"):
        h.update(str(f.relative_to(src)).encode() + b"\0" + f.read_bytes() + b"\0")
    h.update(Path(__file__).read_bytes())
    h.update(f"{python_exe()}\0{sys.version}\0{prefix()}".encode())
    return h.hexdigest()


def installed_ok(pkg: str) -> bool:
    """The installed files a working build leaves (cheap existence checks)."""
    need = [
        prefix() / "share" / pkg / "package.xml",
        prefix() / "share" / "ament_index" / "resource_index" / "packages" / pkg,
        prefix() / "lib" / f"lib{pkg}__rosidl_typesupport_c.so",
        prefix() / "lib" / f"lib{pkg}__rosidl_generator_py.so",
        site_packages() / pkg / "msg" / "__init__.py",
    ]
    return all(p.exists() for p in need)


def stamp_path(pkg: str) -> Path:
    return prefix() / "share" / pkg / STAMP_NAME


def tf2_msgs_status() -> str:
    """``"ours"`` (the stand-in this script installed), ``"other"`` (a real tf2_msgs), or ``"missing"``."""
    probe = ("import os, tf2_msgs.msg; "
             "print(os.path.dirname(os.path.abspath(tf2_msgs.__file__)))")
    proc = subprocess.run([python_exe(), "-c", probe], capture_output=True, text=True)
    if proc.returncode != 0:
        return "missing"
    where = Path(proc.stdout.strip().splitlines()[-1]).resolve()
    ours = (prefix() / "share" / "tf2_msgs" / STANDIN_MARKER).is_file()
    if ours and where == (site_packages() / "tf2_msgs").resolve():
        return "ours"
    return "other"


def cmake_configure_args(src: Path, build: Path) -> list[str]:
    p = str(prefix())
    return [
        cmake_exe(), "-S", str(src), "-B", str(build),
        f"-DCMAKE_INSTALL_PREFIX={p}",
        f"-DCMAKE_PREFIX_PATH={p}",
        f"-DPython3_EXECUTABLE={python_exe()}",
        "-DPython3_FIND_VIRTUALENV=FIRST",
        "-DCMAKE_BUILD_TYPE=Release",
        "-DBUILD_TESTING=OFF",
        # lib/*.so find their siblings; site-packages/<pkg>/*.so find <prefix>/lib.
        "-DCMAKE_INSTALL_RPATH=$ORIGIN;$ORIGIN/../../..",
        "-DCMAKE_INSTALL_RPATH_USE_LINK_PATH=OFF",
    ]


def verify(pkg: str, src: Path) -> list[str]:
    """Import every message of ``pkg`` in a fresh interpreter, load its type support, CDR round-trip."""
    names = sorted(p.stem for p in (src / "msg").glob("*.msg"))
    code = (
        "import importlib, sys\n"
        "from rclpy.serialization import serialize_message, deserialize_message\n"
        f"m = importlib.import_module('{pkg}.msg')\n"
        f"for n in {names!r}:\n"
        "    cls = getattr(m, n)\n"
        "    cls.__class__.__import_type_support__()\n"
        "    assert cls._TYPE_SUPPORT is not None, n\n"
        "    x = cls()\n"
        "    y = deserialize_message(serialize_message(x), cls)\n"
        "    if x != y:\n"
        "        sys.exit(f'{n}: CDR round trip changed the message')\n"
        "print(m.__file__)\n"
    )
    env = dict(os.environ)
    # A fresh interpreter, as a user would start it: let the wheels' bootstrapper set LD_LIBRARY_PATH.
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    proc = subprocess.run([python_exe(), "-c", code], capture_output=True, text=True, env=env, cwd="/")
    if proc.returncode != 0:
        raise StepError(f"{pkg}: verify", f"the installed package does not load:\n{proc.stdout}{proc.stderr}")
    return names


def build_package(pkg: str, src: Path, *, force: bool, jobs: int, verbose: bool) -> bool:
    """Configure, build, install and verify one package; return False when it was up to date."""
    digest = source_hash(src)
    stamp = stamp_path(pkg)
    if not force and stamp.is_file() and stamp.read_text().strip() == digest and installed_ok(pkg):
        log(f"{pkg}: up to date (stamp {stamp})")
        return False

    build = prefix() / "var" / "cache" / "grape_yield_ros" / "interfaces" / pkg
    config = {"source": str(src), "prefix": str(prefix()), "python": python_exe()}
    config_file = build / "grape_yield_build_config.json"
    if build.exists():
        try:
            same = json.loads(config_file.read_text()) == config
        except (OSError, ValueError):
            same = False
        if not same or force:
            log(f"{pkg}: removing old build tree {build}")
            shutil.rmtree(build)
    build.mkdir(parents=True, exist_ok=True)
    config_file.write_text(json.dumps(config))

    t0 = time.monotonic()
    log(f"{pkg}: configure ({src} -> {build})")
    run(f"{pkg}: configure", cmake_configure_args(src, build), verbose=verbose)
    t1 = time.monotonic()
    log(f"{pkg}: build with {jobs} job(s)")
    run(f"{pkg}: build", [cmake_exe(), "--build", str(build), "--parallel", str(jobs)], verbose=verbose)
    t2 = time.monotonic()
    log(f"{pkg}: install into {prefix()}")
    run(f"{pkg}: install", [cmake_exe(), "--install", str(build)], verbose=verbose)
    if pkg == "tf2_msgs":
        (prefix() / "share" / "tf2_msgs" / STANDIN_MARKER).write_text(
            "tf2_msgs here is grape_yield_ros's wire-compatible stand-in (TFMessage only), "
            "installed by tools/build_interfaces.py.\n")
    if not installed_ok(pkg):
        raise StepError(f"{pkg}: install", "cmake --install finished but expected files are missing from "
                                           f"{prefix()} (lib/lib{pkg}__*.so, share/{pkg}, site-packages/{pkg})")
    t3 = time.monotonic()
    names = verify(pkg, src)
    t4 = time.monotonic()
    log(f"{pkg}: verify ok ({', '.join(names)})")
    stamp.write_text(digest + "\n")
    log(f"{pkg}: done in {t4 - t0:.1f} s (configure {t1 - t0:.1f}, build {t2 - t1:.1f}, "
        f"install {t3 - t2:.1f}, verify {t4 - t3:.1f})")
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--force", action="store_true", help="rebuild from a clean build tree even if up to date")
    ap.add_argument("--jobs", "-j", type=int, default=max(1, os.cpu_count() or 1),
                    help="parallel compile jobs (default: number of CPUs)")
    ap.add_argument("--verbose", "-v", action="store_true", help="show the commands and their full output")
    args = ap.parse_args(argv)

    t0 = time.monotonic()
    try:
        if sys.prefix == sys.base_prefix and not os.environ.get("GRAPE_YIELD_ALLOW_SYSTEM_PREFIX"):
            raise StepError("check", f"not running in a virtual environment (sys.prefix={sys.prefix}); run it "
                                     "as .venv/bin/python tools/build_interfaces.py (or set "
                                     "GRAPE_YIELD_ALLOW_SYSTEM_PREFIX=1 to install into this prefix)")
        log(f"check: interpreter {sys.executable}, prefix {prefix()}")
        check_tools()
        n = fix_exports(args.verbose)
        log(f"fix-exports: {n} CMake export file(s) rewritten to {python_include_dir()} and numpy's include dir")

        packages = [("grape_yield_msgs", MSG_DEFS / "grape_yield_msgs")]
        status = tf2_msgs_status()
        if status == "other":
            log("tf2_msgs: a real tf2_msgs is importable here; not building the stand-in")
        else:
            log("tf2_msgs: " + ("not importable; building the wire-compatible stand-in (TFMessage only)"
                                if status == "missing" else "the stand-in installed earlier; checking it"))
            packages.insert(0, ("tf2_msgs", MSG_DEFS / "tf2_msgs"))
        for pkg, src in packages:
            if not (src / "package.xml").is_file():
                raise StepError(f"{pkg}: configure", f"no package.xml in {src}")
            build_package(pkg, src, force=args.force, jobs=args.jobs, verbose=args.verbose)
    except StepError as e:
        print(str(e), file=sys.stderr, flush=True)
        return 1
    log(f"all done in {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
