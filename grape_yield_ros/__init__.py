"""grape_yield_ros: grape yield estimation from a colour camera and a ToF depth camera.

The pipeline core (:mod:`grape_yield_ros.core`) knows nothing of ROS; the node
graph (:mod:`grape_yield_ros.ros`) and the offline ``grape-yield process`` command
drive it.
"""

__version__ = "0.1.0"
