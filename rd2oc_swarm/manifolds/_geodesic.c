/*
 * Geodesic kernel of the ellipsoid x^T A x = 1, A = diag(1/a^2, 1/b^2, 1/c^2).
 *
 * Plain C99 + math.h, loaded from Python with ctypes (rd2oc_swarm/manifolds/_kernel.py).
 * It is built as a CPython extension module only so that setuptools compiles and
 * installs it next to the package; PyInit__geodesic at the end creates an empty module.
 *
 * Equations, in ambient coordinates, on t in [0, 1] for the geodesic t -> Exp_x(t v):
 *   x' = p,  p' = -(p^T A p / |A x|^2) A x                       (geodesic)
 *   W' = -((W^T A p) / |A x|^2) A x                               (parallel transport)
 *   m'' = -K(x) |v|^2 m,  m(0) = 0, m'(0) = 1,  K = det(A) / |A x|^4   (reduced length m(1) |v|)
 *
 * Integrator: fixed-step explicit Runge-Kutta of order 8, the 12 stages of the 8th-order
 * solution of DOP853 (no error estimate, no dense output). The number of equal steps of one
 * geodesic is n_steps(|v|) (see there): it grows with the length and the largest principal
 * curvature of the surface, so that the endpoint error stays near 1e-13 of the axis scale.
 *
 * After the last step the state is settled onto the surface: one Newton step of the point
 * along the normal, x -= (x^T A x - 1) / (2 |A x|^2) A x, then the velocity and the
 * transported vector lose their (round-off sized) normal components at the new point.
 *
 * Log: Newton shooting from the chord guess with the exact Jacobian of Exp in the end frame
 * (tangential part: identity along the geodesic; perpendicular part: the reduced length m(1)).
 * Early iterations use a quarter of the steps; the last ones use the full count, frozen,
 * and the result is accepted only when |Exp(v) - y| <= tol, m(1) > 0 (before the first
 * conjugate point) and |v| < log_radius.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#if defined(__GNUC__)
#define RD2OC_EXPORT __attribute__((visibility("default")))
#else
#define RD2OC_EXPORT
#endif

/* Parameters of one ellipsoid; mirrored by _kernel.GeoParams (keep the order). */
typedef struct {
    double A[3];        /* 1/a^2, 1/b^2, 1/c^2 */
    double rate;        /* integration steps per unit of geodesic length (kappa_max / theta) */
    double log_radius;  /* log fails for |v| >= log_radius (and chord >= log_radius) */
    double tol_rel;     /* Newton accepts |Exp(v) - y| <= tol_rel * chord + tol_abs */
    double tol_abs;
    double switch_rel;  /* coarse steps until |Exp(v) - y| <= switch_rel * chord */
    int64_t max_iter;   /* Newton iterations in all */
} rd2oc_geo_t;

/* log status codes, mirrored by _kernel.py */
enum { LOG_OK = 0, LOG_CHORD_FAR = 1, LOG_DEGENERATE = 2, LOG_NO_CONVERGENCE = 3,
       LOG_NOT_MINIMIZING = 4, LOG_TOO_LONG = 5 };

/* state layout: x[0..2], p[3..5], then W[6..8] when MODE_W, then m, m' when MODE_M */
enum { MODE_W = 1, MODE_M = 2 };
#define DMAX 11
#define MAX_STEPS 100000000.0

