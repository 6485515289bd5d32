"""f_θ and its plan Jacobian as generated C, loaded into CasADi as an external function.

The NMPC linearises the model at the H stage inputs of every cycle: 12 forward passes and 12
Jacobians of a 100 → 3 × 128 → 5 residual MLP, ~4 M multiply-adds — 90 % of a cycle in CasADi's
virtual machine, whose dense layers (like CasADi's generated C) are scalar sparse loops at ~1 GFLOP/s
here. This module writes the network as batched, register-blocked matrix products over the H stages
(GCC vector extensions, ``-O3 -march=<controller.solver.march>``: AVX-512/AVX2 where the CPU has
them), the forward pass in double and the Jacobian in single precision (relative error ~1e-7, ample
for a Gauss–Newton step), with the weights compiled in, and hands CasADi the functions

    f_theta_lin(X) → (F, J)    X: n_in × H stage inputs;  F: 5 × H increments f_θ(x_j);
                               J: block diagonal (5H × n_v·H), stage j's ∂f_θ/∂x_v
    f_theta_fwd(X) → F         the forward pass alone

where x_v are the n_v inputs that vary with the plan (history buffer and input: the heights and the
anchor are constants of the horizon, eq. 5b) — only those columns are ever needed. Gradients of the
tanh layers run in reverse mode from the 5 outputs, all stages in one product per layer. The last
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
and add by target (a fused operation rounds once, a separate pair twice). Each shared library is built once per (source, compiler, flags,
CPU) and kept in ``build_dir``.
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

SOURCE_VERSION = "f_theta_lin-v7"


def cflags(march: str) -> list[str]:
    """The compiler flags for a target (``native``, ``x86-64-v3``, …): IEEE operations one by one."""
    return ["-O3", f"-march={march}", "-ffp-contract=off", "-fPIC", "-shared", "-fno-math-errno",
            "-fno-strict-aliasing"]

_GEMM = r"""
/* C (M × N) += A (M × K) · B (K × N), row-major, register-blocked ROWS rows × NQ vectors;
   M a multiple of ROWS, N of WIDTH. */
static void GEMM(int M, int N, int K, const REAL *A, int lda, const REAL *B, int ldb, REAL *C, int ldc) {
  for (int m = 0; m < M; m += ROWS) {
    const REAL *a = A + m * lda;
    int n = 0;
    for (; n + NQ * WIDTH <= N; n += NQ * WIDTH) {
      VEC c[ROWS][NQ] = {{0}};
      for (int k = 0; k < K; ++k) {
        VEC b[NQ];
        for (int q = 0; q < NQ; ++q) b[q] = *(const VEC *)(B + k * ldb + n + q * WIDTH);
        for (int i = 0; i < ROWS; ++i) {
          VEC s = (VEC){0} + a[i * lda + k];
          for (int q = 0; q < NQ; ++q) c[i][q] = FMA(s, b[q], c[i][q]);
        }
      }
      for (int i = 0; i < ROWS; ++i)
        for (int q = 0; q < NQ; ++q) *(VEC *)(C + (m + i) * ldc + n + q * WIDTH) += c[i][q];
    }
    for (; n < N; n += WIDTH) {
      VEC c[ROWS] = {0};
      for (int k = 0; k < K; ++k) {
        VEC b = *(const VEC *)(B + k * ldb + n);
        for (int i = 0; i < ROWS; ++i) c[i] = FMA((VEC){0} + a[i * lda + k], b, c[i]);
      }
      for (int i = 0; i < ROWS; ++i) *(VEC *)(C + (m + i) * ldc + n) += c[i];
    }
  }
}
"""


def _gemm(name: str, real: str, vec: str, width: str, rows: str, nq: str) -> str:
    return (_GEMM.replace("GEMM", name).replace("REAL", real).replace("FMA", f"fma_{vec}").replace("VEC", vec)
            .replace("WIDTH", width).replace("ROWS", rows).replace("NQ", nq))


_PRELUDE = r"""
#include <math.h>
#include <string.h>
#define casadi_real double
#define casadi_int long long int
#define EXPORT __attribute__((visibility("default")))
"""

_KERNELS = _PRELUDE + r"""
/* Vector widths and register blocks from the target (-march): AVX-512 8 doubles/16 floats, blocks
   of 4 rows × 4 vectors (double, H rows) and 12 × 2 (float, 5H rows) in its 32 registers; AVX/AVX2
   4/8, 4 × 2 and 6 × 2 in 16; else SSE2 2/4 likewise — GCC lowers a vector type the target lacks to
   scalar code. Widths and blocks only choose which elements are computed together: each element's
   arithmetic, and so its bits, is the same on every target. The forward pass runs in double (F exact
   to CasADi's), the Jacobian in float. */
