/* The per-tick arithmetic of sim/controller.py + sim/hotpath.py (+ the momentum
 * observer of sim/observer.py), in C, for the 1 kHz loop. Same equations, same
 * order of the allocation math; tests/test_sim_hotpath.py checks it against the
 * numpy path and allocator.Allocator.allocate. Loaded through ctypes
 * (sim/kernel.py), which prepends the OFF_* buffer offsets as #defines.
 *
 * Buffer b: doubles; parameters, per-tick inputs (Pinocchio terms), outputs.
 * Matrices are row-major. Units SI, world axes unless noted.
 */
#include <math.h>
#include <string.h>

#define B(name) (b + OFF_##name)

static void cross3(const double *a, const double *c, double *o) {
  o[0] = a[1] * c[2] - a[2] * c[1];
  o[1] = a[2] * c[0] - a[0] * c[2];
  o[2] = a[0] * c[1] - a[1] * c[0];
}

/* Solve A X = R for SPD A (n x n, row-major, overwritten by its Cholesky
 * factor), R n x k row-major, overwritten by X. Returns 0 on failure. */
static int chol_solve(double *A, int n, double *R, int k) {
  for (int j = 0; j < n; j++) {
    double s = A[j * n + j];
    for (int p = 0; p < j; p++) s -= A[j * n + p] * A[j * n + p];
    if (s <= 0.0) return 0;
    double d = sqrt(s);
    A[j * n + j] = d;
    for (int i = j + 1; i < n; i++) {
      double t = A[i * n + j];
      for (int p = 0; p < j; p++) t -= A[i * n + p] * A[j * n + p];
      A[i * n + j] = t / d;
    }
  }
  for (int c = 0; c < k; c++) {
    for (int i = 0; i < n; i++) { /* L y = r */
      double t = R[i * k + c];
      for (int p = 0; p < i; p++) t -= A[i * n + p] * R[p * k + c];
      R[i * k + c] = t / A[i * n + i];
    }
    for (int i = n - 1; i >= 0; i--) { /* L^T x = y */
      double t = R[i * k + c];
      for (int p = i + 1; p < n; p++) t -= A[p * n + i] * R[p * k + c];
      R[i * k + c] = t / A[i * n + i];
    }
  }
  return 1;
}

/* log map of a rotation matrix (row-major) -> rotation vector (as pinocchio.log3) */
static void log3(const double *R, double *w) {
  double tr = R[0] + R[4] + R[8];
  double c = 0.5 * (tr - 1.0);
  if (c > 1.0) c = 1.0;
  if (c < -1.0) c = -1.0;
  double th = acos(c);
  double v0 = R[7] - R[5], v1 = R[2] - R[6], v2 = R[3] - R[1];
  double f;
  if (th < 1e-6) f = 0.5 * (1.0 + th * th / 6.0);
  else f = 0.5 * th / sin(th);
  /* near pi the sin form loses accuracy; the rod never gets there */
  w[0] = f * v0; w[1] = f * v1; w[2] = f * v2;
}

/* J (6 x 7) times v (7) */
static void jmul(const double *J, const double *v, double *o) {
  for (int i = 0; i < 6; i++) {
    double s = 0.0;
    for (int j = 0; j < 7; j++) s += J[i * 7 + j] * v[j];
    o[i] = s;
  }
}
/* J^T (7 x 6) times f (6) */
static void jtmul(const double *J, const double *f, double *o) {
  for (int j = 0; j < 7; j++) {
    double s = 0.0;
    for (int i = 0; i < 6; i++) s += J[i * 7 + j] * f[i];
    o[j] = s;
  }
}
static void gram(const double *J, double *G) {
  for (int i = 0; i < 6; i++)
    for (int k = i; k < 6; k++) {
      double s = 0.0;
      for (int j = 0; j < 7; j++) s += J[i * 7 + j] * J[k * 7 + j];
      G[i * 6 + k] = G[k * 6 + i] = s;
    }
}

