"""Process orchestration: a distributed run or a replay as ROS 2 processes, stopped by pid."""
