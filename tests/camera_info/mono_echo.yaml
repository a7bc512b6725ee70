# the same camera's camera_info as 'ros2 topic echo --once /camera_info' prints it (ROS 2 Humble; its --- too)
header:
  stamp:
    sec: 1718500617
    nanosec: 444867328
  frame_id: head_camera_optical_frame
height: 480
width: 640
distortion_model: plumb_bob
d:
- -0.291
- 0.0854
- 0.00061
- -0.00042
- 0.0
k:
- 523.4
- 0.0
- 318.2
- 0.0
- 524.9
- 243.7
- 0.0
- 0.0
- 1.0
r:
- 1.0
- 0.0
- 0.0
- 0.0
- 1.0
- 0.0
- 0.0
- 0.0
- 1.0
p:
- 460.420169
- 0.0
- 317.405527
- 0.0
- 0.0
- 491.041519
- 244.574036
- 0.0
- 0.0
- 0.0
- 1.0
- 0.0
binning_x: 0
binning_y: 0
roi:
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: false
---
