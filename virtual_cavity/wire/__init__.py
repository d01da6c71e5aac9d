"""The wire format of the topic contract: the CDR codec of the message types and their stamps
(no rclpy: the bags are written and read without ROS; the lowest layer with the kernels' jit)."""
