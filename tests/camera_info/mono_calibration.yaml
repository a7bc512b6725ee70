# a monocular camera's calibration file, as ROS's camera_calibration writes it (ost.yaml; P from alpha 0)
image_width: 640
image_height: 480
camera_name: head_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [523.4, 0.0, 318.2, 0.0, 524.9, 243.7, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.291, 0.0854, 0.00061, -0.00042, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [460.420169, 0.0, 317.405527, 0.0, 0.0, 491.041519, 244.574036, 0.0, 0.0, 0.0, 1.0, 0.0]
