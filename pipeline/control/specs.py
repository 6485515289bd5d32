"""The NMPC declared before it is built, as acados declares an OCP: the model (``ModelSpec``), the
problem's constants and bounds (``NmpcSpec``, ``StateBounds``) and the solver's options
(``SolverOptions``), each a frozen value checked once in ``from_config``. ``stages/`` builds them from
the config and hands them on; ``NeuralMpc`` and ``model_functions`` read no config.
"""

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from pipeline.control.geometric import FlipperRules
from pipeline.errors import ConfigError
from pipeline.params import NmpcParams

BACKENDS = ("compiled", "casadi", "l4casadi")  # f_θ's linearisation: generated C, CasADi's VM, L4CasADi
QP_SOLVERS = ("daqp", "qrqp", "qpoases", "osqp")  # CasADi conic plugins for the condensed QP
MAX_HORIZON = 200  # the condensed QP's memory grows with H² (H = 10,000 asked for 596 GiB)


@dataclass(frozen=True)
class SolverOptions:
    """SQP-RTI (``sqp.py``): iterations per cycle, the step tolerance, the line search, the QP plugin, f_θ's
    backend and where its compiled library goes, and the wall-clock deadline (acted on only in real time)."""

    rti_iterations: int
    step_tol: float
    halvings: int
    merit_penalty: float
    qp: str
    model: str
    march: str
    build_dir: Path
    deadline_ms: float
    realtime: bool

    @classmethod
    def from_config(cls, solver: DictConfig) -> "SolverOptions":
        """``solver``: ``controller.solver``."""
        options = cls(int(solver.rti_iterations), float(solver.step_tol), int(solver.halvings),
                      float(solver.merit_penalty), str(solver.qp), str(solver.model), str(solver.march),
                      Path(solver.build_dir), float(solver.deadline_ms), bool(solver.realtime))
        if options.halvings < 0 or options.merit_penalty <= 0 or options.rti_iterations < 1:
            raise ConfigError(f"controller.solver: halvings={options.halvings} must be ≥ 0, merit_penalty="
                              f"{options.merit_penalty} > 0 and rti_iterations={options.rti_iterations} ≥ 1")
        if options.qp not in QP_SOLVERS:
            raise ConfigError(f"controller.solver.qp={options.qp!r}: one of {', '.join(QP_SOLVERS)}")
        if options.model not in BACKENDS:
            raise ConfigError(f"controller.solver.model={options.model!r}: expected compiled, casadi or l4casadi")
        return options


@dataclass(frozen=True)
class StateBounds:
    """s_lb ≤ ŝ ≤ s_ub on [x, z, θ_p, θ_f, θ_r] (eq. 7c); an infinite pair adds no QP rows."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    @classmethod
    def from_config(cls, bounds: DictConfig) -> "StateBounds":
        """``bounds``: ``controller.state_bounds``."""
        lower, upper = tuple(float(v) for v in bounds.lower), tuple(float(v) for v in bounds.upper)
        if len(lower) != 5 or len(upper) != 5 or not all(lo < hi for lo, hi in zip(lower, upper, strict=True)):
            raise ConfigError(f"controller.state_bounds: lower={list(lower)} and upper={list(upper)} must be 5 values "
                              "each (x, z, θ_p, θ_f, θ_r) with lower < upper")
        return cls(lower, upper)

    @property
    def bounded(self) -> tuple[int, ...]:
        """The states with a finite bound: the only ones the QP constrains."""
        return tuple(i for i in range(5) if np.isfinite(self.lower[i]) or np.isfinite(self.upper[i]))


@dataclass(frozen=True)
class ModelSpec:
    """f_θ as the solver takes it: the weights file, the input layout (n_m heights each side, k history
    steps), the horizon it is linearised over and the backend that does it."""

    weights: Path
    n_m: int
    k: int
    horizon: int
    backend: str
    build_dir: Path
    march: str


@dataclass(frozen=True)
class NmpcSpec:
    """Everything ``NeuralMpc`` is built from: H and the cycle, the sensing geometry, λ_0 (Table III), the
    command before the first cycle, the flipper channels' change limit, W_e's scale, the state bounds, whether
    the plan obeys the applied control's rate limit (``sqp_iteration``), the solver's options, the flipper
    reference rules (eq. 13's targets) and the robot's limits it needs."""

    horizon: int
    control_dt: float
    n_m: int
    k: int
    d_m: float
    params: NmpcParams
    v0: float
    flipper_du_max: float
    terminal_scale: float
    state_bounds: StateBounds
    plan_rate_limit: bool
    solver: SolverOptions
    flipper_reference: FlipperRules
    flipper_rate: float
    track_length: float

    @classmethod
    def from_config(cls, cfg: DictConfig) -> "NmpcSpec":
        """``cfg``: the composed config (``controller``, ``sim``, ``robot``)."""
        ctrl, sim, robot = cfg.controller, cfg.sim, cfg.robot
        horizon = ctrl.horizon
        if isinstance(horizon, bool) or not isinstance(horizon, int | float) or not math.isfinite(horizon) \
                or horizon != int(horizon):
            raise ConfigError(f"controller.horizon={horizon!r}: expected an integer")
        if not 1 <= horizon <= MAX_HORIZON:
            raise ConfigError(f"controller.horizon={horizon!r}: must be in [1, {MAX_HORIZON}]")
        spec = cls(int(horizon), float(sim.control_dt), int(sim.sensing.n_m), int(sim.sensing.history),
                   float(sim.sensing.d_m), NmpcParams.from_config(ctrl.params), float(ctrl.v0),
                   float(ctrl.flipper_du_max), float(ctrl.terminal_scale), StateBounds.from_config(ctrl.state_bounds),
                   bool(ctrl.plan_rate_limit), SolverOptions.from_config(ctrl.solver),
                   FlipperRules.from_config(ctrl.flipper_reference, robot, float(sim.sensing.d_m)),
                   float(robot.limits.flipper_rate), float(robot.track.wheel_base))
        if spec.flipper_du_max <= 0:
            raise ConfigError(f"controller.flipper_du_max={spec.flipper_du_max} must be > 0")
        return spec

    def model(self, weights: Path) -> ModelSpec:
        """f_θ from ``weights`` over this horizon, by this solver's backend."""
        return ModelSpec(Path(weights), self.n_m, self.k, self.horizon, self.solver.model, self.solver.build_dir,
                         self.solver.march)
