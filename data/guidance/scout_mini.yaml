# Assembly guidance for the SCOUT-MINI-like robot (obj_000001), tyre change.
# Format: selfpose-guidance/1 (README, "Guidance files"). Coordinates: object frame of
# data/models/obj_000001.ply, metres: origin at the bounding-box centre, x forward,
# y left, z up; the ground is at z = -0.125. Wheel centres are at x = +-0.19,
# y = +-0.2475, z = -0.0375 (tyre radius 0.0875 m); the hub's outer face is at
# |y| = 0.292, and each hub has four screws on a 0.03 m circle around the axle.
format: selfpose-guidance/1
obj_id: 1
model: obj_000001.ply
parts:
  tyre_fl:
    label: front-left tyre
    anchor: [0.1900, 0.2920, -0.0375]   # hub centre, outer face
    points:
      screw_1: [0.2112, 0.2920, -0.0163]
      screw_2: [0.1688, 0.2920, -0.0163]
      screw_3: [0.1688, 0.2920, -0.0587]
      screw_4: [0.2112, 0.2920, -0.0587]
  tyre_fr:
    label: front-right tyre
    anchor: [0.1900, -0.2920, -0.0375]
    points:
      screw_1: [0.2112, -0.2920, -0.0163]
      screw_2: [0.1688, -0.2920, -0.0163]
      screw_3: [0.1688, -0.2920, -0.0587]
      screw_4: [0.2112, -0.2920, -0.0587]
  tyre_rl:
    label: rear-left tyre
    anchor: [-0.1900, 0.2920, -0.0375]
    points:
      screw_1: [-0.1688, 0.2920, -0.0163]
      screw_2: [-0.2112, 0.2920, -0.0163]
      screw_3: [-0.2112, 0.2920, -0.0587]
      screw_4: [-0.1688, 0.2920, -0.0587]
  tyre_rr:
    label: rear-right tyre
    anchor: [-0.1900, -0.2920, -0.0375]
    points:
      screw_1: [-0.1688, -0.2920, -0.0163]
      screw_2: [-0.2112, -0.2920, -0.0163]
      screw_3: [-0.2112, -0.2920, -0.0587]
      screw_4: [-0.1688, -0.2920, -0.0587]
  top_plate:
    label: top plate
    anchor: [0.0000, 0.0000, 0.0570]    # centre of the aluminium plate's top face
  lidar:
    label: lidar
    anchor: [-0.1700, 0.1100, 0.1250]   # top of the lidar, rear left
steps:
  - title: "1/5 Loosen the front-left hub screws"
    text: Undo the four hub screws crosswise (1-3-2-4) with a 4 mm hex key.
    highlight: [tyre_fl.screw_1, tyre_fl.screw_2, tyre_fl.screw_3, tyre_fl.screw_4]
    arrows:
      - {start: [0.1900, 0.2920, -0.0375], end: [0.1900, 0.3720, -0.0375], label: screws out}
  - title: "2/5 Pull off the front-left tyre"
    text: Pull the tyre straight off the axle, away from the chassis.
    highlight: [tyre_fl]
    arrows:
      - {start: [0.1900, 0.2920, -0.0375], end: [0.1900, 0.4200, -0.0375], label: pull}
  - title: "3/5 Loosen the front-right hub screws"
    text: Undo the four hub screws crosswise (1-3-2-4).
    highlight: [tyre_fr.screw_1, tyre_fr.screw_2, tyre_fr.screw_3, tyre_fr.screw_4]
    arrows:
      - {start: [0.1900, -0.2920, -0.0375], end: [0.1900, -0.3720, -0.0375], label: screws out}
  - title: "4/5 Pull off the front-right tyre"
    text: Pull the tyre straight off the axle.
    highlight: [tyre_fr]
    arrows:
      - {start: [0.1900, -0.2920, -0.0375], end: [0.1900, -0.4200, -0.0375], label: pull}
  - title: "5/5 Repeat for the rear tyres"
    text: Same two steps on the rear-left and rear-right wheels; lidar side first.
    highlight: [tyre_rl, tyre_rr]
    arrows:
      - {start: [-0.1900, 0.2920, -0.0375], end: [-0.1900, 0.4200, -0.0375], label: pull}
      - {start: [-0.1900, -0.2920, -0.0375], end: [-0.1900, -0.4200, -0.0375], label: pull}
