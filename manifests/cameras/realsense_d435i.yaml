# Paper target "narrow FoV": Intel RealSense D435i colour camera, its whole frame resized to 128x128.
description: >-
  RealSense D435i colour stream at 1280x720 (fx = fy ~ 910, cx 640, cy 355, no distortion;
  nominal figures, shared/reference/cameras.md), the whole frame resized to the policy's
  128x128 input (anisotropic, as a robot's driver feeds it; Camera.resize: scale 128/1280 x
  128/720, pixel centres at integers): fx = 91, fy = 161.78, cx = 63.55, cy = 62.7.  Field
  of view 70.2 deg x 43.2 deg.  Mounted at the paper's target pose [0.2, 0.0, 0.3] m,
  looking ahead.
model: pinhole
width: 128
height: 128
fx: 91.0
fy: 161.77777777777777
cx: 63.55
cy: 62.7
mount: {xyz: [0.2, 0.0, 0.3], rpy: [0.0, 0.0, 0.0]}
