"""PyBullet simulation of the articulated tracked robot (paper Sec. III-A/B, V-A).

Sign conventions, used everywhere in the project (the paper's sagittal x–z plane, Fig. 3):
- world frame: x forward along the course, y to the left, z up; the terrain varies along x only.
- pitch θ_p: positive **nose-up** (climbing stairs gives θ_p > 0). PyBullet's Euler pitch is
  positive nose-down; ``robot.chassis_state`` converts, nowhere else.
- roll φ: positive when the left side is up (right-hand rule about +x, as PyBullet).
- flipper angles θ_f, θ_r: 0 when the flipper is aligned with the chassis, pointing outward
  (front pair forward, rear pair backward); positive raises the flipper **tip**, for both pairs.
  The rates ω_f, ω_r follow the same signs.
- task vector s = [x, z, θ_p, θ_f, θ_r]: x, z of the chassis centre of mass (the base link frame).
- IMU: specific force in the chassis frame (gravity included: +9.81 m/s² on z at rest), angular
  rates in the chassis frame, roll/pitch in the conventions above.
"""
