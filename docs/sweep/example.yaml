# The paper's iiwa14 pair (examples/paper_iiwa_limits.json: arm 2's joint 5 derated to 7 N*m,
# internal-force limit 18 N, internal-torque limit 8 N*m), arm 1 hit: where can the rod's COM be
# carried in the x-z plane, and how far apart may the arms hold it, so that a push is still
# fully absorbed? The arms follow the rod by inverse kinematics (bases fixed).
# The request lies outside this directory: run with --allow-outside.
request: ../../examples/paper_iiwa_limits.json
grid:
  object_position:
    x: {start: -0.2, stop: 0.2, num: 9}
    z: {start: -0.1, stop: 0.2, num: 7}
  grasp_spread: {scale: {start: 0.8, stop: 1.2, num: 5}}
  disturbed: [arm1]
directions: {fibonacci: 64}
disturbance_magnitude: 25.0
