"""The pipeline core: pure numpy / scipy / OpenCV / onnxruntime. No rclpy import here."""
