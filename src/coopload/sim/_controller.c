/* The simulation controller's per-tick arithmetic, compiled (a CPython extension).
 *
 * It computes what coopload/sim/controller.py's ControlLaw (numpy) computes, in one call a
 * tick: the object wrench F_o^d and the pose error (eqs. 19-20), and for every arm
 * the bias b_i = nle_i + tau0_i - J_i^T (J_i J_i^T)^-1 J_i tau0_i with the posture
 * torque tau0 = K_n (q0 - q) - D_n dq, and, for the arms given an external joint
 * torque, F_i^ext = (J_i J_i^T)^-1 J_i tau_ext,i (the same Cholesky factor).
 * Why compiled: at 1 kHz with the QP in the loop these few hundred flops cost more
 * in numpy calls than in arithmetic (a dozen calls a tick), and the loop's speed
 * target needs them gone. The numpy ControlLaw stays the reference and the fallback.
 *
 *   law = ControlLaw(n_joints=(7, 7), mass=..., inertia=(Ix, Iy, Iz), gravity=(gx, gy, gz),
 *                    p_start=..., p_goal=..., t_move=..., kp_lin=..., kd_lin=..., k_rot=...,
 *                    d_rot=..., null_kp=..., null_kd=..., q_posture=(all arms' joints), bias=out)
 *   f_o, err = law.tick(t, pos, rot, vel6, jacobians, nles, qs, dqs[, tau_ext, f_ext_out])
 *
 * Any number of arms K and joints n_i per arm (sized at construction). The bias is
 * written into ``bias`` (float64, C-contiguous, sum n_i), the array given at
 * construction, so views of it stay valid. The log3 follows Pinocchio 3's
 * (renormalised R, Taylor terms near 0, the Shepperd-style branch near pi) so the
 * two paths agree to the last bit on the rotation error.
 *
 * weld_rod_forces(...) is coopload/sim/weld.py's per-tick product (each grasp weld's multipliers times
 * its constraint rows on the rod's dofs), for the same reason; put_rows and rows_minus are the
 * loop's per-tick copies and the grasps (coopload/sim/simulation.py, controller.py).
 *
 * Matrices are read through their strides (any float64 array); everything else is
 * converted once by numpy. Compile without FMA contraction (setup.py), so the object
 * wrench rounds as the Python floats of the numpy path do.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <float.h>
#include <math.h>
#include <string.h>

static PyObject *LinAlgError = NULL;

/* ---- log3 ------------------------------------------------------------------ */

/* log(R) (rotation vector) of a rotation matrix R (row-major), as pinocchio::log3. */
static void log3(const double *Rin, double *out) {
    const double eps = DBL_EPSILON;
    const double prec = pow(eps, 1.0 / 3.0); /* Pinocchio's TaylorSeriesExpansion precision<2> */
    double c0[3] = {Rin[0], Rin[3], Rin[6]}, c1[3] = {Rin[1], Rin[4], Rin[7]}, c2[3];
    const double n0 = sqrt(c0[0] * c0[0] + c0[1] * c0[1] + c0[2] * c0[2]);
    const double n1 = sqrt(c1[0] * c1[0] + c1[1] * c1[1] + c1[2] * c1[2]);
    for (int e = 0; e < 3; e++) { c0[e] = c0[e] / n0; c1[e] = c1[e] / n1; }
    /* re-orthonormalise: a slightly non-orthogonal R (rounding) still has a proper log */
    c2[0] = c0[1] * c1[2] - c0[2] * c1[1];
    c2[1] = c0[2] * c1[0] - c0[0] * c1[2];
    c2[2] = c0[0] * c1[1] - c0[1] * c1[0];
    c0[0] = c1[1] * c2[2] - c1[2] * c2[1];
    c0[1] = c1[2] * c2[0] - c1[0] * c2[2];
    c0[2] = c1[0] * c2[1] - c1[1] * c2[0];
    double R[9];
    for (int e = 0; e < 3; e++) { R[3 * e] = c0[e]; R[3 * e + 1] = c1[e]; R[3 * e + 2] = c2[e]; }
    const double tr = R[0] + R[4] + R[8];
    const double cosv = (tr - 1.0) / 2.0;
    if (cosv >= -1.0 + prec) {
        const double acos_expansion = sqrt(2.0 * (1.0 - cosv) + eps * eps);
        /* acos loses half the digits near 0: its expansion there, as Pinocchio */
        const double theta = tr <= 3.0 - prec ? (tr >= -1.0 + prec ? acos(cosv) : M_PI - acos_expansion)
                                              : acos_expansion;
        const double a0 = 0.5 * (R[7] - R[5]), a1 = 0.5 * (R[2] - R[6]), a2 = 0.5 * (R[3] - R[1]);
        const double n2 = a0 * a0 + a1 * a1 + a2 * a2;
        const double t = theta >= prec ? theta / sin(theta) : 1.0 + n2 / 6.0 + n2 * n2 * 3.0 / 40.0;
        out[0] = t * a0;
        out[1] = t * a1;
        out[2] = t * a2;
        return;
    }
    /* near pi the antisymmetric part vanishes: the axis from the largest diagonal term */
    double val[3];
    for (int e = 0; e < 3; e++) val[e] = 2.0 * R[4 * e] - tr + 1.0;
    const int i0 = val[0] >= val[1] ? (val[0] >= val[2] ? 0 : 2) : (val[1] >= val[2] ? 1 : 2);
    const int i1 = (i0 + 1) % 3, i2 = (i0 + 2) % 3;
#define RR(a, b) R[3 * (a) + (b)]
    const double s = sqrt(val[i0] + eps + eps * eps) * (RR(i2, i1) >= RR(i1, i2) ? 1.0 : -1.0);
    double axis[3];
    axis[i0] = s / 2.0;
    axis[i1] = 1.0 / (2.0 * s) * (RR(i1, i0) + RR(i0, i1));
    axis[i2] = 1.0 / (2.0 * s) * (RR(i2, i0) + RR(i0, i2));
    const double w = 1.0 / (2.0 * s) * (RR(i2, i1) - RR(i1, i2));
#undef RR
    const double an = sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]);
    const double angle = 2.0 * atan2(an, w);
    for (int e = 0; e < 3; e++) out[e] = angle * (axis[e] / an);
}

