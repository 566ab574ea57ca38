# Paper target "wide FoV": ELP 170 deg USB fisheye at 128x128.
description: >-
  ELP 170 deg fisheye has no public calibration; equidistant Kannala-Brandt starting point at
  640x480: f ~ 270 px, cx 320, cy 240, k = 0 (HFOV ~ 136 deg; shared/reference/cameras.md).
  Centre-cropped to the 480x480 square (x0 = 80, y0 = 0) and resized to 128x128 (scale
  128/480): f = 72 px, cx = cy = (240 + 0.5) * 128/480 - 0.5.  Field of view 101.9 deg x
  101.9 deg across the square (the crop drops the widest part of the 136 deg horizontal
  view).  Mounted at the paper's target pose [0.2, 0.0, 0.3] m, looking ahead.
model: kannala_brandt
width: 128
height: 128
fx: 72.0
fy: 72.0
cx: 63.63333333333333
cy: 63.63333333333333
k1: 0.0
k2: 0.0
k3: 0.0
k4: 0.0
mount: {xyz: [0.2, 0.0, 0.3], rpy: [0.0, 0.0, 0.0]}