#if defined(__AVX512F__)
#define VW 8
#define NQ 4
#define ROWS_F 12
#elif defined(__AVX__)
#define VW 4
#define NQ 2
#define ROWS_F 6
#else
#define VW 2
#define NQ 2
#define ROWS_F 6
#endif
typedef double vd __attribute__((vector_size(8 * VW), aligned(8)));
typedef double vd8 __attribute__((vector_size(64), aligned(8)));  /* the head's fixed 8-lane sum */
typedef float vf __attribute__((vector_size(8 * VW), aligned(4)));
#define VWF (2 * VW)

/* a·b + c rounded once (IEEE fma), lane by lane: the FMA instruction where the target has it, libm's
   fma (exact, so the same bits, slower) where it does not. Written out, because the compiler's own
   contraction of a·b + c depends on the target; -ffp-contract=off forbids it everywhere else. */
#include <immintrin.h>
static inline vd fma_vd(vd a, vd b, vd c) {
#if defined(__AVX512F__)
  return (vd)_mm512_fmadd_pd((__m512d)a, (__m512d)b, (__m512d)c);
#elif defined(__FMA__) && defined(__AVX__)
  return (vd)_mm256_fmadd_pd((__m256d)a, (__m256d)b, (__m256d)c);
#else
  vd r;
  for (int q = 0; q < VW; ++q) r[q] = fma(a[q], b[q], c[q]);
  return r;
#endif
}
static inline vf fma_vf(vf a, vf b, vf c) {
#if defined(__AVX512F__)
  return (vf)_mm512_fmadd_ps((__m512)a, (__m512)b, (__m512)c);
#elif defined(__FMA__) && defined(__AVX__)
  return (vf)_mm256_fmadd_ps((__m256)a, (__m256)b, (__m256)c);
#else
  vf r;
  for (int q = 0; q < VWF; ++q) r[q] = fmaf(a[q], b[q], c[q]);
  return r;
#endif
}

@GEMM_DOUBLE@
@GEMM_FLOAT@
/* tanh on a vector: sign(x)·(1 − 2/(e^{2|x|} + 1)), e^y = 2^n e^r with |r| ≤ ln2/2 and a degree-13
   Taylor polynomial; absolute error a few 1e-16 (libm's scalar tanh costs a third of the model). */
typedef long long vi __attribute__((vector_size(8 * VW)));
#define VD(c) ((vd){0} + (c))
#define VI(c) ((vi){0} + (c))
static inline vd vtanh(vd x) {
  const vi sign_bit = VI((long long)0x8000000000000000ULL), sign = (vi)x & sign_bit;
  vd a = (vd)((vi)x & ~sign_bit);
  vi keep = ~(a >= 20.0);  /* tanh(20) = 1 in double; a NaN stays a NaN */
  a = (vd)(((vi)a & keep) | ((vi)VD(20.0) & ~keep));
  vd y = 2.0 * a;
  vd k = y * 0x1.71547652b82fep0 + 0x1.8p52;  /* round(y / ln 2) in the low mantissa bits */
  vd n = k - 0x1.8p52;
  vd r = (y - n * 0x1.62e42fee00000p-1) - n * 0x1.a39ef35793c76p-33;
  vd p = VD(1.0 / 6227020800.0);
  static const double c[13] = {1.0 / 479001600.0, 1.0 / 39916800.0, 1.0 / 3628800.0, 1.0 / 362880.0,
                               1.0 / 40320.0, 1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0,
                               1.0 / 6.0, 0.5, 1.0, 1.0};
  for (int i = 0; i < 13; ++i) p = fma_vd(p, r, VD(c[i]));
  vd e = p * (vd)((((vi)k - (vi)VD(0x1.8p52)) + 1023) << 52);
  vd t = 1.0 - 2.0 / (e + 1.0);
  return (vd)((vi)t | sign);
}

