"""The message layer, free of rclpy: numpy <-> ROS messages (written against field names, so that
rclpy and rosbags messages serve alike), the sensor profiles' topics, the assembly of messages into
:class:`~grape_yield_ros.core.types.Frame` objects, and the result messages. ``bag/``, ``ros/`` and
``commands/`` import it; it imports none of them, so data walks one way:
messages -> Frame -> stages (``core/``) -> results -> messages."""
