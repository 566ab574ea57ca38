# Paper target "wide FoV": ELP 170 deg USB fisheye, its whole frame resized to 128x128.
description: >-
  ELP 170 deg fisheye has no public calibration; equidistant Kannala-Brandt starting point at
  640x480: f ~ 270 px, cx 320, cy 240, k = 0 (HFOV ~ 136 deg; shared/reference/cameras.md).
  The whole 640x480 frame resized to the policy's 128x128 input (anisotropic, as a robot's
  driver feeds it; Camera.resize: scale 128/640 x 128/480, pixel centres at integers):
  fx = 54, fy = 72, cx = 63.6, cy = 63.633.  Field of view 135.8 deg x 101.9 deg.  Mounted
  at the paper's target pose [0.2, 0.0, 0.3] m, looking ahead.
model: kannala_brandt
width: 128
height: 128
fx: 54.0
fy: 72.0
cx: 63.6
cy: 63.633333333333333
k1: 0.0
k2: 0.0
k3: 0.0
k4: 0.0
mount: {xyz: [0.2, 0.0, 0.3], rpy: [0.0, 0.0, 0.0]}
