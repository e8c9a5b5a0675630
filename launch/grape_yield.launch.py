"""ros2 launch grape_yield_ros grape_yield.launch.py [profile:=note10|azure_kinect] [detector:=fused|yolo|peaks]
[params_file:=YAML]

The node graph of `grape-yield graph --processes`, for colcon workspaces: one process per node in
the /grape namespace, every node with the profile's params file (config/<profile>.yaml unless
params_file is given). DDS: source the workspace and export the loopback profile first
(README: "The node graph"), or use your own DDS set-up to reach a camera on another host.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

#: the nodes (executables of setup.py), in data-flow order: keep in step with grape_yield_ros/ros/graph.py
NODES = ("ingest", "depth_peaks", "registration", "detector", "snapping", "berry_model", "yield")


def _nodes(context):
    import os

    from ament_index_python.packages import get_package_share_directory

    profile = LaunchConfiguration("profile").perform(context)
    detector = LaunchConfiguration("detector").perform(context)
    params = LaunchConfiguration("params_file").perform(context) or os.path.join(
        get_package_share_directory("grape_yield_ros"), "config", f"{profile}.yaml")
    return [Node(package="grape_yield_ros", executable=name, name=name, namespace="grape", output="screen",
                 parameters=[params, {"profile": profile, "detector": detector}])
            for name in NODES if not (name == "detector" and detector == "peaks")]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("profile", default_value="note10", description="note10 or azure_kinect"),
        DeclareLaunchArgument("detector", default_value="fused", description="fused, yolo or peaks"),
        DeclareLaunchArgument("params_file", default_value="", description="params file (default: the profile's)"),
        OpaqueFunction(function=_nodes),
    ])
