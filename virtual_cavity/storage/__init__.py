"""Recordings: the CDR codec of the message types, the MCAP/rosbag2 writer and reader,
recovery, and series <-> bag."""
