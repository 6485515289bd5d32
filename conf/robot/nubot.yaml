# NuBot rescue ATR (the paper's platform), from its public description; see
# ../shared/notes/robot-and-simulation-facts.md. SI units, angles in rad.
name: nubot
mass:
  chassis: 15.0
  track: 10.0      # each main track (lumped into the chassis link, less its wheels)
  flipper: 2.5     # each of the four flippers, wheels included
wheel_mass: 0.5        # per wheel; light wheels (0.1 kg) stall on stair noses (solver mass ratio)
wheel_shape: cylinder    # cylinder | sphere (one contact per wheel, faster, climbs worse)
chassis:
  length: 0.60
  width: 0.20
  height: 0.14
  z_offset: 0.03   # box centre above the wheel axes: belly 0.04 m above the track bottom
track:
  wheel_radius: 0.091
  width: 0.18
  wheel_base: 0.552      # centre distance of the end wheels
  lateral_offset: 0.145  # tracks at y = ±0.145
  wheels_per_side: 9     # spacing ≈ 0.76 r (7 per side stall on 0.17 m stairs: noses settle between wheels)
flipper:
  pivot_x: 0.276         # pivots at the track ends, x = ±0.276
  lateral_offset: 0.266
  length: 0.336          # pivot to tip-wheel centre
  wheels: 2              # root and tip (each wheel joint adds ~DOF² solver cost: 4 wheels run at 0.7× the speed)
  root_radius: 0.09
  tip_radius: 0.05
  width: 0.04
  plate_half_height: 0.04  # solid plate between the wheels (collision, low friction), inside the wheel envelope
friction:
  wheel: 2.5             # × ground 1.0 (PyBullet multiplies); Gazebo track mu 2, FTR-Bench 5–10; 2.0 stalls on 0.20/0.28 stairs
  chassis: 0.5
  flipper_plate: 0.2     # the plate slides over stair noses (1.0 stalls on 0.20/0.30 stairs)
limits:
  speed: 0.6             # |v| (m/s)
  flipper_rate: 1.0      # |ω_f|, |ω_r| (rad/s)
  flipper_angle: 1.0472  # |θ_f|, |θ_r| ≤ 60°
  wheel_torque: 40.0     # N·m per wheel
  flipper_torque: 200.0  # N·m per flipper joint
