# the same left camera's camera_info as 'ros2 topic echo --once' prints it
header:
  stamp:
    sec: 1718500617
    nanosec: 444867328
  frame_id: narrow_stereo_left_optical_frame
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
- 0.999579489
- -0.008783023
- -0.027635189
- 0.008727582
- 0.999959654
- -0.002126159
- 0.027652748
- 0.001884076
- 0.999615814
p:
- 498.858711
- 0.0
- 339.070679
- 0.0
- 0.0
- 498.858711
- 242.804371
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
