/* The allocator's per-tick arithmetic, compiled (a CPython extension).
 *
 * It computes exactly what coopload/core/allocator.py's numpy path computes (Allocator.build,
 * then Allocator.solve), in the same order: G^W, N(alpha) = B alpha, Z, the map
 * F = offset + M x, every limit's rows, the scaled QP rows, the ratio test, the
 * residual check and the report. It knows no limit kind: each limit's
 * compute_rows(tick) (coopload/core/limits.py) gives value = wrench F_i + internal I_i
 * + offset for its arm i, and the kernel substitutes F. The limits and the solves
 * stay in Python (allocator.solvers), on arrays this kernel writes in place;
 * coopload/core/kernel.py builds it for an Allocator.
 *
 *   k.run(f_o, grasps, disturbances, jacobians, biases, R, alpha, t0) -> Allocation or None
 *
 * chains the steps below (each also a method, for tests and benchmarks/breakdown.py):
 *   code = assemble(...)
 *   1 -> stage 1 LP on (A1, h1); code = after_lp(x)
 *   2 -> stage 2 QP on (H2, A2, h2); after_qp(y) (a refusal: the numpy path, when Kernel.exact
 *        was called; else alpha backed off once and again)
 * Each stage's answer goes through the exact finish (certify_fast: the active set's KKT
 * certificate, coopload/core/solvers/crossover.py at its first threshold; the Python crossover
 * through Kernel.exact's finisher where it does not settle); after_lp answers stage 2 with
 * stage 1's y when that certifies.
 *   0 -> finish(t0, iterations): the Allocation (None: residual check failed)
 *   4 -> infeasible (a fixed row already over, or a stage's backend refused): run diagnoses it
 *        on the working sets the Allocator's Diagnosis kept (Kernel.diagnosis; diagnose below)
 *        and reports the least violation and its conflicts, or hands the tick over as for -1
 *        where that check fails (the numpy path's Diagnosis then remembers the new sets)
 *  -1 -> input the kernel does not take (wrong, or an unusual form), rows a limit
 *        gives that are not of the contract's form, or an outcome it does not
 *        report (solver failure): run returns None and the numpy path
 *        answers, or raises the error that names the field.
 *
 * Matrices are row-major. A wrench is (force, torque), world axes.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <math.h>
#include <string.h>

#define RESIDUAL_TOL 1e-6
#define ACTIVE_TOL 1e-6
#define ALPHA_BAND 1e-7
#define STAGE2_ROOM 1e-12  /* core.py STAGE2_ROOM: rounding-level room for stage 2 at alpha* */

typedef struct {
    PyObject_HEAD
    int k, n6, p, per_axis, ny, n_alpha, nx, analytic;
    int n_var, n_rows, m, n_up, ncols;  /* n_up: the "upper" A-rows (first); ncols: A1's columns this tick */
    int n_comp, *comp;                  /* compensating arms, in order */
    int *all_arms;                      /* 0 .. k-1 */
    int *set_len, *set_arms;            /* C_d for every arm d: k x k */
    int *n_joints;                      /* joints arm i's Jacobian must have (-1: any) */
    int n_limits, *limit_len;           /* rows of each limit */
    int *limit_internal;                /* the limit's reads_internal */
    int *limit_const, *limit_read;      /* constant_rows, and whether they have been read */
    int *limit_jrows, *row_joint;       /* joint_rows: per limit whether it has them, per row its joint */
    int *row_arm, *a_src;               /* each row's arm; each A-row's row */
    double *lower, *upper, *scale;      /* per row */
    double *wco, *uco, *cco;            /* this tick's rows: wrench (6), internal (6), offset */
    double *w;                          /* W's diagonal, 6k */
    /* per-tick work */
    double *GW, *B, *Z, *f0, *offset, *mmap, *x, *LM, *vrow;
    double *Ms, *GWs;                   /* a restricted inverse (|C_d| > 1) */
    double *PM, *PO;                    /* (I - G^W G) M (6k x ncols); PO: four 6k vectors (below) */
    double *zw;                         /* Z y_scale / sqrt(w) for a Hessian (6k x 6k at most) */
    double *fo, *grasp, *fext, *rot;    /* the data of the Tick's arrays */
    int has_internal;                   /* some limit reads internal wrenches */
    double r6[36], wcomp[6], a_fixed[6], a_star[6], y_scale;
    double time_limit;                  /* [s] from t0; past it the numpy path answers "timeout" */
    int has_fixed, have_astar, backed_off, state;
    PyArrayObject *A1, *h1, *A2, *h2, *H2;
    PyObject *tick, *tick_jac, *tick_bias;  /* the Tick handed to compute_rows, its two lists */
    PyObject *limit_fns;                /* tuple: each limit's bound compute_rows */
    PyObject *rows_type;                /* allocator.limits.LimitRows */
    PyObject **jac, **bias;             /* this tick's arrays (owned refs) */
    int *nj;                            /* joints of arm i this tick (-1: no Jacobian) */
    double *mem;
    PyObject *stage1, *stage2, *q1, *q2, *allocation_type, *method_name, *solver_name, *names, *clock;
    PyObject *key_status, *key_x, *key_iterations, *key_name, *key_value, *key_limit, *key_excess;
    PyObject *str_optimal;
    /* contacts (Kernel.contact): lambda columns after the internal ones, and the rest grip */
    int ny_int, n_press, contact_ready, *press_arm;  /* ny = ny_int + n_press */
    double *press_dir;                  /* 6 per lambda, object axes */
    int grip_m, grip_up, grip_n, *grip_src;  /* the grip's A-rows (upper sides first), its variables */
    double *Zg, *grip, grip_scale;      /* Z_all (6k x grip_n), F_grip (6k) */
    PyArrayObject *A0, *h0, *H0;
    PyObject *stage0, *q0, *key_grip, *specs, *key_contact_data;  /* specs: the arms' ContactSpecs, or None */
    double **limit_obj, *limit_obj_data;  /* per limit: its object_rows (n x 6), or NULL */
    /* the exact finish (Kernel.exact): stage 1's bounds (stage 2's: the first ny), the grip's
     * (free), work for the certificate, the Python crossover for what it does not settle */
    int exact_ready, approx, *iwork;
    double *lb1, *ub1, *glb, *gub, *ework;
    PyObject *finisher, *key_accuracy, *str_exact, *str_approx;
    /* the diagnosis of an infeasible tick (Kernel.diagnosis): the Diagnosis's memory (its working
     * sets, read as classes per row and bound), the stage-1 backend's refusal, work */
    int diag_ready, fixed_over, refused, *rclass, *bclass, *wrow, *wbound, wbudget, *seen;
    /* warm answers: per stage (0 grip, 1, 2) the last certified working set (indices as
     * active_set writes them, warm_cap each) and answer (warm_nmax each); warm_n -1: none */
    int *warm_idx, warm_w[3], warm_n[3], warm_cap, warm_nmax;
    double *warm_x, gy[48];
    double *dwork;
    PyObject *memory, *lp_seen, *qp_seen, *str_infeasible;
} Kernel;

/* ---- small dense helpers ------------------------------------------------ */

static inline void cross(const double *a, const double *b, double *out) {
    out[0] = a[1] * b[2] - a[2] * b[1];
    out[1] = a[2] * b[0] - a[0] * b[2];
    out[2] = a[0] * b[1] - a[1] * b[0];
}

/* 1 + how far v is past the nearer side of row r, in its scale (|v| / b for |v| <= b). */
static inline double row_ratio(const Kernel *s, int r, double v) {
    return 1.0 + fmax((v - s->upper[r]) / s->scale[r], (s->lower[r] - v) / s->scale[r]);
}

/* G^W over the arms in `arms` (count na) into gw (6 na x 6, in the arms' order):
 * W_S G_S^T M^-1 with M = G_S W_S G_S^T = [[m I, -S(c)], [S(c), Q]], m = sum m_i,
 * c = sum m_i r_i, Q = sum (j_i I + m_i (|r_i|^2 I - r_i r_i^T)). By the Schur
 * complement P = Q + S(c)^2 / m (symmetric positive definite, 3 x 3):
 * M^-1 = [[I/m - S(c) P^-1 S(c) / m^2, S(c) P^-1 / m], [-P^-1 S(c) / m, P^-1]],
 * and arm i's rows W_i G_i^T M^-1 = [m_i (M^-1_top - S(r_i) M^-1_bottom); j_i M^-1_bottom].
 * Returns -1 when M is singular. */
static int weighted_inverse(const Kernel *s, const int *arms, int na, double *minv, double *gw) {
    double msum = 0.0, c[3] = {0.0, 0.0, 0.0}, q[9] = {0.0};
    for (int t = 0; t < na; t++) {
        const double *r = s->grasp + 3 * arms[t];
        const double mi = s->w[6 * arms[t]], ji = s->w[6 * arms[t] + 3];
        const double rr = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
        msum += mi;
        for (int e = 0; e < 3; e++) {
            c[e] += mi * r[e];
            for (int f = 0; f < 3; f++) q[e * 3 + f] += mi * ((e == f ? rr : 0.0) - r[e] * r[f]) + (e == f ? ji : 0.0);
        }
    }
    if (!(msum > 0.0)) return -1;
    const double im = 1.0 / msum, cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2];
    double pm[9], pi[9];  /* P = Q + (c c^T - |c|^2 I) / m, and its inverse */
    for (int e = 0; e < 3; e++)
        for (int f = 0; f < 3; f++) pm[e * 3 + f] = q[e * 3 + f] + (c[e] * c[f] - (e == f ? cc : 0.0)) * im;
    pi[0] = pm[4] * pm[8] - pm[5] * pm[7];
    pi[1] = pm[2] * pm[7] - pm[1] * pm[8];
    pi[2] = pm[1] * pm[5] - pm[2] * pm[4];
    const double det = pm[0] * pi[0] + pm[3] * pi[1] + pm[6] * pi[2];
    /* P is symmetric positive definite unless M is singular (to rounding) */
    if (!(det > 1e-300) || !(pm[0] > 0.0)) return -1;
    const double id = 1.0 / det;
    pi[3] = pm[5] * pm[6] - pm[3] * pm[8];
    pi[4] = pm[0] * pm[8] - pm[2] * pm[6];
    pi[5] = pm[2] * pm[3] - pm[0] * pm[5];
    pi[6] = pm[3] * pm[7] - pm[4] * pm[6];
    pi[7] = pm[1] * pm[6] - pm[0] * pm[7];
    pi[8] = pm[0] * pm[4] - pm[1] * pm[3];
    for (int e = 0; e < 9; e++) pi[e] *= id;
    double sp[9];  /* S(c) P^-1: row e is c x (column f of P^-1) ... computed entrywise */
    const double sc[9] = {0.0, -c[2], c[1], c[2], 0.0, -c[0], -c[1], c[0], 0.0};
    for (int e = 0; e < 3; e++)
        for (int f = 0; f < 3; f++)
            sp[e * 3 + f] = sc[e * 3 + 0] * pi[0 * 3 + f] + sc[e * 3 + 1] * pi[1 * 3 + f] + sc[e * 3 + 2] * pi[2 * 3 + f];
    for (int e = 0; e < 3; e++)
        for (int f = 0; f < 3; f++) {
            /* S(c) P^-1 S(c): (sp S(c))[e][f]; P^-1 S(c) = -(S(c) P^-1)^T since both symmetric/skew */
            const double sps = sp[e * 3 + 0] * sc[0 * 3 + f] + sp[e * 3 + 1] * sc[1 * 3 + f] + sp[e * 3 + 2] * sc[2 * 3 + f];
            minv[e * 6 + f] = (e == f ? im : 0.0) - sps * im * im;
            minv[e * 6 + 3 + f] = sp[e * 3 + f] * im;
            minv[(3 + e) * 6 + f] = sp[f * 3 + e] * im;  /* -P^-1 S(c) / m = (S(c) P^-1)^T / m */
            minv[(3 + e) * 6 + 3 + f] = pi[e * 3 + f];
        }
    for (int t = 0; t < na; t++) {
        const double *r = s->grasp + 3 * arms[t];
        const double mi = s->w[6 * arms[t]], ji = s->w[6 * arms[t] + 3];
        double *g = gw + 36 * t;
        for (int col = 0; col < 6; col++) {
            const double bot[3] = {minv[18 + col], minv[24 + col], minv[30 + col]};
            double rxb[3];
            cross(r, bot, rxb);
            for (int e = 0; e < 3; e++) {
                g[e * 6 + col] = mi * (minv[e * 6 + col] - rxb[e]);
                g[(3 + e) * 6 + col] = ji * bot[e];
            }
        }
    }
    return 0;
}

/* G v for a stacked wrench v (6k): (sum f_i, sum r_i x f_i + t_i). */
static void grasp_times(const Kernel *s, const double *v, double *out) {
    for (int e = 0; e < 6; e++) out[e] = 0.0;
    for (int i = 0; i < s->k; i++) {
        const double *f = v + 6 * i;
        double rxf[3];
        cross(s->grasp + 3 * i, f, rxf);
        for (int e = 0; e < 3; e++) {
            out[e] += f[e];
            out[3 + e] += rxf[e] + f[3 + e];
        }
    }
}


/* ---- input ------------------------------------------------------------------ */

/* Clear an Exception (the numpy path meets it again and decides); 0 if it was one.
 * KeyboardInterrupt, SystemExit and the like stay set: -1. */
static int clear_exception(void) {
    if (!PyErr_ExceptionMatches(PyExc_Exception)) return -1;
    PyErr_Clear();
    return 0;
}

/* 0 when every entry is finite (x * 0 is then 0 exactly, else NaN), -1 otherwise. */
static inline int nonfinite(const double *v, npy_intp n) {
    double acc = 0.0;
    for (npy_intp t = 0; t < n; t++) acc += v[t] * 0.0;
    return acc == 0.0 ? 0 : -1;
}

/* A float64 C-contiguous array of o, or NULL (no error set; an interrupt stays set). */
static PyArrayObject *as_doubles(PyObject *o) {
    if (PyArray_CheckExact(o)) {  /* the common case, without PyArray_FromAny's machinery */
        PyArrayObject *arr = (PyArrayObject *)o;
        if (PyArray_TYPE(arr) == NPY_DOUBLE && PyArray_ISCARRAY_RO(arr) && PyArray_ISNOTSWAPPED(arr)) {
            Py_INCREF(o);
            return arr;
        }
    }
    PyArrayObject *a = (PyArrayObject *)PyArray_FROMANY(o, NPY_DOUBLE, 0, 0, NPY_ARRAY_IN_ARRAY);
    if (a == NULL) clear_exception();
    return a;
}

/* Whether a has exactly the shape (d0) or (d0, d1) (d1 < 0: one dimension). */
static inline int has_shape(PyArrayObject *a, npy_intp d0, npy_intp d1) {
    if (d1 < 0) return PyArray_NDIM(a) == 1 && PyArray_DIM(a, 0) == d0;
    return PyArray_NDIM(a) == 2 && PyArray_DIM(a, 0) == d0 && PyArray_DIM(a, 1) == d1;
}

/* Copy o, finite and of shape (d0[, d1]), into dst; -1 when it is not. */
static int copy_in(PyObject *o, double *dst, npy_intp d0, npy_intp d1) {
    PyArrayObject *a = as_doubles(o);
    if (a == NULL) return -1;
    const npy_intp n = PyArray_SIZE(a);
    int bad = !has_shape(a, d0, d1);
    if (!bad) {
        memcpy(dst, PyArray_DATA(a), n * sizeof(double));
        bad = nonfinite(dst, n);
    }
    Py_DECREF(a);
    return bad ? -1 : 0;
}

static void drop_tick_refs(Kernel *s) {
    for (int i = 0; i < s->k; i++) {
        if (s->jac[i] == NULL && s->bias[i] == NULL) continue;
        Py_CLEAR(s->jac[i]);
        Py_CLEAR(s->bias[i]);
        s->nj[i] = -1;
        Py_INCREF(Py_None);
        PyList_SetItem(s->tick_jac, i, Py_None);
        Py_INCREF(Py_None);
        PyList_SetItem(s->tick_bias, i, Py_None);
    }
}

/* Arm i's Jacobian (6 x n, n = n_joints[i] when known) and bias (n), finite, as float64
 * C arrays: kept for the tick and put into the Tick's lists. -1: let numpy decide. */
static int take_arm(Kernel *s, int i, PyObject *j, PyObject *b) {
    if (j == Py_None && b == Py_None) return 0;
    if (!PyArray_Check(j) || !PyArray_Check(b) || PyArray_NDIM((PyArrayObject *)j) != 2
        || PyArray_DIM((PyArrayObject *)j, 0) != 6) return -1;
    const npy_intp n = PyArray_DIM((PyArrayObject *)j, 1);
    if (s->n_joints[i] >= 0 && n != s->n_joints[i]) return -1;
    PyArrayObject *ja = as_doubles(j);
    if (ja == NULL) return -1;
    PyArrayObject *ba = as_doubles(b);
    if (ba == NULL || !has_shape(ba, n, -1) || nonfinite(PyArray_DATA(ja), 6 * n) || nonfinite(PyArray_DATA(ba), n)) {
        Py_DECREF(ja);
        Py_XDECREF(ba);
        return -1;
    }
    s->jac[i] = (PyObject *)ja;
    s->bias[i] = (PyObject *)ba;
    s->nj[i] = (int)n;
    Py_INCREF(ja);
    PyList_SetItem(s->tick_jac, i, (PyObject *)ja);
    Py_INCREF(ba);
    PyList_SetItem(s->tick_bias, i, (PyObject *)ba);
    return 0;
}

/* The per-arm Jacobians and biases: None, or k items each. -1: let numpy decide. */
static int take_robot(Kernel *s, PyObject *jacs, PyObject *biases) {
    if (jacs == Py_None && biases == Py_None) return 0;
    if (jacs == Py_None || biases == Py_None) return -1;
    PyObject *jf = PySequence_Fast(jacs, ""), *bf = jf ? PySequence_Fast(biases, "") : NULL;
    int bad = bf == NULL || PySequence_Fast_GET_SIZE(jf) != s->k || PySequence_Fast_GET_SIZE(bf) != s->k;
    for (int i = 0; i < s->k && !bad; i++)
        bad = take_arm(s, i, PySequence_Fast_GET_ITEM(jf, i), PySequence_Fast_GET_ITEM(bf, i));
    Py_XDECREF(jf);
    Py_XDECREF(bf);
    if (PyErr_Occurred()) clear_exception();
    return bad ? -1 : 0;
}

/* Alpha given to this tick: a scalar or p finite numbers in [0, 1], into a_fixed. */
static int take_alpha(Kernel *s, PyObject *o) {
    PyArrayObject *a = as_doubles(o);
    if (a == NULL) return -1;
    const npy_intp na = PyArray_SIZE(a);
    const double *ad = PyArray_DATA(a);
    int bad = PyArray_NDIM(a) > 1 || (na != 1 && na != s->p);
    for (int t = 0; t < s->p && !bad; t++) {
        const double v = ad[na == 1 ? 0 : t];
        bad = !(v >= 0.0 && v <= 1.0);  /* NaN too */
        s->a_fixed[t] = v;
    }
    Py_DECREF(a);
    return bad ? -1 : 0;
}