#define A1_0 0.05260015195876773
#define A2_0 0.0197250569845379
#define A2_1 0.0591751709536137
#define A3_0 0.02958758547680685
#define A3_2 0.08876275643042054
#define A4_0 0.2413651341592667
#define A4_2 -0.8845494793282861
#define A4_3 0.924834003261792
#define A5_0 0.037037037037037035
#define A5_3 0.17082860872947386
#define A5_4 0.12546768756682242
#define A6_0 0.037109375
#define A6_3 0.17025221101954405
#define A6_4 0.06021653898045596
#define A6_5 -0.017578125
#define A7_0 0.03709200011850479
#define A7_3 0.17038392571223998
#define A7_4 0.10726203044637328
#define A7_5 -0.015319437748624402
#define A7_6 0.008273789163814023
#define A8_0 0.6241109587160757
#define A8_3 -3.3608926294469414
#define A8_4 -0.868219346841726
#define A8_5 27.59209969944671
#define A8_6 20.154067550477894
#define A8_7 -43.48988418106996
#define A9_0 0.47766253643826434
#define A9_3 -2.4881146199716677
#define A9_4 -0.590290826836843
#define A9_5 21.230051448181193
#define A9_6 15.279233632882423
#define A9_7 -33.28821096898486
#define A9_8 -0.020331201708508627
#define A10_0 -0.9371424300859873
#define A10_3 5.186372428844064
#define A10_4 1.0914373489967295
#define A10_5 -8.149787010746927
#define A10_6 -18.52006565999696
#define A10_7 22.739487099350505
#define A10_8 2.4936055526796523
#define A10_9 -3.0467644718982196
#define A11_0 2.273310147516538
#define A11_3 -10.53449546673725
#define A11_4 -2.0008720582248625
#define A11_5 -17.9589318631188
#define A11_6 27.94888452941996
#define A11_7 -2.8589982771350235
#define A11_8 -8.87285693353063
#define A11_9 12.360567175794303
#define A11_10 0.6433927460157636
#define B0 0.054293734116568765
#define B5 4.450312892752409
#define B6 1.8915178993145003
#define B7 -5.801203960010585
#define B8 0.3111643669578199
#define B9 -0.1521609496625161
#define B10 0.20136540080403034
#define B11 0.04471061572777259


static inline void rhs(const rd2oc_geo_t *s, int mode, double vv, const double *y, double *f)
{
    const double *A = s->A;
    double g0 = A[0] * y[0], g1 = A[1] * y[1], g2 = A[2] * y[2];
    double gg = g0 * g0 + g1 * g1 + g2 * g2;
    double inv = 1.0 / gg;
    double lam = (A[0] * y[3] * y[3] + A[1] * y[4] * y[4] + A[2] * y[5] * y[5]) * inv;
    f[0] = y[3];
    f[1] = y[4];
    f[2] = y[5];
    f[3] = -lam * g0;
    f[4] = -lam * g1;
    f[5] = -lam * g2;
    int j = 6;
    if (mode & MODE_W) {
        double mu = (A[0] * y[6] * y[3] + A[1] * y[7] * y[4] + A[2] * y[8] * y[5]) * inv;
        f[6] = -mu * g0;
        f[7] = -mu * g1;
        f[8] = -mu * g2;
        j = 9;
    }
    if (mode & MODE_M) {
        double K = A[0] * A[1] * A[2] * inv * inv;
        f[j] = y[j + 1];
        f[j + 1] = -K * vv * y[j];
    }
}

