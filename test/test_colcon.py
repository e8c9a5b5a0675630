"""Install path (b): a colcon workspace on the PyPI wheels as underlay, then a node from the install space.

Builds, in ``tmp_path``, a workspace holding copies of ``msg_defs/grape_yield_msgs`` (ament_cmake) and
of the repository's ament_python package ``grape_yield_ros`` (package.xml, setup.py, setup.cfg,
resource/, grape_yield_ros/, config/, launch/ only: colcon never sees .venv, .git or build trees), with this
venv as the underlay (``AMENT_PREFIX_PATH``/``CMAKE_PREFIX_PATH``), using the venv's colcon. The
tf2_msgs stand-in (``msg_defs/tf2_msgs``, COLCON_IGNOREd in the repository) is copied in only when the
underlay has no tf2_msgs. Then ``install/grape_yield_ros/lib/grape_yield_ros/ingest`` is started
with the workspace's ``local_setup.bash`` sourced, must show up in the ROS graph, and must exit
cleanly (status 0, no traceback) on SIGINT.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PREFIX = Path(sys.prefix)
NODE = "ingest"
PY_PACKAGE_ITEMS = ["package.xml", "setup.py", "setup.cfg", "resource", "grape_yield_ros", "config", "launch"]
_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "COLCON_IGNORE")


def _underlay_has(pkg: str, env: dict) -> bool:
    return any((Path(p) / "share" / "ament_index" / "resource_index" / "packages" / pkg).is_file()
               for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p)


def _make_workspace(ws: Path, env: dict) -> list[str]:
    src = ws / "src"
    src.mkdir(parents=True)
    shutil.copytree(REPO / "msg_defs" / "grape_yield_msgs", src / "grape_yield_msgs", ignore=_IGNORE)
    packages = ["grape_yield_msgs", "grape_yield_ros"]
    if not _underlay_has("tf2_msgs", env):
        shutil.copytree(REPO / "msg_defs" / "tf2_msgs", src / "tf2_msgs", ignore=_IGNORE)
        packages.insert(0, "tf2_msgs")
    dst = src / "grape_yield_ros"
    dst.mkdir()
    for item in PY_PACKAGE_ITEMS:
        p = REPO / item
        if p.is_dir():
            shutil.copytree(p, dst / item, ignore=_IGNORE)
        else:
            shutil.copy2(p, dst / item)
    return packages


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A built workspace: (path, env for running from it, build seconds)."""
    colcon = PREFIX / "bin" / "colcon"
    if not colcon.is_file():
        pytest.fail(f"colcon is not installed in {PREFIX} (pip install colcon-common-extensions)")
    ws = tmp_path_factory.mktemp("colcon_ws")
    env = dict(os.environ)
    underlay = [str(PREFIX)] + [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    env.update({
        "AMENT_PREFIX_PATH": os.pathsep.join(dict.fromkeys(underlay)),
        "CMAKE_PREFIX_PATH": os.pathsep.join(dict.fromkeys(
            [str(PREFIX)] + [p for p in env.get("CMAKE_PREFIX_PATH", "").split(os.pathsep) if p])),
        "PATH": os.pathsep.join([str(PREFIX / "bin"), env.get("PATH", "")]),
        "COLCON_HOME": str(ws / ".colcon_home"),  # no user defaults/mixins
        "COLCON_LOG_PATH": str(ws / "log"),
        "PYTHONDONTWRITEBYTECODE": "1",
    })
    packages = _make_workspace(ws, env)
    cmd = [str(colcon), "build", "--base-paths", "src", "--build-base", "build", "--install-base", "install",
           "--event-handlers", "console_direct-", "console_stderr-", "status-", "summary+",
           "--cmake-args", "-DBUILD_TESTING=OFF", f"-DPython3_EXECUTABLE={PREFIX / 'bin' / 'python'}",
           "-DCMAKE_BUILD_TYPE="]  # no optimisation: the test checks the build, not speed
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=ws, env=env, capture_output=True, text=True, timeout=420)
    seconds = time.monotonic() - t0
    print(f"colcon build of {packages}: {seconds:.1f} s")
    if proc.returncode != 0:
        logs = sorted((ws / "log").glob("latest_build/*/stdout_stderr.log"))
        tail = "\n".join(f"--- {p.parent.name}\n" + "\n".join(p.read_text().splitlines()[-30:]) for p in logs)
        pytest.fail(f"colcon build failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}\n{tail}")
    return ws, env, seconds


