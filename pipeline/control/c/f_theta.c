/* Vector widths and register blocks from the target (-march): AVX-512 8 doubles/16 floats, blocks
   of 6 rows × 4 vectors (double, H rows) and 12 × 2 (float, NL·H rows) in its 32 registers; AVX/AVX2
   4/8, 6 × 2 and 6 × 2 in 16; else SSE2 2/4 likewise — GCC lowers a vector type the target lacks to
   scalar code. Widths and blocks only choose which elements are computed together: each element's
   arithmetic, and so its bits, is the same on every target. The forward pass runs in double (F exact
   to CasADi's), the Jacobian in float. A block's inner step loads its row of B into registers once
   and broadcasts each A entry from memory, so FMAs, not loads, bound it. */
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

/* every lane *a: a broadcast from memory with AVX (on SSE2 0 + a: an add more, the same products) */
static inline vd splat_vd(const double *a) {
#if defined(__AVX512F__)
  return (vd)_mm512_set1_pd(*a);
#elif defined(__AVX__)
  return (vd)_mm256_broadcast_sd(a);
#else
  return (vd){0} + *a;
#endif
}
static inline vf splat_vf(const float *a) {
#if defined(__AVX512F__)
  return (vf)_mm512_set1_ps(*a);
#elif defined(__AVX__)
  return (vf)_mm256_broadcast_ss(a);
#else
  return (vf){0} + *a;
#endif
}
/* keep v in a register: the compiler would otherwise reload a reused operand from memory at every
   use, and the loads, not the FMAs, would bound the kernel */
#define PIN(v) __asm__("" : "+v"(v))

@GEMM_DOUBLE@
@GEMM_FLOAT@
/* tanh on a vector: sign(x)·(1 − 2/(e^{2|x|} + 1)), e^y = 2^n e^r with |r| ≤ ln2/2 and a degree-13
   Taylor polynomial; absolute error a few 1e-16 (libm's scalar tanh costs a third of the model). */
typedef long long vi __attribute__((vector_size(8 * VW)));
#define VD(c) ((vd){0} + (c))
#define VI(c) ((vi){0} + (c))
#define TW 4  /* vectors per call, interleaved: the polynomial is a chain of dependent FMAs */
static inline void vtanh(vd *x) {
  const vi sign_bit = VI((long long)0x8000000000000000ULL);
  vi sign[TW];
  vd k[TW], r[TW], p[TW];
  for (int q = 0; q < TW; ++q) {
    sign[q] = (vi)x[q] & sign_bit;
    vd a = (vd)((vi)x[q] & ~sign_bit);
    vi keep = ~(a >= 20.0);  /* tanh(20) = 1 in double; a NaN stays a NaN */
    a = (vd)(((vi)a & keep) | ((vi)VD(20.0) & ~keep));
    vd y = 2.0 * a;
    k[q] = y * 0x1.71547652b82fep0 + 0x1.8p52;  /* round(y / ln 2) in the low mantissa bits */
    vd n = k[q] - 0x1.8p52;
    r[q] = (y - n * 0x1.62e42fee00000p-1) - n * 0x1.a39ef35793c76p-33;
    p[q] = VD(1.0 / 6227020800.0);
  }
  static const double c[13] = {1.0 / 479001600.0, 1.0 / 39916800.0, 1.0 / 3628800.0, 1.0 / 362880.0,
                               1.0 / 40320.0, 1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0,
                               1.0 / 6.0, 0.5, 1.0, 1.0};
  for (int i = 0; i < 13; ++i)
    for (int q = 0; q < TW; ++q) p[q] = fma_vd(p[q], r[q], VD(c[i]));
  for (int q = 0; q < TW; ++q) {
    vd e = p[q] * (vd)((((vi)k[q] - (vi)VD(0x1.8p52)) + 1023) << 52);
    vd t = 1.0 - 2.0 / (e + 1.0);
    x[q] = (vd)((vi)t | sign[q]);
  }
}

/* h = tanh(z + b) row by row; slope = 1 − h² (tanh'), kept for the reverse pass. */
static void tanh_layer(int rows, const double *z, const double *b, double *h, double *slope) {
  for (int r = 0; r < rows; ++r)
    for (int i = 0; i < NH; i += TW * VW) {
      vd t[TW];
      for (int q = 0; q < TW; ++q) t[q] = *(const vd *)(z + r * NH + i + q * VW) + *(const vd *)(b + i + q * VW);
      vtanh(t);
      for (int q = 0; q < TW; ++q) {
        *(vd *)(h + r * NH + i + q * VW) = t[q];
        *(vd *)(slope + r * NH + i + q * VW) = 1.0 - t[q] * t[q];
      }
    }
}