/* One step of size h of the 8th-order DOP853 solution (stages generated from the tableau). */
static inline void rk_step(const rd2oc_geo_t *s, int mode, int D, double vv, double *y, double h)
{
    double K[12][DMAX];
    double Y[DMAX];
    rhs(s, mode, vv, y, K[0]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A1_0 * K[0][k]);
    rhs(s, mode, vv, Y, K[1]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A2_0 * K[0][k] + A2_1 * K[1][k]);
    rhs(s, mode, vv, Y, K[2]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A3_0 * K[0][k] + A3_2 * K[2][k]);
    rhs(s, mode, vv, Y, K[3]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A4_0 * K[0][k] + A4_2 * K[2][k] + A4_3 * K[3][k]);
    rhs(s, mode, vv, Y, K[4]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A5_0 * K[0][k] + A5_3 * K[3][k] + A5_4 * K[4][k]);
    rhs(s, mode, vv, Y, K[5]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A6_0 * K[0][k] + A6_3 * K[3][k] + A6_4 * K[4][k] + A6_5 * K[5][k]);
    rhs(s, mode, vv, Y, K[6]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A7_0 * K[0][k] + A7_3 * K[3][k] + A7_4 * K[4][k] + A7_5 * K[5][k] + A7_6 * K[6][k]);
    rhs(s, mode, vv, Y, K[7]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A8_0 * K[0][k] + A8_3 * K[3][k] + A8_4 * K[4][k] + A8_5 * K[5][k] + A8_6 * K[6][k] + A8_7 * K[7][k]);
    rhs(s, mode, vv, Y, K[8]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A9_0 * K[0][k] + A9_3 * K[3][k] + A9_4 * K[4][k] + A9_5 * K[5][k] + A9_6 * K[6][k] + A9_7 * K[7][k] + A9_8 * K[8][k]);
    rhs(s, mode, vv, Y, K[9]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A10_0 * K[0][k] + A10_3 * K[3][k] + A10_4 * K[4][k] + A10_5 * K[5][k] + A10_6 * K[6][k] + A10_7 * K[7][k] + A10_8 * K[8][k] + A10_9 * K[9][k]);
    rhs(s, mode, vv, Y, K[10]);
    for (int k = 0; k < D; ++k) Y[k] = y[k] + h * (A11_0 * K[0][k] + A11_3 * K[3][k] + A11_4 * K[4][k] + A11_5 * K[5][k] + A11_6 * K[6][k] + A11_7 * K[7][k] + A11_8 * K[8][k] + A11_9 * K[9][k] + A11_10 * K[10][k]);
    rhs(s, mode, vv, Y, K[11]);
    for (int k = 0; k < D; ++k) y[k] += h * (B0 * K[0][k] + B5 * K[5][k] + B6 * K[6][k] + B7 * K[7][k] + B8 * K[8][k] + B9 * K[9][k] + B10 * K[10][k] + B11 * K[11][k]);

}

/* Equal steps for a geodesic of length L: n = ceil(rate * L), at least 1. */
static int64_t n_steps(const rd2oc_geo_t *s, double L)
{
    double r = s->rate * L;
    if (!(r < MAX_STEPS)) r = MAX_STEPS;  /* also catches NaN */
    int64_t n = (int64_t)ceil(r);
    return n < 1 ? 1 : n;
}

static void integrate(const rd2oc_geo_t *s, int mode, int D, double vv, double *y, int64_t n)
{
    double h = 1.0 / (double)n;
    for (int64_t i = 0; i < n; ++i) rk_step(s, mode, D, vv, y, h);
}

/* Put the point back on the surface and the vectors back into its tangent plane. */
static void settle(const rd2oc_geo_t *s, int mode, double *y)
{
    const double *A = s->A;
    double g[3], f = -1.0, gg = 0.0;
    for (int k = 0; k < 3; ++k) {
        g[k] = A[k] * y[k];
        f += g[k] * y[k];
        gg += g[k] * g[k];
    }
    double t = f / (2.0 * gg);
    for (int k = 0; k < 3; ++k) y[k] -= t * g[k];
    gg = 0.0;
    for (int k = 0; k < 3; ++k) {
        g[k] = A[k] * y[k];
        gg += g[k] * g[k];
    }
    double dp = (g[0] * y[3] + g[1] * y[4] + g[2] * y[5]) / gg;
    for (int k = 0; k < 3; ++k) y[3 + k] -= dp * g[k];
    if (mode & MODE_W) {
        double dw = (g[0] * y[6] + g[1] * y[7] + g[2] * y[8]) / gg;
        for (int k = 0; k < 3; ++k) y[6 + k] -= dw * g[k];
    }
}

