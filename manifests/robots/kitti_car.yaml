name: kitti_car
description: >-
  The KITTI recording car (VW Passat). A cylinder of half the car width; speeds of urban
  driving in the odometry sequences.
radius: 0.9
v_max: 12.0
w_max: 0.6
