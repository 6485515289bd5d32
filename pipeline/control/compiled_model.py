"""f_θ and its plan Jacobian as generated C, loaded into CasADi as an external function.

The NMPC linearises the model at the H stage inputs of every cycle: 12 forward passes and 12
Jacobians of a 100 → 3 × 128 → 5 residual MLP, ~4 M multiply-adds, most of a cycle in CasADi's
virtual machine, whose dense layers (like CasADi's generated C) are scalar sparse loops. The target
is a cycle of ≤ 1 ms median (``bench=nmpc``). This module writes the network as batched,
register-blocked matrix products over the H stages (GCC vector extensions, ``-O3
-march=<controller.solver.march>``: AVX-512/AVX2 where the CPU has them), the forward pass in double
and the Jacobian in single precision (ample for a Gauss–Newton step), with the weights compiled in,
and hands CasADi the functions

    f_theta_lin(X) → (F, J)    X: n_in × H stage inputs;  F: 5 × H increments f_θ(x_j);
                               J: block diagonal (5H × n_v·H), stage j's ∂f_θ/∂x_v
    f_theta_fwd(X) → F         the forward pass alone

where x_v are the n_v inputs that vary with the plan (history buffer and input: the heights and the
anchor are constants of the horizon, eq. 5b) — only those columns are ever needed. A model whose
flipper channels compose with the servo's kinematics (``model.flippers``: Δŝ = m ⊙ N(x) + κ(x)) has
m folded into the head and κ, with its two partials, added in C. Gradients of the
tanh layers run in reverse mode from the outputs the network reaches (5, or 3 with kinematic
flippers), all stages in one product per layer. The last
forward pass is kept: the line search's accepted trial point (``f_theta_fwd``) is where the next
SQP iteration linearises, so ``f_theta_lin`` on the same X only runs the reverse pass.

The NMPC problem's own small maps are generated here too (``plan_functions``): the stage inputs
X = T w + L m and the condensing recursion, whose sparse products and slices cost CasADi's VM more
than the model's linearisation does in C.

The results are the same bits on every x86-64 CPU, whatever vector width the build targets: every
output element is one sequential sum in a fixed order (the register blocks split rows and columns,
never a sum), the one horizontal sum (the head) has a fixed 8-lane order, the matrix products and
the tanh polynomial use explicit fused multiply–adds (the FMA instruction, or libm's exact ``fma``
on a target without it), and ``-ffp-contract=off`` keeps the compiler from fusing any other multiply
and add by target (a fused operation rounds once, a separate pair twice). The C lives beside this
module in ``c/`` (``gemm.c``, a template; ``f_theta.c``; ``plan_functions.c``), each prefixed here
with its constants. Each shared library is built once per (source, compiler, flags, CPU) and kept in
``build_dir``.
"""

import hashlib
import os
import platform
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from pipeline.errors import InputError
from pipeline.kinematics.flippers import FlipperKinematics
from pipeline.kinematics.weights import read_weights

SOURCE_VERSION = "f_theta_lin-v9"


def cflags(march: str) -> list[str]:
    """The compiler flags for a target (``native``, ``x86-64-v3``, …): IEEE operations one by one."""
    return ["-O3", f"-march={march}", "-ffp-contract=off", "-fPIC", "-shared", "-fno-math-errno",
            "-fno-strict-aliasing"]



_C = Path(__file__).with_name("c")
_BUILT: dict[tuple, Path] = {}  # this process's libraries by (weights digest, horizon, columns, build dir, -march)


def _c(name: str) -> str:
    """A C source of ``c/``; the model kernels and the plan functions start with the common prelude."""
    text = (_C / name).read_text()
    return text if name == "gemm.c" else (_C / "prelude.c").read_text() + text


def _gemm(name: str, real: str, vec: str, width: str, rows: str, nq: str) -> str:
    return (_c("gemm.c").replace("GEMM", name).replace("REAL", real).replace("FMA", f"fma_{vec}").replace("VEC", vec)
            .replace("WIDTH", width).replace("ROWS", rows).replace("NQ", nq))





def _array(name: str, stack: list[np.ndarray], ctype: str = "double") -> str:
    """A static C array (one row per array in ``stack``), exact: hexadecimal floating point (a float
    array holds the values rounded to single precision)."""
    cast = np.float32 if ctype == "float" else np.float64
    rows = ["{" + ",".join(float(v).hex() for v in np.ravel(a).astype(cast)) + "}" for a in stack]
    if len(rows) == 1:
        return f"static const {ctype} {name}[{stack[0].size}] = {rows[0]};\n"
    return f"static const {ctype} {name}[{len(stack)}][{stack[0].size}] = {{{','.join(rows)}}};\n"


