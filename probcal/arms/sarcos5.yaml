# Sarcos Dextrous Arm, first 5 joints (the arm calibrated by Hollerbach, Giugovaz, Buehler
# and Xu, IROS 1993): a RECONSTRUCTION, not the paper's Table 1 (see docs/arms.md).
# source: reconstruction (the seed paper's Table 1 is unreadable in the available copy); see docs/arms.md
# From the example of the dataset format (docs/format.md): j1 alpha 90, j2 alpha -90 and theta_offset 135 deg.
# Assumed: everything else (lengths 0.43 and 0.40 m, j4 offset, limits).
# Joint layout assumed: j1, j2, j3 intersect at the shoulder; j3 turns about the upper arm
# (d3); j4 is the elbow (bent 90 deg at q4 = 0); j5 turns about the forearm (d5).
# Entries that no joint axis defines (j1 theta_offset and d: the base frame about and
# along axis 1; j5 theta_offset, a, alpha: frame 5 beyond axis 5) are zeros; they and
# d5 (which only places frame 5 on axis 5) are not identifiable. Which entries the seed's
# Table 1 marks n/a could not be read.
# limits: [low, high] of each joint reading, in this file's angle unit (deg); assumed.
name: sarcos5
units: {length: m, angle: deg}
joints:
  - {name: j1, type: revolute, a: 0.0, d: 0.0,  alpha: 90.0,  theta_offset: 0.0,   limits: [-90.0, 90.0]}
  - {name: j2, type: revolute, a: 0.0, d: 0.0,  alpha: -90.0, theta_offset: 135.0, limits: [-90.0, 90.0]}
  - {name: j3, type: revolute, a: 0.0, d: 0.43, alpha: 90.0,  theta_offset: 0.0,   limits: [-90.0, 90.0]}
  - {name: j4, type: revolute, a: 0.0, d: 0.0,  alpha: -90.0, theta_offset: 90.0,  limits: [-80.0, 80.0]}
  - {name: j5, type: revolute, a: 0.0, d: 0.40, alpha: 0.0,   theta_offset: 0.0,   limits: [-90.0, 90.0]}