/* An (n, cols) float64 array of any strides (cols 0: an (n,) vector) into dst, None as
 * zeros; -1 when it is anything else or has a non-finite entry. */
static int read_rows(PyObject *o, int n, int cols, double *dst) {
    const int width = cols ? cols : 1;
    if (o == Py_None) {
        memset(dst, 0, (size_t)n * width * sizeof(double));
        return 0;
    }
    if (!PyArray_Check(o)) return -1;
    PyArrayObject *a = (PyArrayObject *)o;
    if (!has_shape(a, n, cols ? cols : -1) || PyArray_TYPE(a) != NPY_DOUBLE || !PyArray_ISNOTSWAPPED(a)
        || !PyArray_ISALIGNED(a))
        return -1;
    const char *base = PyArray_BYTES(a);
    const npy_intp s0 = PyArray_STRIDE(a, 0), s1 = cols ? PyArray_STRIDE(a, 1) : 0;
    for (int r = 0; r < n; r++)
        for (int c = 0; c < width; c++) dst[r * width + c] = *(const double *)(base + r * s0 + c * s1);
    return nonfinite(dst, (npy_intp)n * width);
}

/* Every limit's compute_rows(tick), read into wco, uco, cco. 0; -1: let numpy decide (an
 * Exception, or rows not of the form LimitRows(wrench, internal, offset) promises). */
/* Limit l's joint_rows from the arm's Jacobian and bias (finite: take_arm checked) as its compute_rows gives
 * them: wrench J_i^T[j], no internal part, offset b_i[j]. 0 when the arm has no Jacobian this tick or a
 * joint is out of range: compute_rows then answers (or raises, and the tick goes the numpy way). */
static int joint_rows(Kernel *s, int l, int r0) {
    const int arm = s->row_arm[r0], n = s->limit_len[l], nj = s->nj[arm];
    if (s->jac[arm] == NULL) return 0;
    for (int r = 0; r < n; r++)
        if (s->row_joint[r0 + r] >= nj) return 0;
    const double *J = PyArray_DATA((PyArrayObject *)s->jac[arm]), *b = PyArray_DATA((PyArrayObject *)s->bias[arm]);
    for (int r = 0; r < n; r++) {
        const int j = s->row_joint[r0 + r];
        double *w = s->wco + 6 * (r0 + r);
        for (int c = 0; c < 6; c++) w[c] = J[c * nj + j];
        memset(s->uco + 6 * (r0 + r), 0, 6 * sizeof(double));
        s->cco[r0 + r] = b[j];
    }
    return 1;
}

static int take_rows(Kernel *s) {
    int r0 = 0;
    for (int l = 0; l < s->n_limits; l++) {
        const int n = s->limit_len[l];
        if (s->limit_read[l]) {  /* constant rows, read on an earlier tick */
            r0 += n;
            continue;
        }
        if (s->limit_obj && s->limit_obj[l]) {  /* rows fixed to the object: wrench = A blockdiag(R^T, R^T) */
            const int arm = s->row_arm[r0];
            const double *fe = s->fext + 6 * arm, *R = s->rot;
            for (int r = 0; r < n; r++) {
                const double *a = s->limit_obj[l] + 6 * r;
                double *w = s->wco + 6 * (r0 + r), c = 0.0;
                for (int j = 0; j < 3; j++) {
                    w[j] = a[0] * R[3 * j] + a[1] * R[3 * j + 1] + a[2] * R[3 * j + 2];
                    w[3 + j] = a[3] * R[3 * j] + a[4] * R[3 * j + 1] + a[5] * R[3 * j + 2];
                }
                for (int j = 0; j < 6; j++) c += w[j] * fe[j];
                s->cco[r0 + r] = c;
                memset(s->uco + 6 * (r0 + r), 0, 6 * sizeof(double));
            }
            r0 += n;
            continue;
        }
        if (s->limit_jrows[l] && joint_rows(s, l, r0)) {
            r0 += n;
            continue;
        }
        PyObject *res = PyObject_CallOneArg(PyTuple_GET_ITEM(s->limit_fns, l), s->tick);
        if (res == NULL) {
            clear_exception();
            return -1;
        }
        int bad = !PyObject_TypeCheck(res, (PyTypeObject *)s->rows_type) || PyTuple_GET_SIZE(res) != 3
            || (!s->limit_internal[l] && PyTuple_GET_ITEM(res, 1) != Py_None)
            || read_rows(PyTuple_GET_ITEM(res, 0), n, 6, s->wco + 6 * r0)
            || read_rows(PyTuple_GET_ITEM(res, 1), n, 6, s->uco + 6 * r0)
            || read_rows(PyTuple_GET_ITEM(res, 2), n, 0, s->cco + r0);
        Py_DECREF(res);
        if (bad) return -1;
        s->limit_read[l] = s->limit_const[l];
        r0 += n;
    }
    return 0;
}

/* ---- the tick ------------------------------------------------------------- */

/* B (6k x p) and w_comp: N(alpha) = B alpha (coopload/core/compensation.py). */
static int build_compensation(Kernel *s) {
    const int k = s->k, n6 = s->n6, p = s->p;
    memset(s->B, 0, (size_t)n6 * p * sizeof(double));
    memset(s->wcomp, 0, sizeof s->wcomp);
    for (int d = 0; d < k; d++) {
        const int ns = s->set_len[d];
        const double *fe = s->fext + 6 * d;
        int hit = 0;
        for (int t = 0; t < 6; t++) hit |= fe[t] != 0.0;
        if (!ns || !hit) continue;
        double wd[6];  /* G_d F_d^ext */
        cross(s->grasp + 3 * d, fe, wd + 3);
        for (int e = 0; e < 3; e++) {
            wd[e] = fe[e];
            wd[3 + e] += fe[3 + e];
        }
        for (int e = 0; e < 6; e++) s->wcomp[e] += wd[e];
        double u[36];  /* 6 x p */
        if (s->per_axis) {
            for (int b = 0; b < 6; b++) {
                double proj = 0.0;
                for (int l = 0; l < 6; l++) proj += s->r6[l * 6 + b] * wd[l];
                for (int a = 0; a < 6; a++) u[a * 6 + b] = s->r6[a * 6 + b] * proj;
            }
        } else {
            for (int a = 0; a < 6; a++) u[a] = wd[a];
        }
        const int *arms = s->set_arms + d * k;
        if (ns == 1) {  /* G_c^-1 = 2 I - G_c = [[I, 0], [-S(r_c), I]] */
            const int cc = arms[0];
            for (int col = 0; col < p; col++) {
                const double uf[3] = {u[col], u[p + col], u[2 * p + col]};
                double rxu[3];
                cross(s->grasp + 3 * cc, uf, rxu);
                for (int e = 0; e < 3; e++) {
                    s->B[(6 * cc + e) * p + col] -= uf[e];
                    s->B[(6 * cc + 3 + e) * p + col] -= u[(3 + e) * p + col] - rxu[e];
                }
            }
            continue;
        }
        if (weighted_inverse(s, arms, ns, s->Ms, s->GWs)) return -1;
        for (int q = 0; q < ns; q++)
            for (int a = 0; a < 6; a++) {
                const double *row = s->GWs + 6 * (6 * q + a);
                for (int col = 0; col < p; col++) {
                    double v = 0.0;
                    for (int l = 0; l < 6; l++) v += row[l] * u[l * p + col];
                    s->B[(6 * arms[q] + a) * p + col] -= v;
                }
            }
    }
    return 0;
}


/* ---- the exact finish (coopload/core/solvers/crossover.py's certify, at its first threshold) ---- */

#define CERT_TOL 1e-9      /* crossover.LADDER[0]: a row this close to its bound is in W */
#define PRIMAL_TOL 1e-11   /* crossover.PRIMAL_TOL */
#define DUAL_TOL 1e-9      /* crossover.DUAL_TOL */
#define VALUE_TOL 1e-11    /* crossover.VALUE_TOL */

/* In-place Cholesky (lower, row-major) of a w x w symmetric matrix; 0 when it is not safely
 * positive definite (a dependent row set). */
static int cholesky(double *a, int w) {
    double dmax = 0.0;
    for (int i = 0; i < w; i++) dmax = fmax(dmax, a[i * w + i]);
    for (int j = 0; j < w; j++) {
        double d = a[j * w + j];
        for (int t = 0; t < j; t++) d -= a[j * w + t] * a[j * w + t];
        if (!(d > 1e-12 * dmax)) return 0;
        d = sqrt(d);
        a[j * w + j] = d;
        for (int i = j + 1; i < w; i++) {
            double v = a[i * w + j];
            for (int t = 0; t < j; t++) v -= a[i * w + t] * a[j * w + t];
            a[i * w + j] = v / d;
        }
    }
    return 1;
}

static void lower_solve(const double *l, int w, double *b) {  /* L z = b */
    for (int i = 0; i < w; i++) {
        double v = b[i];
        for (int t = 0; t < i; t++) v -= l[i * w + t] * b[t];
        b[i] = v / l[i * w + i];
    }
}

static void upper_solve(const double *l, int w, double *b) {  /* L^T z = b */
    for (int i = w - 1; i >= 0; i--) {
        double v = b[i];
        for (int t = i + 1; t < w; t++) v -= l[t * w + i] * b[t];
        b[i] = v / l[i * w + i];
    }
}

static inline double dot(const double *a, const double *b, int n) {
    double v = 0.0;
    for (int t = 0; t < n; t++) v += a[t] * b[t];
    return v;
}

/* |f - E mu| with E's columns the w rows (n each, row-major). */
static double residual_norm(const double *rows, int w, int n, const double *f, const double *mu) {
    double r2 = 0.0;
    for (int t = 0; t < n; t++) {
        double v = f[t];
        for (int a = 0; a < w; a++) v -= rows[a * n + t] * mu[a];
        r2 += v * v;
    }
    return sqrt(r2);
}

/* Lawson-Hanson NNLS: mu >= 0 (w) minimising |E mu - f|, E's columns the w rows of rw_rows (n
 * each). Returns the residual norm (-1: a singular subproblem after a step).
 * work: w * w + 2 w + n doubles; pas: 2 w ints. */
static double nnls(const double *rows, int w, int n, const double *f, double *mu, double *work, int *pas) {
    double *g = work, *z = g + w * w, *res = z + w;
    int *idx = pas + w;
    for (int a = 0; a < w; a++) { mu[a] = 0.0; pas[a] = 0; }
    double fs = 0.0;
    for (int t = 0; t < n; t++) fs = fmax(fs, fabs(f[t]));
    for (int outer = 0; outer <= 3 * w; outer++) {
        for (int t = 0; t < n; t++) {
            double v = f[t];
            for (int a = 0; a < w; a++) if (mu[a] != 0.0) v -= rows[a * n + t] * mu[a];
            res[t] = v;
        }
        int j = -1;
        double best = 1e-13 * fmax(fs, 1.0);
        for (int a = 0; a < w; a++) {
            if (pas[a]) continue;
            const double v = dot(rows + (size_t)a * n, res, n);
            if (v > best) { best = v; j = a; }
        }
        if (j < 0) break;
        pas[j] = 1;
        for (int inner = 0; inner <= 3 * w; inner++) {
            int np = 0;
            for (int a = 0; a < w; a++) if (pas[a]) idx[np++] = a;
            for (int p = 0; p < np; p++) {
                for (int q = 0; q < np; q++) g[p * np + q] = dot(rows + (size_t)idx[p] * n, rows + (size_t)idx[q] * n, n);
                z[p] = dot(rows + (size_t)idx[p] * n, f, n);
            }
            if (!cholesky(g, np)) {  /* j is (numerically) in the span already: converged */
                pas[j] = 0;
                if (mu[j] != 0.0) return -1.0;
                goto converged;
            }
            lower_solve(g, np, z);
            upper_solve(g, np, z);
            int positive = 1;
            for (int p = 0; p < np; p++) if (!(z[p] > 0.0)) positive = 0;
            if (positive) {
                for (int p = 0; p < np; p++) mu[idx[p]] = z[p];
                break;
            }
            double step = 1.0;
            for (int p = 0; p < np; p++) {
                const double m0 = mu[idx[p]];
                if (!(z[p] > 0.0) && m0 - z[p] > 0.0) step = fmin(step, m0 / (m0 - z[p]));
            }
            for (int p = 0; p < np; p++) {
                const int a = idx[p];
                mu[a] += step * (z[p] - mu[a]);
                if (mu[a] <= 1e-15) { mu[a] = 0.0; pas[a] = 0; }
            }
        }
    }
converged:;
    return residual_norm(rows, w, n, f, mu);
}

/* A greedy independent subset of the w vectors v (n each): their indices in sel (k of them) and
 * the Cholesky factor of their Gram matrix in l (k x k, row-major, lower). A vector closer than
 * 1e-6 rad to the span of those kept before is dropped (a dependent row of a degenerate W).
 * l: w * w doubles; row: w doubles. Returns k. */
static int independent(const double *v, int w, int n, int *sel, double *l, double *row) {
    int k = 0;
    for (int a = 0; a < w; a++) {
        const double *va = v + (size_t)a * n;
        const double nn = dot(va, va, n);
        if (!(nn > 0.0)) continue;
        double d = nn;
        for (int j = 0; j < k; j++) {
            double val = dot(va, v + (size_t)sel[j] * n, n);
            for (int t = 0; t < j; t++) val -= row[t] * l[j * w + t];
            row[j] = val / l[j * w + j];
            d -= row[j] * row[j];
        }
        if (!(d > 1e-12 * nn)) continue;
        for (int j = 0; j < k; j++) l[k * w + j] = row[j];
        l[k * w + k] = sqrt(d);
        sel[k++] = a;
    }
    for (int i = 0; i < k; i++)  /* compact to stride k (destinations never pass their sources) */
        for (int j = 0; j <= i; j++) l[i * k + j] = l[i * w + j];
    return k;
}

/* The multipliers mu >= 0 (w) with E mu = f (E's columns the w rows), residual as nnls returns:
 * when the rows are independent and their least-squares multipliers are all >= 0 (the common,
 * non-degenerate case) by one Cholesky, else by nnls. work: as nnls and independent. */
static double multipliers(const double *rows, int w, int n, const double *f, double *mu, double *work, int *iwork,
                          int *sel) {
    double *l = work, *row = l + (size_t)w * w;
    if (independent(rows, w, n, sel, l, row) == w) {
        for (int a = 0; a < w; a++) mu[a] = dot(rows + (size_t)a * n, f, n);
        lower_solve(l, w, mu);
        upper_solve(l, w, mu);
        int positive = 1;
        for (int a = 0; a < w; a++) if (mu[a] < 0.0) positive = 0;
        if (positive) {
            return residual_norm(rows, w, n, f, mu);
        }
    }
    return nnls(rows, w, n, f, mu, work, iwork);
}

/* The point nearest x on {R_W z = r_W}, by the least-norm step onto an independent subset of
 * W (the rest must then hold: the caller checks). work: w * w + 2 w doubles; sel: w ints. */
static void onto_rows(const double *rows, const double *rw, int w, int n, const double *x, double *out,
                      double *work, int *sel) {
    memcpy(out, x, n * sizeof(double));
    if (!w) return;
    double *l = work, *u = l + (size_t)w * w, *row = u + w;
    const int k = independent(rows, w, n, sel, l, row);
    for (int j = 0; j < k; j++) u[j] = rw[sel[j]] - dot(rows + (size_t)sel[j] * n, x, n);
    lower_solve(l, k, u);
    upper_solve(l, k, u);
    for (int j = 0; j < k; j++)
        for (int t = 0; t < n; t++) out[t] += rows[(size_t)sel[j] * n + t] * u[j];
}

/* Every row met by z, and the rows that carry a multiplier tight (complementarity). */
static int kkt_met(const double *A, const double *h, const double *lb, const double *ub, int n, int m,
                   const double *z, const double *rows, const double *rw, const double *mu, int w, double value) {
    for (int t = 0; t < n; t++) if (!isfinite(z[t])) return 0;
    for (int i = 0; i < m; i++) if (dot(A + (size_t)i * n, z, n) - h[i] > PRIMAL_TOL) return 0;
    for (int t = 0; t < n; t++)
        if (z[t] - ub[t] > PRIMAL_TOL || lb[t] - z[t] > PRIMAL_TOL) return 0;
    double moved = 0.0;  /* what the rows' misfit can move the objective: sum mu |row - bound| */
    for (int a = 0; a < w; a++) {
        if (!(mu[a] > 0.0)) continue;
        const double miss = fabs(dot(rows + (size_t)a * n, z, n) - rw[a]);
        if (miss > PRIMAL_TOL) return 0;
        moved += mu[a] * miss;
    }
    return moved <= VALUE_TOL * fmax(1.0, fabs(value));
}

static int certify_on(const double *H, const double *q, const double *A, const double *h, const double *lb,
                      const double *ub, int n, int m, double *x, int w, double *work, int *iwork);

/* The working set W at x: the A-rows within CERT_TOL of their bound, then per variable its finite
 * bounds within CERT_TOL (upper, then lower), as indices: i (A-row), m + t (upper), m + n + t. */
static int active_set(const double *A, const double *h, const double *lb, const double *ub, int n, int m,
                      const double *x, int *idx) {
    int w = 0;
    for (int i = 0; i < m; i++) if (h[i] - dot(A + (size_t)i * n, x, n) <= CERT_TOL) idx[w++] = i;
    for (int t = 0; t < n; t++) {
        if (isfinite(ub[t]) && ub[t] - x[t] <= CERT_TOL) idx[w++] = m + t;
        if (isfinite(lb[t]) && x[t] - lb[t] <= CERT_TOL) idx[w++] = m + n + t;
    }
    return w;
}

/* W's rows (w x n) and right-hand sides from its indices, on this tick's A, h, lb, ub. */
static void working_rows(const double *A, const double *h, const double *lb, const double *ub, int n, int m,
                         const int *idx, int w, double *rows, double *rw) {
    for (int a = 0; a < w; a++) {
        double *row = rows + (size_t)a * n;
        const int i = idx[a], upper = i < m + n, t = upper ? i - m : i - m - n;
        if (i < m) {
            memcpy(row, A + (size_t)i * n, n * sizeof(double));
            rw[a] = h[i];
            continue;
        }
        memset(row, 0, n * sizeof(double));
        row[t] = upper ? 1.0 : -1.0;
        rw[a] = upper ? ub[t] : -lb[t];
    }
}

/* The KKT certificate of x for min 1/2 x^T H x + q^T x (H NULL: an LP) subject to A x <= h (m
 * rows) and lb <= x <= ub, as crossover.certify at tol CERT_TOL: 1 with x replaced by the
 * certified point, 0 when not certified here (the Python crossover then decides).
 * work: Kernel.ework (exact()); iwork: Kernel.iwork. */
static int certify_fast(const double *H, const double *q, const double *A, const double *h, const double *lb,
                        const double *ub, int n, int m, double *x, double *work, int *iwork) {
    const int cap = m + 2 * n;
    int *idx = iwork + 3 * cap;
    const int w = active_set(A, h, lb, ub, n, m, x, idx);
    working_rows(A, h, lb, ub, n, m, idx, w, work, work + (size_t)cap * n);
    return certify_on(H, q, A, h, lb, ub, n, m, x, w, work, iwork);
}

