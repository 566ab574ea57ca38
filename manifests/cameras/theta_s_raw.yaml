# GO Stanford's source camera: the raw Ricoh Theta S USB live stream (1280x720).
description: >-
  Raw Ricoh Theta S dual-fisheye stream, 1280x720.  Lens circles centred at (310, 321)
  (front) and (971, 321) (rear), radius ~ 290 px: the official ExAug crop centres
  (shared/reference/datasets.md).  Each lens ~ 190 deg, roughly equidistant; the focal length
  is chosen so the 290 px circle is the 95 deg incidence: f = 290 / radians(95) = 174.9 px
  (the reference's unverified estimate is ~ 185 px).  The lens images are turned in the
  stream: the front one needs a 90 deg clockwise turn to stand upright (lens_roll = pi/2), the
  rear one a counter-clockwise turn (lens_roll_rear = -pi/2), as in the official crop.  Camera
  about 0.46 m above the ground (DVMPC / ExAug README), on the robot's centre line.
model: dual_fisheye
width: 1280
height: 720
fx: 174.9
fy: 174.9
cx: 310.0
cy: 321.0
cx_rear: 971.0
cy_rear: 321.0
k1: 0.0
k2: 0.0
k3: 0.0
k4: 0.0
lens_roll: 1.5707963267948966      # pi/2
lens_roll_rear: -1.5707963267948966
max_theta: 1.6580627893946132      # 95 deg
lens_radius: 290.0
mount: {xyz: [0.0, 0.0, 0.46], rpy: [0.0, 0.0, 0.0]}