/* ---- reading arguments ------------------------------------------------------ */

/* A float64 view of an argument: the array itself when it is one, else numpy's conversion. */
typedef struct {
    PyObject *owned;
    const char *data;
    npy_intp s0, s1;
} View;

static void view_release(View *v) { Py_CLEAR(v->owned); }

/* rows x cols (cols = 0: a vector of rows). name/arm for the error (arm < 0: no index). */
static int view_get(PyObject *o, int rows, int cols, View *v, const char *name, int arm) {
    PyArrayObject *a;
    v->owned = NULL;
    if (PyArray_Check(o) && PyArray_TYPE((PyArrayObject *)o) == NPY_DOUBLE && PyArray_ISALIGNED((PyArrayObject *)o)) {
        a = (PyArrayObject *)o;
    } else {
        v->owned = PyArray_FROM_OTF(o, NPY_DOUBLE, NPY_ARRAY_ALIGNED);
        if (v->owned == NULL) {
            PyErr_Clear();
            if (arm >= 0) PyErr_Format(PyExc_ValueError, "%s[%d]: not an array of numbers", name, arm);
            else PyErr_Format(PyExc_ValueError, "%s: not an array of numbers", name);
            return -1;
        }
        a = (PyArrayObject *)v->owned;
    }
    const int nd = PyArray_NDIM(a);
    const npy_intp *sh = PyArray_DIMS(a);
    int ok = cols ? (nd == 2 && sh[0] == rows && sh[1] == cols) : (nd == 1 && sh[0] == rows);
    if (!ok) {
        char got[64];
        if (nd == 1) snprintf(got, sizeof got, "(%ld,)", (long)sh[0]);
        else if (nd == 2) snprintf(got, sizeof got, "(%ld, %ld)", (long)sh[0], (long)sh[1]);
        else snprintf(got, sizeof got, "with %d dimensions", nd);
        char want[48];
        if (cols) snprintf(want, sizeof want, "(%d, %d)", rows, cols);
        else snprintf(want, sizeof want, "(%d,)", rows);
        if (arm >= 0) PyErr_Format(PyExc_ValueError, "%s[%d]: shape %s; expected %s", name, arm, got, want);
        else PyErr_Format(PyExc_ValueError, "%s: shape %s; expected %s", name, got, want);
        view_release(v);
        return -1;
    }
    v->data = PyArray_BYTES(a);
    v->s0 = PyArray_STRIDES(a)[0];
    v->s1 = cols ? PyArray_STRIDES(a)[1] : 0;
    return 0;
}

#define V1(v, i) (*(const double *)((v).data + (i) * (v).s0))
#define V2(v, i, j) (*(const double *)((v).data + (i) * (v).s0 + (j) * (v).s1))

/* ---- the type ---------------------------------------------------------------- */

typedef struct {
    PyObject_HEAD
    int k, n_total, n_max;
    int *nj, *off;                  /* joints of arm i; its first index in the stacked joints */
    double mass, mkp, mkd, k_rot, d_rot, null_kp, null_kd, t_move;
    double inertia[3], p_start[3], p_goal[3], delta[3], ff_static[3];
    double *kq0;                    /* null_kp q_posture, stacked */
    double *jw;                     /* one arm's J, 6 x n_max row-major (work) */
    double *tau0;                   /* one arm's posture torque (work) */
    PyArrayObject *bias;            /* the output, stacked (owned ref) */
} Law;