def _sourced(ws: Path, command: str) -> list[str]:
    return ["bash", "-c", f"source '{ws}/install/local_setup.bash' && {command}"]


def test_install_space_layout(workspace):
    ws, env, _ = workspace
    assert (ws / "install" / "grape_yield_ros" / "lib" / "grape_yield_ros" / NODE).is_file()
    from grape_yield_ros.ros.graph import NODES
    for name in NODES:   # `ros2 run grape_yield_ros NAME` for every node of the graph
        assert (ws / "install" / "grape_yield_ros" / "lib" / "grape_yield_ros" / name).is_file(), name
    assert (ws / "install" / "grape_yield_ros" / "share" / "grape_yield_ros" / "launch"
            / "grape_yield.launch.py").is_file()
    assert (ws / "install" / "grape_yield_ros" / "share" / "grape_yield_ros" / "config"
            / "fastdds_localhost.xml").is_file()
    assert (ws / "install" / "grape_yield_msgs" / "share" / "grape_yield_msgs" / "msg" / "Berry.msg").is_file()
    assert any((ws / "install" / "grape_yield_msgs" / "lib").glob("libgrape_yield_msgs__rosidl_typesupport_c.so"))


def test_sourced_workspace_resolves_to_install_space(workspace):
    """With local_setup.bash sourced, Python finds both packages in the install space, not the venv/repo."""
    ws, env, _ = workspace
    code = ("import grape_yield_ros, grape_yield_msgs.msg, json; "
            "from grape_yield_ros.resources import config_file; "
            "print(json.dumps([grape_yield_ros.__file__, grape_yield_msgs.msg.__file__, "
            "str(config_file('fastdds_localhost.xml'))]))")
    proc = subprocess.run(_sourced(ws, f"'{PREFIX / 'bin' / 'python'}' -c \"{code}\""), env=env,
                          capture_output=True, text=True, timeout=60, cwd=ws)
    assert proc.returncode == 0, proc.stderr
    paths = json.loads(proc.stdout.strip().splitlines()[-1])
    for p in paths:
        assert Path(p).resolve().is_relative_to((ws / "install").resolve()), paths


def test_node_from_install_space_starts_and_stops_on_sigint(workspace, dds_env, ros_domain_id):
    ws, env, _ = workspace
    run_env = dict(env)
    run_env.update({k: dds_env[k] for k in
                    ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION",
                     "ROS_DOMAIN_ID")})
    exe = ws / "install" / "grape_yield_ros" / "lib" / "grape_yield_ros" / NODE
    node = subprocess.Popen(_sourced(ws, f"exec '{exe}'"), env=run_env, cwd=ws, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        probe = subprocess.Popen([sys.executable, str(Path(__file__).with_name("graph_probe.py")), "30"],
                                 env=run_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        while probe.poll() is None and node.poll() is None:
            time.sleep(0.05)
        if node.poll() is not None:
            probe.kill()
            probe.communicate()
            pytest.fail(f"{NODE} exited early ({node.returncode}):\n{node.stderr.read()[-3000:]}")
        p_out, p_err = probe.communicate()
        assert probe.returncode == 0, f"{NODE} never appeared in the ROS graph:\n{p_out}\n{p_err}"
        seen = json.loads(p_out.strip().splitlines()[-1])["nodes"]
        assert seen, "no node in the graph"
        node.send_signal(signal.SIGINT)
        out, err = node.communicate(timeout=15)
    finally:
        if node.poll() is None:
            node.kill()
            node.communicate()
    assert node.returncode == 0, f"{NODE} exit status {node.returncode} on SIGINT:\n{err[-3000:]}"
    assert "Traceback" not in err, err[-3000:]
