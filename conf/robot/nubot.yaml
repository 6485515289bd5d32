# NuBot rescue ATR (the paper's platform), from its public description; see
# ../shared/notes/robot-and-simulation-facts.md. SI units, angles in rad.
name: nubot
mass:
  chassis: 15.0
  track: 10.0      # each main track
  flipper: 2.5     # each of the four flippers
track:
  wheel_radius: 0.091
  wheel_base: 0.552      # centre distance of the end wheels
  width: 0.18
  lateral_offset: 0.145  # tracks at y = ±0.145
flipper:
  pivot_x: 0.276         # pivots at the track ends, x = ±0.276
  lateral_offset: 0.266
  length: 0.336          # pivot to tip-wheel centre
  tip_radius: 0.09
  width: 0.04
limits:
  speed: 0.6             # |v| (m/s)
  flipper_rate: 1.0      # |ω_f|, |ω_r| (rad/s)
  flipper_angle: 1.0472  # |θ_f|, |θ_r| ≤ 60°
control_dt: 0.1          # commands u = [v, ω_f, ω_r] at 10 Hz
