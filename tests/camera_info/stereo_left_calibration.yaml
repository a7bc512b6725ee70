# the left camera of a stereo pair, as camera_calibration writes it (R and P from cv2.stereoRectify)
image_width: 640
image_height: 480
camera_name: narrow_stereo/left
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
  data: [0.999579489, -0.008783023, -0.027635189, 0.008727582, 0.999959654, -0.002126159, 0.027652748, 0.001884076, 0.999615814]
projection_matrix:
  rows: 3
  cols: 4
  data: [498.858711, 0.0, 339.070679, 0.0, 0.0, 498.858711, 242.804371, 0.0, 0.0, 0.0, 1.0, 0.0]
