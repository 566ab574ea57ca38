# Held-out evaluation camera: a model and mount no training dataset has.
description: >-
  Held-out target in the spirit of the paper's Vizbot test robot: a double-sphere fisheye
  (Usenko et al. 2018) none of the source datasets uses.  128x128, fx = fy = 45 px,
  cx = cy = 63.5, xi = -0.2, alpha = 0.6 (typical double-sphere values for a ~ 130 deg lens;
  132.5 deg across the image), mounted higher and further forward than the training targets
  (xyz [0.25, 0.0, 0.45] m) and pitched 0.17 rad (~ 10 deg) down.  Invented for evaluation,
  not a calibration of a real unit.
model: double_sphere
width: 128
height: 128
fx: 45.0
fy: 45.0
cx: 63.5
cy: 63.5
xi: -0.2
alpha: 0.6
mount: {xyz: [0.25, 0.0, 0.45], rpy: [0.0, 0.17, 0.0]}
