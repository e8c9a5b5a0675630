"""grape_yield_ros: an ament_python package that also installs with plain pip."""

from glob import glob

from setuptools import find_packages, setup

package_name = "grape_yield_ros"

# One executable per ROS node (``ros2 run grape_yield_ros NODE``): name -> module:function.
NODES = {
    "ingest": "grape_yield_ros.ros.ingest_node:main",
    "depth_peaks": "grape_yield_ros.ros.depth_peaks_node:main",
    "registration": "grape_yield_ros.ros.registration_node:main",
    "detector": "grape_yield_ros.ros.detector_node:main",
    "snapping": "grape_yield_ros.ros.snapping_node:main",
    "berry_model": "grape_yield_ros.ros.berry_model_node:main",
    "yield": "grape_yield_ros.ros.yield_node:main",
}

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["grape_yield_ros", "grape_yield_ros.*"]),
    package_data={"grape_yield_ros": ["models/*.onnx", "models/*.pt", "config/*.yaml", "config/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", sorted(glob("config/*"))),
        ("share/" + package_name + "/launch", sorted(glob("launch/*.launch.py"))),
    ],
    python_requires=">=3.10",
    install_requires=["numpy", "scipy", "opencv-python-headless", "onnxruntime", "pyyaml", "rosbags", "mcap",
                      "numba", "foxglove-sdk", "dask", "distributed"],
    extras_require={
        # Training only: never imported by the runtime. ultralytics is AGPL-3.0. torch 2.14.1 with
        # torchvision 0.29.1 (pip takes both from local disk for Python 3.11 here; torchvision from
        # PyPI fails beside torch 2.13's CPU build). ultralytics pulls opencv-python beside the
        # runtime's opencv-python-headless, so `make train-setup` keeps it in a venv of its own.
        "train": ["torch==2.14.1", "torchvision==0.29.1", "ultralytics==8.4.190", "onnx==1.23.2"],
        # Anchors for `grape-yield bench` (the alternatives a user would otherwise run).
        # open3d-cpu needs the system library libusb-1.0 (Debian: libusb-1.0-0) to import.
        "bench": ["open3d-cpu==0.20.0", "findpeaks==2.7.5"],
        "test": ["pytest", "mcap-ros2-support", "websockets", "hypothesis"],
    },
    zip_safe=True,
    maintainer="grape_yield_ros developers",
    maintainer_email="dev@grape-yield-ros.invalid",
    description="Grape yield estimation from colour + ToF depth, as ROS 2 nodes and an offline bag processor",
    license="Apache-2.0",
    entry_points={
        "console_scripts": ["grape-yield = grape_yield_ros.cli:main"]
        + [f"{name} = {target}" for name, target in NODES.items()],
    },
)
