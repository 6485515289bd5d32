"""The dynamics f_θ for the NMPC: the learned model from ``weights.npz`` in CasADi's VM, its
linearisation over the horizon by backend (generated C, CasADi's VM, L4CasADi), and the analytic
stand-in used for building and testing.
"""

import hashlib
from pathlib import Path

import casadi as ca
import numpy as np

from pipeline.control.specs import ModelSpec
from pipeline.errors import ConfigError
from pipeline.kinematics.features import n_inputs, plan_columns
from pipeline.kinematics.flippers import FlipperKinematics
from pipeline.kinematics.weights import read_weights


def learned_model(weights_path: Path) -> tuple[ca.Function, ca.Function, dict]:
    """f_θ from ``weights.npz`` (format: ``pipeline.kinematics.model``) as dense MX matrix operations,
    with its Jacobian accumulated from the 5 outputs backwards (cheaper than ``ca.jacobian``'s), and
    composed with the flippers' kinematics κ where the file says so (``kinematics.flippers``)."""
    w, meta = read_weights(weights_path)
    x = ca.MX.sym("x", meta["n_in"])
    h = ca.tanh(ca.mtimes(ca.DM(w["W0"]), (x - ca.DM(w["in_mean"])) / ca.DM(w["in_std"])) + ca.DM(w["b0"]))
    slopes = [1 - h**2]  # tanh' of each layer, for the Jacobian
    for i in range(1, meta["blocks"] + 1):
        t = ca.tanh(ca.mtimes(ca.DM(w[f"W{i}"]), h) + ca.DM(w[f"b{i}"]))
        slopes.append(1 - t**2)
        h = h + t
    y = (ca.mtimes(ca.DM(w["W_head"]), h) + ca.DM(w["b_head"])) * ca.DM(w["out_std"]) + ca.DM(w["out_mean"])
    J = ca.DM(w["out_std"][:, None] * w["W_head"])  # ∂y/∂h_last, then back through the blocks
    for i in range(meta["blocks"], 0, -1):
        J = J + ca.mtimes(J * ca.repmat(slopes[i].T, 5, 1), ca.DM(w[f"W{i}"]))
    J = ca.mtimes(J * ca.repmat(slopes[0].T, 5, 1), ca.DM(w["W0"] / w["in_std"][None, :]))
    flippers = FlipperKinematics.from_meta(meta)
    if flippers is not None:
        mask, kappa = ca.DM(flippers.mask), kinematic_increments(x, flippers)
        y, J = y * mask + kappa, J * ca.repmat(mask, 1, meta["n_in"]) + ca.jacobian(kappa, x)
    return ca.Function("f_theta", [x], [y]), ca.Function("f_theta_jacobian", [x], [J]), meta


def kinematic_increments(x: ca.MX, flippers: FlipperKinematics) -> ca.MX:
    """κ(x), 5 × 1: clip(θ + clip(ω, ±ω_max)·Δt, ±θ_max) − θ on the flipper channels, zero elsewhere."""
    steps = []
    for theta, omega in zip(flippers.theta, flippers.omega, strict=True):
        rate = ca.fmin(ca.fmax(x[omega], -flippers.rate_limit), flippers.rate_limit)
        steps.append(ca.fmin(ca.fmax(x[theta] + rate * flippers.dt, -flippers.angle_limit), flippers.angle_limit)
                     - x[theta])
    return ca.vertcat(0, 0, 0, *steps)


def analytic_model(n_m: int, k: int, dt: float) -> ca.Function:
    """The stand-in for building and testing: increments = commanded kinematics (x += v dt, θ += ω dt)."""
    x = ca.MX.sym("x", n_inputs(n_m, k))
    u = x[-3:]
    return ca.Function("f_kinematic", [x], [ca.vertcat(u[0] * dt, 0, 0, u[1] * dt, u[2] * dt)])


def vm_linearisation(f: ca.Function, jac: ca.Function, horizon: int, columns: np.ndarray) -> ca.Function:
    """f_θ and its Jacobian at the H stage inputs in CasADi's virtual machine, with the signature of the
    compiled one (``pipeline.control.compiled_model``): X (n_in × H) → (F 5 × H, J block diagonal
    5H × n_v·H, stage j's Jacobian in the plan-dependent input ``columns``)."""
    X = ca.MX.sym("X", f.size1_in(0), horizon)
    J = ca.diagcat(*[jac(X[:, j])[:, list(columns)] for j in range(horizon)])
    return ca.Function("f_theta_lin_vm", [X], [f.map(horizon)(X), J], ["X"], ["F", "J"])


def model_functions(spec: ModelSpec) -> tuple[ca.Function, ca.Function]:
    """The learned model's (linearisation, forward pass) over the horizon by the backend ``spec.backend``
    (one of ``specs.BACKENDS``, checked where the spec is made)."""
    columns = plan_columns(spec.n_m, spec.k)
    if spec.backend == "compiled":
        from pipeline.control import compiled_model

        return compiled_model.build(spec.weights, spec.horizon, columns, spec.build_dir, spec.march)
    if spec.backend == "casadi":
        f, jac, _ = learned_model(spec.weights)
    else:
        f, jac = l4casadi_model(spec.weights, spec.build_dir / "l4casadi")
    return vm_linearisation(f, jac, spec.horizon, columns), f.map(spec.horizon)


def l4casadi_model(weights_path: Path, build_dir: Path) -> tuple[ca.Function, ca.Function]:
    """The paper's path (optional): the torch checkpoint beside ``weights.npz`` through L4CasADi
    (libtorch, TorchScript) as f and its Jacobian. L4CasADi 2.0.0's adjoint functions fail under
    torch 2.13, so only its forward Jacobian is generated."""
    try:
        import l4casadi
    except ImportError as exc:
        raise ConfigError("controller.solver.model=l4casadi: the l4casadi package is not installed "
                          "(docs/nmpc.md, Optional extras)") from exc
    from pipeline.kinematics.model import load_checkpoint

    model, meta = load_checkpoint(weights_path.parent / "model.pt")
    name = "f_theta_l4c_" + hashlib.sha256(weights_path.read_bytes()).hexdigest()[:12]
    torch_model = l4casadi.L4CasADi(model, name=name, build_dir=str(build_dir), generate_adj1=False,
                                    generate_jac_adj1=False)
    x = ca.MX.sym("x", int(meta["n_in"]))
    y = ca.reshape(torch_model(ca.reshape(x, 1, -1)), 5, 1)  # L4CasADi takes row vectors
    return ca.Function("f_theta_l4c", [x], [y]), ca.Function("f_theta_l4c_jacobian", [x], [ca.jacobian(y, x)])