static void Law_dealloc(Law *s) {
    PyMem_Free(s->nj);
    PyMem_Free(s->off);
    PyMem_Free(s->kq0);
    PyMem_Free(s->jw);
    PyMem_Free(s->tau0);
    Py_XDECREF(s->bias);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

/* n finite numbers from a sequence into out; name for the error. */
static int read_doubles(PyObject *o, int n, double *out, const char *name) {
    View v;
    if (view_get(o, n, 0, &v, name, -1) < 0) return -1;
    for (int i = 0; i < n; i++) {
        out[i] = V1(v, i);
        if (!isfinite(out[i])) {
            view_release(&v);
            PyErr_Format(PyExc_ValueError, "%s[%d]: not a finite number", name, i);
            return -1;
        }
    }
    view_release(&v);
    return 0;
}

static int read_scalar(PyObject *o, double *out, const char *name, int positive) {
    *out = PyFloat_AsDouble(o);
    if (*out == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        PyErr_Format(PyExc_ValueError, "%s: not a number", name);
        return -1;
    }
    if (!isfinite(*out) || (positive && !(*out > 0.0))) {
        PyErr_Format(PyExc_ValueError, "%s: must be a finite%s number", name, positive ? " positive" : "");
        return -1;
    }
    return 0;
}

static int Law_init(Law *s, PyObject *args, PyObject *kw) {
    static char *names[] = {"n_joints", "mass", "inertia", "gravity", "p_start", "p_goal", "t_move", "kp_lin",
                            "kd_lin", "k_rot", "d_rot", "null_kp", "null_kd", "q_posture", "bias", NULL};
    PyObject *o[15];
    if (!PyArg_ParseTupleAndKeywords(args, kw, "$OOOOOOOOOOOOOOO", names, &o[0], &o[1], &o[2], &o[3], &o[4],
                                     &o[5], &o[6], &o[7], &o[8], &o[9], &o[10], &o[11], &o[12], &o[13], &o[14]))
        return -1;
    if (s->nj != NULL) {
        PyErr_SetString(PyExc_RuntimeError, "ControlLaw: already initialised");
        return -1;
    }
    PyObject *seq = PySequence_Fast(o[0], "n_joints: must be a sequence of joint counts");
    if (seq == NULL) {
        PyErr_Clear();
        PyErr_SetString(PyExc_ValueError, "n_joints: must be a sequence of joint counts");
        return -1;
    }
    const Py_ssize_t k = PySequence_Fast_GET_SIZE(seq);
    if (k < 1 || k > 1024) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "n_joints: one entry per arm, at least one arm");
        return -1;
    }
    s->k = (int)k;
    s->nj = PyMem_Calloc(k, sizeof(int));
    s->off = PyMem_Calloc(k, sizeof(int));
    if (!s->nj || !s->off) {
        Py_DECREF(seq);
        PyErr_NoMemory();
        return -1;
    }
    s->n_total = s->n_max = 0;
    for (Py_ssize_t i = 0; i < k; i++) {
        long n = PyLong_AsLong(PySequence_Fast_GET_ITEM(seq, i));
        if (n == -1 && PyErr_Occurred()) PyErr_Clear();
        if (n < 1 || n > 4096) {
            Py_DECREF(seq);
            PyErr_Format(PyExc_ValueError, "n_joints[%zd]: must be a positive integer", i);
            return -1;
        }
        s->nj[i] = (int)n;
        s->off[i] = s->n_total;
        s->n_total += (int)n;
        if (n > s->n_max) s->n_max = (int)n;
    }
    Py_DECREF(seq);
    double kp_lin, kd_lin, gravity[3];
    if (read_scalar(o[1], &s->mass, "mass", 1) < 0 || read_doubles(o[2], 3, s->inertia, "inertia") < 0 ||
        read_doubles(o[3], 3, gravity, "gravity") < 0 || read_doubles(o[4], 3, s->p_start, "p_start") < 0 ||
        read_doubles(o[5], 3, s->p_goal, "p_goal") < 0 || read_scalar(o[6], &s->t_move, "t_move", 1) < 0 ||
        read_scalar(o[7], &kp_lin, "kp_lin", 0) < 0 || read_scalar(o[8], &kd_lin, "kd_lin", 0) < 0 ||
        read_scalar(o[9], &s->k_rot, "k_rot", 0) < 0 || read_scalar(o[10], &s->d_rot, "d_rot", 0) < 0 ||
        read_scalar(o[11], &s->null_kp, "null_kp", 0) < 0 || read_scalar(o[12], &s->null_kd, "null_kd", 0) < 0)
        return -1;
    s->kq0 = PyMem_Calloc(s->n_total, sizeof(double));
    s->jw = PyMem_Calloc(6 * (size_t)s->n_max, sizeof(double));
    s->tau0 = PyMem_Calloc(s->n_max, sizeof(double));
    if (!s->kq0 || !s->jw || !s->tau0) {
        PyErr_NoMemory();
        return -1;
    }
    if (read_doubles(o[13], s->n_total, s->kq0, "q_posture") < 0) return -1;
    for (int j = 0; j < s->n_total; j++) s->kq0[j] = s->null_kp * s->kq0[j];
    PyObject *b = o[14];
    if (!PyArray_Check(b) || PyArray_TYPE((PyArrayObject *)b) != NPY_DOUBLE || PyArray_NDIM((PyArrayObject *)b) != 1 ||
        PyArray_DIMS((PyArrayObject *)b)[0] != s->n_total || !PyArray_IS_C_CONTIGUOUS((PyArrayObject *)b) ||
        !PyArray_ISWRITEABLE((PyArrayObject *)b)) {
        PyErr_Format(PyExc_ValueError, "bias: must be a writeable C-contiguous float64 array of shape (%d,)",
                     s->n_total);
        return -1;
    }
    Py_INCREF(b);
    s->bias = (PyArrayObject *)b;
    /* the same expressions as the numpy path, in the same order */
    s->mkp = s->mass * kp_lin;
    s->mkd = s->mass * kd_lin;
    for (int e = 0; e < 3; e++) {
        s->delta[e] = s->p_goal[e] - s->p_start[e];
        s->ff_static[e] = s->mass * -gravity[e];
    }
    return 0;
}