static inline double dot3(const double *a, const double *b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

static inline void cross3(const double *a, const double *b, double *c)
{
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}

/* ------------------------------------------------------------------ exported */

/* Number of integration steps used for a geodesic of length L (for tests and benchmarks). */
RD2OC_EXPORT int64_t rd2oc_geo_steps(const rd2oc_geo_t *s, double L) { return n_steps(s, L); }

/* y[i] = Exp_x[i](v[i]); vel[i] (nullable) = the geodesic's velocity at t = 1. Arrays (n, 3). */
RD2OC_EXPORT void rd2oc_geo_exp(const rd2oc_geo_t *s, int64_t n, const double *x, const double *v,
                                double *y, double *vel)
{
    for (int64_t i = 0; i < n; ++i) {
        double st[6];
        const double *xi = x + 3 * i, *vi = v + 3 * i;
        memcpy(st, xi, 3 * sizeof(double));
        memcpy(st + 3, vi, 3 * sizeof(double));
        double L = sqrt(dot3(vi, vi));
        if (L > 0.0) {
            integrate(s, 0, 6, 0.0, st, n_steps(s, L));
            settle(s, 0, st);
        }
        memcpy(y + 3 * i, st, 3 * sizeof(double));
        if (vel) memcpy(vel + 3 * i, st + 3, 3 * sizeof(double));
    }
}

/* y[i] (nullable) = Exp_x[i](v[i]); wout[i] = w[i] transported along t -> Exp_x[i](t v[i]). */
RD2OC_EXPORT void rd2oc_geo_exp_transport(const rd2oc_geo_t *s, int64_t n, const double *x, const double *v,
                                          const double *w, double *y, double *wout)
{
    for (int64_t i = 0; i < n; ++i) {
        double st[9];
        const double *vi = v + 3 * i;
        memcpy(st, x + 3 * i, 3 * sizeof(double));
        memcpy(st + 3, vi, 3 * sizeof(double));
        memcpy(st + 6, w + 3 * i, 3 * sizeof(double));
        double L = sqrt(dot3(vi, vi));
        if (L > 0.0) {
            integrate(s, MODE_W, 9, 0.0, st, n_steps(s, L));
            settle(s, MODE_W, st);
        }
        if (y) memcpy(y + 3 * i, st, 3 * sizeof(double));
        memcpy(wout + 3 * i, st + 6, 3 * sizeof(double));
    }
}

/* Exp with the reduced-length equation: y, vel, and m(1) (nullable outputs except y). */
RD2OC_EXPORT void rd2oc_geo_exp_jacobi(const rd2oc_geo_t *s, int64_t n, const double *x, const double *v,
                                       double *y, double *vel, double *m1)
{
    for (int64_t i = 0; i < n; ++i) {
        double st[8];
        const double *vi = v + 3 * i;
        memcpy(st, x + 3 * i, 3 * sizeof(double));
        memcpy(st + 3, vi, 3 * sizeof(double));
        st[6] = 0.0;
        st[7] = 1.0;
        double vv = dot3(vi, vi);
        if (vv > 0.0) {
            integrate(s, MODE_M, 8, vv, st, n_steps(s, sqrt(vv)));
            settle(s, 0, st);
        } else {
            st[6] = 1.0;
        }
        memcpy(y + 3 * i, st, 3 * sizeof(double));
        if (vel) memcpy(vel + 3 * i, st + 3, 3 * sizeof(double));
        if (m1) m1[i] = st[6];
    }
}

static int log_one(const rd2oc_geo_t *s, const double *x, const double *y, double *v,
                   int *iters, double *m1out)
{
    const double *A = s->A;
    double d[3] = {y[0] - x[0], y[1] - x[1], y[2] - x[2]};
    v[0] = v[1] = v[2] = 0.0;
    *iters = 0;
    *m1out = 1.0;
    if (d[0] == 0.0 && d[1] == 0.0 && d[2] == 0.0) return LOG_OK;
    double chord = sqrt(dot3(d, d));
    if (chord >= s->log_radius) return LOG_CHORD_FAR;

    double nx[3] = {A[0] * x[0], A[1] * x[1], A[2] * x[2]};
    double gx = sqrt(dot3(nx, nx));
    for (int k = 0; k < 3; ++k) nx[k] /= gx;
    double dn = dot3(d, nx);
    double e[3] = {d[0] - dn * nx[0], d[1] - dn * nx[1], d[2] - dn * nx[2]};
    double te = sqrt(dot3(e, e));
    if (!(te > 1e-12 * chord)) return LOG_DEGENERATE;
    for (int k = 0; k < 3; ++k) e[k] /= te;

    /* length guess: the chord of the normal section's osculating circle at x */
    double kap = (A[0] * e[0] * e[0] + A[1] * e[1] * e[1] + A[2] * e[2] * e[2]) / gx;
    double q = 0.5 * kap * chord;
    double L = q < 1.0 ? 2.0 * asin(q) / kap : 1.5707963267948966 * chord;
    for (int k = 0; k < 3; ++k) v[k] = L * e[k];

    double tol = s->tol_rel * chord + s->tol_abs;
    double switch_tol = s->switch_rel * chord;
    int coarse = n_steps(s, L) >= 4;
    int64_t nfull = 0;
    double Lfull = 0.0;
    double m1 = 0.0;
    int converged = 0;
    int it;
    for (it = 1; it <= s->max_iter; ++it) {
        L = sqrt(dot3(v, v));
        if (!(L > 0.0) || !(L < 4.0 * s->log_radius)) break;
        int64_t nst;
        if (coarse) {
            nst = (n_steps(s, L) + 3) / 4;
        } else {
            if (nfull == 0 || L > Lfull * 1.001) {
                Lfull = L;
                nfull = n_steps(s, L);
            }
            nst = nfull;
        }
        double st[8] = {x[0], x[1], x[2], v[0], v[1], v[2], 0.0, 1.0};
        integrate(s, MODE_M, 8, L * L, st, nst);
        settle(s, 0, st);
        m1 = st[6];
        double r[3] = {y[0] - st[0], y[1] - st[1], y[2] - st[2]};
        double res = sqrt(dot3(r, r));
        if (!coarse && res <= tol) {
            converged = 1;
            break;
        }
        if (coarse && (res <= switch_tol || it >= s->max_iter / 2)) coarse = 0;
        if (!(fabs(m1) > 1e-300)) break;
        /* end frame: T along the geodesic, N = n(y1) x T */
        double p = sqrt(dot3(st + 3, st + 3));
        double T[3] = {st[3] / p, st[4] / p, st[5] / p};
        double ny[3] = {A[0] * st[0], A[1] * st[1], A[2] * st[2]};
        double gy = sqrt(dot3(ny, ny));
        for (int k = 0; k < 3; ++k) ny[k] /= gy;
        double N[3];
        cross3(ny, T, N);
        double da = dot3(r, T), db = dot3(r, N) / m1;
        double ev[3] = {v[0] / L, v[1] / L, v[2] / L}, ep[3];
        cross3(nx, ev, ep);
        for (int k = 0; k < 3; ++k) v[k] += da * ev[k] + db * ep[k];
    }
    *iters = it;
    *m1out = m1;
    if (!converged) return LOG_NO_CONVERGENCE;
    if (!(m1 > 0.0)) return LOG_NOT_MINIMIZING;
    if (!(L < s->log_radius)) return LOG_TOO_LONG;
    return LOG_OK;
}

/* v[i] = Log_x[i](y[i]) with status[i] (LOG_*), iters[i] and m1[i] (both nullable).
   Returns the number of pairs whose status is not LOG_OK. */
RD2OC_EXPORT int64_t rd2oc_geo_log(const rd2oc_geo_t *s, int64_t n, const double *x, const double *y,
                                   double *v, int32_t *status, int32_t *iters, double *m1)
{
    int64_t bad = 0;
    for (int64_t i = 0; i < n; ++i) {
        int it;
        double m;
        int st = log_one(s, x + 3 * i, y + 3 * i, v + 3 * i, &it, &m);
        status[i] = st;
        if (iters) iters[i] = it;
        if (m1) m1[i] = m;
        bad += st != LOG_OK;
    }
    return bad;
}

/* ------------------------------------------------- CPython module (empty) */
static struct PyModuleDef moddef = {
    PyModuleDef_HEAD_INIT, "_geodesic",
    "Geodesic kernel of the ellipsoid: plain C functions loaded with ctypes (see _kernel.py).",
    -1, NULL,
};

PyMODINIT_FUNC PyInit__geodesic(void) { return PyModule_Create(&moddef); }