/* certify_fast's certificate on a given working set: its w rows and right-hand sides at the start
 * of work (as working_rows writes them); x the point to start from (an LP's is moved onto W). */
static int certify_on(const double *H, const double *q, const double *A, const double *h, const double *lb,
                      const double *ub, int n, int m, double *x, int w, double *work, int *iwork) {
    const int cap = m + 2 * n;
    int *sel = iwork + 2 * cap;
    double *rows = work, *rw = rows + (size_t)cap * n, *mu = rw + cap, *x2 = mu + cap, *grad = x2 + n;
    double *scratch = grad + n;
    double qs = 1.0;
    for (int t = 0; t < n; t++) qs = fmax(qs, fabs(q[t]));
    if (H == NULL) {  /* the multipliers first: the LP's gradient is q wherever x is */
        for (int t = 0; t < n; t++) grad[t] = -q[t];
        const double res = w ? multipliers(rows, w, n, grad, mu, scratch, iwork, sel) : sqrt(dot(q, q, n));
        if (res < 0.0 || res > DUAL_TOL * qs) return 0;
        if (kkt_met(A, h, lb, ub, n, m, x, rows, rw, mu, w, dot(q, x, n))) return 1;  /* x as it is */
        onto_rows(rows, rw, w, n, x, x2, scratch, sel);
        if (!kkt_met(A, h, lb, ub, n, m, x2, rows, rw, mu, w, dot(q, x2, n))) {
            int ws = 0;  /* only the rows carrying a multiplier */
            for (int a = 0; a < w; a++)
                if (mu[a] > 0.0) {
                    memmove(rows + (size_t)ws * n, rows + (size_t)a * n, n * sizeof(double));
                    rw[ws] = rw[a];
                    mu[ws++] = mu[a];
                }
            onto_rows(rows, rw, ws, n, x, x2, scratch, sel);
            if (!kkt_met(A, h, lb, ub, n, m, x2, rows, rw, mu, ws, dot(q, x2, n))) return 0;
        }
        memcpy(x, x2, n * sizeof(double));
        return 1;
    }
    {  /* the minimiser on W: x2 = -H^-1 (q + R_W^T mu), mu from the Schur complement on an
        * independent subset of W (L H L^T = H; v_a = L^-1 row a) */
        double *l = scratch, *u = l + (size_t)n * n, *v = u + n, *ls = v + (size_t)n * w, *row = ls + (size_t)w * w;
        memcpy(l, H, (size_t)n * n * sizeof(double));
        if (!cholesky(l, n)) return 0;
        memcpy(u, q, n * sizeof(double));
        lower_solve(l, n, u);
        for (int a = 0; a < w; a++) {
            memcpy(v + (size_t)a * n, rows + (size_t)a * n, n * sizeof(double));
            lower_solve(l, n, v + (size_t)a * n);
        }
        const int k = independent(v, w, n, sel, ls, row);
        for (int j = 0; j < k; j++) mu[j] = -(rw[sel[j]] + dot(v + (size_t)sel[j] * n, u, n));
        lower_solve(ls, k, mu);
        upper_solve(ls, k, mu);
        for (int t = 0; t < n; t++) {
            double val = u[t];
            for (int j = 0; j < k; j++) val += v[(size_t)sel[j] * n + t] * mu[j];
            x2[t] = val;
        }
        upper_solve(l, n, x2);
        for (int t = 0; t < n; t++) x2[t] = -x2[t];
    }
    double gs = qs;
    for (int i = 0; i < n; i++) {
        grad[i] = -(q[i] + dot(H + (size_t)i * n, x2, n));
        gs = fmax(gs, fabs(grad[i]));
    }
    const double res = w ? multipliers(rows, w, n, grad, mu, scratch, iwork, sel) : sqrt(dot(grad, grad, n));
    if (res < 0.0 || res > DUAL_TOL * gs) return 0;
    double value = dot(q, x2, n);  /* the objective 1/2 x^T H x + q^T x */
    for (int i = 0; i < n; i++) value += 0.5 * x2[i] * dot(H + (size_t)i * n, x2, n);
    if (!kkt_met(A, h, lb, ub, n, m, x2, rows, rw, mu, w, value)) return 0;
    memcpy(x, x2, n * sizeof(double));
    return 1;
}

/* (I - G^W G) v for a stacked wrench v (6k): the internal part of v, world axes. */
static void internal_part(const Kernel *s, const double *v, double *out) {
    double gv[6];
    grasp_times(s, v, gv);
    for (int r = 0; r < s->n6; r++) {
        double x = v[r];
        for (int t = 0; t < 6; t++) x -= s->GW[r * 6 + t] * gv[t];
        out[r] = x;
    }
}

static int stage2_rows(Kernel *s, double back_off) {
    /* h2 = h1 - A1[:, ny:] a, a = max(a_star - back_off, 0); A2 = A1[:, :ny] */
    const int m = s->m, ny = s->ny, nc = s->ncols;
    const double *A1 = PyArray_DATA(s->A1), *h1 = PyArray_DATA(s->h1);
    double *A2 = PyArray_DATA(s->A2), *h2 = PyArray_DATA(s->h2);
    double a[6];
    const int na = nc - ny;
    for (int t = 0; t < na; t++) a[t] = s->have_astar ? fmax(s->a_star[t] - back_off, 0.0) : 0.0;
    for (int r = 0; r < m; r++) {
        const double *row = A1 + (size_t)r * nc;
        memcpy(A2 + (size_t)r * ny, row, ny * sizeof(double));
        double v = h1[r];
        if (s->have_astar) {
            for (int t = 0; t < na; t++) v -= row[ny + t] * a[t];
            v += STAGE2_ROOM;
        }
        h2[r] = v;
    }
    return 2;
}

/* Steps return their next code (0, 1, 2), -1 (hand over to the numpy path) or ERROR
 * (a Python exception is set). */
#define ERROR (-2)

static PyObject *new_vector(npy_intp n, double **data);

/* A stage's answer x (n) that certify_fast did not settle, through the Python crossover
 * (Kernel.exact's finisher(stage, x or None) -> (x, certified) or None); have_x 0: the exact
 * method alone. 1: x replaced (s->approx set when not certified); 0: no answer; ERROR. */
static int python_finish(Kernel *s, int stage, double *x, int n, int have_x) {
    if (s->finisher == NULL) return 0;
    PyObject *arg = Py_None;
    if (have_x) {
        double *d;
        if ((arg = new_vector(n, &d)) == NULL) return ERROR;
        memcpy(d, x, n * sizeof(double));
    } else {
        Py_INCREF(arg);
    }
    PyObject *st = PyLong_FromLong(stage);
    PyObject *out = NULL;
    if (st != NULL) {
        PyObject *args[2] = {st, arg};
        out = PyObject_Vectorcall(s->finisher, args, 2, NULL);
    }
    Py_XDECREF(st);
    Py_DECREF(arg);
    if (out == NULL) return clear_exception() ? ERROR : 0;
    int got = 0;
    if (PyTuple_Check(out) && PyTuple_GET_SIZE(out) == 2) {
        const int cert = PyObject_IsTrue(PyTuple_GET_ITEM(out, 1));
        if (cert >= 0 && copy_in(PyTuple_GET_ITEM(out, 0), x, n, -1) == 0) {
            got = 1;
            if (!cert) s->approx = 1;
        }
    }
    Py_DECREF(out);
    if (PyErr_Occurred()) return clear_exception() ? ERROR : 0;
    return got;
}

/* certify_fast, else the Python crossover, on stage `stage`'s answer x (n): 1 x exact or
 * the best known (s->approx then), 0 no answer, ERROR. */
static void keep_active(Kernel *s, int stage, const double *A, const double *h, const double *lb,
                        const double *ub, int n, int m, const double *x);

static int exact_finish(Kernel *s, int stage, const double *H, PyObject *q, const double *A, const double *h,
                        const double *lb, const double *ub, int n, int m, double *x) {
    if (!s->exact_ready) return 1;
    if (certify_fast(H, PyArray_DATA((PyArrayObject *)q), A, h, lb, ub, n, m, x, s->ework, s->iwork)) {
        keep_active(s, stage, A, h, lb, ub, n, m, x);
        return 1;
    }
    const int approx = s->approx;
    s->approx = 0;
    const int got = python_finish(s, stage, x, n, 1);
    if (got == 1 && !s->approx) keep_active(s, stage, A, h, lb, ub, n, m, x);
    else s->warm_n[stage] = -1;
    s->approx |= approx;
    return got;
}

/* ---- warm answers: a stage answered on the previous tick's certified working set ----------
 *
 * Each stage's certified answer leaves its working set (the rows and bounds within CERT_TOL)
 * and the answer; the next tick first runs the certificate (certify_on) on that working set with
 * its own rows, from the kept answer: certified, the stage needs no backend call; otherwise the
 * backend solves it as before. A wrong guess costs one small certificate, never a wrong answer. */
static void keep_active(Kernel *s, int stage, const double *A, const double *h, const double *lb,
                        const double *ub, int n, int m, const double *x) {
    s->warm_w[stage] = active_set(A, h, lb, ub, n, m, x, s->warm_idx + (size_t)stage * s->warm_cap);
    s->warm_n[stage] = n;
    memcpy(s->warm_x + (size_t)stage * s->warm_nmax, x, n * sizeof(double));
}

/* Stage `stage` answered into x (n) on its kept working set: 1 certified (and kept again), 0 not
 * (x then holds the kept answer: the backend's overwrites it). */
static int warm_answer(Kernel *s, int stage, const double *H, PyObject *q, const double *A, const double *h,
                       const double *lb, const double *ub, int n, int m, double *x) {
    if (!s->exact_ready || s->warm_n[stage] != n) return 0;
    const int w = s->warm_w[stage];
    working_rows(A, h, lb, ub, n, m, s->warm_idx + (size_t)stage * s->warm_cap, w, s->ework,
                 s->ework + (size_t)(m + 2 * n) * n);
    memcpy(x, s->warm_x + (size_t)stage * s->warm_nmax, n * sizeof(double));
    if (!certify_on(H, PyArray_DATA((PyArrayObject *)q), A, h, lb, ub, n, m, x, w, s->ework, s->iwork)) return 0;
    keep_active(s, stage, A, h, lb, ub, n, m, x);
    return 1;
}

/* ---- the least-violation diagnosis of an infeasible tick (allocator/diagnose.py) ----------
 *
 * diagnose.py's warm start, in C: stage 1 (min sum s, A x - s <= h, s >= 0, lb <= x <= ub) at
 * the vertex the Diagnosis's remembered classes name (_stage1_on), stage 2 (the x nearest the
 * nominal share, 1/2 x^T H x + lin^T x, within the budget sum s <= s* (1 + tol) + tol) on its
 * remembered working set (_on_working_set), each kept only when it meets _kkt_ok's conditions
 * at EXACT_TOL. Anything else (no memory yet, a changed working set) goes to the numpy path,
 * whose Diagnosis then remembers the new working sets for the next tick. */
#define DIAGNOSE 4
#define DIAG_BIG 1e20          /* allocator.solvers.base.BIG */
#define EXACT_TOL 1e-11        /* diagnose.EXACT_TOL */
#define SLACK_TOL 1e-9         /* diagnose.STAGE2_SLACK_TOL */
#define FEASIBILITY_TOL 1e-7   /* diagnose.FEASIBILITY_TOL */
enum { SLACK_ROW, TIGHT_ROW, VIOLATED_ROW, NEITHER_ROW };  /* a row's class; stage 2: S, T, V, N */
enum { FREE, AT_LOWER, AT_UPPER };                        /* a variable's bound */

/* The stage's form over z = (x, s) (diagnose._stage1_form / _stage2_form), not formed: H NULL
 * for stage 1 (cost sum s), else stage 2 with the budget row last. */
typedef struct { const double *A, *h, *lb, *ub, *H, *lin; double budget; int n, m; } DiagForm;

static inline double worse(double a, double b) { return b > a || isnan(b) ? b : a; }  /* NaN sticks */

/* How far a constraint value v (lo <= v <= up, multiplier lam) is from meeting its side:
 * diagnose._kkt_ok's feasibility and activity terms (lam past cut holds a side). */
static inline double miss(double v, double lo, double up, double lam, double cut) {
    const double held = lam > cut ? up : lam < -cut ? lo : v;
    return worse(worse(v - up, lo - v), fabs(v - held));
}

static double form_scale(const DiagForm *f) {  /* _kkt_ok's: the finite upper bounds, the rows */
    double sc = 1.0;
    for (int j = 0; j < f->n; j++) {
        const double u = fabs(fmin(f->ub[j], DIAG_BIG));
        if (u < DIAG_BIG) sc = fmax(sc, u);
    }
    for (int i = 0; i < f->m; i++) if (fabs(f->h[i]) < DIAG_BIG) sc = fmax(sc, fabs(f->h[i]));
    if (f->H != NULL) sc = fmax(sc, fabs(f->budget));
    for (int t = 0; t < f->m * f->n; t++) sc = fmax(sc, fabs(f->A[t]));
    return sc;
}

/* diagnose._kkt_ok on form f: z = (x, s), lam = (x's bounds, s's bounds, the rows[, budget]),
 * > 0 at an upper side, < 0 at a lower one. */
static int diag_kkt(const DiagForm *f, const double *z, const double *lam, double rel) {
    const int n = f->n, m = f->m, nl = n + 2 * m + (f->H != NULL);
    const double *x = z, *sl = z + n, *lr = lam + n + m, lb2 = f->H ? lam[nl - 1] : 0.0;
    const double tol = rel * form_scale(f);
    double big = 1.0, worst = 0.0, total = 0.0;
    for (int t = 0; t < nl; t++) big = worse(big, fabs(lam[t]));
    const double cut = tol * big;
    for (int j = 0; j < n; j++) {
        double st = lam[j] + (f->H ? f->lin[j] + dot(f->H + (size_t)j * n, x, n) : 0.0);
        for (int i = 0; i < m; i++) st += f->A[(size_t)i * n + j] * lr[i];
        worst = worse(worst, fabs(st) / big);
        worst = worse(worst, miss(x[j], fmax(f->lb[j], -DIAG_BIG), fmin(f->ub[j], DIAG_BIG), lam[j], cut));
    }
    for (int i = 0; i < m; i++) {
        const double st = (f->H ? lb2 : 1.0) + lam[n + i] - lr[i];
        worst = worse(worst, fabs(st) / big);
        worst = worse(worst, miss(sl[i], 0.0, DIAG_BIG, lam[n + i], cut));
        worst = worse(worst, miss(dot(f->A + (size_t)i * n, x, n) - sl[i], -DIAG_BIG, f->h[i], lr[i], cut));
        total += sl[i];
    }
    if (f->H) worst = worse(worst, miss(total, -DIAG_BIG, f->budget, lb2, cut));
    return worst <= tol;  /* false on NaN */
}

/* a y = b (w x w, row-major; both overwritten, y in b) by Gaussian elimination with partial
 * pivoting; 0 on a zero or non-finite pivot (a singular guess: it fails). */
static int gauss(double *a, int w, double *b) {
    for (int c = 0; c < w; c++) {
        int piv = c;
        for (int r = c + 1; r < w; r++) if (fabs(a[r * w + c]) > fabs(a[piv * w + c])) piv = r;
        const double p = a[piv * w + c];
        if (!(p != 0.0 && isfinite(p))) return 0;
        if (piv != c) {
            for (int t = 0; t < w; t++) { const double v = a[c * w + t]; a[c * w + t] = a[piv * w + t]; a[piv * w + t] = v; }
            const double v = b[c]; b[c] = b[piv]; b[piv] = v;
        }
        for (int r = c + 1; r < w; r++) {
            const double l = a[r * w + c] / p;
            if (l == 0.0) continue;
            for (int t = c; t < w; t++) a[r * w + t] -= l * a[c * w + t];
            b[r] -= l * b[c];
        }
    }
    for (int r = w - 1; r >= 0; r--) {
        double v = b[r];
        for (int t = r + 1; t < w; t++) v -= a[r * w + t] * b[t];
        b[r] = v / a[r * w + r];
    }
    for (int t = 0; t < w; t++) if (!isfinite(b[t])) return 0;
    return 1;
}

/* diagnose._stage1_on: x on the tight rows and held bounds (n of them), their multipliers
 * balancing the violated rows' gradient; z (n + m), lam (n + 2m); 1 when certified. */
static int diag_stage1(const Kernel *s, const DiagForm *f, double *z, double *lam, double *work) {
    const int n = f->n, m = f->m;
    double *c = work, *ct = c + (size_t)n * n, *mult = ct + (size_t)n * n;
    int w = 0;
    for (int i = 0; i < m; i++) {
        if (s->rclass[i] != TIGHT_ROW) continue;
        if (w == n) return 0;
        memcpy(c + (size_t)w * n, f->A + (size_t)i * n, n * sizeof(double));
        z[w++] = f->h[i];
    }
    for (int j = 0; j < n; j++) {
        if (s->bclass[j] == FREE) continue;
        if (w == n) return 0;
        memset(c + (size_t)w * n, 0, n * sizeof(double));
        c[(size_t)w * n + j] = 1.0;
        z[w++] = s->bclass[j] == AT_LOWER ? f->lb[j] : f->ub[j];
    }
    if (w != n) return 0;
    memset(mult, 0, n * sizeof(double));
    for (int i = 0; i < m; i++)
        if (s->rclass[i] == VIOLATED_ROW)
            for (int j = 0; j < n; j++) mult[j] -= f->A[(size_t)i * n + j];
    for (int a = 0; a < n; a++)
        for (int b = 0; b < n; b++) ct[b * n + a] = c[a * n + b];
    if (!gauss(c, n, z) || !gauss(ct, n, mult)) return 0;
    int k = 0;
    double *lr = lam + n + m;
    for (int i = 0; i < m; i++) {
        const int cl = s->rclass[i];
        lr[i] = cl == TIGHT_ROW ? mult[k++] : cl == VIOLATED_ROW ? 1.0 : 0.0;
        lam[n + i] = lr[i] - 1.0;
        z[n + i] = cl == VIOLATED_ROW ? dot(f->A + (size_t)i * n, z, n) - f->h[i] : 0.0;
    }
    for (int j = 0; j < n; j++) lam[j] = s->bclass[j] == FREE ? 0.0 : mult[k++];
    return diag_kkt(f, z, lam, EXACT_TOL);
}

/* diagnose._on_working_set for stage 2, reduced to x: the working set holds x's bounds (wbound),
 * per row its row and s_i >= 0 (TIGHT: A_i x = h_i, s_i = 0), its row alone (VIOLATED: s_i =
 * A_i x - h_i) or s_i >= 0 alone (SLACK), and the budget (wbudget: sum over the violated rows
 * of A_i x - h_i = budget). The KKT system [H C^T; C 0] over x and the held rows' multipliers
 * is the full one's with s eliminated; z and lam are then rebuilt for the full check. */