def source(weights: dict[str, np.ndarray], meta: dict, horizon: int, varying: np.ndarray) -> str:
    """The C source of ``f_theta_lin`` for these weights, horizon and plan-dependent input columns."""
    n_in, hidden, blocks = int(meta["n_in"]), int(meta["hidden"]), int(meta["blocks"])
    if hidden % 32:
        raise InputError(f"compiled model: hidden width {hidden} must be a multiple of 32")
    n_v = len(varying)
    flippers = FlipperKinematics.from_meta(meta)
    # the outputs the network reaches (the reverse pass runs from these alone): all five, or the mask's
    learned = [o for o, m in enumerate(flippers.mask if flippers is not None else (1.0,) * 5) if m]
    # padding: n_v to whole vectors, H rows to the double blocks (6), NL·H rows to the float blocks (ROWS_F | 12)
    n_v_pad, h_pad, m_pad = -(-n_v // 16) * 16, -(-horizon // 6) * 6, -(-len(learned) * horizon // 12) * 12
    W0 = weights["W0"].astype(float) / weights["in_std"].astype(float)[None, :]  # x ↦ W0 (x − μ)/σ + b0
    b0 = weights["b0"] - W0 @ weights["in_mean"]
    W0V = np.zeros((hidden, n_v_pad))
    W0V[:, :n_v] = W0[:, varying]
    out_std = weights["out_std"].astype(float)
    head_weights, head_bias = out_std[:, None] * weights["W_head"], out_std * weights["b_head"] + weights["out_mean"]
    defines = {"NIN": n_in, "NH": hidden, "NB": blocks, "NO": 5, "NL": len(learned), "NV": n_v, "NVP": n_v_pad,
               "H": horizon, "HP": h_pad, "MP": m_pad}
    if flippers is not None:  # Δŝ = m ⊙ N(x) + κ(x): m folded into the head, κ added in C
        mask = np.asarray(flippers.mask)
        head_weights, head_bias = mask[:, None] * head_weights, mask * head_bias
        defines |= {"KAPPA": 1, "KDT": flippers.dt.hex(), "KRATE": flippers.rate_limit.hex(),
                    "KANGLE": flippers.angle_limit.hex()}
        for name, (front, rear) in (("THETA", flippers.theta), ("OMEGA", flippers.omega)):
            defines |= {f"K{name}_F": front, f"K{name}_R": rear,
                        f"KV{name}_F": _plan_index(varying, front), f"KV{name}_R": _plan_index(varying, rear)}
    head = "\n".join(f"#define {k} {v}" for k, v in defines.items()) + \
        f"\nstatic const int LO[{len(learned)}] = {{{','.join(map(str, learned))}}};"
    kernels = _c("f_theta.c").replace("@GEMM_DOUBLE@", _gemm("gemm_d", "double", "vd", "VW", "6", "NQ")).replace(
        "@GEMM_FLOAT@", _gemm("gemm_f", "float", "vf", "VWF", "ROWS_F", "2"))
    blocks_range = range(1, blocks + 1)
    return "".join([
        f"/* {SOURCE_VERSION}: generated by pipeline/control/compiled_model.py — do not edit */\n", head, "\n",
        # forward pass (double): input layer transposed, block weights transposed, biases, head
        _array("W0T", [W0.T]), _array("B0", [b0]), _array("WT", [weights[f"W{i}"].T for i in blocks_range]),
        _array("BB", [weights[f"b{i}"] for i in blocks_range]), _array("WH", [head_weights]),
        _array("BH", [head_bias]),
        # reverse pass (float): head, block weights, the input layer's plan-dependent columns
        _array("WHF", [head_weights], "float"), _array("WF", [weights[f"W{i}"] for i in blocks_range], "float"),
        _array("W0VF", [W0V], "float"),
        _block_diagonal_pattern(horizon, n_v), kernels])


def _plan_index(varying: np.ndarray, column: int) -> int:
    """Where input ``column`` sits among the plan-dependent ones (the Jacobian's columns)."""
    where = np.flatnonzero(varying == column)
    if not len(where):
        raise InputError(f"compiled model: the flippers' kinematics read input {column}, which does not vary "
                         "with the plan")
    return int(where[0])


def _cpu_key() -> str:
    """A native build is specific to the CPU it was built on (its instructions, not its results)."""
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        flags = ""
    return f"{platform.machine()} {flags}"


def _library(src: str, stem: str, build_dir: Path, march: str) -> Path:
    """``src`` compiled (once) for ``march`` into ``build_dir``, keyed by source, compiler, flags and CPU."""
    cc, flags = os.environ.get("CC", "gcc"), cflags(march)
    key = hashlib.sha256("\n".join([src, cc, *flags, _cpu_key()]).encode()).hexdigest()[:16]
    lib = Path(build_dir) / f"{stem}_{key}.so"
    if not lib.exists():
        lib.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
            c_file, tmp_lib = Path(tmp) / f"{stem}.c", Path(tmp) / lib.name
            c_file.write_text(src)
            try:
                proc = subprocess.run([cc, *flags, str(c_file), "-o", str(tmp_lib), "-lm"],
                                      capture_output=True, text=True)
            except FileNotFoundError as exc:
                raise InputError(f"compiled model: no C compiler {cc!r} (set CC, or use "
                                 "controller.solver.model=casadi)") from exc
            if proc.returncode != 0:
                raise InputError(f"compiled model: {cc} failed on {c_file.name}:\n{proc.stderr[-2000:]}")
            os.replace(tmp_lib, lib)  # atomic: parallel workers never load a half-written library
    return lib


def build(weights_path: Path, horizon: int, varying: np.ndarray, build_dir: Path,
          march: str = "native") -> tuple[ca.Function, ca.Function]:
    """Generate, compile (once) and load ``f_theta_lin`` and ``f_theta_fwd`` (X → F alone) for the model
    in ``weights_path``."""
    varying = np.asarray(varying, int)
    key = (hashlib.sha256(Path(weights_path).read_bytes()).hexdigest(), horizon, varying.tobytes(),
           str(Path(build_dir).resolve()), march)
    lib = _BUILT.get(key)
    if lib is None or not lib.exists():  # generating the source costs more than the whole rest of a build
        w, meta = read_weights(weights_path)
        lib = _BUILT[key] = _library(source(w, meta, horizon, varying), "f_theta_lin", build_dir, march)
    return ca.external("f_theta_lin", str(lib)), ca.external("f_theta_fwd", str(lib))




def plan_functions(T: np.ndarray, L: np.ndarray, sources: np.ndarray, build_dir: Path,
                   march: str = "native") -> tuple[ca.Function, ca.Function]:
    """The NMPC problem's own maps as generated C, the twins of ``Problem.stage_input_function`` and
    ``Problem.condensing`` (whose small sparse products cost the VM tens of microseconds each):

        stage_inputs(w, m) → X = T w + L m       condensing(J, d, W_s) → (G, g, GᵀW_sG)

    for the selection T (H × n_in × n_w, 0/1), the measured part L and the plan map ``sources``
    (H × n_v, ``Problem.plan_sources``)."""
    horizon, n_in, n_w = T.shape
    n_v = sources.shape[1]
    T_flat = T.reshape(horizon * n_in, n_w)
    t_rows, t_cols = np.nonzero(T_flat)
    if not np.all(T_flat[t_rows, t_cols] == 1) or len(np.unique(t_rows)) != len(t_rows):
        raise InputError("compiled plan functions: T must select one entry of w per stage input")
    l_rows, l_cols = np.nonzero(L)
    head = "\n".join(f"#define {k} {v}" for k, v in {
        "H": horizon, "NIN": n_in, "NX": horizon * n_in, "NW": n_w, "NM": L.shape[1], "NT": len(t_rows),
        "NV": n_v, "NS": 5 * horizon, "NU": 3 * horizon}.items())

    def ints(name: str, values: np.ndarray) -> str:
        return f"static const int {name}[{len(values)}] = {{{','.join(map(str, np.asarray(values, int)))}}};\n"

    table = ",".join("{" + ",".join(map(str, row)) + "}" for row in np.asarray(sources, int))
    src = "".join([f"/* {SOURCE_VERSION}: plan functions, generated by pipeline/control/compiled_model.py */\n",
                   head, "\n", ints("TR", t_rows), ints("TC", t_cols),
                   ints("LP", np.searchsorted(l_rows, np.arange(horizon * n_in + 1))), ints("LC", l_cols),
                   _array("LV", [L[l_rows, l_cols]]),
                   f"static const int SRC[{horizon}][{n_v}] = {{{table}}};\n",
                   _block_diagonal_pattern(horizon, n_v), _c("plan_functions.c")])
    lib = str(_library(src, "plan_functions", build_dir, march))
    return ca.external("stage_inputs", lib), ca.external("condensing", lib)


def _block_diagonal_pattern(horizon: int, n_v: int) -> str:
    """SP_J: CasADi's compressed column pattern of the block-diagonal J (column j·n_v + v: rows 5j..5j+4)."""
    ncol = n_v * horizon
    colind = 5 * np.arange(ncol + 1)
    rows = (5 * (np.arange(ncol) // n_v))[:, None] + np.arange(5)[None, :]
    pattern = np.concatenate([[5 * horizon, ncol], colind, rows.ravel()]).astype(int)
    return f"static const long long int SP_J[{pattern.size}] = {{{','.join(map(str, pattern))}}};\n"
