# Paper target "narrow FoV": Intel RealSense D435i colour camera at 128x128.
description: >-
  RealSense D435i colour stream at 1280x720 (fx = fy ~ 910, cx 640, cy 355, no distortion;
  nominal figures, shared/reference/cameras.md), centre-cropped to the 720x720 square
  (x0 = 280, y0 = 0) and resized to 128x128 (scale 128/720): fx = fy = 910 * 128/720,
  cx = (360 + 0.5) * 128/720 - 0.5, cy = (355 + 0.5) * 128/720 - 0.5.  Field of view
  43.2 deg x 43.2 deg.  Mounted at the paper's target pose [0.2, 0.0, 0.3] m, looking ahead.
model: pinhole
width: 128
height: 128
fx: 161.77777777777777
fy: 161.77777777777777
cx: 63.58888888888889
cy: 62.7
mount: {xyz: [0.2, 0.0, 0.3], rpy: [0.0, 0.0, 0.0]}
