"""The node graph: which nodes, their arguments, and running them in one process or one per node.

::

    camera topics (contract s.1, live or `grape-yield replay`)
        -> ingest -> frame
    frame -> depth_peaks -> depth/filtered, peaks, berries/depth
    frame + depth/filtered -> registration -> points
    frame + depth/filtered -> detector -> detections                     (not with detector peaks)
    frame + depth/filtered + berries/depth + detections -> snapping -> berries/snapped
    frame + depth/filtered + berries/snapped -> berry_model -> berries, berries/markers
    frame + berries -> yield -> yield

All in the ``/grape`` namespace. Each node is also its own executable (``ros2 run grape_yield_ros
NAME``, setup.py) and a module (``python -m grape_yield_ros.ros.NAME_node``).
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import subprocess
import sys

from ..messages.results import NAMESPACE

log = logging.getLogger(__name__)

#: node name -> (module under grape_yield_ros.ros, class), in data-flow order
NODES = {
    "ingest": ("ingest_node", "IngestNode"),
    "depth_peaks": ("depth_peaks_node", "DepthPeaksNode"),
    "registration": ("registration_node", "RegistrationNode"),
    "detector": ("detector_node", "DetectorNode"),
    "snapping": ("snapping_node", "SnappingNode"),
    "berry_model": ("berry_model_node", "BerryModelNode"),
    "yield": ("yield_node", "YieldNode"),
}
EXECUTORS = ("single", "multi")


def node_names(detector: str = "fused", cloud: bool = True) -> list[str]:
    """The nodes a graph runs: no detector node for ``peaks``, no registration without the cloud."""
    return [n for n in NODES if not (n == "detector" and detector == "peaks") and not (n == "registration" and not cloud)]


def node_class(name: str):
    mod, cls = NODES[name]
    return getattr(importlib.import_module(f"{__package__}.{mod}"), cls)


def ros_args(profile: str, params_file: str | None, detector: str, extra: list[str] = ()) -> list[str]:
    """The ``--ros-args`` every node of the graph gets: the namespace, the params file, the profile
    (ingest) and the detector (snapping)."""
    args = ["--ros-args", "-r", f"__ns:={NAMESPACE}"]
    if params_file:
        args += ["--params-file", str(params_file)]
    args += ["-p", f"profile:={profile}", "-p", f"detector:={detector}"]
    return args + list(extra)


def make_executor(kind: str):
    """``single``: rclpy's SingleThreadedExecutor (the default: see the README's measurements);
    ``multi``: MultiThreadedExecutor (one thread per core). rclpy.experimental's EventsExecutor is
    not offered (README: the node graph, executors)."""
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

    if kind == "multi":
        return MultiThreadedExecutor()
    return SingleThreadedExecutor()


def run_in_process(names: list[str], args: list[str], executor: str = "single", ready=None, extra=()) -> int:
    """All ``names`` as nodes of this process on one executor, plus a node from each factory in
    ``extra`` (the Foxglove bridge); spins until Ctrl-C or shutdown. ``ready(nodes)`` is called
    once they exist. Exit status 0, or 2 when a node refused its configuration (logged by the node,
    naming the bad value)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from ..errors import GrapeYieldError
    from .dds import apply_loopback_env
    from .frame_node import dump_stacks_on_sigusr1, freeze_startup_objects, quiet_teardown, spin_until_shutdown

    apply_loopback_env()
    dump_stacks_on_sigusr1()
    rclpy.init(args=[sys.argv[0]] + args)
    nodes = []
    try:
        # the executor before the nodes (see frame_node.spin_node: made after a Ctrl-C, it fails half-built)
        ex = make_executor(executor)
        for n in names:
            nodes.append(node_class(n)())
        for factory in extra:
            nodes.append(factory())
        for node in nodes:
            ex.add_node(node)
        if ready is not None:
            ready(nodes)
        freeze_startup_objects()
        spin_until_shutdown(ex)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except GrapeYieldError:
        return 2
    except Exception:
        # SIGINT mid-spin: rclpy's handler shuts the context down while the executor builds its wait set
        # (RCLError "the given context is not valid"), a normal stop; anything else goes on up
        if rclpy.ok():
            raise
    finally:
        quiet_teardown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def node_command(name: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", f"{__package__}.{NODES[name][0]}"] + args


def spawn(names: list[str], args: list[str], env: dict | None = None, **popen) -> dict[str, subprocess.Popen]:
    """One process per node (``--processes``), each with the loopback DDS set-up unless ``env``
    says otherwise."""
    from .dds import loopback_env

    if env is None:
        env = {**os.environ}
        for k, v in loopback_env().items():
            env.setdefault(k, v)
    return {n: subprocess.Popen(node_command(n, args), env=env, **popen) for n in names}


def stop(procs: dict[str, subprocess.Popen], timeout: float = 10.0, sig: int = signal.SIGINT) -> dict[str, int]:
    """Stop the processes one after the other in their order (data flow: the ingest first, while its
    subscribers still take what it sent): ``sig`` (Ctrl-C's SIGINT), then SIGKILL after ``timeout``. A
    node that has not stopped by then is first sent SIGUSR1, on which it writes every thread's stack to
    its stderr (``frame_node.dump_stacks_on_sigusr1``), so that its log says where it hung. Their exit
    codes."""
    codes = {}
    for n, p in procs.items():
        if p.poll() is None:
            p.send_signal(sig)
        try:
            codes[n] = p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s of %s: killed (its stacks are in its log)", n, timeout,
                        signal.Signals(sig).name)
            p.send_signal(signal.SIGUSR1)
            try:
                codes[n] = p.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[n] = p.wait()
    return codes