/* h = tanh(z + b) row by row; slope = 1 − h² (tanh'), kept for the reverse pass. */
static void tanh_layer(int rows, const double *z, const double *b, double *h, double *slope) {
  for (int r = 0; r < rows; ++r)
    for (int i = 0; i < NH; i += VW) {
      vd t = vtanh(*(const vd *)(z + r * NH + i) + *(const vd *)(b + i));
      *(vd *)(h + r * NH + i) = t;
      *(vd *)(slope + r * NH + i) = 1.0 - t * t;
    }
}

/* The last forward pass, per thread: input X, hidden output h, the layers' slopes, increments F.
   The line search's accepted trial point is where the next SQP iteration linearises, so
   f_theta_lin finds its forward pass done when X matches bit for bit (a memo: any other X
   recomputes it). */
static _Thread_local struct {
  int valid;
  double X[HP * NIN], h[HP * NH], S[(NB + 1) * HP * NH], F[H * NO];
} last;

/* Work (doubles): z HP×NH | t HP×NH, then (floats) J MP×NH | A MP×NH | Jv MP×NVP */
#define WORK_D (2 * HP * NH)
#define WORK (WORK_D + (2 * MP * NH + MP * NVP + 1) / 2)

/* forward: input layer (normalisation folded in), residual tanh blocks, linear head (one 8-lane
   dot product per stage and output, lanes summed in order: the same sum on every target), into
   ``last``. */
static void forward(const double *x, double *w) {
  double *X = last.X, *h = last.h, *S = last.S, *z = w, *t = z + HP * NH;
  last.valid = 0;
  memcpy(X, x, sizeof(double) * H * NIN);
  memset(X + H * NIN, 0, sizeof(double) * (HP - H) * NIN);
  memset(z, 0, sizeof(double) * HP * NH);
  gemm_d(HP, NH, NIN, X, NIN, W0T, NH, z, NH);
  tanh_layer(HP, z, B0, h, S);
  for (int l = 0; l < NB; ++l) {
    memset(z, 0, sizeof(double) * HP * NH);
    gemm_d(HP, NH, NH, h, NH, WT[l], NH, z, NH);
    tanh_layer(HP, z, BB[l], t, S + (l + 1) * HP * NH);
    for (int r = 0; r < HP * NH; ++r) h[r] += t[r];
  }
  for (int j = 0; j < H; ++j)
    for (int o = 0; o < NO; ++o) {
      vd8 acc = {0};
      for (int i = 0; i < NH; i += 8) acc += *(const vd8 *)(WH + o * NH + i) * *(const vd8 *)(h + j * NH + i);
      double y = BH[o];
      for (int q = 0; q < 8; ++q) y += acc[q];
      last.F[j * NO + o] = y;
    }
  last.valid = 1;
}

