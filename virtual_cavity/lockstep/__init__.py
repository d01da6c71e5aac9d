"""The lockstep protocol of the distributed engine (pure Python, no rclpy) and the topic
contract, in one place."""