static int diag_stage2(const Kernel *s, const DiagForm *f, double *z, double *lam, double *work) {
    const int n = f->n, m = f->m;
    int nv = 0, w = 0;
    for (int i = 0; i < m; i++) nv += s->wrow[i] == VIOLATED_ROW;
    for (int i = 0; i < m; i++) w += s->wrow[i] == TIGHT_ROW;
    for (int j = 0; j < n; j++) w += s->wbound[j] != FREE;
    if (s->wbudget && !nv) return 0;  /* a budget held by no slack: singular */
    w += s->wbudget;
    const int N = n + w;
    double *k = work, *rhs = k + (size_t)N * N;
    memset(k, 0, (size_t)N * N * sizeof(double));
    for (int a = 0; a < n; a++) {
        memcpy(k + (size_t)a * N, f->H + (size_t)a * n, n * sizeof(double));
        rhs[a] = -f->lin[a];
    }
    int r = n;
    for (int j = 0; j < n; j++) {
        if (s->wbound[j] == FREE) continue;
        k[(size_t)r * N + j] = k[(size_t)j * N + r] = 1.0;
        rhs[r++] = s->wbound[j] == AT_LOWER ? fmax(f->lb[j], -DIAG_BIG) : fmin(f->ub[j], DIAG_BIG);
    }
    for (int i = 0; i < m; i++) {
        if (s->wrow[i] != TIGHT_ROW) continue;
        for (int j = 0; j < n; j++) k[(size_t)r * N + j] = k[(size_t)j * N + r] = f->A[(size_t)i * n + j];
        rhs[r++] = f->h[i];
    }
    if (s->wbudget) {
        rhs[r] = f->budget;
        for (int i = 0; i < m; i++) {
            if (s->wrow[i] != VIOLATED_ROW) continue;
            for (int j = 0; j < n; j++) k[(size_t)r * N + j] += f->A[(size_t)i * n + j];
            rhs[r] += f->h[i];
        }
        for (int j = 0; j < n; j++) k[(size_t)j * N + r] = k[(size_t)r * N + j];
    }
    if (!gauss(k, N, rhs)) return 0;
    memcpy(z, rhs, n * sizeof(double));
    const double beta = s->wbudget ? rhs[N - 1] : 0.0;
    int q = n;
    for (int j = 0; j < n; j++) lam[j] = s->wbound[j] == FREE ? 0.0 : rhs[q++];
    double *lr = lam + n + m;
    for (int i = 0; i < m; i++) {
        const int cl = s->wrow[i];
        lr[i] = cl == TIGHT_ROW ? rhs[q++] : cl == VIOLATED_ROW ? beta : 0.0;
        lam[n + i] = cl == VIOLATED_ROW ? 0.0 : lr[i] - beta;  /* s_i's stationarity */
        z[n + i] = cl == VIOLATED_ROW ? dot(f->A + (size_t)i * n, z, n) - f->h[i] : 0.0;
    }
    lam[n + 2 * m] = beta;
    return diag_kkt(f, z, lam, EXACT_TOL);
}

/* The Diagnosis's remembered working sets (diagnose.Diagnosis.memory) for A (m x n), read into
 * rclass/bclass (stage 1) and wrow/wbound/wbudget (stage 2) when they changed; 0 when there are
 * none (or in a form not read here: the numpy path decides), ERROR. */
static PyArrayObject *guess_array(PyObject *tuple, int t, int type, npy_intp size) {
    PyArrayObject *a = (PyArrayObject *)PyArray_FROM_OTF(PyTuple_GET_ITEM(tuple, t), type, NPY_ARRAY_IN_ARRAY);
    if (a != NULL && (PyArray_NDIM(a) != 1 || (size >= 0 && PyArray_SIZE(a) != size))) Py_CLEAR(a);
    return a;
}

static int read_lp_guess(Kernel *s, PyObject *g, int n) {
    const int m = s->m;
    if (!PyTuple_Check(g) || PyTuple_GET_SIZE(g) != 4) return 0;
    PyArrayObject *a[4];
    int ok = 1;
    for (int t = 0; t < 4; t++) {
        a[t] = guess_array(g, t, NPY_BOOL, t < 2 ? m : n);
        ok = ok && a[t] != NULL;
    }
    if (ok) {
        const npy_bool *tight = PyArray_DATA(a[0]), *viol = PyArray_DATA(a[1]), *lo = PyArray_DATA(a[2]),
                       *up = PyArray_DATA(a[3]);
        for (int i = 0; i < m; i++) s->rclass[i] = tight[i] ? TIGHT_ROW : viol[i] ? VIOLATED_ROW : SLACK_ROW;
        for (int j = 0; j < n; j++) s->bclass[j] = lo[j] ? AT_LOWER : up[j] ? AT_UPPER : FREE;
    }
    for (int t = 0; t < 4; t++) Py_XDECREF(a[t]);
    return ok;
}

static int read_qp_guess(Kernel *s, PyObject *g, int n) {
    const int m = s->m;
    if (!PyTuple_Check(g) || PyTuple_GET_SIZE(g) != 2) return 0;
    PyArrayObject *idx = guess_array(g, 0, NPY_INTP, -1);
    PyArrayObject *up = idx ? guess_array(g, 1, NPY_BOOL, PyArray_SIZE(idx)) : NULL;
    int ok = up != NULL;
    int *sb = s->seen;  /* s_i >= 0 held, per row (scratch) */
    for (int i = 0; i < m; i++) { s->wrow[i] = 0; sb[i] = 0; }
    for (int j = 0; j < n; j++) s->wbound[j] = FREE;
    s->wbudget = 0;
    for (npy_intp t = 0; ok && t < PyArray_SIZE(idx); t++) {
        const npy_intp c = ((const npy_intp *)PyArray_DATA(idx))[t];
        const int upper = ((const npy_bool *)PyArray_DATA(up))[t];
        if (c >= 0 && c < n) s->wbound[c] = upper ? AT_UPPER : AT_LOWER;
        else if (c >= n && c < n + m && !upper) sb[c - n] = 1;
        else if (c >= n + m && c < n + 2 * m && upper) s->wrow[c - n - m] = 1;
        else if (c == n + 2 * m && upper) s->wbudget = 1;
        else ok = 0;  /* s_i at its (infinite) upper side, a row at its lower one: not a guess to try */
    }
    for (int i = 0; i < m && ok; i++) {
        s->wrow[i] = s->wrow[i] ? (sb[i] ? TIGHT_ROW : VIOLATED_ROW) : sb[i] ? SLACK_ROW : NEITHER_ROW;
        ok = s->wrow[i] != NEITHER_ROW;
    }
    Py_XDECREF(idx);
    Py_XDECREF(up);
    return ok;
}

/* The entry under ("lp" or "qp", m, n) of the memory, borrowed, or NULL (none, or ERROR set). */
static PyObject *memory_entry(Kernel *s, const char *stage, int n) {
    PyObject *key = Py_BuildValue("(sii)", stage, s->m, n);
    if (key == NULL) return NULL;
    PyObject *v = PyDict_GetItemWithError(s->memory, key);
    Py_DECREF(key);
    return v;
}

static int read_guesses(Kernel *s, int n) {
    PyObject *lp = memory_entry(s, "lp", n), *qp = lp ? memory_entry(s, "qp", n) : NULL;
    if (qp == NULL) return PyErr_Occurred() ? ERROR : 0;
    if (lp != s->lp_seen) {
        Py_CLEAR(s->lp_seen);
        if (!read_lp_guess(s, lp, n)) return PyErr_Occurred() ? ERROR : 0;
        Py_INCREF(lp);
        s->lp_seen = lp;
    }
    if (qp != s->qp_seen) {
        Py_CLEAR(s->qp_seen);
        if (!read_qp_guess(s, qp, n)) return PyErr_Occurred() ? ERROR : 0;
        Py_INCREF(qp);
        s->qp_seen = qp;
    }
    return 1;
}

/* Allocator._infeasible's stage-2 objective: H = M^T W^-1 M, lin = M^T W^-1 (offset - f0), both
 * over H's largest diagonal entry (the W^-1 distance to the nominal share F_a(0)). */
static void diag_objective(const Kernel *s, int n, double *H, double *lin) {
    const double *mm = s->mmap;
    double top = 0.0;
    for (int a = 0; a < n; a++) {
        double l = 0.0;
        for (int r = 0; r < s->n6; r++) l += mm[r * n + a] * (s->offset[r] - s->f0[r]) / s->w[r];
        lin[a] = l;
        for (int b = a; b < n; b++) {
            double v = 0.0;
            for (int r = 0; r < s->n6; r++) v += mm[r * n + a] * mm[r * n + b] / s->w[r];
            H[a * n + b] = H[b * n + a] = v;
        }
        top = fmax(top, H[a * n + a]);
    }
    if (!(top > 0.0)) return;
    for (int t = 0; t < n * n; t++) H[t] /= top;
    for (int a = 0; a < n; a++) lin[a] /= top;
}

/* The least-violation x of this tick into s->x and each A-row's slack into the slack buffer,
 * both certified on the remembered working sets: 1; 0 when not settled here; ERROR. */
static int diagnose(Kernel *s, double **slack) {
    const int n = s->ncols, m = s->m;
    if (n == 0) {  /* nothing to choose: each row's own excess */
        const double *h = PyArray_DATA(s->h1);
        *slack = s->dwork;
        for (int i = 0; i < m; i++) s->dwork[i] = fmax(-h[i], 0.0);
        return 1;
    }
    const int got = read_guesses(s, n);
    if (got != 1) return got;
    double *H = s->dwork, *lin = H + (size_t)n * n, *z = lin + n, *lam = z + n + m, *work = lam + n + 2 * m + 1;
    DiagForm f = {PyArray_DATA(s->A1), PyArray_DATA(s->h1), s->lb1, s->ub1, NULL, NULL, 0.0, n, m};
    if (!diag_stage1(s, &f, z, lam, work)) return 0;
    double total = 0.0;
    for (int i = 0; i < m; i++) total += fmax(z[n + i], 0.0);
    diag_objective(s, n, H, lin);
    f.H = H;
    f.lin = lin;
    f.budget = total * (1 + SLACK_TOL) + SLACK_TOL;
    if (!diag_stage2(s, &f, z, lam, work)) return 0;
    double *sl = *slack = z + n;  /* z's slack part is free again: max(A x - h, 0) at the clipped x */
    for (int j = 0; j < n; j++) s->x[j] = fmin(fmax(z[j], s->lb1[j]), s->ub1[j]);
    for (int i = 0; i < m; i++) sl[i] = fmax(dot(f.A + (size_t)i * n, s->x, n) - f.h[i], 0.0);
    return 1;
}

static int diagnosable(const Kernel *s) { return s->diag_ready && s->exact_ready; }

/* Every row at F = offset + M x: L_r M into LM (n_var x nc), the value at offset into vrow,
 * the fixed rows checked at f0. L_r M = wrench_r . M_arm + (R6 internal_r) . (P M)_arm with
 * P = I - G^W G, since I_arm = R6^T (P (F + F^ext))_arm. s->fixed_over: a fixed row is already
 * over (the tick is infeasible: Allocator.solve's fixed_excess). */
static double fixed_value(const Kernel *s, int r) {  /* a fixed limit reads F_arm only, F_arm = f0_arm */
    const double *wr = s->wco + 6 * r;
    double v = s->cco[r];
    for (int l = 0; l < 6; l++) v += wr[l] * s->f0[6 * s->row_arm[r] + l];
    return v;
}

static void limit_rows(Kernel *s) {
    const int nc = s->ncols, nv = s->n_var;
    const double *pm = s->PM, *po = s->PO;
    s->fixed_over = 0;
    for (int r = 0; r < s->n_rows; r++) {
        const int arm = s->row_arm[r];
        const double *wr = s->wco + 6 * r, *ur = s->uco + 6 * r;
        if (r >= nv) {
            if (row_ratio(s, r, fixed_value(s, r)) > 1 + RESIDUAL_TOL) s->fixed_over = 1;
            continue;
        }
        double ru[6] = {0.0};  /* R6 internal_r: the internal coefficients in world axes */
        if (s->has_internal)
            for (int l = 0; l < 6; l++) {
                const int q0 = l < 3 ? 0 : 3;
                for (int q = q0; q < q0 + 3; q++) ru[l] += s->r6[l * 6 + q] * ur[q];
            }
        double v = s->cco[r];
        for (int l = 0; l < 6; l++) v += wr[l] * s->offset[6 * arm + l];
        if (s->has_internal)
            for (int l = 0; l < 6; l++) v += ru[l] * po[6 * arm + l];
        s->vrow[r] = v;
        double *lm = s->LM + (size_t)r * nc;
        for (int t = 0; t < nc; t++) {
            double a = 0.0;
            for (int l = 0; l < 6; l++) a += wr[l] * s->mmap[(6 * arm + l) * nc + t];
            if (s->has_internal)
                for (int l = 0; l < 6; l++) a += ru[l] * pm[(6 * arm + l) * nc + t];
            lm[t] = a;
        }
    }
}

/* A1 x <= h1: an "upper" row (L_r M x + v_r)/s_r <= upper_r/s_r for every variable row
 * with a finite upper side, then a "lower" row -(L_r M x + v_r)/s_r <= -lower_r/s_r. */
static void scaled_rows(Kernel *s) {
    const int nc = s->ncols;
    double *A1 = PyArray_DATA(s->A1), *h1 = PyArray_DATA(s->h1);
    for (int a = 0; a < s->m; a++) {
        const int r = s->a_src[a];
        const double sc = s->scale[r], *lm = s->LM + (size_t)r * nc;
        double *row = A1 + (size_t)a * nc;
        if (a < s->n_up) {
            for (int t = 0; t < nc; t++) row[t] = lm[t] / sc;
            h1[a] = s->upper[r] / sc - s->vrow[r] / sc;
        } else {
            for (int t = 0; t < nc; t++) row[t] = -lm[t] / sc;
            h1[a] = s->vrow[r] / sc - s->lower[r] / sc;
        }
    }
}

static int assemble_rest(Kernel *s);

/* H = Zw^T Zw / its largest diagonal entry, Zw = Z scale / sqrt(w) (Z: 6k x n, row-major), as
 * coopload/core/allocator.py forms stage 2's and the rest grip's Hessians. */
static void weighted_gram(Kernel *s, const double *Z, int n, double scale, double *H) {
    const int n6 = s->n6;
    double *zw = s->zw, dmax = 0.0;
    for (int r = 0; r < n6; r++) {
        const double f = scale / sqrt(s->w[r]);
        for (int a = 0; a < n; a++) zw[r * n + a] = Z[r * n + a] * f;
    }
    for (int a = 0; a < n; a++)
        for (int b = a; b < n; b++) {
            double v = 0.0;
            for (int r = 0; r < n6; r++) v += zw[r * n + a] * zw[r * n + b];
            H[a * n + b] = H[b * n + a] = v;
        }
    for (int a = 0; a < n; a++) dmax = fmax(dmax, H[a * n + a]);
    for (int t = 0; t < n * n; t++) H[t] /= dmax;
}

/* The rest grip's rows at the plain share f0 (coopload/core/allocator.py Allocator.grip_problem):
 * A0 y <= h0 over F = f0 + Z_all grip_scale y, the rest-grip rows read at rest (value =
 * wrench F_arm), and H0 = Zw^T Zw / max diag. 0: f0 already holds (F_grip = 0); 3: the
 * grip QP must be solved; -1: the numpy path decides (K = 1 and a row is not met). */
static int grip_rows(Kernel *s) {
    const int n6 = s->n6, gn = s->grip_n, gm = s->grip_m;
    memset(s->grip, 0, n6 * sizeof(double));
    double ys = 1.0;
    for (int t = 0; t < 6; t++) ys = fmax(ys, fabs(s->fo[t]));
    s->grip_scale = ys;
    const double r0[3] = {s->grasp[0], s->grasp[1], s->grasp[2]};
    for (int col = 0; col + 1 < s->k; col++) {  /* arm 0's block of column j: G_0 - I - G_j */
        const double *rj = s->grasp + 3 * (col + 1);
        const double d[3] = {r0[0] - rj[0], r0[1] - rj[1], r0[2] - rj[2]};
        const double sd[9] = {0.0, -d[2], d[1], d[2], 0.0, -d[0], -d[1], d[0], 0.0};
        for (int a = 0; a < 6; a++)
            for (int b = 0; b < 6; b++)
                s->Zg[a * gn + 6 * col + b] = (a == b ? -1.0 : 0.0) + (a >= 3 && b < 3 ? sd[(a - 3) * 3 + b] : 0.0);
    }
    double *A0 = PyArray_DATA(s->A0), *h0 = PyArray_DATA(s->h0);
    double hmin = HUGE_VAL;
    for (int a = 0; a < gm; a++) {
        const int r = s->grip_src[a], arm = s->row_arm[r];
        const double *wr = s->wco + 6 * r, sc = s->scale[r];
        double v = 0.0;
        for (int l = 0; l < 6; l++) v += wr[l] * s->f0[6 * arm + l];
        const double sign = a < s->grip_up ? 1.0 : -1.0;
        for (int t = 0; t < gn; t++) {
            double c = 0.0;
            for (int l = 0; l < 6; l++) c += wr[l] * s->Zg[(6 * arm + l) * gn + t];
            A0[a * gn + t] = sign * c * ys / sc;
        }
        h0[a] = a < s->grip_up ? (s->upper[r] - v) / sc : (v - s->lower[r]) / sc;
        hmin = fmin(hmin, h0[a]);
    }
    if (!gm || hmin >= 0.0) return 0;
    if (!gn) return -1;
    weighted_gram(s, s->Zg, gn, ys, PyArray_DATA(s->H0));
    return 3;
}

/* The grip QP's answer y: checked against its rows, F_grip = Z_all grip_scale y added to f0,
 * then the rest of the assembly. */
static int grip_answer(Kernel *s, int certified);

static int after_grip(Kernel *s, PyObject *y) {
    if (s->state != 3) { PyErr_SetString(PyExc_RuntimeError, "after_grip out of order"); return ERROR; }
    if (s->grip_n > 48 || copy_in(y, s->gy, s->grip_n, -1)) {
        s->state = -1;
        drop_tick_refs(s);
        return PyErr_Occurred() ? ERROR : -1;
    }
    return grip_answer(s, 0);
}

/* The grip's answer in s->gy (certified: already certified, else the exact finish), checked
 * against its rows, added to f0; then the rest of the assembly. */
static int grip_answer(Kernel *s, int certified) {
    const int gn = s->grip_n, gm = s->grip_m;
    double *yv = s->gy;
    const double *A0 = PyArray_DATA(s->A0), *h0 = PyArray_DATA(s->h0);
    const int got = certified ? 1 : exact_finish(s, 0, PyArray_DATA(s->H0), s->q0, A0, h0, s->glb, s->gub, gn, gm, yv);
    if (got != 1) { s->state = -1; drop_tick_refs(s); return got == ERROR ? ERROR : -1; }
    for (int a = 0; a < gm; a++) {
        double v = -h0[a];
        for (int t = 0; t < gn; t++) v += A0[a * gn + t] * yv[t];
        if (!(v <= RESIDUAL_TOL)) { s->state = -1; drop_tick_refs(s); return -1; }
    }
    for (int r = 0; r < s->n6; r++) {
        double v = 0.0;
        for (int t = 0; t < gn; t++) v += s->Zg[r * gn + t] * (yv[t] * s->grip_scale);
        s->grip[r] = v;
        s->f0[r] += v;
    }
    return assemble_rest(s);
}

