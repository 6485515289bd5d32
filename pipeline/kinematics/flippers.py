"""The flipper channels of f_θ (``model.flippers``). The paper's model learns all five increments, but
each flipper pair is a position servo that follows the commanded rate, so its increment is nearly known:

  learned    Δŝ = N(x)                       the paper's (Sec. III-B, eq. 9a)
  kinematic  Δŝ = m ⊙ N(x) + κ(x)            m = (1, 1, 1, 0, 0): only x, z and θ_p are learned
  residual   Δŝ = N(x) + κ(x)                a learned correction on top of κ

with κ(x) = (0, 0, 0, κ_f, κ_r) and κ_i = clip(θ_i + clip(ω_i, ±ω_max)·Δt, ±θ_max) − θ_i: the simulator's
flipper target, advanced by the commanded rate ω_i (in x's input u) from the pair's angle θ_i in the
newest row of the history buffer (the current state), within the servo's rate and angle limits.

The composition lives in the weights' meta (``to_meta``), so the torch model, CasADi's VM, the generated
C and L4CasADi all rebuild the same f_θ from the file alone. This module holds its parameters and the
columns it reads; each backend writes κ in its own arithmetic.
"""

from dataclasses import dataclass

from pipeline.errors import ConfigError
from pipeline.kinematics.features import HISTORY_WIDTH, n_inputs

MODES = ("learned", "kinematic", "residual")
_THETA, _OMEGA = (3, 4), (1, 2)  # θ_f, θ_r within a buffer row; ω_f, ω_r within u


def check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ConfigError(f"model.flippers={mode!r}: expected one of {', '.join(MODES)}")


@dataclass(frozen=True)
class FlipperKinematics:
    """κ's parameters and where it reads x: ``theta`` the columns of θ_f, θ_r (the buffer's newest row),
    ``omega`` those of ω_f, ω_r (the input u)."""

    mode: str
    dt: float
    rate_limit: float
    angle_limit: float
    theta: tuple[int, int]
    omega: tuple[int, int]

    @classmethod
    def build(cls, mode: str, dt: float, rate_limit: float, angle_limit: float, n_m: int,
              k: int) -> "FlipperKinematics | None":
        """The composition for ``model.flippers=mode`` on inputs of (n_m, k); None for ``learned`` (N alone)."""
        check_mode(mode)
        if mode == "learned":
            return None
        newest = 2 * n_m + 1 + HISTORY_WIDTH * (k - 1)
        u = n_inputs(n_m, k) - 3
        return cls(mode, float(dt), float(rate_limit), float(angle_limit), (newest + _THETA[0], newest + _THETA[1]),
                   (u + _OMEGA[0], u + _OMEGA[1]))

    @classmethod
    def from_meta(cls, meta: dict) -> "FlipperKinematics | None":
        """The composition a weights file was trained with (none in the paper's, ``learned``)."""
        spec = meta.get("flippers")
        if spec is None:
            return None
        return cls(str(spec["mode"]), float(spec["dt"]), float(spec["rate_limit"]), float(spec["angle_limit"]),
                   tuple(int(c) for c in spec["theta"]), tuple(int(c) for c in spec["omega"]))

    def to_meta(self) -> dict:
        return {"mode": self.mode, "dt": self.dt, "rate_limit": self.rate_limit, "angle_limit": self.angle_limit,
                "theta": list(self.theta), "omega": list(self.omega)}

    @property
    def mask(self) -> tuple[float, ...]:
        """m: the channels the network's output reaches."""
        return (1.0, 1.0, 1.0, 0.0, 0.0) if self.mode == "kinematic" else (1.0,) * 5
