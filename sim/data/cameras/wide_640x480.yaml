%YAML 1.2
---
# 640x480 pinhole, 90 deg horizontal field of view (fx = 320 / tan(45 deg)), no
# distortion: an intruder-detection camera. A crossing intruder on a collision course
# stays at a constant bearing atan(v_obstacle / v_vehicle) off the nose: 31 deg for
# 30 ft/s against 50 ft/s, outside the default camera's 30 deg half-width.
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 320., 0., 319.5, 0., 320., 239.5,
       0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