/* R orthonormal to ROTATION_TOL with det +1, as coopload/core/allocator.py _rotation checks it. */
#define ROTATION_TOL 1e-6
static int is_rotation(const double *r) {
    for (int i = 0; i < 3; i++)
        for (int j = i; j < 3; j++) {
            const double d = r[3 * i] * r[3 * j] + r[3 * i + 1] * r[3 * j + 1] + r[3 * i + 2] * r[3 * j + 2];
            if (!(fabs(d - (i == j ? 1.0 : 0.0)) <= ROTATION_TOL)) return 0;
        }
    return r[0] * (r[4] * r[8] - r[5] * r[7]) - r[1] * (r[3] * r[8] - r[5] * r[6])
           + r[2] * (r[3] * r[7] - r[4] * r[6]) > 0.0;
}

static int assemble(Kernel *s, PyObject *const *args) {
    const int k = s->k, n6 = s->n6, p = s->p;
    drop_tick_refs(s);
    s->state = -1;
#define FALLBACK do { drop_tick_refs(s); return PyErr_Occurred() ? ERROR : -1; } while (0)
    if (copy_in(args[0], s->fo, 6, -1) || copy_in(args[1], s->grasp, k, 3)) FALLBACK;
    if (args[2] == Py_None) memset(s->fext, 0, n6 * sizeof(double));
    else if (copy_in(args[2], s->fext, k, 6)) FALLBACK;
    if (args[5] == Py_None) {
        memset(s->rot, 0, 9 * sizeof(double));
        s->rot[0] = s->rot[4] = s->rot[8] = 1.0;
    } else if (copy_in(args[5], s->rot, 3, 3) || !is_rotation(s->rot)) FALLBACK;  /* numpy names it */
    memset(s->r6, 0, sizeof s->r6);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) s->r6[i * 6 + j] = s->r6[(i + 3) * 6 + j + 3] = s->rot[i * 3 + j];
    const int fixed = !s->n_comp || args[6] != Py_None;
    if (!s->n_comp) {  /* alpha has no effect without a compensator: 0, whatever was given */
        for (int t = 0; t < p; t++) s->a_fixed[t] = 0.0;
    } else if (fixed) {
        if (take_alpha(s, args[6])) FALLBACK;
    } else {
        for (int t = 0; t < p; t++) s->a_fixed[t] = 1.0;
    }
    if (!s->analytic && fixed != (s->n_alpha == 0)) FALLBACK;  /* the numpy path's business */
    if (s->n_press && !s->contact_ready) FALLBACK;
    if (!s->n_comp)  /* no compensator: the numpy path warns of a disturbance */
        for (int r = 0; r < n6; r++) if (s->fext[r] != 0.0) FALLBACK;
    if (take_robot(s, args[3], args[4]) || take_rows(s)) FALLBACK;

    if (weighted_inverse(s, s->all_arms, k, s->Ms, s->GW)) FALLBACK;
    if (build_compensation(s)) FALLBACK;
    for (int r = 0; r < n6; r++) {
        double v = 0.0;
        for (int t = 0; t < 6; t++) v += s->GW[r * 6 + t] * s->fo[t];
        s->f0[r] = v;
    }
    s->have_astar = 0;
    s->backed_off = 0;
    s->approx = 0;
    s->has_fixed = fixed || s->analytic;
    if (s->grip_m) {
        const int g = grip_rows(s);
        if (g < 0) FALLBACK;
        if (g == 3) { s->state = 3; return 3; }
    }
    return assemble_rest(s);
#undef FALLBACK
}

/* assemble, from f0 (F_grip included) on. */
static int assemble_rest(Kernel *s) {
    const int n6 = s->n6, p = s->p, ny = s->ny, fixed = s->has_fixed;
#define FALLBACK do { drop_tick_refs(s); return PyErr_Occurred() ? ERROR : -1; } while (0)
    if (s->analytic) { s->state = 0; return 0; }  /* no rows needed: the report evaluates the limits */

    s->y_scale = 1.0;
    if (ny) {
        double ys = 1.0;
        for (int t = 0; t < 6; t++) ys = fmax(ys, fmax(fabs(s->fo[t]), fabs(s->wcomp[t])));
        s->y_scale = ys;
        /* arm c0's block of column j: G_c0 - I - G_j = [[-I, 0], [S(r_c0 - r_j), -I]] */
        const int c0 = s->comp[0];
        for (int col = 0; col + 1 < s->n_comp; col++) {
            const double *r0 = s->grasp + 3 * c0, *rj = s->grasp + 3 * s->comp[col + 1];
            const double d[3] = {r0[0] - rj[0], r0[1] - rj[1], r0[2] - rj[2]};
            const double sd[9] = {0.0, -d[2], d[1], d[2], 0.0, -d[0], -d[1], d[0], 0.0};
            double *zb = s->Z + (size_t)(6 * c0) * ny + 6 * col;
            for (int a = 0; a < 6; a++)
                for (int b = 0; b < 6; b++)
                    zb[a * ny + b] = (a == b ? -1.0 : 0.0) + (a >= 3 && b < 3 ? sd[(a - 3) * 3 + b] : 0.0);
        }
        /* a pressing arm i's column: R6 press on arm i, (G_c0 - I - G_i) R6 press on arm c0 */
        for (int q = 0; q < s->n_press; q++) {
            const int col = s->ny_int + q, i = s->press_arm[q];
            const double *dq = s->press_dir + 6 * q, *ri = s->grasp + 3 * i, *r0 = s->grasp + 3 * c0;
            double vf[3], vt[3], rxv[3];
            for (int a = 0; a < 3; a++) {
                vf[a] = s->rot[a * 3] * dq[0] + s->rot[a * 3 + 1] * dq[1] + s->rot[a * 3 + 2] * dq[2];
                vt[a] = s->rot[a * 3] * dq[3] + s->rot[a * 3 + 1] * dq[4] + s->rot[a * 3 + 2] * dq[5];
            }
            const double d[3] = {r0[0] - ri[0], r0[1] - ri[1], r0[2] - ri[2]};
            cross(d, vf, rxv);
            for (int a = 0; a < 3; a++) {
                s->Z[(6 * i + a) * ny + col] = vf[a];
                s->Z[(6 * i + 3 + a) * ny + col] = vt[a];
                s->Z[(6 * c0 + a) * ny + col] = -vf[a];
                s->Z[(6 * c0 + 3 + a) * ny + col] = rxv[a] - vt[a];
            }
        }
    }
    /* M = [Z y_scale, B] (alpha free) or Z y_scale (alpha fixed); offset = f0 (+ B alpha) */
    const int nc = s->ncols = fixed ? ny : ny + p;
    for (int r = 0; r < n6; r++) {
        for (int t = 0; t < ny; t++) s->mmap[r * nc + t] = s->Z[r * ny + t] * s->y_scale;
        double off = s->f0[r];
        for (int t = 0; t < p; t++) {
            if (fixed) off += s->B[r * p + t] * s->a_fixed[t];
            else s->mmap[r * nc + ny + t] = s->B[r * p + t];
        }
        s->offset[r] = off;
    }
    /* When a limit reads internal wrenches, (I - G^W G) is applied to M's columns and to
     * offset + F^ext once (PM, PO) rather than formed as a matrix. */
    if (s->has_internal) {
        double *cv = s->PO + n6;  /* PO: P(offset + F^ext), a column, its internal part, finish's loaded F */
        for (int r = 0; r < n6; r++) cv[r] = s->offset[r] + s->fext[r];
        internal_part(s, cv, s->PO);
        for (int t = 0; t < nc; t++) {
            for (int r = 0; r < n6; r++) cv[r] = s->mmap[r * nc + t];
            internal_part(s, cv, s->PO + 2 * n6);
            for (int r = 0; r < n6; r++) s->PM[r * nc + t] = s->PO[2 * n6 + r];
        }
    }
    limit_rows(s);
    scaled_rows(s);
    if (s->fixed_over) {  /* infeasible: the kernel diagnoses it where it can, else the numpy path */
        if (!diagnosable(s)) FALLBACK;
        return s->state = DIAGNOSE;
    }
    const double *h1 = PyArray_DATA(s->h1);
    if (ny) weighted_gram(s, s->Z, ny, s->y_scale, PyArray_DATA(s->H2));  /* stage 2's Hessian */
    if (s->nx == 0) {
        for (int r = 0; r < s->m; r++)
            if (-h1[r] > RESIDUAL_TOL) {  /* infeasible */
                if (!diagnosable(s)) FALLBACK;
                return s->state = DIAGNOSE;
            }
        s->state = 0;
        return 0;
    }
    if (s->n_alpha && s->m) { s->state = 1; return 1; }
    if (s->n_alpha) {  /* nothing limits alpha */
        for (int t = 0; t < ny; t++) s->x[t] = 0.0;
        for (int t = 0; t < p; t++) s->x[ny + t] = s->a_star[t] = 1.0;
        s->have_astar = 1;
        if (!ny) { s->state = 0; return 0; }
    }
    return s->state = stage2_rows(s, 0.0);
#undef FALLBACK
}

/* The exact largest scalar alpha <= 1 with y = x[:-1] held (core._ratio_test; < 0: none >= 0). */
static double ratio_alpha(const Kernel *s) {
    const int nc = s->ncols;
    const double *A1 = PyArray_DATA(s->A1), *h1 = PyArray_DATA(s->h1);
    double smallest = HUGE_VAL;
    int any = 0;
    for (int r = 0; r < s->m; r++) {
        const double a = A1[r * nc + nc - 1];
        if (!(a > 1e-12)) continue;
        double slack = h1[r];
        for (int t = 0; t < nc - 1; t++) slack -= A1[r * nc + t] * s->x[t];
        smallest = fmin(smallest, slack / a);
        any = 1;
    }
    return any ? fmin(1.0, smallest) : 1.0;
}

/* Stage 1 over alpha alone (scalar, no y): the ratio test is the LP's optimum (after_lp takes
 * it whatever the backend answered), so no solve is needed when its alpha >= 0 meets every row
 * (core.Allocator._stage does the same); 0: the backend decides, as before. */
static int alpha_alone(Kernel *s) {
    if (s->ncols != 1 || s->per_axis) return 0;
    s->x[0] = 0.0;
    const double alpha = ratio_alpha(s), *A1 = PyArray_DATA(s->A1), *h1 = PyArray_DATA(s->h1);
    if (!(alpha >= 0.0)) return 0;
    for (int r = 0; r < s->m; r++) if (!(A1[r] * alpha - h1[r] <= PRIMAL_TOL)) return 0;
    return 1;
}

static int lp_answer(Kernel *s);
static int lp_certified(Kernel *s);

static int after_lp(Kernel *s, PyObject *x) {
    if (s->state != 1) { PyErr_SetString(PyExc_RuntimeError, "after_lp out of order"); return ERROR; }
    if (copy_in(x, s->x, s->nx, -1)) { s->state = -1; return PyErr_Occurred() ? ERROR : -1; }
    return lp_answer(s);
}

/* Stage 1's answer in s->x: the ratio test (scalar alpha), the exact finish, then stage 2's rows
 * (or its answer from stage 1's vertex). */
static int lp_answer(Kernel *s) {
    const int nc = s->ncols, m = s->m;
    if (!s->per_axis) {  /* exact ratio test on alpha with y held (core._ratio_test) */
        const double alpha = ratio_alpha(s);
        if (alpha >= 0.0) s->x[nc - 1] = alpha;
        if (alpha >= 0.0 && nc == 1) goto certified;  /* alpha alone: the ratio test is the LP's optimum */
    }
    const int got = exact_finish(s, 1, NULL, s->q1, PyArray_DATA(s->A1), PyArray_DATA(s->h1), s->lb1, s->ub1,
                                 nc, m, s->x);
    if (got != 1) { s->state = -1; return got == ERROR ? ERROR : -1; }
certified:
    return lp_certified(s);
}

/* Stage 1's certified answer in s->x: alpha*, stage 2's rows, or stage 2's answer from stage 1's
 * vertex when that certifies. */
static int lp_certified(Kernel *s) {
    const int ny = s->ny, m = s->m;
    if (!ny) return s->state = 0;
    for (int t = 0; t < s->p; t++) s->a_star[t] = fmin(fmax(s->x[ny + t], 0.0), 1.0);
    s->have_astar = 1;
    s->state = stage2_rows(s, 0.0);
    /* stage 1's y as stage 2's answer when it certifies (its vertex pins y, or is the nearest):
     * then no stage-2 solve (crossover.stage2_from_vertex) */
    if (s->exact_ready && certify_fast(PyArray_DATA(s->H2), PyArray_DATA((PyArrayObject *)s->q2), PyArray_DATA(s->A2),
                                       PyArray_DATA(s->h2), s->lb1, s->ub1, ny, m, s->x, s->ework, s->iwork)) {
        keep_active(s, 2, PyArray_DATA(s->A2), PyArray_DATA(s->h2), s->lb1, s->ub1, ny, m, s->x);
        for (int t = 0; t < s->p; t++) s->x[ny + t] = s->a_star[t];
        return s->state = 0;
    }
    return s->state;
}

/* stage 2's answer in s->x[:ny]: the exact finish, then alpha* (backed off when it was) */
static int qp_certified(Kernel *s);

static int after_qp_values(Kernel *s) {
    const int got = exact_finish(s, 2, PyArray_DATA(s->H2), s->q2, PyArray_DATA(s->A2), PyArray_DATA(s->h2),
                                 s->lb1, s->ub1, s->ny, s->m, s->x);
    if (got != 1) { s->state = -1; return got == ERROR ? ERROR : -1; }
    return qp_certified(s);
}

static int qp_certified(Kernel *s) {
    if (s->backed_off) s->approx = 1;
    if (s->have_astar)
        for (int t = 0; t < s->p; t++)
            s->x[s->ny + t] = fmax(s->a_star[t] - (s->backed_off ? ALPHA_BAND : 0.0), 0.0);
    return s->state = 0;
}

static int after_qp(Kernel *s, PyObject *y) {
    if (s->state != 2) { PyErr_SetString(PyExc_RuntimeError, "after_qp out of order"); return ERROR; }
    if (copy_in(y, s->x, s->ny, -1)) { s->state = -1; return PyErr_Occurred() ? ERROR : -1; }
    return after_qp_values(s);
}

static PyObject *boxed(int code) { return code == ERROR ? NULL : PyLong_FromLong(code); }

static PyObject *Kernel_assemble(Kernel *s, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "assemble takes 7 arguments");
        return NULL;
    }
    return boxed(assemble(s, args));
}

static PyObject *Kernel_after_lp(Kernel *s, PyObject *x) { return boxed(after_lp(s, x)); }

static PyObject *Kernel_after_grip(Kernel *s, PyObject *y) { return boxed(after_grip(s, y)); }

static PyObject *Kernel_after_qp(Kernel *s, PyObject *y) { return boxed(after_qp(s, y)); }

static PyObject *new_vector(npy_intp n, double **data) {
    PyObject *a = PyArray_SimpleNew(1, &n, NPY_DOUBLE);
    if (a) *data = PyArray_DATA((PyArrayObject *)a);
    return a;
}

static PyObject *new_matrix(npy_intp r, npy_intp c, double **data) {
    npy_intp dims[2] = {r, c};
    PyObject *a = PyArray_SimpleNew(2, dims, NPY_DOUBLE);
    if (a) *data = PyArray_DATA((PyArrayObject *)a);
    return a;
}

/* A violation entry {"name", "value", "limit", "excess"} for row r: the side it is past
 * (a symmetric row names its upper bound). */
static PyObject *violation(Kernel *s, int r, double v) {
    const double lo = s->lower[r], up = s->upper[r];
    const double limit = v > up || lo == -up ? up : lo, excess = v > up ? v - up : lo - v;
    PyObject *d = PyDict_New();
    if (d == NULL) return NULL;
    PyObject *value = PyFloat_FromDouble(v), *lim = PyFloat_FromDouble(limit), *exc = PyFloat_FromDouble(excess);
    int err = !value || !lim || !exc
        || PyDict_SetItem(d, s->key_name, PyTuple_GET_ITEM(s->names, r))
        || PyDict_SetItem(d, s->key_value, value) || PyDict_SetItem(d, s->key_limit, lim)
        || PyDict_SetItem(d, s->key_excess, exc);
    Py_XDECREF(value); Py_XDECREF(lim); Py_XDECREF(exc);
    if (err) { Py_DECREF(d); return NULL; }
    return d;
}

/* tau_i = J_i^T F_i + b_i per arm (None without a Jacobian) into the list: reported, whatever
 * the limits. -1 on an error. */
static int torques(const Kernel *s, const double *fw, PyObject *list) {
    for (int i = 0; i < s->k; i++) {
        PyObject *tau;
        if (s->nj[i] < 0) {
            tau = Py_None;
            Py_INCREF(tau);
        } else {
            const int n = s->nj[i];
            double *td;
            tau = new_vector(n, &td);
            if (tau == NULL) return -1;
            const double *j = PyArray_DATA((PyArrayObject *)s->jac[i]);
            const double *b = PyArray_DATA((PyArrayObject *)s->bias[i]);
            for (int q = 0; q < n; q++) {
                double v = b[q];
                for (int l = 0; l < 6; l++) v += j[l * n + q] * fw[6 * i + l];
                td[q] = v;
            }
        }
        PyList_SET_ITEM(list, i, tau);
    }
    return 0;
}

/* Every row at the returned F (fw, internal iw): ratio = 1 + (how far past the nearer side) /
 * scale; the active names (active NULL: not listed) and the violations. The largest ratio, or
 * NAN on an error. */
static double row_report(Kernel *s, const double *fw, const double *iw, PyObject *active, PyObject *violations) {
    double max_ratio = s->n_rows ? -HUGE_VAL : 0.0;
    for (int r = 0; r < s->n_rows; r++) {
        const int arm = s->row_arm[r];
        const double *wr = s->wco + 6 * r, *ur = s->uco + 6 * r;
        double v = s->cco[r];
        for (int l = 0; l < 6; l++) v += wr[l] * fw[6 * arm + l] + ur[l] * iw[6 * arm + l];
        const double ratio = row_ratio(s, r, v);
        if (ratio > max_ratio) max_ratio = ratio;
        if (active && ratio >= 1 - ACTIVE_TOL && PyList_Append(active, PyTuple_GET_ITEM(s->names, r))) return NAN;
        if (ratio > 1 + RESIDUAL_TOL) {
            PyObject *d = violation(s, r, v);
            const int bad = d == NULL || PyList_Append(violations, d);
            Py_XDECREF(d);
            if (bad) return NAN;
        }
    }
    return max_ratio;
}

/* Every A-row met by x (the residual check), whatever the solver claimed. */
static int rows_met(const Kernel *s) {
    if (s->analytic || !s->m || !s->nx) return 1;
    const double *A1 = PyArray_DATA(s->A1), *h1 = PyArray_DATA(s->h1);
    const int nc = s->ncols;
    for (int r = 0; r < s->m; r++) {
        double v = -h1[r];
        for (int t = 0; t < nc; t++) v += A1[r * nc + t] * s->x[t];
        if (v > RESIDUAL_TOL) return 0;
    }
    return 1;
}