EXPORT int f_theta_lin(const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w, int mem) {
  (void)iw; (void)mem;
  if (!last.valid || memcmp(last.X, arg[0], sizeof(double) * H * NIN)) forward(arg[0], w);
  if (res[0]) memcpy(res[0], last.F, sizeof(double) * H * NO);
  const double *S = last.S;
  float *J = (float *)(w + WORK_D), *A = J + MP * NH, *Jv = A + MP * NH;
  if (!res[1]) return 0;
  /* reverse: J = ∂y/∂h for rows r = NO·j + o, back through h ← h + tanh(W h + b), then the input layer */
  for (int j = 0; j < H; ++j) memcpy(J + j * NO * NH, WHF, sizeof(float) * NO * NH);
  memset(J + NO * H * NH, 0, sizeof(float) * (MP - NO * H) * NH);
  memset(A + NO * H * NH, 0, sizeof(float) * (MP - NO * H) * NH);
  memset(Jv, 0, sizeof(float) * MP * NVP);
  for (int l = NB; l >= 0; --l) {
    const double *s = S + l * HP * NH;
    for (int r = 0; r < NO * H; ++r)
      for (int i = 0; i < NH; ++i) A[r * NH + i] = J[r * NH + i] * (float)s[(r / NO) * NH + i];
    if (l > 0) gemm_f(MP, NH, NH, A, NH, WF[l - 1], NH, J, NH);
  }
  gemm_f(MP, NVP, NH, A, NH, W0VF, NVP, Jv, NVP);
  for (int j = 0; j < H; ++j)
    for (int v = 0; v < NV; ++v)
      for (int o = 0; o < NO; ++o) res[1][NO * (j * NV + v) + o] = Jv[(NO * j + o) * NVP + v];
  return 0;
}

EXPORT casadi_int f_theta_lin_n_in(void) { return 1; }
EXPORT casadi_int f_theta_lin_n_out(void) { return 2; }
EXPORT const char *f_theta_lin_name_in(casadi_int i) { return i == 0 ? "X" : 0; }
EXPORT const char *f_theta_lin_name_out(casadi_int i) { return i == 0 ? "F" : i == 1 ? "J" : 0; }
static const casadi_int SP_X[3] = {NIN, H, 1}, SP_F[3] = {NO, H, 1};
EXPORT const casadi_int *f_theta_lin_sparsity_in(casadi_int i) { return i == 0 ? SP_X : 0; }
EXPORT const casadi_int *f_theta_lin_sparsity_out(casadi_int i) { return i == 0 ? SP_F : i == 1 ? SP_J : 0; }
/* Work sizes of both functions: one input, n_res outputs, WORK doubles. */
static int work_sizes(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w, casadi_int n_res) {
  if (sz_arg) *sz_arg = 1;
  if (sz_res) *sz_res = n_res;
  if (sz_iw) *sz_iw = 0;
  if (sz_w) *sz_w = WORK;
  return 0;
}
EXPORT int f_theta_lin_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w) {
  return work_sizes(sz_arg, sz_res, sz_iw, sz_w, 2);
}

