"""Recordings: the mcap file format (``mcap_file``), the Foxglove views (``foxglove``) and ROS 2 messages
(``ros2``) written into them. Live recording and replay over zenoh are the launcher's.
"""