/* F_o^d (world axes, at the COM) and the pose error e = (p - p_d, log R). */
static void object_wrench(const Law *s, double t, const double *pos, const double *rot, const double *v6,
                          double *f, double *err) {
    double pd[3], ff[3];
    if (t >= s->t_move) {
        for (int e = 0; e < 3; e++) { pd[e] = s->p_goal[e]; ff[e] = s->ff_static[e]; }
    } else {  /* min-jerk reference */
        const double x = t / s->t_move;
        const double sx = pow(x, 3) * (10 - 15 * x + 6 * x * x);
        const double ds = 30 * pow(x, 2) * pow(1 - x, 2) / s->t_move;
        const double dds = 60 * x * (1 - x) * (1 - 2 * x) / pow(s->t_move, 2);
        const double c = s->mass * dds + s->mkd * ds;
        for (int e = 0; e < 3; e++) {
            pd[e] = s->p_start[e] + sx * s->delta[e];
            ff[e] = c * s->delta[e] + s->ff_static[e];
        }
    }
    double r[3];
    log3(rot, r);  /* R_d = I: log(R R_d^T), world axes */
    const double ex = pos[0] - pd[0], ey = pos[1] - pd[1], ez = pos[2] - pd[2];
    const double wx = v6[3], wy = v6[4], wz = v6[5];
    const double ix = s->inertia[0], iy = s->inertia[1], iz = s->inertia[2], dr = s->d_rot, kr = s->k_rot;
    /* c = w x (I w) - d_rot w, object axes; F_rot = R c - k_rot e_r */
    const double cx = wy * iz * wz - wz * iy * wy - dr * wx;
    const double cy = wz * ix * wx - wx * iz * wz - dr * wy;
    const double cz = wx * iy * wy - wy * ix * wx - dr * wz;
    f[0] = ff[0] - s->mkd * v6[0] - s->mkp * ex;
    f[1] = ff[1] - s->mkd * v6[1] - s->mkp * ey;
    f[2] = ff[2] - s->mkd * v6[2] - s->mkp * ez;
    f[3] = rot[0] * cx + rot[1] * cy + rot[2] * cz - kr * r[0];
    f[4] = rot[3] * cx + rot[4] * cy + rot[5] * cz - kr * r[1];
    f[5] = rot[6] * cx + rot[7] * cy + rot[8] * cz - kr * r[2];
    err[0] = ex; err[1] = ey; err[2] = ez;
    err[3] = r[0]; err[4] = r[1]; err[5] = r[2];
}

/* In place: lower Cholesky factor of the 6 x 6 SPD a (row-major, lower triangle read). 0, or
 * the 1-based column where a pivot is not positive (as LAPACK's info). */
static int cholesky6(double *a) {
    for (int j = 0; j < 6; j++) {
        double d = a[6 * j + j];
        for (int p = 0; p < j; p++) d -= a[6 * j + p] * a[6 * j + p];
        if (!(d > 0.0)) return j + 1;
        d = sqrt(d);
        a[6 * j + j] = d;
        for (int i = j + 1; i < 6; i++) {
            double v = a[6 * i + j];
            for (int p = 0; p < j; p++) v -= a[6 * i + p] * a[6 * j + p];
            a[6 * i + j] = v / d;
        }
    }
    return 0;
}