/* Everything up to the LP rows. Returns the number of rows pairs (nrows). */
int tick_pre(double *b, const double *qpos, const double *qvel, const double *xpos, const double *xmat,
             const double *qfrc_act, const double *qfrc_con, const double *site_xpos) {
  const int qa1 = (int)*B(qadr1), qa2 = (int)*B(qadr2), da1 = (int)*B(dadr1), da2 = (int)*B(dadr2);
  const int rd = (int)*B(rod_dadr);
  const double *q1 = qpos + qa1, *q2 = qpos + qa2, *dq1 = qvel + da1, *dq2 = qvel + da2;
  const double *R = xmat;
  const double *pos = xpos;
  double vel[3] = {qvel[rd], qvel[rd + 1], qvel[rd + 2]};
  const double *wl = qvel + rd + 3; /* angular velocity, body (object) axes */
  double om[3];
  for (int i = 0; i < 3; i++) om[i] = R[i * 3] * wl[0] + R[i * 3 + 1] * wl[1] + R[i * 3 + 2] * wl[2];

  /* reference: min-jerk from p_start by delta over t_move */
  double t = *B(t), tm = *B(t_move), s = 1.0, ds = 0.0, dds = 0.0;
  if (t < tm) {
    double x = t / tm;
    s = x * x * x * (10 - 15 * x + 6 * x * x);
    ds = 30 * x * x * (1 - x) * (1 - x) / tm;
    dds = 60 * x * (1 - x) * (1 - 2 * x) / (tm * tm);
  }
  double *err = B(err), *fo = B(f_o);
  const double *ps = B(p_start), *dl = B(delta), *I = B(inertia);
  double m = *B(mass);
  for (int i = 0; i < 3; i++) {
    err[i] = pos[i] - (ps[i] + s * dl[i]);
    fo[i] = m * (dds * dl[i] - *B(kd_lin) * (vel[i] - ds * dl[i]) - *B(kp_lin) * err[i]);
  }
  fo[2] += m * 9.81;
  log3(R, err + 3);
  double wo[3], eo[3], a[3], Iw[3], t1[3];
  for (int i = 0; i < 3; i++) { /* R^T omega, R^T e_r: object axes */
    wo[i] = R[i] * om[0] + R[3 + i] * om[1] + R[6 + i] * om[2];
    eo[i] = R[i] * err[3] + R[3 + i] * err[4] + R[6 + i] * err[5];
  }
  for (int i = 0; i < 3; i++) {
    a[i] = I[i] * (-B(kd_rot)[i] * wo[i] - B(kp_rot)[i] * eo[i]);
    Iw[i] = I[i] * wo[i];
  }
  double Ra[3], RIw[3];
  for (int i = 0; i < 3; i++) {
    Ra[i] = R[i * 3] * a[0] + R[i * 3 + 1] * a[1] + R[i * 3 + 2] * a[2];
    RIw[i] = R[i * 3] * Iw[0] + R[i * 3 + 1] * Iw[1] + R[i * 3 + 2] * Iw[2];
  }
  cross3(om, RIw, t1);
  for (int i = 0; i < 3; i++) fo[3 + i] = Ra[i] + t1[i];

  /* momentum observer on arm 1 (M, C, g of this state given by Pinocchio) */
  double *r = B(obs_r);
  if (*B(obs_on) != 0.0) {
    const double *M = B(M1), *C = B(C1), *g = B(g1);
    double p[7];
    for (int i = 0; i < 7; i++) {
      double sum = 0.0;
      for (int j = 0; j < 7; j++) sum += (i <= j ? M[i * 7 + j] : M[j * 7 + i]) * dq1[j];
      p[i] = sum;
    }
    double *p0 = B(obs_p0), *in = B(obs_int), *beta = B(obs_beta);
    if (*B(obs_init) == 0.0) {
      memcpy(p0, p, sizeof p);
      *B(obs_init) = 1.0;
    } else {
      double dt = *B(dt);
      for (int i = 0; i < 7; i++) {
        in[i] += dt * (beta[i] + r[i] + qfrc_act[da1 + i] + qfrc_con[da1 + i]);
        r[i] = B(obs_gain)[i] * (p[i] - p0[i] - in[i]);
      }
    }
    for (int i = 0; i < 7; i++) { /* beta = C^T dq - g */
      double sum = 0.0;
      for (int j = 0; j < 7; j++) sum += C[j * 7 + i] * dq1[j];
      beta[i] = sum - g[i];
    }
  }

  /* null-space terms and (J_1^T)^+ tau_ext: one Cholesky per arm */
  const double *J1 = B(J1), *J2 = B(J2);
  double t01[7], t02[7], G1[36], G2[36], R1[12], R2[6], tmp[7];
  const double *qp1 = B(qpost1), *qp2 = B(qpost2), nkp = *B(null_kp), nkd = *B(null_kd);
  for (int i = 0; i < 7; i++) {
    t01[i] = -nkp * (q1[i] - qp1[i]) - nkd * dq1[i];
    t02[i] = -nkp * (q2[i] - qp2[i]) - nkd * dq2[i];
  }
  gram(J1, G1);
  gram(J2, G2);
  double jt[6], jr[6];
  jmul(J1, t01, jt);
  jmul(J1, r, jr);
  for (int i = 0; i < 6; i++) { R1[i * 2] = jt[i]; R1[i * 2 + 1] = jr[i]; }
  jmul(J2, t02, R2);
  if (!chol_solve(G1, 6, R1, 2) || !chol_solve(G2, 6, R2, 1)) return -1;
  double *b1 = B(b1), *b2 = B(b2), x1[6];
  for (int i = 0; i < 6; i++) x1[i] = R1[i * 2];
  jtmul(J1, x1, tmp);
  for (int i = 0; i < 7; i++) b1[i] = B(nle1)[i] + t01[i] - tmp[i];
  jtmul(J2, R2, tmp);
  for (int i = 0; i < 7; i++) b2[i] = B(nle2)[i] + t02[i] - tmp[i];
  double *f1 = B(f1_used);
  if (*B(use_tau_ext) != 0.0) for (int i = 0; i < 6; i++) f1[i] = R1[i * 2 + 1];
  else memcpy(f1, B(f1_in), 6 * sizeof(double));

  /* allocation (sim/hotpath.py) */
  double r1[3], r2[3];
  /* grasp r_i: flange - COM, world. The flange position is MuJoCo's site_xpos of this
   * state (equal to Pinocchio's to 1e-12, tests/test_sim_scene.py), read in place. */
  const double *fl1 = site_xpos + 3 * (int)*B(site1), *fl2 = site_xpos + 3 * (int)*B(site2);
  for (int i = 0; i < 3; i++) {
    r1[i] = fl1[i] - pos[i];
    r2[i] = fl2[i] - pos[i];
    B(p1)[i] = fl1[i];
    B(p2)[i] = fl2[i];
  }
  double A[36] = {0}, sr[3] = {r1[0] + r2[0], r1[1] + r2[1], r1[2] + r2[2]};
  A[0] = A[7] = A[14] = 2.0;
  A[3 * 6 + 1] = -sr[2]; A[3 * 6 + 2] = sr[1];
  A[4 * 6 + 0] = sr[2]; A[4 * 6 + 2] = -sr[0];
  A[5 * 6 + 0] = -sr[1]; A[5 * 6 + 1] = sr[0];
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++) A[i * 6 + 3 + j] = A[(3 + j) * 6 + i];
  double n1 = r1[0] * r1[0] + r1[1] * r1[1] + r1[2] * r1[2];
  double n2 = r2[0] * r2[0] + r2[1] * r2[1] + r2[2] * r2[2];
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++)
      A[(3 + i) * 6 + 3 + j] = (i == j ? 2.0 + n1 + n2 : 0.0) - r1[i] * r1[j] - r2[i] * r2[j];
  double wext[6], c3[3];
  cross3(r1, f1, c3);
  for (int i = 0; i < 3; i++) { wext[i] = f1[i]; wext[3 + i] = f1[3 + i] + c3[i]; }
  double Y[12];
  for (int i = 0; i < 6; i++) { Y[i * 2] = fo[i]; Y[i * 2 + 1] = wext[i]; }
  if (!chol_solve(A, 6, Y, 2)) return -1;
  double yo[6], ye[6];
  for (int i = 0; i < 6; i++) { yo[i] = Y[i * 2]; ye[i] = Y[i * 2 + 1]; }
  double *f0 = B(f0), *b2v = B(b2v);
  cross3(r1, yo + 3, c3);
  for (int i = 0; i < 3; i++) f0[i] = yo[i] - c3[i];
  cross3(r2, yo + 3, c3);
  for (int i = 0; i < 3; i++) f0[6 + i] = yo[i] - c3[i];
  for (int i = 0; i < 3; i++) f0[3 + i] = f0[9 + i] = yo[3 + i];
  cross3(r2, wext, c3);
  for (int i = 0; i < 3; i++) { b2v[i] = -wext[i]; b2v[3 + i] = -(wext[3 + i] - c3[i]); }
  double gy[12];
  cross3(r1, ye + 3, c3);
  for (int i = 0; i < 3; i++) gy[i] = ye[i] - c3[i];
  cross3(r2, ye + 3, c3);
  for (int i = 0; i < 3; i++) gy[6 + i] = ye[i] - c3[i];
  for (int i = 0; i < 3; i++) gy[3 + i] = gy[9 + i] = ye[3 + i];
  double i0[12], ia[12];
  for (int i = 0; i < 12; i++) { i0[i] = -gy[i]; ia[i] = gy[i]; }
  for (int i = 0; i < 6; i++) { i0[i] += f1[i]; ia[6 + i] += b2v[i]; }
  double *i0o = B(i0o), *iao = B(iao);
  for (int blk = 0; blk < 4; blk++) /* R^T per 3-block: object axes */
    for (int i = 0; i < 3; i++) {
      i0o[blk * 3 + i] = R[i] * i0[blk * 3] + R[3 + i] * i0[blk * 3 + 1] + R[6 + i] * i0[blk * 3 + 2];
      iao[blk * 3 + i] = R[i] * ia[blk * 3] + R[3 + i] * ia[blk * 3 + 1] + R[6 + i] * ia[blk * 3 + 2];
    }
  double *t20 = B(tau2_0), *t2a = B(tau2_a), *tau1 = B(tau1);
  jtmul(J2, f0 + 6, t20);
  for (int i = 0; i < 7; i++) t20[i] += b2[i];
  jtmul(J2, b2v, t2a);
  jtmul(J1, f0, tau1);
  for (int i = 0; i < 7; i++) tau1[i] += b1[i];

  /* LP rows, divided by their bound (allocator.core._rows order: torques, arm1 internal, arm2 internal) */
  int n = 0;
  double *Ar = B(A_rows), *hr = B(h_rows);
  double v0[19], va[19], bd[19];
  for (int j = 0; j < 7; j++)
    if (isfinite(B(tq_bound)[j])) { v0[n] = t20[j]; va[n] = t2a[j]; bd[n] = B(tq_bound)[j]; n++; }
  for (int arm = 0; arm < 2; arm++)
    for (int c = 0; c < 6; c++)
      if (isfinite(B(in_bound)[c])) {
        v0[n] = i0o[arm * 6 + c]; va[n] = iao[arm * 6 + c]; bd[n] = B(in_bound)[c]; n++;
      }
  for (int i = 0; i < n; i++) {
    double cc = va[i] / bd[i], vv = v0[i] / bd[i];
    Ar[i] = cc; Ar[n + i] = -cc;
    hr[i] = 1.0 - vv; hr[n + i] = 1.0 + vv;
  }
  return n;
}

/* Final torques for alpha: into ctrl (14) and the record row. */
void tick_post(double *b, double alpha, double *ctrl) {
  double *rec = B(rec);
  const double *t20 = B(tau2_0), *t2a = B(tau2_a), *tau1 = B(tau1);
  for (int i = 0; i < 7; i++) {
    ctrl[i] = rec[REC_TAU + i] = tau1[i];
    ctrl[7 + i] = rec[REC_TAU + 7 + i] = t20[i] + alpha * t2a[i];
  }
  for (int i = 0; i < 12; i++) rec[REC_INT + i] = B(i0o)[i] + alpha * B(iao)[i];
  for (int i = 0; i < 6; i++) { rec[REC_ERR + i] = B(err)[i]; rec[REC_F1 + i] = B(f1_used)[i]; }
  for (int i = 0; i < 7; i++) rec[REC_OBS + i] = B(obs_r)[i];
  rec[REC_ALPHA] = alpha;
}
