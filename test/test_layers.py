"""The package's layers import one way: core <- messages <- bag/ros/commands (design.md)."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "grape_yield_ros"


def _imports(path: Path, top_level_only: bool = False) -> set[str]:
    """The modules a file imports (absolute names, relative ones resolved): lazy imports inside
    functions included unless ``top_level_only``."""
    mod = "grape_yield_ros." + ".".join(path.relative_to(PKG).with_suffix("").parts)
    base = mod.split(".")[:-1]
    out = set()
    tree = ast.parse(path.read_text())
    for node in (tree.body if top_level_only else ast.walk(tree)):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                head = ".".join(base[:len(base) - node.level + 1])
                name = f"{head}.{node.module}" if node.module else head
                out.add(name)
                out |= {f"{name}.{a.name}" for a in node.names}
            else:
                out.add(node.module)
    return out


@pytest.mark.parametrize("layer,forbidden", [
    ("core", ("grape_yield_ros.messages", "grape_yield_ros.bag", "grape_yield_ros.ros",
              "grape_yield_ros.commands")),
    ("messages", ("grape_yield_ros.bag", "grape_yield_ros.ros", "grape_yield_ros.commands")),
    ("bag", ("grape_yield_ros.ros", "grape_yield_ros.commands")),
])
def test_layer_imports_only_downwards(layer, forbidden):
    bad = []
    for f in sorted((PKG / layer).glob("*.py")):
        for name in _imports(f):
            if any(name == x or name.startswith(x + ".") for x in forbidden):
                bad.append(f"{f.name}: {name}")
    assert not bad, bad


@pytest.mark.parametrize("layer", ["core", "messages", "bag"])
def test_layer_imports_without_rclpy(layer):
    """Nothing below ros/ needs rclpy to import (they serve rosbags messages offline); core never
    touches it at all, messages and bag only lazily, to serialise messages that are rclpy's."""
    for f in sorted((PKG / layer).glob("*.py")):
        names = _imports(f, top_level_only=layer != "core")
        assert not any(n == "rclpy" or n.startswith("rclpy.") for n in names), f.name