static void chol_solve6(const double *l, double *x) {
    for (int i = 0; i < 6; i++) {
        double v = x[i];
        for (int p = 0; p < i; p++) v -= l[6 * i + p] * x[p];
        x[i] = v / l[6 * i + i];
    }
    for (int i = 5; i >= 0; i--) {
        double v = x[i];
        for (int p = i + 1; p < 6; p++) v -= l[6 * p + i] * x[p];
        x[i] = v / l[6 * i + i];
    }
}

/* the K sequences of per-arm arrays, each checked for length K */
static PyObject *arm_list(PyObject *o, int k, const char *name) {
    PyObject *seq = PySequence_Fast(o, name);
    if (seq == NULL) {
        PyErr_Clear();
        PyErr_Format(PyExc_ValueError, "%s: must be a sequence of one array per arm", name);
        return NULL;
    }
    if (PySequence_Fast_GET_SIZE(seq) != k) {
        PyErr_Format(PyExc_ValueError, "%s: %zd entries; expected one per arm (%d)", name,
                     PySequence_Fast_GET_SIZE(seq), k);
        Py_DECREF(seq);
        return NULL;
    }
    return seq;
}

static PyObject *Law_tick(Law *s, PyObject *const *args, Py_ssize_t nargs) {
    if (s->nj == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "ControlLaw: not initialised");
        return NULL;
    }
    if (nargs != 8 && nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "tick(t, pos, rot, vel6, jacobians, nles, qs, dqs[, tau_ext, f_ext_out])");
        return NULL;
    }
    double t, pos[3], rot[9], v6[6];
    if (read_scalar(args[0], &t, "t", 0) < 0 || read_doubles(args[1], 3, pos, "pos") < 0 ||
        read_doubles(args[3], 6, v6, "vel6") < 0)
        return NULL;
    {
        View rv;
        if (view_get(args[2], 3, 3, &rv, "rot", -1) < 0) return NULL;
        for (int a = 0; a < 3; a++)
            for (int b = 0; b < 3; b++) rot[3 * a + b] = V2(rv, a, b);
        view_release(&rv);
    }
    PyObject *tau_ext = nargs == 10 ? args[8] : Py_None, *f_out = nargs == 10 ? args[9] : Py_None;
    const int k = s->k;
    PyObject *jacs = NULL, *nles = NULL, *qs = NULL, *dqs = NULL, *tes = NULL, *ret = NULL;
    double *fx = NULL;  /* f_ext_out's rows */
    if (!(jacs = arm_list(args[4], k, "jacobians")) || !(nles = arm_list(args[5], k, "nles")) ||
        !(qs = arm_list(args[6], k, "qs")) || !(dqs = arm_list(args[7], k, "dqs")))
        goto done;
    if (tau_ext != Py_None) {
        if (!(tes = arm_list(tau_ext, k, "tau_ext"))) goto done;
        PyArrayObject *fa = (PyArrayObject *)f_out;
        if (!PyArray_Check(f_out) || PyArray_TYPE(fa) != NPY_DOUBLE || PyArray_NDIM(fa) != 2 ||
            PyArray_DIMS(fa)[0] != k || PyArray_DIMS(fa)[1] != 6 || !PyArray_IS_C_CONTIGUOUS(fa) ||
            !PyArray_ISWRITEABLE(fa)) {
            PyErr_Format(PyExc_ValueError, "f_ext_out: must be a writeable C-contiguous float64 array of shape (%d, 6)",
                         k);
            goto done;
        }
        fx = (double *)PyArray_DATA(fa);
    }
    double *bias = (double *)PyArray_DATA(s->bias);
    for (int i = 0; i < k; i++) {
        const int n = s->nj[i], o = s->off[i];
        View jv, nv, qv, dv, tv;
        int has_te = tes != NULL && PySequence_Fast_GET_ITEM(tes, i) != Py_None;
        if (view_get(PySequence_Fast_GET_ITEM(jacs, i), 6, n, &jv, "jacobians", i) < 0) goto done;
        double *jw = s->jw, *tau0 = s->tau0;
        for (int r = 0; r < 6; r++)
            for (int j = 0; j < n; j++) jw[r * n + j] = V2(jv, r, j);
        view_release(&jv);
        if (view_get(PySequence_Fast_GET_ITEM(qs, i), n, 0, &qv, "qs", i) < 0) goto done;
        if (view_get(PySequence_Fast_GET_ITEM(dqs, i), n, 0, &dv, "dqs", i) < 0) {
            view_release(&qv);
            goto done;
        }
        for (int j = 0; j < n; j++) {  /* posture torque */
            double v = s->kq0[o + j] - s->null_kp * V1(qv, j);
            tau0[j] = v - s->null_kd * V1(dv, j);
        }
        view_release(&qv);
        view_release(&dv);
        double a[36], x[6], xe[6];
        for (int r = 0; r < 6; r++) {  /* J J^T (lower) and J tau0 */
            const double *jr = jw + r * n;
            for (int c = 0; c <= r; c++) {
                const double *jc = jw + c * n;
                double v = 0.0;
                for (int j = 0; j < n; j++) v += jr[j] * jc[j];
                a[6 * r + c] = v;
            }
            double v = 0.0;
            for (int j = 0; j < n; j++) v += jr[j] * tau0[j];
            x[r] = v;
        }
        if (has_te) {
            if (view_get(PySequence_Fast_GET_ITEM(tes, i), n, 0, &tv, "tau_ext", i) < 0) goto done;
            for (int r = 0; r < 6; r++) {
                const double *jr = jw + r * n;
                double v = 0.0;
                for (int j = 0; j < n; j++) v += jr[j] * V1(tv, j);
                xe[r] = v;
            }
            view_release(&tv);
        }
        if (cholesky6(a)) {
            PyErr_Format(LinAlgError, "J J^T of arm %d singular at t = %.3f s (an arm at a singularity)", i, t);
            goto done;
        }
        chol_solve6(a, x);
        if (view_get(PySequence_Fast_GET_ITEM(nles, i), n, 0, &nv, "nles", i) < 0) goto done;
        for (int j = 0; j < n; j++) {  /* b = nle + tau0 - J^T (J J^T)^-1 J tau0 */
            double v = 0.0;
            for (int r = 0; r < 6; r++) v += jw[r * n + j] * x[r];
            bias[o + j] = (V1(nv, j) + tau0[j]) - v;
        }
        view_release(&nv);
        if (has_te) {
            chol_solve6(a, xe);
            memcpy(fx + 6 * i, xe, sizeof xe);
        }
    }
    {
        npy_intp six = 6;
        PyObject *fo = PyArray_SimpleNew(1, &six, NPY_DOUBLE);
        if (fo == NULL) goto done;
        double err[6];
        object_wrench(s, t, pos, rot, v6, (double *)PyArray_DATA((PyArrayObject *)fo), err);
        PyObject *e = PyTuple_New(6);
        if (e == NULL) {
            Py_DECREF(fo);
            goto done;
        }
        for (int c = 0; c < 6; c++) {
            PyObject *fl = PyFloat_FromDouble(err[c]);
            if (fl == NULL) {
                Py_DECREF(fo);
                Py_DECREF(e);
                goto done;
            }
            PyTuple_SET_ITEM(e, c, fl);
        }
        ret = PyTuple_Pack(2, fo, e);
        Py_DECREF(fo);
        Py_DECREF(e);
    }
