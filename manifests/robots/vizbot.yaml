name: vizbot
description: >-
  Held-out evaluation robot in the role of the paper's Vizbot: a size and turning limit that
  none of the training robots has.
radius: 0.35
v_max: 0.4
w_max: 0.8
