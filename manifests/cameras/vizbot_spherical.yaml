# Held-out evaluation camera (Table I[a]): the spherical target on the Vizbot-role robot.
description: >-
  Ricoh Theta S dual fisheye as the paper's spherical target: two upright 128x128 lenses side
  by side (front left, rear right, the rear lens is the front one turned by pi about the
  vertical).  Each lens is the raw stream's 560x560 crop (theta_s_raw.yaml) resized to
  128x128: equidistant f = 174.9 * 128/560 = 39.98 px, lens circle radius 290 * 128/560 =
  66.3 px (slightly clipped by the square), max_theta 95 deg (190 deg per lens; 183 deg
  across the square's width).  Lens centres at the square centres (63.5, 63.5) and
  (191.5, 63.5).  Mounted where the training target is not: 0.1 m ahead of the base centre and 0.55 m high
  (the paper raises the Vizbot camera on a platform), front lens ahead. Evaluation only.
model: dual_fisheye
width: 256
height: 128
fx: 39.98
fy: 39.98
cx: 63.5
cy: 63.5
cx_rear: 191.5
cy_rear: 63.5
k1: 0.0
k2: 0.0
k3: 0.0
k4: 0.0
lens_roll: 0.0
lens_roll_rear: 0.0
max_theta: 1.6580627893946132   # 95 deg
lens_radius: 66.3
mount: {xyz: [0.1, 0.0, 0.55], rpy: [0.0, 0.0, 0.0]}