#ifdef KAPPA
/* κ (kinematics/flippers.py): the flipper target advanced by the clipped commanded rate, clipped to
   the angle limit, less the current angle, for pair i of stage input x; and its partials in θ and ω,
   by CasADi's convention for fmin/fmax (½ to each argument on a tie). */
static const int KT[2] = {KTHETA_F, KTHETA_R}, KW[2] = {KOMEGA_F, KOMEGA_R};     /* columns of x */
static const int KVT[2] = {KVTHETA_F, KVTHETA_R}, KVW[2] = {KVOMEGA_F, KVOMEGA_R}; /* among the plan's */
static double clip_slope(double a, double bound) {  /* ∂ fmin(fmax(a, −bound), bound) / ∂a */
  const double b = fmax(a, -bound);
  return (a > -bound ? 1.0 : a == -bound ? 0.5 : 0.0) * (b < bound ? 1.0 : b == bound ? 0.5 : 0.0);
}
static double kappa(const double *x, int i, double *d_theta, double *d_omega) {
  const double w = x[KW[i]], th = x[KT[i]];
  const double a = th + fmin(fmax(w, -KRATE), KRATE) * KDT;
  if (d_theta) {
    const double s = clip_slope(a, KANGLE);
    *d_theta = s - 1.0;
    *d_omega = s * clip_slope(w, KRATE) * KDT;
  }
  return fmin(fmax(a, -KANGLE), KANGLE) - th;
}
#endif

/* The last forward pass, per thread: input X, hidden output h, the layers' slopes, increments F.
   The line search's accepted trial point is where the next SQP iteration linearises, so
   f_theta_lin finds its forward pass done when X matches bit for bit (a memo: any other X
   recomputes it). */
static _Thread_local struct {
  int valid;
  double X[HP * NIN], h[HP * NH], S[(NB + 1) * HP * NH], F[H * NO];
} last;

/* Work (doubles): z HP×NH | t HP×NH, then (floats) J MP×NH | A MP×NH | Jv MP×NVP (MP: NL·H rows padded) */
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
#ifdef KAPPA
  for (int j = 0; j < H; ++j)
    for (int i = 0; i < 2; ++i) last.F[j * NO + 3 + i] += kappa(X + j * NIN, i, 0, 0);
#endif
  last.valid = 1;
}

EXPORT int f_theta_lin(const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w, int mem) {
  (void)iw; (void)mem;
  if (!last.valid || memcmp(last.X, arg[0], sizeof(double) * H * NIN)) forward(arg[0], w);
  if (res[0]) memcpy(res[0], last.F, sizeof(double) * H * NO);
  const double *S = last.S;
  float *J = (float *)(w + WORK_D), *A = J + MP * NH, *Jv = A + MP * NH;
  if (!res[1]) return 0;
  /* reverse: J = ∂y/∂h for rows r = NL·j + q (output LO[q]), back through h ← h + tanh(W h + b), then the
     input layer. Only the NL outputs the network reaches: a masked output's rows would be zeros (its
     Jacobian is +0 before κ's partials), and each row's sums are its own, so the others keep their bits. */
  for (int j = 0; j < H; ++j)
    for (int q = 0; q < NL; ++q) memcpy(J + (NL * j + q) * NH, WHF + LO[q] * NH, sizeof(float) * NH);
  memset(J + NL * H * NH, 0, sizeof(float) * (MP - NL * H) * NH);
  memset(A + NL * H * NH, 0, sizeof(float) * (MP - NL * H) * NH);
  memset(Jv, 0, sizeof(float) * MP * NVP);
  for (int l = NB; l >= 0; --l) {
    const double *s = S + l * HP * NH;
    for (int r = 0; r < NL * H; ++r)
      for (int i = 0; i < NH; ++i) A[r * NH + i] = J[r * NH + i] * (float)s[(r / NL) * NH + i];
    if (l > 0) gemm_f(MP, NH, NH, A, NH, WF[l - 1], NH, J, NH);
  }
  gemm_f(MP, NVP, NH, A, NH, W0VF, NVP, Jv, NVP);
  if (NL < NO) memset(res[1], 0, sizeof(double) * NO * NV * H);  /* the masked outputs' entries: +0 */
  for (int j = 0; j < H; ++j)
    for (int v = 0; v < NV; ++v)
      for (int q = 0; q < NL; ++q) res[1][NO * (j * NV + v) + LO[q]] = Jv[(NL * j + q) * NVP + v];
#ifdef KAPPA
  for (int j = 0; j < H; ++j)
    for (int i = 0; i < 2; ++i) {
      double d_theta, d_omega;
      kappa(last.X + j * NIN, i, &d_theta, &d_omega);
      res[1][NO * (j * NV + KVT[i]) + 3 + i] += d_theta;
      res[1][NO * (j * NV + KVW[i]) + 3 + i] += d_omega;
    }
#endif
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