done:
    Py_XDECREF(jacs);
    Py_XDECREF(nles);
    Py_XDECREF(qs);
    Py_XDECREF(dqs);
    Py_XDECREF(tes);
    return ret;
}

static PyObject *py_log3(PyObject *self, PyObject *arg) {
    View v;
    double r[9], out[3];
    if (view_get(arg, 3, 3, &v, "R", -1) < 0) return NULL;
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) r[3 * a + b] = V2(v, a, b);
    view_release(&v);
    npy_intp three = 3;
    PyObject *res = PyArray_SimpleNew(1, &three, NPY_DOUBLE);
    if (res == NULL) return NULL;
    log3(r, out);
    memcpy(PyArray_DATA((PyArrayObject *)res), out, sizeof out);
    return res;
}

/* weld_rod_forces(efc_force, efc_J, k, nv, rod_dadr, out): row i of out (k, 6) = weld i's
 * multipliers (efc rows 6i .. 6i+5) times their efc_J rows on the rod's 6 dofs (coopload/sim/weld.py). */
static PyObject *py_weld_rod_forces(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "weld_rod_forces(efc_force, efc_J, k, nv, rod_dadr, out)");
        return NULL;
    }
    const long k = PyLong_AsLong(args[2]), nv = PyLong_AsLong(args[3]), rod = PyLong_AsLong(args[4]);
    if (PyErr_Occurred()) return NULL;
    if (k < 1 || nv < 6 || rod < 0 || rod + 6 > nv) {
        PyErr_SetString(PyExc_ValueError, "weld_rod_forces: need k >= 1 and 0 <= rod_dadr <= nv - 6");
        return NULL;
    }
    PyArrayObject *lam = (PyArrayObject *)args[0], *jac = (PyArrayObject *)args[1], *out = (PyArrayObject *)args[5];
    if (!PyArray_Check(args[0]) || PyArray_TYPE(lam) != NPY_DOUBLE || !PyArray_IS_C_CONTIGUOUS(lam) ||
        PyArray_SIZE(lam) < 6 * k) {
        PyErr_Format(PyExc_ValueError, "efc_force: must be a C-contiguous float64 array of at least %ld", 6 * k);
        return NULL;
    }
    if (!PyArray_Check(args[1]) || PyArray_TYPE(jac) != NPY_DOUBLE || !PyArray_IS_C_CONTIGUOUS(jac) ||
        PyArray_SIZE(jac) < 6 * k * nv) {
        PyErr_Format(PyExc_ValueError, "efc_J: must be a dense C-contiguous float64 array of at least %ld",
                     6 * k * nv);
        return NULL;
    }
    if (!PyArray_Check(args[5]) || PyArray_TYPE(out) != NPY_DOUBLE || !PyArray_IS_C_CONTIGUOUS(out) ||
        PyArray_NDIM(out) != 2 || PyArray_DIMS(out)[0] != k || PyArray_DIMS(out)[1] != 6 ||
        !PyArray_ISWRITEABLE(out)) {
        PyErr_Format(PyExc_ValueError, "out: must be a writeable C-contiguous float64 array of shape (%ld, 6)", k);
        return NULL;
    }
    const double *l = PyArray_DATA(lam), *j = PyArray_DATA(jac);
    double *o = PyArray_DATA(out);
    for (long i = 0; i < k; i++)
        for (int c = 0; c < 6; c++) {
            double v = 0.0;
            for (int r = 0; r < 6; r++) v += l[6 * i + r] * j[(6 * i + r) * nv + rod + c];
            o[6 * i + c] = v;
        }
    Py_RETURN_NONE;
}

