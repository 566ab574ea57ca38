name: turtlebot2
description: >-
  Kobuki/TurtleBot2, the GO Stanford robot. Radius of the Kobuki base (0.354 m diameter);
  velocity limits of the Kobuki driver defaults, as used for teleoperation.
radius: 0.18
v_max: 0.5
w_max: 1.5
