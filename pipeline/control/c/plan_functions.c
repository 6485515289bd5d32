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