/* Allocation.contact_data = (the arms' specs, R, F^ext) (copies: the kernel's arrays are reused). */
static int contact_data(Kernel *s, PyObject *out) {
    double *rd, *fd;
    PyObject *rot = new_matrix(3, 3, &rd), *fext = rot ? new_matrix(s->k, 6, &fd) : NULL;
    if (fext == NULL) { Py_XDECREF(rot); return -1; }
    memcpy(rd, s->rot, 9 * sizeof(double));
    memcpy(fd, s->fext, s->n6 * sizeof(double));
    PyObject *t = PyTuple_Pack(3, s->specs, rot, fext);
    Py_DECREF(rot);
    Py_DECREF(fext);
    const int err = t == NULL || PyObject_SetAttr(out, s->key_contact_data, t);
    Py_XDECREF(t);
    return err ? -1 : 0;
}

/* The Allocation for this tick (allocator.core.Allocation, positional in field order), or
 * None when the residual check fails or the tick ran late (the numpy path answers). t0:
 * time.perf_counter() at the call's start. conflicts NULL: optimal; else infeasible, with the
 * limits that must give way (Allocator._infeasible: alpha None, F_a(0), their names active). */
static PyObject *finish(Kernel *s, double t0, long iterations, PyObject *conflicts) {
    if (s->state != 0) { PyErr_SetString(PyExc_RuntimeError, "finish out of order"); return NULL; }
    s->state = -1;
    const int k = s->k, n6 = s->n6, p = s->p, ny = s->ny, nx = s->nx;
    if (!conflicts && !rows_met(s)) { drop_tick_refs(s); Py_RETURN_NONE; }
    double alpha[6];
    for (int t = 0; t < p; t++)
        alpha[t] = s->has_fixed ? s->a_fixed[t] : fmin(fmax(s->x[ny + t], 0.0), 1.0);
    enum { STATUS, METHOD, SOLVER, ALPHA, WRENCHES, TORQUES, INTERNAL, OBJECT, RESIDUAL, ACTIVE,
           VIOLATIONS, CONFLICTS, ANALYTIC, TIME, ITERATIONS, RATIO, NFIELDS };
    PyObject *f[NFIELDS] = {NULL};
    PyObject *out = NULL;
    double *fw = NULL, *fa = NULL, *iw = NULL, *ow = NULL, *res = NULL, *av = NULL;
    f[WRENCHES] = new_matrix(k, 6, &fw);
    f[ANALYTIC] = new_matrix(k, 6, &fa);
    f[INTERNAL] = new_matrix(k, 6, &iw);
    f[OBJECT] = new_vector(6, &ow);
    f[RESIDUAL] = new_vector(6, &res);
    if (conflicts) { f[ALPHA] = Py_None; Py_INCREF(Py_None); }
    else f[ALPHA] = s->per_axis ? new_vector(6, &av) : PyFloat_FromDouble(alpha[0]);
    f[TORQUES] = PyList_New(k);
    f[ACTIVE] = PyList_New(0);
    f[VIOLATIONS] = PyList_New(0);
    f[CONFLICTS] = conflicts ? conflicts : PyList_New(0);
    Py_XINCREF(conflicts);
    f[ITERATIONS] = PyLong_FromLong(iterations);
    for (int t = 0; t < NFIELDS; t++)
        if (t != STATUS && t != METHOD && t != SOLVER && t != TIME && t != RATIO && f[t] == NULL) goto done;
    if (av) memcpy(av, alpha, 6 * sizeof(double));
    double *ld = s->PO + 3 * n6;  /* F + F^ext */
    for (int r = 0; r < n6; r++) {
        double v = s->f0[r], a = 0.0;
        for (int t = 0; t < p; t++) a += s->B[r * p + t] * alpha[t];
        fa[r] = conflicts ? v : v + a;
        v += a;
        for (int t = 0; t < ny; t++) v += s->Z[r * ny + t] * s->y_scale * s->x[t];
        fw[r] = v;
        ld[r] = v + s->fext[r];
    }
    grasp_times(s, ld, ow);
    for (int i = 0; i < 6; i++) res[i] = ow[i] - s->fo[i];
    for (int i = 0; i < k; i++) {
        double tmp[6];
        for (int l = 0; l < 6; l++) {
            const int r = 6 * i + l;
            double v = ld[r];
            for (int t = 0; t < 6; t++) v -= s->GW[r * 6 + t] * ow[t];
            tmp[l] = v;
        }
        for (int q = 0; q < 6; q++) {  /* row-wise R6^T: object axes */
            const int l0 = q < 3 ? 0 : 3;
            double v = 0.0;
            for (int l = l0; l < l0 + 3; l++) v += tmp[l] * s->r6[l * 6 + q];
            iw[6 * i + q] = v;
        }
    }
    if (torques(s, fw, f[TORQUES])) goto done;
    const double max_ratio = row_report(s, fw, iw, conflicts ? NULL : f[ACTIVE], f[VIOLATIONS]);
    if (isnan(max_ratio)) goto done;
    for (Py_ssize_t c = 0; conflicts && c < PyList_GET_SIZE(conflicts); c++)
        if (PyList_Append(f[ACTIVE], PyDict_GetItem(PyList_GET_ITEM(conflicts, c), s->key_name))) goto done;
    f[RATIO] = PyFloat_FromDouble(max_ratio);
    PyObject *now = PyObject_CallNoArgs(s->clock);
    if (now == NULL || f[RATIO] == NULL) { Py_XDECREF(now); goto done; }
    const double elapsed = PyFloat_AsDouble(now) - t0;
    Py_DECREF(now);
    if (!s->analytic && nx && elapsed > s->time_limit) {  /* late: the numpy path answers "timeout" */
        out = Py_None;
        Py_INCREF(out);
        goto done;
    }
    f[TIME] = PyFloat_FromDouble(elapsed * 1e6);
    if (f[TIME] == NULL) goto done;
    f[STATUS] = conflicts ? s->str_infeasible : s->str_optimal; Py_INCREF(f[STATUS]);
    f[METHOD] = s->method_name; Py_INCREF(f[METHOD]);
    f[SOLVER] = s->solver_name; Py_INCREF(f[SOLVER]);
    out = PyObject_Vectorcall(s->allocation_type, f, NFIELDS, NULL);
    if (out != NULL && s->exact_ready && !conflicts
        && PyObject_SetAttr(out, s->key_accuracy, s->approx ? s->str_approx : s->str_exact))
        Py_CLEAR(out);
    if (out != NULL && s->specs != NULL && s->specs != Py_None && contact_data(s, out)) Py_CLEAR(out);
    if (out != NULL && s->grip_m) {  /* Allocation.grip: F_grip (k x 6) */
        double *gd;
        PyObject *g = new_matrix(k, 6, &gd);
        if (g != NULL) memcpy(gd, s->grip, n6 * sizeof(double));
        if (g == NULL || PyObject_SetAttr(out, s->key_grip, g)) Py_CLEAR(out);
        Py_XDECREF(g);
    }
done:
    for (int t = 0; t < NFIELDS; t++) Py_XDECREF(f[t]);
    drop_tick_refs(s);
    return out;
}

/* A conflict {"name", "limit", "excess"} of A-row a (Allocator._infeasible): its row's finite
 * bound on the side the A-row stands for (a symmetric row names its upper one), slack in units. */
static PyObject *conflict(const Kernel *s, int a, double slack) {
    const int r = s->a_src[a];
    const double lo = s->lower[r], up = s->upper[r];
    PyObject *d = PyDict_New(), *lim = PyFloat_FromDouble(a < s->n_up || lo == -up ? up : lo);
    PyObject *exc = PyFloat_FromDouble(slack * s->scale[r]);
    const int err = !d || !lim || !exc || PyDict_SetItem(d, s->key_name, PyTuple_GET_ITEM(s->names, r))
        || PyDict_SetItem(d, s->key_limit, lim) || PyDict_SetItem(d, s->key_excess, exc);
    Py_XDECREF(lim); Py_XDECREF(exc);
    if (err) Py_CLEAR(d);
    return d;
}

/* The limits that must give way: the fixed rows over at f0 (their values), then each row with a
 * slack past FEASIBILITY_TOL, once per row (Allocator._infeasible). NULL on an error. */
static PyObject *conflicts_list(Kernel *s, const double *slack) {
    PyObject *list = PyList_New(0);
    for (int r = s->n_var; r < s->n_rows && list; r++) {
        const double v = fixed_value(s, r);
        if (!(row_ratio(s, r, v) > 1 + RESIDUAL_TOL)) continue;
        PyObject *d = violation(s, r, v);
        if (d == NULL || PyList_Append(list, d)) Py_CLEAR(list);
        Py_XDECREF(d);
    }
    for (int r = 0; r < s->n_var; r++) s->seen[r] = 0;
    for (int a = 0; a < s->m && list; a++) {
        if (!(slack[a] > FEASIBILITY_TOL) || s->seen[s->a_src[a]]) continue;
        s->seen[s->a_src[a]] = 1;
        PyObject *d = conflict(s, a, slack[a]);
        if (d == NULL || PyList_Append(list, d)) Py_CLEAR(list);
        Py_XDECREF(d);
    }
    return list;
}

/* An infeasible tick (s->state DIAGNOSE): diagnosed here and reported, or None for the numpy
 * path (not settled here; or, after stage 1's refusal, no violation after all: that path's exact
 * retry decides). */
static PyObject *diagnosed(Kernel *s, double t0, long iterations) {
    double *slack;
    const int got = diagnose(s, &slack);
    double total = 0.0;
    for (int a = 0; got == 1 && a < s->m; a++) total += slack[a];
    if (got != 1 || (!s->fixed_over && !(total > FEASIBILITY_TOL))) {
        s->state = -1;
        drop_tick_refs(s);
        if (got == ERROR) return NULL;
        Py_RETURN_NONE;
    }
    PyObject *conflicts = conflicts_list(s, slack);
    if (conflicts == NULL) { s->state = -1; drop_tick_refs(s); return NULL; }
    s->state = 0;
    PyObject *out = finish(s, t0, iterations, conflicts);
    Py_DECREF(conflicts);
    return out;
}

static PyObject *Kernel_finish(Kernel *s, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) { PyErr_SetString(PyExc_TypeError, "finish(t0, iterations)"); return NULL; }
    const double t0 = PyFloat_AsDouble(args[0]);
    const long it = PyLong_AsLong(args[1]);
    if (PyErr_Occurred()) return NULL;
    return finish(s, t0, it, NULL);
}

/* One stage's solve through the bound backend: 1 optimal (x in *x_out, new ref), 0 not,
 * -1 an error that must propagate. */
static int solve_stage(Kernel *s, PyObject *fn, PyObject *H, PyObject *q, PyObject *A, long *iterations,
                       PyObject **x_out) {
    PyObject *args[3] = {H, q, A};
    *x_out = NULL;
    PyObject *res = PyObject_Vectorcall(fn, args, 3, NULL);
    if (res == NULL) return clear_exception();
    PyObject *status = PyObject_GetAttr(res, s->key_status);
    PyObject *it = PyObject_GetAttr(res, s->key_iterations);
    if (it != NULL) { *iterations += PyLong_AsLong(it); Py_DECREF(it); }
    int ok = status != NULL && PyUnicode_Check(status) && PyUnicode_Compare(status, s->str_optimal) == 0;
    s->refused = !ok && status != NULL && s->str_infeasible != NULL && PyUnicode_Check(status)
        && PyUnicode_Compare(status, s->str_infeasible) == 0;
    Py_XDECREF(status);
    if (ok) {
        *x_out = PyObject_GetAttr(res, s->key_x);
        ok = *x_out != NULL;
    }
    Py_DECREF(res);
    if (PyErr_Occurred()) {
        Py_CLEAR(*x_out);
        return clear_exception();
    }
    return ok;
}

/* run(f_o, grasps, disturbances, jacobians, biases, rotation, alpha, t0) -> Allocation or None:
 * the whole tick, with the solves through the stage backends. None: the numpy
 * path answers (input the kernel does not take, infeasible, a solver failure). */
static PyObject *Kernel_run(Kernel *s, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 8) { PyErr_SetString(PyExc_TypeError, "run takes 8 arguments"); return NULL; }
    const double t0 = PyFloat_AsDouble(args[7]);
    if (t0 == -1.0 && PyErr_Occurred()) return NULL;
    long iterations = 0, grip_iterations = 0;  /* the grip's are not counted (as in core.py) */
    PyObject *x = NULL;
    int ok, code = assemble(s, args);
    if (code == 3 && warm_answer(s, 0, PyArray_DATA(s->H0), s->q0, PyArray_DATA(s->A0), PyArray_DATA(s->h0), s->glb,
                                 s->gub, s->grip_n, s->grip_m, s->gy))
        code = grip_answer(s, 1);  /* the previous tick's working set holds: no solve */
    if (code == 3) {
        ok = solve_stage(s, s->stage0, (PyObject *)s->H0, s->q0, (PyObject *)s->A0, &grip_iterations, &x);
        if (ok < 0) goto error;
        if (!ok) goto fallback;
        code = after_grip(s, x);
        Py_CLEAR(x);
    }
    if (code == 1 && alpha_alone(s)) code = lp_answer(s);  /* no solve needed */
    if (code == 1 && warm_answer(s, 1, NULL, s->q1, PyArray_DATA(s->A1), PyArray_DATA(s->h1), s->lb1, s->ub1,
                                 s->ncols, s->m, s->x))
        code = lp_certified(s);
    if (code == 1) {
        ok = solve_stage(s, s->stage1, Py_None, s->q1, (PyObject *)s->A1, &iterations, &x);
        if (ok < 0) goto error;
        if (!ok && !(s->refused && diagnosable(s))) goto fallback;  /* infeasible: diagnosed here */
        code = ok ? after_lp(s, x) : (s->state = DIAGNOSE);
        Py_CLEAR(x);
    }
    if (code == DIAGNOSE) return diagnosed(s, t0, iterations);
    if (code == 2 && warm_answer(s, 2, PyArray_DATA(s->H2), s->q2, PyArray_DATA(s->A2), PyArray_DATA(s->h2), s->lb1,
                                 s->ub1, s->ny, s->m, s->x))
        code = qp_certified(s);
    if (code == 2) {
        ok = solve_stage(s, s->stage2, (PyObject *)s->H2, s->q2, (PyObject *)s->A2, &iterations, &x);
        if (ok == 0 && s->refused && !s->have_astar && diagnosable(s))  /* alpha fixed: no y meets the rows */
            return s->state = DIAGNOSE, diagnosed(s, t0, iterations);
        if (ok == 0 && s->exact_ready) goto fallback;  /* the numpy path: the exact method, said in warnings */
        if (ok == 0 && s->have_astar && !s->backed_off) {  /* absorb a looser stage 1 once */
            s->backed_off = 1;
            stage2_rows(s, ALPHA_BAND);
            ok = solve_stage(s, s->stage2, (PyObject *)s->H2, s->q2, (PyObject *)s->A2, &iterations, &x);
        }
        if (ok < 0) goto error;
        if (!ok) goto fallback;
        code = after_qp(s, x);
        Py_CLEAR(x);
    }
    if (code == 0) return finish(s, t0, iterations, NULL);
    if (code == ERROR) goto error;
fallback:
    s->state = -1;
    drop_tick_refs(s);
    Py_RETURN_NONE;
error:
    s->state = -1;
    drop_tick_refs(s);
    return NULL;
}

/* ---- construction ----------------------------------------------------------- */

static int int_list(PyObject *seq, int *dst, int n, const char *what) {
    PyObject *f = PySequence_Fast(seq, what);
    if (f == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(f) != n) {
        PyErr_Format(PyExc_ValueError, "%s: %d entries expected", what, n);
        Py_DECREF(f);
        return -1;
    }
    for (int i = 0; i < n; i++) {
        long v = PyLong_AsLong(PySequence_Fast_GET_ITEM(f, i));
        if (v == -1 && PyErr_Occurred()) { Py_DECREF(f); return -1; }
        dst[i] = (int)v;
    }
    Py_DECREF(f);
    return 0;
}

/* o as a float64 C-contiguous array of `size` elements (writeable when asked), new ref or NULL. */
static PyArrayObject *work_array(PyObject *o, npy_intp size, int writeable, const char *what) {
    if (!PyArray_Check(o) || PyArray_TYPE((PyArrayObject *)o) != NPY_DOUBLE
        || !PyArray_IS_C_CONTIGUOUS((PyArrayObject *)o) || !PyArray_ISNOTSWAPPED((PyArrayObject *)o)
        || (writeable && !PyArray_ISWRITEABLE((PyArrayObject *)o)) || PyArray_SIZE((PyArrayObject *)o) != size) {
        PyErr_Format(PyExc_ValueError, "%s: a%s C-contiguous float64 array of %zd entries expected", what,
                     writeable ? " writeable" : "", (Py_ssize_t)size);
        return NULL;
    }
    Py_INCREF(o);
    return (PyArrayObject *)o;
}

/* A copy of `size` doubles of o into dst, or -1 with a ValueError. */
static int copy_structure(PyObject *o, double *dst, npy_intp size, const char *what) {
    PyArrayObject *a = as_doubles(o);
    if (a == NULL || PyArray_SIZE(a) != size) {
        Py_XDECREF(a);
        PyErr_Format(PyExc_ValueError, "%s: %zd numbers expected", what, (Py_ssize_t)size);
        return -1;
    }
    memcpy(dst, PyArray_DATA(a), size * sizeof(double));
    Py_DECREF(a);
    return 0;
}

/* The Tick compute_rows reads: (desired_wrench (6), grasps (k, 3), disturbances (k, 6),
 * rotation (3, 3), jacobians [k], biases [k]); the kernel writes into its arrays. */
static int take_tick(Kernel *s, PyObject *tick) {
    if (!PyTuple_Check(tick) || PyTuple_GET_SIZE(tick) != 6) {
        PyErr_SetString(PyExc_ValueError, "tick: a Tick of six fields expected");
        return -1;
    }
    const npy_intp sizes[4] = {6, 3 * (npy_intp)s->k, 6 * (npy_intp)s->k, 9};
    double **data[4] = {&s->fo, &s->grasp, &s->fext, &s->rot};
    for (int t = 0; t < 4; t++) {
        PyArrayObject *a = work_array(PyTuple_GET_ITEM(tick, t), sizes[t], 0, "tick array");
        if (a == NULL) return -1;
        *data[t] = PyArray_DATA(a);
        Py_DECREF(a);  /* the tick holds it */
    }
    PyObject *jl = PyTuple_GET_ITEM(tick, 4), *bl = PyTuple_GET_ITEM(tick, 5);
    if (!PyList_CheckExact(jl) || !PyList_CheckExact(bl) || PyList_GET_SIZE(jl) != s->k
        || PyList_GET_SIZE(bl) != s->k) {
        PyErr_SetString(PyExc_ValueError, "tick: jacobians and biases lists of k entries expected");
        return -1;
    }
    Py_INCREF(tick); s->tick = tick;
    Py_INCREF(jl); s->tick_jac = jl;
    Py_INCREF(bl); s->tick_bias = bl;
    return 0;
}