/* A float64 C-contiguous view of o (o itself, a new reference) or a converted copy; NULL with an error. */
static PyArrayObject *as_doubles(PyObject *o) {
    return (PyArrayObject *)PyArray_FROMANY(o, NPY_DOUBLE, 0, 0, NPY_ARRAY_C_CONTIGUOUS | NPY_ARRAY_ALIGNED);
}

/* put_rows(k, srcs, dsts): for each i, dsts[i]'s k-th block of srcs[i].size doubles = srcs[i]
 * (any array-like; dsts[i]: writeable C-contiguous float64 with at least (k + 1) blocks). The
 * simulation loop's per-tick copies (records, motor commands) in one call instead of one numpy
 * assignment each (coopload/sim/simulation.py). */
static PyObject *py_put_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "put_rows(k, srcs, dsts)");
        return NULL;
    }
    const Py_ssize_t k = PyLong_AsSsize_t(args[0]);
    if (k == -1 && PyErr_Occurred()) return NULL;
    PyObject *srcs = PySequence_Fast(args[1], "srcs: a sequence"), *dsts = NULL;
    if (srcs == NULL) return NULL;
    dsts = PySequence_Fast(args[2], "dsts: a sequence");
    if (dsts == NULL) { Py_DECREF(srcs); return NULL; }
    const Py_ssize_t n = PySequence_Fast_GET_SIZE(srcs);
    if (k < 0 || PySequence_Fast_GET_SIZE(dsts) != n) {
        PyErr_SetString(PyExc_ValueError, "put_rows: need k >= 0 and as many dsts as srcs");
        goto fail;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *d = PySequence_Fast_GET_ITEM(dsts, i);
        PyArrayObject *da = (PyArrayObject *)d;
        if (!PyArray_Check(d) || PyArray_TYPE(da) != NPY_DOUBLE || !PyArray_IS_C_CONTIGUOUS(da) ||
            !PyArray_ISWRITEABLE(da)) {
            PyErr_Format(PyExc_ValueError, "dsts[%zd]: must be a writeable C-contiguous float64 array", i);
            goto fail;
        }
        PyArrayObject *sa = as_doubles(PySequence_Fast_GET_ITEM(srcs, i));
        if (sa == NULL) goto fail;
        const npy_intp m = PyArray_SIZE(sa);
        if ((k + 1) * m > PyArray_SIZE(da)) {
            PyErr_Format(PyExc_ValueError, "dsts[%zd]: %zd doubles, too few for block %zd of %zd", i,
                         (Py_ssize_t)PyArray_SIZE(da), k, (Py_ssize_t)m);
            Py_DECREF(sa);
            goto fail;
        }
        memcpy((double *)PyArray_DATA(da) + k * m, PyArray_DATA(sa), (size_t)m * sizeof(double));
        Py_DECREF(sa);
    }
    Py_DECREF(srcs);
    Py_DECREF(dsts);
    Py_RETURN_NONE;
fail:
    Py_DECREF(srcs);
    Py_DECREF(dsts);
    return NULL;
}

