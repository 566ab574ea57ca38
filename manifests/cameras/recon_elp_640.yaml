# RECON's source camera: the Jackal's ELP 170 deg fisheye at its native 640x480.
description: >-
  ELP 170 deg USB fisheye as recorded by RECON (640x480).  No public calibration: equidistant
  Kannala-Brandt f = 270 px, cx 320, cy 240, k = 0 (HFOV ~ 136 deg; shared/reference/
  cameras.md).  Mounted about 0.45 m forward and 0.95 m above the ground
  (shared/reference/datasets.md), looking ahead.
model: kannala_brandt
width: 640
height: 480
fx: 270.0
fy: 270.0
cx: 320.0
cy: 240.0
k1: 0.0
k2: 0.0
k3: 0.0
k4: 0.0
mount: {xyz: [0.45, 0.0, 0.95], rpy: [0.0, 0.0, 0.0]}