/* f_theta_fwd(X) → F: the forward pass alone (the line search's trial points). */
EXPORT int f_theta_fwd(const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w, int mem) {
  casadi_real *both[2] = {res[0], 0};
  return f_theta_lin(arg, both, iw, w, mem);
}
EXPORT casadi_int f_theta_fwd_n_in(void) { return 1; }
EXPORT casadi_int f_theta_fwd_n_out(void) { return 1; }
EXPORT const char *f_theta_fwd_name_in(casadi_int i) { return i == 0 ? "X" : 0; }
EXPORT const char *f_theta_fwd_name_out(casadi_int i) { return i == 0 ? "F" : 0; }
EXPORT const casadi_int *f_theta_fwd_sparsity_in(casadi_int i) { return i == 0 ? SP_X : 0; }
EXPORT const casadi_int *f_theta_fwd_sparsity_out(casadi_int i) { return i == 0 ? SP_F : 0; }
EXPORT int f_theta_fwd_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w) {
  return work_sizes(sz_arg, sz_res, sz_iw, sz_w, 1);
}
"""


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
    if hidden % 16:
        raise InputError(f"compiled model: hidden width {hidden} must be a multiple of 16")
    n_v = len(varying)
    # padding: n_v to whole vectors, H rows to the double blocks (4), 5H rows to the float blocks (ROWS_F | 12)
    n_v_pad, h_pad, m_pad = -(-n_v // 16) * 16, -(-horizon // 4) * 4, -(-5 * horizon // 12) * 12
    W0 = weights["W0"].astype(float) / weights["in_std"].astype(float)[None, :]  # x ↦ W0 (x − μ)/σ + b0
    b0 = weights["b0"] - W0 @ weights["in_mean"]
    W0V = np.zeros((hidden, n_v_pad))
    W0V[:, :n_v] = W0[:, varying]
    out_std = weights["out_std"].astype(float)
    head_weights = out_std[:, None] * weights["W_head"]
    head = "\n".join(f"#define {k} {v}" for k, v in {
        "NIN": n_in, "NH": hidden, "NB": blocks, "NO": 5, "NV": n_v, "NVP": n_v_pad, "H": horizon,
        "HP": h_pad, "MP": m_pad}.items())
    kernels = _KERNELS.replace("@GEMM_DOUBLE@", _gemm("gemm_d", "double", "vd", "VW", "4", "NQ")).replace(
        "@GEMM_FLOAT@", _gemm("gemm_f", "float", "vf", "VWF", "ROWS_F", "2"))
    blocks_range = range(1, blocks + 1)
    return "".join([
        f"/* {SOURCE_VERSION}: generated by pipeline/control/compiled_model.py — do not edit */\n", head, "\n",
        # forward pass (double): input layer transposed, block weights transposed, biases, head
        _array("W0T", [W0.T]), _array("B0", [b0]), _array("WT", [weights[f"W{i}"].T for i in blocks_range]),
        _array("BB", [weights[f"b{i}"] for i in blocks_range]), _array("WH", [head_weights]),
        _array("BH", [out_std * weights["b_head"] + weights["out_mean"]]),
        # reverse pass (float): head, block weights, the input layer's plan-dependent columns
        _array("WHF", [head_weights], "float"), _array("WF", [weights[f"W{i}"] for i in blocks_range], "float"),
        _array("W0VF", [W0V], "float"),
        _block_diagonal_pattern(horizon, n_v), kernels])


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
    import json

    w = dict(np.load(weights_path))
    meta = json.loads(str(w.pop("meta")))
    lib = str(_library(source(w, meta, horizon, np.asarray(varying, int)), "f_theta_lin", build_dir, march))
    return ca.external("f_theta_lin", lib), ca.external("f_theta_fwd", lib)


_PLAN_FUNCTIONS = _PRELUDE + r"""
/* X = T w + L m (stage_input_matrix): L in compressed rows, T a 0/1 selection (row TR[p] reads
   w[TC[p]]); X column-major NIN × H, stage j's inputs contiguous. */
EXPORT int stage_inputs(const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w, int mem) {
  (void)iw; (void)w; (void)mem;
  const double *plan = arg[0], *m = arg[1];
  double *X = res[0];
  for (int r = 0; r < NX; ++r) {
    double x = 0.0;
    for (int p = LP[r]; p < LP[r + 1]; ++p) x += LV[p] * m[LC[p]];
    X[r] = x;
  }
  for (int p = 0; p < NT; ++p) X[TR[p]] += plan[TC[p]];
  return 0;
}
EXPORT casadi_int stage_inputs_n_in(void) { return 2; }
EXPORT casadi_int stage_inputs_n_out(void) { return 1; }
EXPORT const char *stage_inputs_name_in(casadi_int i) { return i == 0 ? "w" : i == 1 ? "m" : 0; }
EXPORT const char *stage_inputs_name_out(casadi_int i) { return i == 0 ? "X" : 0; }
static const casadi_int SP_W[3] = {NW, 1, 1}, SP_M[3] = {NM, 1, 1}, SP_X[3] = {NIN, H, 1};
EXPORT const casadi_int *stage_inputs_sparsity_in(casadi_int i) { return i == 0 ? SP_W : i == 1 ? SP_M : 0; }
EXPORT const casadi_int *stage_inputs_sparsity_out(casadi_int i) { return i == 0 ? SP_X : 0; }

/* Δŝ_{j+1} = Δŝ_j + J_j Δx_j − d_j, Δx_j[v] = Δw[SRC[j][v]] (a state: its row of G and entry of g;
   an input: a unit row); G row-major in the work, then GᵀW_sG row by row of G (contiguous, vectorised). */
