# KITTI's source camera: left colour camera (cam2) of odometry sequence 00, rectified.
description: >-
  KITTI odometry sequence 00, camera 2 (left colour), rectified 1241x376: fx = fy = 718.856,
  cx = 607.1928, cy = 185.2157 from P2 of sequences/00/calib.txt, no distortion (rectified).
  Field of view 81.6 deg x 29.3 deg.  About 1.65 m above the road (KITTI setup description).
  The robot base is cam0 projected onto the road (the frame poses/XX.txt describes); cam2 sits
  P2[0,3] / fx = 45.38225 / 718.856 = 0.0631 m to cam0's left (ingest reads this offset from each
  sequence's own calib.txt).
model: pinhole
width: 1241
height: 376
fx: 718.856
fy: 718.856
cx: 607.1928
cy: 185.2157
mount: {xyz: [0.0, 0.0631, 1.65], rpy: [0.0, 0.0, 0.0]}
