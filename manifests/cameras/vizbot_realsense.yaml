# Held-out evaluation camera (Table I[c]): the narrow-FoV target on the Vizbot-role robot.
description: >-
  The RealSense D435i colour camera of realsense_d435i.yaml (whole 1280x720 frame resized to
  128x128: fx = 91, fy = 161.78, cx = 63.55, cy = 62.7; 70.2 x 43.2 deg) mounted where the
  training target is not: 0.1 m ahead of the base centre, 0.55 m high (the paper raises the
  Vizbot camera on a platform). Evaluation only.
model: pinhole
width: 128
height: 128
fx: 91.0
fy: 161.77777777777777
cx: 63.55
cy: 62.7
mount: {xyz: [0.1, 0.0, 0.55], rpy: [0.0, 0.0, 0.0]}
