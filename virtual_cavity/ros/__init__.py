"""The ROS 2 nodes (the only modules, with launch/, that touch rclpy): cavity (time master),
player, recorder, and the controller node shell."""
