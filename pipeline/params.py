"""Plain data shared across layers: the names of the task state and the input, the cost terms, and λ.

No heavy imports here (NumPy and OmegaConf only): the adaptation layer, the controller, the
recording and the reports all speak these names.
"""

from dataclasses import dataclass, fields, replace

import numpy as np
from omegaconf import DictConfig

from pipeline.errors import ConfigError

STATE_NAMES = ("x", "z", "pitch", "front_flipper", "rear_flipper")  # s = [x, z, θ_p, θ_f, θ_r]
INPUT_NAMES = ("v", "front_rate", "rear_rate")                     # u = [v, ω_f, ω_r]
# eq. 7a term by term: ‖ŝ − s_ref‖²_W per state, ‖u − u_ff‖²_R per input (the .rrd's nmpc/cost_terms/*)
COST_TERMS = (*STATE_NAMES, *INPUT_NAMES)
# λ by unit, one plot each in the .rrd (lambda/<group>/<name>)
LAMBDA_GROUPS = {"state_weights_W": ("W_fwd", "W_z", "W_pitch", "W_front", "W_rear"),
                 "input_weights_R": ("R_v", "R_front", "R_rear"),
                 "flipper_gains": ("Kp_front", "Kd_front", "Kp_rear", "Kd_rear"),
                 "speeds_m_per_s": ("v_ref", "v_min", "v_max"),
                 "rate_limit_du_max": ("du_max",),
                 "smoothing_alpha_sm": ("alpha_sm",)}


@dataclass(frozen=True)
class NmpcParams:
    """λ — the parameters the language regulator may edit (Table III)."""

    W_fwd: float
    W_z: float
    W_pitch: float
    W_front: float
    W_rear: float
    R_v: float
    R_front: float
    R_rear: float
    Kp_front: float
    Kd_front: float
    Kp_rear: float
    Kd_rear: float
    du_max: float
    alpha_sm: float
    v_ref: float
    v_min: float
    v_max: float

    @classmethod
    def from_config(cls, params: DictConfig) -> "NmpcParams":
        names = {f.name for f in fields(cls)}
        unknown = set(params) - names
        if unknown:
            raise ConfigError(f"controller.params: unknown parameter(s) {sorted(unknown)}")
        return cls(**{k: float(params[k]) for k in names}).validated()

    def validated(self) -> "NmpcParams":
        for name in ("W_fwd", "W_z", "W_pitch", "W_front", "W_rear", "R_v", "R_front", "R_rear"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"controller.params.{name}={getattr(self, name)} must be > 0 (W, R ≻ 0)")
        if not self.v_min < self.v_max:
            raise ConfigError(f"controller.params: v_min={self.v_min} must be < v_max={self.v_max}")
        if not 0 < self.alpha_sm <= 1:
            raise ConfigError(f"controller.params.alpha_sm={self.alpha_sm} must be in (0, 1]")
        if self.du_max <= 0:
            raise ConfigError(f"controller.params.du_max={self.du_max} must be > 0")
        return self

    def edited(self, **changes: float) -> "NmpcParams":
        return replace(self, **changes).validated()

    @property
    def W(self) -> np.ndarray:
        return np.array([self.W_fwd, self.W_z, self.W_pitch, self.W_front, self.W_rear])

    @property
    def R(self) -> np.ndarray:
        return np.array([self.R_v, self.R_front, self.R_rear])


