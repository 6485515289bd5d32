"""The six raw indicators of Sec. V-D, per run, in SI units, from the simulated IMU.

φ, θ_p (rad) from the IMU attitude; φ̇, θ̇_p (rad/s) from the body rates; a_x, a_z (m/s²) the
chassis-frame linear acceleration of the COM without gravity (specific force minus Rᵀg), after the
IMU model's low-pass. Impacts: control steps whose chassis–terrain contact impulse exceeds
``impact_impulse`` (N·s).
"""

import numpy as np

# the indicators as a reader names them, with their SI units (figures and tables)
LABELS = {"max_abs_roll": ("max |roll φ|", "rad"), "max_abs_pitch": ("max |pitch θ_p|", "rad"),
          "max_abs_roll_rate": ("max |roll rate φ̇|", "rad/s"), "max_abs_pitch_rate": ("max |pitch rate θ̇_p|", "rad/s"),
          "max_abs_ax": ("max |a_x|", "m/s²"), "max_abs_az": ("max |a_z|", "m/s²")}


def indicator_signals(a: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """|φ|, |θ_p|, |φ̇|, |θ̇_p|, |a_x|, |a_z| at IMU rate from an episode log's arrays, named by their maxima."""
    roll, pitch = a["imu_roll_pitch"].T
    imu, lin = a["imu"], a["linear_acceleration"]
    return {"max_abs_roll": np.abs(roll), "max_abs_pitch": np.abs(pitch), "max_abs_roll_rate": np.abs(imu[:, 3]),
            "max_abs_pitch_rate": np.abs(imu[:, 4]), "max_abs_ax": np.abs(lin[:, 0]), "max_abs_az": np.abs(lin[:, 2])}


def raw_indicators(a: dict[str, np.ndarray], impact_impulse: float) -> dict[str, float | int]:
    """The indicators' maxima, impacts and the largest impulse from an episode log's arrays
    (``EpisodeLog.arrays()``)."""
    if len(a["imu"]) == 0:
        raise ValueError("episode has no IMU samples: step() was never called")
    impulses = a["chassis_impulse"]
    return {**{k: float(v.max()) for k, v in indicator_signals(a).items()},
            "impact_count": int((impulses > impact_impulse).sum()),
            "max_chassis_impulse": float(impulses.max())}