static char *init_keywords[] = {
    "k", "p", "ny", "n_alpha", "analytic", "w", "comp", "sets", "n_joints", "limits", "n_var", "lower",
    "upper", "scale", "names", "tick", "rows_type", "A1", "h1", "A2", "h2", "H2", "stage1", "stage2", "q1",
    "q2", "allocation", "method", "solver", "time_limit", "clock", NULL};

/* Kernel(*, k, p, ny, n_alpha, analytic, w, comp, sets, n_joints, limits, n_var, lower, upper,
 *        scale, names, tick, rows_type, A1, h1, A2, h2, H2, stage1, stage2, q1, q2, allocation,
 *        method, solver, time_limit, clock): see coopload/core/kernel.py. limits: (compute_rows, arm,
 * rows, reads_internal) per limit, the variable ones (the first n_var rows) first. */
static int Kernel_init(Kernel *s, PyObject *args, PyObject *kw) {
    int k, p, ny, n_alpha, analytic, n_var;
    double time_limit;
    PyObject *w, *comp, *sets, *n_joints, *limits, *lower, *upper, *scale, *names, *tick, *rows_type;
    PyObject *A1, *h1, *A2, *h2, *H2, *st1, *st2, *q1, *q2, *type, *method, *solver, *clock;
    if (s->mem != NULL) { PyErr_SetString(PyExc_RuntimeError, "Kernel is built once"); return -1; }
    if (!PyArg_ParseTupleAndKeywords(args, kw, "$iiiipOOOOOiOOOO!OO!OOOOOOOOOOUOdO", init_keywords, &k, &p,
                                     &ny, &n_alpha, &analytic, &w, &comp, &sets, &n_joints, &limits, &n_var,
                                     &lower, &upper, &scale, &PyTuple_Type, &names, &tick, &PyType_Type,
                                     &rows_type, &A1, &h1, &A2, &h2, &H2, &st1, &st2, &q1, &q2, &type,
                                     &method, &solver, &time_limit, &clock))
        return -1;
    if (!(time_limit > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "time_limit: > 0 (inf for none)");
        return -1;
    }
    s->time_limit = time_limit;
    if (k < 1 || (p != 1 && p != 6) || ny < 0 || n_alpha < 0 || n_var < 0) {
        PyErr_SetString(PyExc_ValueError, "bad structure");
        return -1;
    }
    PyObject *lf = PySequence_Fast(limits, "limits");
    if (lf == NULL) return -1;
    const int n_limits = s->n_limits = (int)PySequence_Fast_GET_SIZE(lf);
    const int n_rows = s->n_rows = (int)PyTuple_GET_SIZE(names);
    s->k = k; s->n6 = 6 * k; s->p = p; s->per_axis = p == 6; s->ny = ny; s->n_alpha = n_alpha;
    s->nx = ny + n_alpha; s->analytic = analytic; s->n_var = n_var;
    const int n6 = s->n6, nc = s->nx > 0 ? s->nx : 1, np_ = ny + p;
    const size_t doubles = (size_t)n6                             /* w */
        + (size_t)n6 * 6 + (size_t)n6 * p                          /* GW, B */
        + (size_t)n6 * (ny ? ny : 1) + 2 * (size_t)n6               /* Z, f0, offset */
        + (size_t)n6 * np_ + nc + (size_t)n_var * np_ + n_var       /* mmap, x, LM, vrow */
        + 36 + (size_t)n6 * 6                                      /* Ms, GWs */
        + 16 * (size_t)n_rows                                      /* lower, upper, scale, wco, uco, cco */
        + (size_t)n6 * np_ + 4 * (size_t)n6                        /* PM, PO */
        + (size_t)n6 * n6;                                         /* zw */
    const size_t ints = 6 * (size_t)k + (size_t)k * k + 2 * (size_t)n_rows + 2 * (size_t)n_var + 5 * (size_t)n_limits;
    s->mem = PyMem_Calloc(doubles, sizeof(double));
    int *imem = s->comp = PyMem_Calloc(ints, sizeof(int));
    s->jac = PyMem_Calloc(k, sizeof(PyObject *));
    s->bias = PyMem_Calloc(k, sizeof(PyObject *));
    if (!s->mem || !imem || !s->jac || !s->bias) { Py_DECREF(lf); PyErr_NoMemory(); return -1; }
    double *d = s->mem;
    s->w = d; d += n6;
    s->GW = d; d += n6 * 6;
    s->B = d; d += n6 * p;
    s->Z = d; d += n6 * (ny ? ny : 1);
    s->f0 = d; d += n6;
    s->offset = d; d += n6;
    s->mmap = d; d += n6 * np_;
    s->x = d; d += nc;
    s->LM = d; d += (size_t)n_var * np_;
    s->vrow = d; d += n_var;
    s->Ms = d; d += 36;
    s->GWs = d; d += n6 * 6;
    s->lower = d; d += n_rows;
    s->upper = d; d += n_rows;
    s->scale = d; d += n_rows;
    s->wco = d; d += 6 * (size_t)n_rows;
    s->uco = d; d += 6 * (size_t)n_rows;
    s->cco = d; d += n_rows;
    s->PM = d; d += n6 * np_;
    s->PO = d; d += 4 * n6;
    s->zw = d; d += (size_t)n6 * n6;
    imem += k;  /* comp */
    s->all_arms = imem; imem += k;
    s->set_len = imem; imem += k;
    s->set_arms = imem; imem += k * k;
    s->n_joints = imem; imem += k;
    s->nj = imem; imem += k;
    s->row_arm = imem; imem += n_rows;
    s->a_src = imem; imem += 2 * n_var;
    s->limit_len = imem; imem += n_limits;
    s->limit_internal = imem; imem += n_limits;
    s->limit_const = imem; imem += n_limits;
    s->limit_read = imem; imem += n_limits;
    s->limit_jrows = imem; imem += n_limits;
    s->row_joint = imem; imem += n_rows;
    for (int i = 0; i < k; i++) { s->all_arms[i] = i; s->nj[i] = -1; }

    int bad = copy_structure(w, s->w, n6, "w") || copy_structure(lower, s->lower, n_rows, "lower")
        || copy_structure(upper, s->upper, n_rows, "upper") || copy_structure(scale, s->scale, n_rows, "scale")
        || int_list(n_joints, s->n_joints, k, "n_joints");
    s->n_comp = bad ? -1 : (int)PySequence_Size(comp);
    if (!bad && (s->n_comp < 0 || s->n_comp > k || int_list(comp, s->comp, s->n_comp, "comp"))) bad = 1;
    s->ny_int = 6 * (s->n_comp > 1 ? s->n_comp - 1 : 0);
    s->n_press = ny - s->ny_int;  /* lambda columns: Kernel.contact gives them */
    if (!bad && (s->n_press < 0 || (s->n_press && s->n_comp < 1))) {
        PyErr_SetString(PyExc_ValueError, "ny does not match the compensating arms");
        bad = 1;
    }
    if (!bad && PySequence_Size(sets) != k) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "sets: k entries expected");
        bad = 1;
    }
    for (int i = 0; i < k && !bad; i++) {
        PyObject *si = PySequence_GetItem(sets, i);
        const int n = si ? (int)PySequence_Size(si) : -1;
        bad = n < 0 || n > k || int_list(si, s->set_arms + i * k, n, "set");
        Py_XDECREF(si);
        s->set_len[i] = n;
    }
    PyObject *fns = bad ? NULL : PyTuple_New(n_limits);
    int r0 = 0;
    for (int l = 0; l < n_limits && fns; l++) {
        PyObject *fn, *joints = Py_None;
        int arm, len, internal, constant;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(lf, l), "Oiipp|O", &fn, &arm, &len, &internal, &constant,
                              &joints)) {
            bad = 1;
            break;
        }
        if (arm < 0 || arm >= k || len < 0 || r0 + len > n_rows || !PyCallable_Check(fn)) {
            PyErr_SetString(PyExc_ValueError, "bad limit");
            bad = 1;
            break;
        }
        if (joints != Py_None) {  /* Limit.joint_rows: row r is tau_j = J_i^T[j] F + b_i[j], j = joints[r] */
            if (internal || int_list(joints, s->row_joint + r0, len, "joint_rows")) {
                if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "joint_rows: a limit without internal rows");
                bad = 1;
                break;
            }
            for (int r = r0; r < r0 + len && !bad; r++) bad = s->row_joint[r] < 0;
            if (bad) {
                PyErr_SetString(PyExc_ValueError, "joint_rows: joint indices >= 0");
                break;
            }
            s->limit_jrows[l] = 1;
        }
        Py_INCREF(fn);
        PyTuple_SET_ITEM(fns, l, fn);
        s->limit_len[l] = len;
        s->limit_internal[l] = internal;
        s->limit_const[l] = constant;
        s->has_internal |= internal;
        for (int r = r0; r < r0 + len; r++) s->row_arm[r] = arm;
        r0 += len;
    }
    Py_DECREF(lf);
    s->limit_fns = fns;
    if (bad || fns == NULL) { if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "bad structure"); return -1; }
    if (r0 != n_rows || n_var > n_rows) {
        PyErr_SetString(PyExc_ValueError, "limits: their rows must add up to the names, n_var at most that");
        return -1;
    }
    for (int r = 0; r < n_rows; r++)
        if (!(s->scale[r] > 0.0) || !(s->lower[r] <= s->upper[r])) {
            PyErr_SetString(PyExc_ValueError, "rows need lower <= upper and scale > 0");
            return -1;
        }
    /* the stage-1 layout: the upper sides in row order, then the lower sides */
    for (int r = 0; r < n_var; r++) if (isfinite(s->upper[r])) s->a_src[s->m++] = r;
    s->n_up = s->m;
    for (int r = 0; r < n_var; r++) if (isfinite(s->lower[r])) s->a_src[s->m++] = r;
    for (int col = 0; col + 1 < s->n_comp; col++) {  /* Z's identity blocks */
        const int j = s->comp[col + 1];
        for (int a = 0; a < 6; a++) s->Z[(6 * j + a) * ny + 6 * col + a] = 1.0;
    }
    const int m = s->m;
    if (take_tick(s, tick) || !(s->A1 = work_array(A1, (npy_intp)m * s->nx, 1, "A1"))
        || !(s->h1 = work_array(h1, m, 1, "h1")) || !(s->A2 = work_array(A2, (npy_intp)m * ny, 1, "A2"))
        || !(s->h2 = work_array(h2, m, 1, "h2")) || !(s->H2 = work_array(H2, (npy_intp)ny * ny, 1, "H2")))
        return -1;
    PyObject **slots[] = {&s->stage1, &s->stage2, &s->q1, &s->q2, &s->allocation_type, &s->method_name,
                          &s->solver_name, &s->names, &s->clock, &s->rows_type};
    PyObject *vals[] = {st1, st2, q1, q2, type, method, solver, names, clock, rows_type};
    for (size_t t = 0; t < sizeof vals / sizeof vals[0]; t++) {
        Py_INCREF(vals[t]);
        *slots[t] = vals[t];
    }
    s->key_status = PyUnicode_InternFromString("status");
    s->key_x = PyUnicode_InternFromString("x");
    s->key_iterations = PyUnicode_InternFromString("iterations");
    s->key_name = PyUnicode_InternFromString("name");
    s->key_value = PyUnicode_InternFromString("value");
    s->key_limit = PyUnicode_InternFromString("limit");
    s->key_excess = PyUnicode_InternFromString("excess");
    s->str_optimal = PyUnicode_InternFromString("optimal");
    if (!s->key_status || !s->key_x || !s->key_iterations || !s->key_name || !s->key_value
        || !s->key_limit || !s->key_excess || !s->str_optimal)
        return -1;
    s->state = -1;
    return 0;
}

/* contact(*, press_arms, press_dirs, grip_src, grip_up, grip_n, A0, h0, H0, q0, stage0): the
 * lambda columns (arm and object-axes direction per column, ny - 6 (|C| - 1) of them) and the
 * rest grip (its A-rows' source rows, upper sides first; grip_n = 6 (k - 1) variables; the
 * arrays its solve reads; stage0 the grip backend's solve_bound). Once, after Kernel(...). */
static PyObject *Kernel_contact(Kernel *s, PyObject *args, PyObject *kw) {
    static char *keys[] = {"press_arms", "press_dirs", "grip_src", "grip_up", "grip_n", "A0", "h0", "H0", "q0",
                           "stage0", "object_rows", "specs", NULL};
    PyObject *pa, *pd, *gs, *A0, *h0, *H0, *q0, *st0, *orows, *specs;
    int gup, gn;
    if (s->mem == NULL || s->contact_ready) { PyErr_SetString(PyExc_RuntimeError, "contact: once, after init"); return NULL; }
    if (!PyArg_ParseTupleAndKeywords(args, kw, "$OOOiiOOOOOOO", keys, &pa, &pd, &gs, &gup, &gn, &A0, &h0, &H0, &q0,
                                     &st0, &orows, &specs))
        return NULL;
    /* object_rows: per limit None or an (n, 6) array (Limit.object_rows), copied */
    if (PySequence_Size(orows) != s->n_limits) { PyErr_SetString(PyExc_ValueError, "object_rows: one per limit"); return NULL; }
    size_t obj_doubles = 0;
    for (int l = 0; l < s->n_limits; l++) {
        PyObject *o = PySequence_GetItem(orows, l);
        if (o == NULL) return NULL;
        if (o != Py_None) obj_doubles += 6 * (size_t)s->limit_len[l];
        Py_DECREF(o);
    }
    s->limit_obj = PyMem_Calloc(s->n_limits + 1, sizeof(double *));
    s->limit_obj_data = PyMem_Calloc(obj_doubles + 1, sizeof(double));
    if (s->limit_obj == NULL || s->limit_obj_data == NULL) { PyErr_NoMemory(); return NULL; }
    double *od = s->limit_obj_data;
    for (int l = 0; l < s->n_limits; l++) {
        PyObject *o = PySequence_GetItem(orows, l);
        if (o == NULL) return NULL;
        if (o != Py_None) {
            const int bad = copy_structure(o, od, 6 * (npy_intp)s->limit_len[l], "object_rows");
            Py_DECREF(o);
            if (bad) return NULL;
            s->limit_obj[l] = od;
            od += 6 * s->limit_len[l];
        } else {
            Py_DECREF(o);
        }
    }
    const Py_ssize_t gm = PySequence_Size(gs);
    if (gm < 0) return NULL;
    if (gup < 0 || gup > gm || gn != (gm ? 6 * (s->k - 1) : 0) || gn > 48) {
        PyErr_SetString(PyExc_ValueError, "contact: bad grip structure");
        return NULL;
    }
    s->press_arm = PyMem_Calloc(s->n_press + 1 + gm, sizeof(int));
    s->grip_src = s->press_arm + s->n_press + 1;
    s->press_dir = PyMem_Calloc(6 * (size_t)s->n_press + (size_t)s->n6 * (gn + 1) + s->n6, sizeof(double));
    if (!s->press_arm || !s->press_dir) { PyErr_NoMemory(); return NULL; }
    s->Zg = s->press_dir + 6 * s->n_press;
    s->grip = s->Zg + (size_t)s->n6 * (gn + 1);
    if (int_list(pa, s->press_arm, s->n_press, "press_arms")
        || copy_structure(pd, s->press_dir, 6 * (npy_intp)s->n_press, "press_dirs")
        || int_list(gs, s->grip_src, (int)gm, "grip_src"))
        return NULL;
    for (int q = 0; q < s->n_press; q++)
        if (s->press_arm[q] < 0 || s->press_arm[q] >= s->k) { PyErr_SetString(PyExc_ValueError, "press_arms"); return NULL; }
    for (Py_ssize_t a = 0; a < gm; a++)
        if (s->grip_src[a] < 0 || s->grip_src[a] >= s->n_rows) { PyErr_SetString(PyExc_ValueError, "grip_src"); return NULL; }
    for (int col = 0; col + 1 < s->k && gn; col++)  /* Z_all's identity blocks: arm j = col + 1 */
        for (int a = 0; a < 6; a++) s->Zg[(6 * (col + 1) + a) * gn + 6 * col + a] = 1.0;
    s->grip_m = (int)gm;
    s->grip_up = gup;
    s->grip_n = gn;
    if (gm) {
        if (!(s->A0 = work_array(A0, gm * gn, 1, "A0")) || !(s->h0 = work_array(h0, gm, 1, "h0"))
            || !(s->H0 = work_array(H0, (npy_intp)gn * gn, 1, "H0")))
            return NULL;
        if (gn && !PyCallable_Check(st0)) { PyErr_SetString(PyExc_ValueError, "stage0: callable"); return NULL; }
    }
    Py_INCREF(st0); s->stage0 = st0;
    Py_INCREF(q0); s->q0 = q0;
    s->key_grip = PyUnicode_InternFromString("grip");
    s->key_contact_data = PyUnicode_InternFromString("contact_data");
    if (s->key_grip == NULL || s->key_contact_data == NULL) return NULL;
    Py_INCREF(specs);
    s->specs = specs;
    s->contact_ready = 1;
    Py_RETURN_NONE;
}

/* exact(*, lb, ub, finisher): the exact finish (coopload/core/solvers/crossover.py): stage 1's
 * simple bounds (nx each; stage 2's are their first ny) and finisher(stage, x or None) ->
 * (x, certified) or None, the Python crossover for an answer certify_fast does not settle.
 * Once, after Kernel(...) (and contact(...) when it is called). */
static PyObject *Kernel_exact(Kernel *s, PyObject *args, PyObject *kw) {
    static char *keys[] = {"lb", "ub", "finisher", NULL};
    PyObject *lb, *ub, *fin;
    if (s->mem == NULL || s->exact_ready) { PyErr_SetString(PyExc_RuntimeError, "exact: once, after init"); return NULL; }
    if (!PyArg_ParseTupleAndKeywords(args, kw, "$OOO", keys, &lb, &ub, &fin)) return NULL;
    if (!PyCallable_Check(fin)) { PyErr_SetString(PyExc_ValueError, "finisher: callable"); return NULL; }
    const int nx = s->nx, gn = s->grip_n;
    const int n = nx > gn ? nx : gn, m = s->m > s->grip_m ? s->m : s->grip_m;
    const size_t cap = (size_t)m + 2 * (size_t)n;
    /* certify_fast: rows, rw, mu, x2, grad, then its scratch (nnls, onto_rows or the Schur step) */
    const size_t work = cap * n + 2 * cap + 2 * (size_t)n + cap * cap + 3 * cap + (size_t)n * n + (size_t)n * (cap + 2) + 16;
    s->lb1 = PyMem_Calloc(2 * (size_t)nx + 2 * (size_t)gn + work + 3 * (size_t)n + 1, sizeof(double));
    s->iwork = PyMem_Calloc(4 * cap + 3 * cap + 1, sizeof(int));
    if (s->lb1 == NULL || s->iwork == NULL) { PyErr_NoMemory(); return NULL; }
    s->warm_idx = s->iwork + 4 * cap;
    s->warm_cap = (int)cap;
    s->warm_nmax = n;
    s->warm_x = s->lb1 + 2 * (size_t)nx + 2 * (size_t)gn + work;
    for (int t = 0; t < 3; t++) s->warm_n[t] = -1;
    s->ub1 = s->lb1 + nx;
    s->glb = s->ub1 + nx;
    s->gub = s->glb + gn;
    s->ework = s->gub + gn;
    for (int t = 0; t < gn; t++) { s->glb[t] = -HUGE_VAL; s->gub[t] = HUGE_VAL; }
    PyObject *bounds[2] = {lb, ub};
    double *dst[2] = {s->lb1, s->ub1};
    for (int b = 0; b < 2; b++) {  /* infinite entries allowed: not copy_in */
        PyArrayObject *a = as_doubles(bounds[b]);
        const int ok = a != NULL && has_shape(a, nx, -1);
        if (ok) memcpy(dst[b], PyArray_DATA(a), nx * sizeof(double));
        Py_XDECREF(a);
        if (!ok) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "exact: lb, ub of nx entries");
            return NULL;
        }
    }
    Py_INCREF(fin);
    s->finisher = fin;
    s->key_accuracy = PyUnicode_InternFromString("accuracy");
    s->str_exact = PyUnicode_InternFromString("exact");
    s->str_approx = PyUnicode_InternFromString("approximate");
    if (!s->key_accuracy || !s->str_exact || !s->str_approx) return NULL;
    s->exact_ready = 1;
    Py_RETURN_NONE;
}