/* rows_minus(a, b, out): out[i] = a[i] - b for a (K, 3), b (3,), out (K, 3) writeable C-contiguous
 * float64 (the grasps r_i = flange_i - COM: numpy's broadcasting subtract costs more than it does). */
static PyObject *py_rows_minus(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "rows_minus(a, b, out)");
        return NULL;
    }
    PyArrayObject *out = (PyArrayObject *)args[2];
    if (!PyArray_Check(args[2]) || PyArray_TYPE(out) != NPY_DOUBLE || !PyArray_IS_C_CONTIGUOUS(out) ||
        PyArray_NDIM(out) != 2 || PyArray_DIMS(out)[1] != 3 || !PyArray_ISWRITEABLE(out)) {
        PyErr_SetString(PyExc_ValueError, "out: must be a writeable C-contiguous float64 array of shape (K, 3)");
        return NULL;
    }
    const npy_intp kk = PyArray_DIMS(out)[0];
    PyArrayObject *a = as_doubles(args[0]), *b = NULL;
    if (a == NULL) return NULL;
    b = as_doubles(args[1]);
    if (b == NULL) { Py_DECREF(a); return NULL; }
    if (PyArray_SIZE(a) != 3 * kk || PyArray_SIZE(b) != 3) {
        PyErr_Format(PyExc_ValueError, "rows_minus: a must have shape (%zd, 3) and b (3,)", (Py_ssize_t)kk);
        Py_DECREF(a);
        Py_DECREF(b);
        return NULL;
    }
    const double *pa = PyArray_DATA(a), *pb = PyArray_DATA(b);
    double *po = PyArray_DATA(out);
    for (npy_intp i = 0; i < kk; i++)
        for (int c = 0; c < 3; c++) po[3 * i + c] = pa[3 * i + c] - pb[c];
    Py_DECREF(a);
    Py_DECREF(b);
    Py_RETURN_NONE;
}

static PyObject *Law_get_n_joints(Law *s, void *closure) {
    PyObject *t = PyTuple_New(s->k);
    if (t == NULL) return NULL;
    for (int i = 0; i < s->k; i++) PyTuple_SET_ITEM(t, i, PyLong_FromLong(s->nj[i]));
    return t;
}

static PyGetSetDef Law_getset[] = {
    {"n_joints", (getter)Law_get_n_joints, NULL, "joints per arm", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyMethodDef Law_methods[] = {
    {"tick", (PyCFunction)(void (*)(void))Law_tick, METH_FASTCALL,
     "tick(t, pos, rot, vel6, jacobians, nles, qs, dqs[, tau_ext, f_ext_out]) -> (f_o, err)\n\n"
     "Writes every arm's bias into the construction's ``bias``; with tau_ext (one entry per arm,\n"
     "None or n_i torques) writes F_i^ext into f_ext_out's row i for the arms given one."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject LawType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "sim._controller.ControlLaw",
    .tp_basicsize = sizeof(Law),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The controller's compiled per-tick arithmetic (see coopload/sim/_controller.c).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Law_init,
    .tp_dealloc = (destructor)Law_dealloc,
    .tp_methods = Law_methods,
    .tp_getset = Law_getset,
};

static PyMethodDef module_methods[] = {
    {"log3", py_log3, METH_O, "log3(R) -> rotation vector (3,), as pinocchio.log3"},
    {"weld_rod_forces", (PyCFunction)(void (*)(void))py_weld_rod_forces, METH_FASTCALL,
     "weld_rod_forces(efc_force, efc_J, k, nv, rod_dadr, out): each weld's force on the rod's dofs (coopload/sim/weld.py)"},
    {"put_rows", (PyCFunction)(void (*)(void))py_put_rows, METH_FASTCALL,
     "put_rows(k, srcs, dsts): block k of each dsts[i] (float64, C-contiguous) = srcs[i]"},
    {"rows_minus", (PyCFunction)(void (*)(void))py_rows_minus, METH_FASTCALL,
     "rows_minus(a, b, out): out[i] = a[i] - b, a (K, 3), b (3,)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef controller_module = {
    PyModuleDef_HEAD_INIT, "_controller", "The simulation controller's compiled per-tick arithmetic.", -1,
    module_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__controller(void) {
    import_array();
    if (PyType_Ready(&LawType) < 0) return NULL;
    PyObject *linalg = PyImport_ImportModule("numpy.linalg");
    if (linalg == NULL) return NULL;
    LinAlgError = PyObject_GetAttrString(linalg, "LinAlgError");
    Py_DECREF(linalg);
    if (LinAlgError == NULL) return NULL;
    PyObject *m = PyModule_Create(&controller_module);
    if (m == NULL) return NULL;
    Py_INCREF(&LawType);
    if (PyModule_AddObject(m, "ControlLaw", (PyObject *)&LawType) < 0) {
        Py_DECREF(&LawType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
