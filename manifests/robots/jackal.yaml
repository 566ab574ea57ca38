name: jackal
description: >-
  Clearpath Jackal, the RECON robot. Half the 0.508 m x 0.430 m footprint diagonal rounded
  down to a cylinder of the track width; 2.0 m/s top speed as specified by Clearpath, capped
  here at RECON's typical driving speed.
radius: 0.25
v_max: 1.0
w_max: 1.5