/* diagnosis(*, memory): the Allocator's Diagnosis memory (diagnose.Diagnosis.memory), whose
 * working sets the kernel tries on an infeasible tick. Once, after exact(...). */
static PyObject *Kernel_diagnosis(Kernel *s, PyObject *args, PyObject *kw) {
    static char *keys[] = {"memory", NULL};
    PyObject *memory;
    if (!s->exact_ready || s->diag_ready) { PyErr_SetString(PyExc_RuntimeError, "diagnosis: once, after exact"); return NULL; }
    if (!PyArg_ParseTupleAndKeywords(args, kw, "$O!", keys, &PyDict_Type, &memory)) return NULL;
    const size_t n = s->nx, m = s->m, big = 2 * n + m + 1;
    /* H, lin, z, lam, then the stages' work: stage 1's two n x n systems, stage 2's KKT */
    const size_t doubles = n * n + n + (n + m) + (n + 2 * m + 1) + 2 * n * n + n + big * big + big;
    s->dwork = PyMem_Calloc(doubles + 1, sizeof(double));
    s->rclass = PyMem_Calloc(3 * m + 2 * n + (size_t)s->n_rows + 1, sizeof(int));
    if (s->dwork == NULL || s->rclass == NULL) { PyErr_NoMemory(); return NULL; }
    s->wrow = s->rclass + m;
    s->seen = s->wrow + m;  /* m or n_rows */
    s->bclass = s->seen + (m > (size_t)s->n_rows ? m : (size_t)s->n_rows);
    s->wbound = s->bclass + n;
    s->str_infeasible = PyUnicode_InternFromString("infeasible");
    if (s->str_infeasible == NULL) return NULL;
    Py_INCREF(memory);
    s->memory = memory;
    s->diag_ready = 1;
    Py_RETURN_NONE;
}

static void Kernel_dealloc(Kernel *s) {
    if (s->jac && s->bias && s->tick_jac) drop_tick_refs(s);
    PyObject **refs[] = {(PyObject **)&s->A1, (PyObject **)&s->h1, (PyObject **)&s->A2, (PyObject **)&s->h2,
                         (PyObject **)&s->H2, &s->tick, &s->tick_jac, &s->tick_bias, &s->limit_fns,
                         &s->stage1, &s->stage2, &s->q1, &s->q2, &s->allocation_type, &s->method_name,
                         &s->solver_name, &s->names, &s->clock, &s->rows_type, &s->key_status, &s->key_x,
                         &s->key_iterations, &s->key_name, &s->key_value, &s->key_limit, &s->key_excess,
                         &s->str_optimal, (PyObject **)&s->A0, (PyObject **)&s->h0, (PyObject **)&s->H0,
                         &s->stage0, &s->q0, &s->key_grip, &s->finisher, &s->key_accuracy, &s->str_exact,
                         &s->str_approx, &s->memory, &s->lp_seen, &s->qp_seen, &s->str_infeasible, &s->specs,
                         &s->key_contact_data};
    for (size_t t = 0; t < sizeof refs / sizeof refs[0]; t++) Py_CLEAR(*refs[t]);
    PyMem_Free(s->press_arm);
    PyMem_Free(s->dwork);
    PyMem_Free(s->rclass);
    PyMem_Free(s->lb1);
    PyMem_Free(s->iwork);
    PyMem_Free(s->limit_obj);
    PyMem_Free(s->limit_obj_data);
    PyMem_Free(s->press_dir);
    PyMem_Free(s->mem);
    PyMem_Free(s->comp);
    PyMem_Free(s->jac);
    PyMem_Free(s->bias);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

static PyMemberDef Kernel_members[] = {  /* the arrays and callables it works with, for benchmarks */
    {"A1", T_OBJECT_EX, offsetof(Kernel, A1), READONLY, "stage 1 rows (m x nx), written each tick"},
    {"h1", T_OBJECT_EX, offsetof(Kernel, h1), READONLY, "stage 1 right-hand side (m)"},
    {"A2", T_OBJECT_EX, offsetof(Kernel, A2), READONLY, "stage 2 rows (m x ny)"},
    {"h2", T_OBJECT_EX, offsetof(Kernel, h2), READONLY, "stage 2 right-hand side (m)"},
    {"H2", T_OBJECT_EX, offsetof(Kernel, H2), READONLY, "stage 2 Hessian (ny x ny)"},
    {"q1", T_OBJECT_EX, offsetof(Kernel, q1), READONLY, "stage 1 linear term"},
    {"q2", T_OBJECT_EX, offsetof(Kernel, q2), READONLY, "stage 2 linear term"},
    {"stage1", T_OBJECT_EX, offsetof(Kernel, stage1), READONLY, "stage 1 solve_bound(H, q, A), or None"},
    {"stage2", T_OBJECT_EX, offsetof(Kernel, stage2), READONLY, "stage 2 solve_bound(H, q, A), or None"},
    {"tick", T_OBJECT_EX, offsetof(Kernel, tick), READONLY, "the Tick the limits read"},
    {NULL, 0, 0, 0, NULL},
};

static PyMethodDef Kernel_methods[] = {
    {"assemble", (PyCFunction)(void (*)(void))Kernel_assemble, METH_FASTCALL,
     "assemble(f_o, grasps, disturbances, jacobians, biases, rotation, alpha) -> code"},
    {"after_lp", (PyCFunction)Kernel_after_lp, METH_O, "after_lp(x) -> code"},
    {"after_grip", (PyCFunction)Kernel_after_grip, METH_O, "after_grip(y) -> code"},
    {"contact", (PyCFunction)(void (*)(void))Kernel_contact, METH_VARARGS | METH_KEYWORDS,
     "contact(*, press_arms, press_dirs, grip_src, grip_up, grip_n, A0, h0, H0, q0, stage0, object_rows, specs)"},
    {"after_qp", (PyCFunction)Kernel_after_qp, METH_O, "after_qp(y) -> code"},
    {"exact", (PyCFunction)(void (*)(void))Kernel_exact, METH_VARARGS | METH_KEYWORDS,
     "exact(*, lb, ub, finisher)"},
    {"diagnosis", (PyCFunction)(void (*)(void))Kernel_diagnosis, METH_VARARGS | METH_KEYWORDS,
     "diagnosis(*, memory)"},
    {"finish", (PyCFunction)(void (*)(void))Kernel_finish, METH_FASTCALL,
     "finish(t0, iterations) -> Allocation or None"},
    {"run", (PyCFunction)(void (*)(void))Kernel_run, METH_FASTCALL,
     "run(f_o, grasps, disturbances, jacobians, biases, rotation, alpha, t0) -> Allocation or None"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "allocator._fastpath.Kernel",
    .tp_basicsize = sizeof(Kernel),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The allocator's compiled per-tick arithmetic (see coopload/core/_fastpath.c).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Kernel_init,
    .tp_dealloc = (destructor)Kernel_dealloc,
    .tp_methods = Kernel_methods,
    .tp_members = Kernel_members,
};

/* certify(H or None, q, A, h, lb, ub, x) -> the certified x, or None: certify_fast on arrays
 * (for the tests: it must agree with coopload/core/solvers/crossover.py's certify). */
static PyObject *module_certify(PyObject *self, PyObject *args) {
    PyObject *o[7];
    if (!PyArg_ParseTuple(args, "OOOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6])) return NULL;
    PyArrayObject *a[7] = {NULL};
    PyObject *out = NULL;
    for (int i = 0; i < 7; i++) {
        if (i == 0 && o[0] == Py_None) continue;
        if ((a[i] = as_doubles(o[i])) == NULL) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "certify: arrays of numbers expected");
            goto done;
        }
    }
    const int n = (int)PyArray_SIZE(a[6]), m = (int)PyArray_SIZE(a[3]);
    if (PyArray_SIZE(a[2]) != (npy_intp)m * n || PyArray_SIZE(a[1]) != n || PyArray_SIZE(a[4]) != n
        || PyArray_SIZE(a[5]) != n || (a[0] && PyArray_SIZE(a[0]) != (npy_intp)n * n)) {
        PyErr_SetString(PyExc_ValueError, "certify: inconsistent shapes");
        goto done;
    }
    const size_t cap = (size_t)m + 2 * (size_t)n;
    double *work = PyMem_Calloc(cap * n + 5 * cap + 2 * (size_t)n + cap * cap + (size_t)n * n + (size_t)n * (cap + 2) + 16, sizeof(double));
    int *iwork = PyMem_Calloc(4 * cap + 1, sizeof(int));
    double *xd;
    PyObject *x = new_vector(n, &xd);
    if (work && iwork && x) {
        memcpy(xd, PyArray_DATA(a[6]), n * sizeof(double));
        if (certify_fast(a[0] ? PyArray_DATA(a[0]) : NULL, PyArray_DATA(a[1]), PyArray_DATA(a[2]), PyArray_DATA(a[3]),
                         PyArray_DATA(a[4]), PyArray_DATA(a[5]), n, m, xd, work, iwork)) {
            out = x;
            x = NULL;
        } else {
            out = Py_None;
            Py_INCREF(out);
        }
    } else if (!PyErr_Occurred()) {
        PyErr_NoMemory();
    }
    Py_XDECREF(x);
    PyMem_Free(work);
    PyMem_Free(iwork);
done:
    for (int i = 0; i < 7; i++) Py_XDECREF(a[i]);
    return out;
}

/* ---- The session's per-arm arithmetic (coopload/streaming/observer.py, session.py) ---- */

/* Element (i, j) of a 2-D double array of any strides. */
static inline double at2(PyArrayObject *a, npy_intp i, npy_intp j) {
    return *(double *)((char *)PyArray_DATA(a) + i * PyArray_STRIDE(a, 0) + j * PyArray_STRIDE(a, 1));
}

static int is_vector(PyObject *o, npy_intp n) {
    PyArrayObject *a = (PyArrayObject *)o;
    return PyArray_CheckExact(o) && PyArray_TYPE(a) == NPY_DOUBLE && PyArray_NDIM(a) == 1 && PyArray_DIM(a, 0) == n
           && PyArray_ISCARRAY_RO(a) && PyArray_ISNOTSWAPPED(a);
}

static int is_matrix(PyObject *o, npy_intp r, npy_intp c) {
    PyArrayObject *a = (PyArrayObject *)o;
    return PyArray_CheckExact(o) && PyArray_TYPE(a) == NPY_DOUBLE && PyArray_NDIM(a) == 2 && PyArray_DIM(a, 0) == r
           && PyArray_DIM(a, 1) == c && PyArray_ISALIGNED(a) && PyArray_ISNOTSWAPPED(a);
}

/* observer_step(integral, r, p0, gain, rnea_p, grav, coriolis, dq, tau, jac, wrist, dt, gain_max) -> r
 *
 * One sample after the first of MomentumObserver.update (whose numpy code is the reference) with the
 * known torque -J^T wrist: p = rnea_p - grav (M dq), base = C^T dq - g + tau - J^T wrist, then the
 * one-term recursion, or n_sub = ceil(K_I,max dt) held sub-steps in closed form. Writes integral in
 * place and returns r as a new array. n joints from r; jac 6 x n, coriolis n x n (any strides).
 * None: an argument of another form (the caller runs the numpy reference). */
static PyObject *module_observer_step(PyObject *self, PyObject *const *a, Py_ssize_t nargs) {
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "observer_step takes 13 arguments");
        return NULL;
    }
    const npy_intp n = PyArray_Check(a[1]) ? PyArray_SIZE((PyArrayObject *)a[1]) : -1;
    if (n < 1 || n > 64 || !is_vector(a[0], n) || !PyArray_ISWRITEABLE((PyArrayObject *)a[0]) || !is_vector(a[1], n) || !is_vector(a[2], n) || !is_vector(a[3], n)
        || !is_vector(a[4], n) || !is_vector(a[5], n) || !is_matrix(a[6], n, n) || !is_vector(a[7], n)
        || !is_vector(a[8], n) || !is_matrix(a[9], 6, n) || !is_vector(a[10], 6)) {
        Py_RETURN_NONE;
    }
    const double step = PyFloat_AsDouble(a[11]), gain_max = PyFloat_AsDouble(a[12]);
    if (PyErr_Occurred()) return NULL;
    double *integral = PyArray_DATA((PyArrayObject *)a[0]);
    const double *r0 = PyArray_DATA((PyArrayObject *)a[1]), *p0 = PyArray_DATA((PyArrayObject *)a[2]),
                 *gain = PyArray_DATA((PyArrayObject *)a[3]), *pr = PyArray_DATA((PyArrayObject *)a[4]),
                 *grav = PyArray_DATA((PyArrayObject *)a[5]), *dq = PyArray_DATA((PyArrayObject *)a[7]),
                 *tau = PyArray_DATA((PyArrayObject *)a[8]), *w = PyArray_DATA((PyArrayObject *)a[10]);
    PyArrayObject *cor = (PyArrayObject *)a[6], *jac = (PyArrayObject *)a[9];
    double *r;
    PyObject *out = new_vector(n, &r);
    if (out == NULL) return NULL;
    double base[64];
    for (npy_intp j = 0; j < n; j++) {
        double ct = 0.0, jw = 0.0;  /* (C^T dq)_j, (J^T w)_j */
        for (npy_intp i = 0; i < n; i++) ct += at2(cor, i, j) * dq[i];
        for (int i = 0; i < 6; i++) jw += at2(jac, i, j) * w[i];
        base[j] = ct - grav[j] + tau[j] - jw;
    }
    const double n_sub = ceil(step * gain_max - 1e-12);
    if (n_sub <= 1) {  /* the formula itself */
        for (npy_intp j = 0; j < n; j++) {
            integral[j] += step * (base[j] + r0[j]);
            r[j] = gain[j] * ((pr[j] - grav[j]) - p0[j] - integral[j]);
        }
        return out;
    }
    const double h = step / n_sub;  /* a gap longer than 1/K_I: see MomentumObserver.update */
    for (npy_intp j = 0; j < n; j++) {
        const double dp = (pr[j] - grav[j]) - p0[j];
        const double r1 = gain[j] * (dp - integral[j] - h * (base[j] + r0[j]));
        r[j] = -base[j] + pow(1.0 - gain[j] * h, n_sub - 1) * (r1 + base[j]);
        integral[j] = dp - r[j] / gain[j];
    }
    return out;
}

/* isolate(jac, tau) -> (J^T)^+ tau (6,) by Cholesky of J J^T, or None where its smallest pivot is
 * not above 1e-6 of the largest (the caller's least squares; coopload/streaming/session.py _isolate). */
static PyObject *module_isolate(PyObject *self, PyObject *const *a, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "isolate takes 2 arguments");
        return NULL;
    }
    const npy_intp n = PyArray_Check(a[1]) ? PyArray_SIZE((PyArrayObject *)a[1]) : -1;
    if (n < 1 || !is_matrix(a[0], 6, n) || !is_vector(a[1], n)) Py_RETURN_NONE;
    PyArrayObject *jac = (PyArrayObject *)a[0];
    const double *tau = PyArray_DATA((PyArrayObject *)a[1]);
    double m[36], f[6];
    for (int i = 0; i < 6; i++) {
        double s = 0.0;
        for (npy_intp k = 0; k < n; k++) s += at2(jac, i, k) * tau[k];
        f[i] = s;
        for (int j = 0; j <= i; j++) {
            double v = 0.0;
            for (npy_intp k = 0; k < n; k++) v += at2(jac, i, k) * at2(jac, j, k);
            m[i * 6 + j] = v;
        }
    }
    double lo = INFINITY, hi = 0.0;
    for (int j = 0; j < 6; j++) {  /* L L^T, L in the lower triangle; pivots: L's diagonal */
        double d = m[j * 6 + j];
        for (int k = 0; k < j; k++) d -= m[j * 6 + k] * m[j * 6 + k];
        if (!(d > 0.0)) Py_RETURN_NONE;
        d = sqrt(d);
        m[j * 6 + j] = d;
        lo = d < lo ? d : lo;
        hi = d > hi ? d : hi;
        for (int i = j + 1; i < 6; i++) {
            double v = m[i * 6 + j];
            for (int k = 0; k < j; k++) v -= m[i * 6 + k] * m[j * 6 + k];
            m[i * 6 + j] = v / d;
        }
    }
    if (!(lo > 1e-6 * hi)) Py_RETURN_NONE;
    for (int i = 0; i < 6; i++) {  /* L y = f, then L^T x = y */
        for (int k = 0; k < i; k++) f[i] -= m[i * 6 + k] * f[k];
        f[i] /= m[i * 6 + i];
    }
    for (int i = 5; i >= 0; i--) {
        for (int k = i + 1; k < 6; k++) f[i] -= m[k * 6 + i] * f[k];
        f[i] /= m[i * 6 + i];
    }
    double *x;
    PyObject *out = new_vector(6, &x);
    if (out != NULL) memcpy(x, f, sizeof f);
    return out;
}

static PyMethodDef module_methods[] = {
    {"certify", module_certify, METH_VARARGS, "certify(H or None, q, A, h, lb, ub, x) -> x or None"},
    {"observer_step", (PyCFunction)(void (*)(void))module_observer_step, METH_FASTCALL,
     "observer_step(integral, r, p0, gain, rnea_p, grav, coriolis, dq, tau, jac, wrist, dt, gain_max) -> r or None"},
    {"isolate", (PyCFunction)(void (*)(void))module_isolate, METH_FASTCALL, "isolate(jac, tau) -> (6,) or None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef fastpath_module = {
    PyModuleDef_HEAD_INIT, "_fastpath", "The allocator's compiled per-tick arithmetic.", -1, module_methods, NULL, NULL,
    NULL, NULL,
};

PyMODINIT_FUNC PyInit__fastpath(void) {
    import_array();
    if (PyType_Ready(&KernelType) < 0) return NULL;
    PyObject *m = PyModule_Create(&fastpath_module);
    if (m == NULL) return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(m, "Kernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
