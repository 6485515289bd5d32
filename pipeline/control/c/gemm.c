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
        for (int q = 0; q < NQ; ++q) {
          b[q] = *(const VEC *)(B + k * ldb + n + q * WIDTH);
          PIN(b[q]);
        }
        for (int i = 0; i < ROWS; ++i) {
          VEC s = splat_VEC(a + i * lda + k);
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
        for (int i = 0; i < ROWS; ++i) c[i] = FMA(splat_VEC(a + i * lda + k), b, c[i]);
      }
      for (int i = 0; i < ROWS; ++i) *(VEC *)(C + (m + i) * ldc + n) += c[i];
    }
  }
}
