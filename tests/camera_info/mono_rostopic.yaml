# the same camera's camera_info as ROS 1's 'rostopic echo -n1 /camera_info' prints it
header: 
  seq: 233
  stamp: 
    secs: 1718500617
    nsecs: 444867328
  frame_id: "head_camera_optical_frame"
height: 480
width: 640
distortion_model: "plumb_bob"
D: [-0.291, 0.0854, 0.00061, -0.00042, 0.0]
K: [523.4, 0.0, 318.2, 0.0, 524.9, 243.7, 0.0, 0.0, 1.0]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [460.420169, 0.0, 317.405527, 0.0, 0.0, 491.041519, 244.574036, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi: 
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: False
---