EXPORT int condensing(const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w, int mem) {
  (void)iw; (void)mem;
  const double *J = arg[0], *d = arg[1], *Ws = arg[2];
  double *G = w, *g = w + NS * NU;
  for (int j = 0; j < H; ++j) {
    double *Gj = G + 5 * j * NU, *gj = g + 5 * j;
    if (j) memcpy(Gj, Gj - 5 * NU, sizeof(double) * 5 * NU); else memset(Gj, 0, sizeof(double) * 5 * NU);
    for (int o = 0; o < 5; ++o) gj[o] = (j ? gj[o - 5] : 0.0) - d[5 * j + o];
    for (int v = 0; v < NV; ++v) {
      const int i = SRC[j][v];
      const double *Jv = J + 5 * (j * NV + v);  /* column j·NV + v of the block diagonal: 5 values */
      if (i < 0) continue;
      if (i >= NS) {
        for (int o = 0; o < 5; ++o) Gj[o * NU + i - NS] += Jv[o];
        continue;
      }
      const double *Gi = G + i * NU;
      for (int o = 0; o < 5; ++o) {
        for (int c = 0; c < NU; ++c) Gj[o * NU + c] += Jv[o] * Gi[c];
        gj[o] += Jv[o] * g[i];
      }
    }
  }
  double *Hs = w + NS * NU + NS;
  memset(Hs, 0, sizeof(double) * NU * NU);
  for (int r = 0; r < NS; ++r)
    for (int a = 0; a < NU; ++a) {
      const double s = Ws[r] * G[r * NU + a];
      for (int b = 0; b < NU; ++b) Hs[a * NU + b] += s * G[r * NU + b];
    }
  for (int r = 0; r < NS; ++r)  /* CasADi's dense matrices are column-major */
    for (int c = 0; c < NU; ++c) res[0][c * NS + r] = G[r * NU + c];
  memcpy(res[1], g, sizeof(double) * NS);
  memcpy(res[2], Hs, sizeof(double) * NU * NU);  /* symmetric */
  return 0;
}
EXPORT casadi_int condensing_n_in(void) { return 3; }
EXPORT casadi_int condensing_n_out(void) { return 3; }
static const char *NAMES_IN[3] = {"J", "d", "Ws"}, *NAMES_OUT[3] = {"G", "g", "Hs"};
EXPORT const char *condensing_name_in(casadi_int i) { return i < 3 ? NAMES_IN[i] : 0; }
EXPORT const char *condensing_name_out(casadi_int i) { return i < 3 ? NAMES_OUT[i] : 0; }
static const casadi_int SP_D[3] = {NS, 1, 1}, SP_G[3] = {NS, NU, 1}, SP_H[3] = {NU, NU, 1};
EXPORT const casadi_int *condensing_sparsity_in(casadi_int i) { return i == 0 ? SP_J : i < 3 ? SP_D : 0; }
EXPORT const casadi_int *condensing_sparsity_out(casadi_int i) {
  return i == 0 ? SP_G : i == 1 ? SP_D : i == 2 ? SP_H : 0;
}
EXPORT int condensing_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w) {
  if (sz_arg) *sz_arg = 3;
  if (sz_res) *sz_res = 3;
  if (sz_iw) *sz_iw = 0;
  if (sz_w) *sz_w = NS * NU + NS + NU * NU;
  return 0;
}
"""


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
                   _block_diagonal_pattern(horizon, n_v), _PLAN_FUNCTIONS])
    lib = str(_library(src, "plan_functions", build_dir, march))
    return ca.external("stage_inputs", lib), ca.external("condensing", lib)


def _block_diagonal_pattern(horizon: int, n_v: int) -> str:
    """SP_J: CasADi's compressed column pattern of the block-diagonal J (column j·n_v + v: rows 5j..5j+4)."""
    ncol = n_v * horizon
    colind = 5 * np.arange(ncol + 1)
    rows = (5 * (np.arange(ncol) // n_v))[:, None] + np.arange(5)[None, :]
    pattern = np.concatenate([[5 * horizon, ncol], colind, rows.ravel()]).astype(int)
    return f"static const long long int SP_J[{pattern.size}] = {{{','.join(map(str, pattern))}}};\n"
