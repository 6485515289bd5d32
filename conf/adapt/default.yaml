# Language-guided adaptation (Sec. III-D): the editable set S (Table III) and the safety gate.
# Nothing outside `editable` can be changed by the regulator. Initial values: controller.params.
editable:
  W_fwd:    {lb: 0.5,    ub: 10.0,  unit: "-",     meaning: "forward-progress tracking weight"}
  W_z:      {lb: 0.05,   ub: 5.0,   unit: "-",     meaning: "COM height tracking weight"}
  W_pitch:  {lb: 1.0,    ub: 40.0,  unit: "-",     meaning: "pitch tracking weight"}
  W_front:  {lb: 0.5,    ub: 20.0,  unit: "-",     meaning: "front flipper angle tracking weight"}
  W_rear:   {lb: 0.5,    ub: 20.0,  unit: "-",     meaning: "rear flipper angle tracking weight"}
  R_v:      {lb: 1.0e-4, ub: 0.1,   unit: "-",     meaning: "speed input penalty"}
  R_front:  {lb: 1.0e-3, ub: 0.5,   unit: "-",     meaning: "front flipper rate penalty"}
  R_rear:   {lb: 1.0e-3, ub: 0.5,   unit: "-",     meaning: "rear flipper rate penalty"}
  Kp_front: {lb: 0.5,    ub: 5.0,   unit: "1/s",   meaning: "front flipper feedforward P gain"}
  Kd_front: {lb: 0.0,    ub: 1.0,   unit: "-",     meaning: "front flipper feedforward D gain"}
  Kp_rear:  {lb: 0.5,    ub: 5.0,   unit: "1/s",   meaning: "rear flipper feedforward P gain"}
  Kd_rear:  {lb: 0.0,    ub: 1.0,   unit: "-",     meaning: "rear flipper feedforward D gain"}
  du_max:   {lb: 0.05,   ub: 0.4,   unit: "m/s per step", meaning: "speed rate limit"}
  alpha_sm: {lb: 0.3,    ub: 1.0,   unit: "-",     meaning: "input smoothing factor"}
  v_ref:    {lb: 0.05,   ub: 0.45,  unit: "m/s",   meaning: "speed target"}
  v_min:    {lb: 0.0,    ub: 0.2,   unit: "m/s",   meaning: "lower speed bound"}
  v_max:    {lb: 0.1,    ub: 0.5,   unit: "m/s",   meaning: "upper speed bound"}
choices:
  # llm.task=choices: the answer is a word per group (lower | default | raise) and code sets λ from it:
  # [λ under "lower", λ under "raise"] per parameter, "default" being λ_0 (controller.params). The values are
  # the rule table's edits (llm=rules: climb-steady, descend-gently, hurry), so every one of its answers is
  # expressible; the others mirror them about λ_0. "raise" smoothness is smoother: a lower du_max; α_sm stays
  # at λ_0 there (0.6 made the descent worse, make sensitivity) and "lower" stops smoothing.
  speed:      {v_ref: [0.15, 0.40], v_max: [0.25, 0.5]}
  level:      {W_pitch: [10.0, 20.0]}
  flippers:   {W_front: [3.0, 8.0], W_rear: [3.0, 8.0], Kp_front: [1.5, 2.5], Kp_rear: [1.5, 2.5]}
  smoothness: {du_max: [0.26, 0.10], alpha_sm: [1.0, 0.8]}
gate:
  # eq. 17 projects onto ‖λ − λ_{t−1}‖∞ ≤ Δu_max; λ mixes weights, gains and speeds of very different
  # scales, so the cap is read per parameter as rate_fraction × (ub − lb) of its range
  rate_fraction: 0.25
prompt:
  # the terrain summary of M_t in the prompt (and the terrain class that triggers guidance), under the
  # robot's footprint: flipper tip to flipper tip (robot.track.wheel_base / 2 + robot.flipper.length)
  edge_tolerance: 0.04   # height changes between neighbouring bins below this are flat (m)
  profile_stride: 2      # the height profile under the footprint, every this many bins
