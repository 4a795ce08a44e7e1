/*
 * Geodesic kernel of the ellipsoid x^T A x = 1, A = diag(1/a^2, 1/b^2, 1/c^2).
 *
 * Plain C99 + math.h, loaded from Python with ctypes (rd2oc_swarm/manifolds/_kernel.py).
 * It is built as a CPython extension module only so that setuptools compiles and installs
 * it next to the package; PyInit__geodesic at the end creates an empty module.
 *
 * Equations, in ambient coordinates, on t in [0, 1] for the geodesic t -> Exp_x(t v):
 *   x' = p,  p' = -(p^T A p / |A x|^2) A x                              (geodesic)
 *   W' = -((W^T A p) / |A x|^2) A x                                      (parallel transport)
 *   m'' = -K(x) |v|^2 m, m(0) = 0, m'(0) = 1, K = det(A) / |A x|^4      (reduced length m(1) |v|)
 *
 * Integrator: fixed-step explicit Runge-Kutta of order 8, the 12 stages of the 8th-order
 * solution of DOP853 (no error estimate, no dense output). A geodesic of length L takes
 * n = ceil(rate * L) equal steps, rate = kappa / step angle, kappa the surface's largest
 * principal curvature (set by the Python side): the ambient direction turns by at most the
 * step angle per step, whatever the shape.
 *
 * After the last step the state is settled onto the surface: one Newton step of the point
 * along the normal, x -= (x^T A x - 1) / (2 |A x|^2) A x, then the velocity and the
 * transported vector lose their normal components at the new point (corrections of the
 * size of the integration error).
 *
 * Batches run LW geodesics side by side ("lanes"): every arithmetic operation is done
 * lane by lane in the same order as for a single geodesic, so a result does not depend on
 * the batch it came in (bit for bit); the lanes only hide the latency of one geodesic's
 * dependent stages. A lane that finishes takes the next geodesic.
 *
 * Log: Newton shooting from the chord guess with the exact Jacobian of Exp in the end frame
 * (along the geodesic: identity; across it: the reduced length m(1)), in a trust region.
 * Early iterations take a quarter of the steps; then the full count, frozen. A pair is
 * accepted when |Exp(v) - y| <= tol at full steps, or when the last full-step Newton
 * correction d is so small that the quadratic remainder 10 kappa (1 + kappa L) |d|^2 is
 * below tol; and only if m(1) > 0 (before the first conjugate point) and |v| < log_radius.
 * When shooting from the chord fails, a continuation along targets moving from x to y
 * is tried (see continuation()).
 *
 * Failing pairs stop as soon as their outcome is known. The lower bound is exact; the other
 * two rules leave margins (on 3e5 random pairs over 11 shapes they changed no pair's
 * acceptance, and a vector only where the continuation then took another path, by < 1e-13):
 * - before shooting, when a lower bound of the distance (lower_bound()) is already at
 *   least log_radius: no answer could be accepted (LOG_FAR);
 * - when a shot is so close to convergence (residual <= switch_tol, a full Newton step)
 *   that its end is known, and that end cannot be accepted: m(1) <= -REJECT_M1, or
 *   |v| - 10 |d| >= (1 + REJECT_LENGTH_REL) log_radius with |m(1)| >= REJECT_M1_LENGTH;
 * - when full-step iterations stop reducing the residual (STALL_ITER in a row without
 *   halving the best residual so far): Newton is cycling, the shot has failed.
 * The continuation still follows a rejected or failed shot from the chord, as before.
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
    double kappa;       /* largest principal curvature, max(a, b, c) / min(a, b, c)^2 */
    double rate;        /* integration steps per unit of geodesic length */
    double log_radius;  /* log fails for |v| >= log_radius (and chord >= log_radius) */
    double tol_rel;     /* Newton accepts |Exp(v) - y| <= tol_rel * chord + tol_abs */
    double tol_abs;
    double switch_rel;  /* quarter steps until |Exp(v) - y| <= switch_rel * chord */
    int64_t max_iter;   /* Newton iterations per shot */
} rd2oc_geo_t;

/* log status codes, mirrored by _kernel.py */
enum { LOG_OK = 0, LOG_CHORD_FAR = 1, LOG_DEGENERATE = 2, LOG_NO_CONVERGENCE = 3,
       LOG_NOT_MINIMIZING = 4, LOG_TOO_LONG = 5, LOG_FAR = 6 };

/* modes: which equations ride along with the geodesic (x[0..2], p[3..5]) */
enum { MODE_X = 0, MODE_W = 1, MODE_M = 2 };  /* +W[6..8] / +m, m' [6..7] */
#define DMAX 9
#define LW 4                /* lanes of a batch */
#define MAX_STEPS 1e8       /* step cap per geodesic (|v| ~ 1e7 / rate) */
#define TRUST_ANGLE 0.5     /* Newton turns the direction by at most this (radians) */
#define ACCEPT_SAFETY 10.0  /* factor on the quadratic remainder estimate */
#define CONT_ITER 12        /* Newton iterations per intermediate continuation target */
#define CONT_MAX_TRIES 32   /* continuation shots per pair */
#define STALL_ITER 6        /* full-step iterations without halving the best residual: failed */
#define REJECT_M1 1e-2      /* a nearly converged shot with m(1) <= -REJECT_M1 is past a conjugate point */
#define REJECT_M1_LENGTH 1e-3       /* the length rule needs |m(1)| at least this (a stable end) */
#define REJECT_LENGTH_REL 1e-4      /* ... and |v| - 10 |d| >= (1 + this) log_radius */
#define FAR_REL 1e-6        /* LOG_FAR when the lower bound is >= (1 + FAR_REL) log_radius */

/* DOP853 (Dormand & Prince; Hairer, Norsett & Wanner) 8th-order solution: A[i][j] for the
   12 stages and the weights B[j], the nonzero ones only. Copied with full precision (Python's
   repr of each double, which round-trips exactly) from scipy 1.17.1,
   scipy.integrate._ivp.dop853_coefficients (A[:12, :12] and B), by a small script that
   printed these lines and the stage lines of DEFINE_RK8_STEP below. */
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

/* ------------------------------------------------------ right-hand sides and RK steps */
/* State of NL lanes: component k of lane l at y[k * NL + l]. */

#define LANE_LOOP(NL, D, BODY) \
    for (int k = 0; k < (D); ++k) \
        for (int l = 0; l < (NL); ++l) { \
            const int i = k * (NL) + l; \
            BODY; \
        }

/* geodesic: x' = p, p' = -lam A x */
#define DEFINE_RHS_X(NAME, NL) \
static inline void NAME(const rd2oc_geo_t *s, const double *vv, const double *y, double *f) \
{ \
    const double A0 = s->A[0], A1 = s->A[1], A2 = s->A[2]; \
    (void)vv; \
    for (int l = 0; l < (NL); ++l) { \
        double g0 = A0 * y[0 * (NL) + l], g1 = A1 * y[1 * (NL) + l], g2 = A2 * y[2 * (NL) + l]; \
        double p0 = y[3 * (NL) + l], p1 = y[4 * (NL) + l], p2 = y[5 * (NL) + l]; \
        double inv = 1.0 / (g0 * g0 + g1 * g1 + g2 * g2); \
        double lam = (A0 * p0 * p0 + A1 * p1 * p1 + A2 * p2 * p2) * inv; \
        f[0 * (NL) + l] = p0; f[1 * (NL) + l] = p1; f[2 * (NL) + l] = p2; \
        f[3 * (NL) + l] = -lam * g0; f[4 * (NL) + l] = -lam * g1; f[5 * (NL) + l] = -lam * g2; \
    } \
}

/* geodesic + parallel transport of W */
#define DEFINE_RHS_XW(NAME, NL) \
static inline void NAME(const rd2oc_geo_t *s, const double *vv, const double *y, double *f) \
{ \
    const double A0 = s->A[0], A1 = s->A[1], A2 = s->A[2]; \
    (void)vv; \
    for (int l = 0; l < (NL); ++l) { \
        double g0 = A0 * y[0 * (NL) + l], g1 = A1 * y[1 * (NL) + l], g2 = A2 * y[2 * (NL) + l]; \
        double p0 = y[3 * (NL) + l], p1 = y[4 * (NL) + l], p2 = y[5 * (NL) + l]; \
        double w0 = y[6 * (NL) + l], w1 = y[7 * (NL) + l], w2 = y[8 * (NL) + l]; \
        double inv = 1.0 / (g0 * g0 + g1 * g1 + g2 * g2); \
        double lam = (A0 * p0 * p0 + A1 * p1 * p1 + A2 * p2 * p2) * inv; \
        double mu = (A0 * w0 * p0 + A1 * w1 * p1 + A2 * w2 * p2) * inv; \
        f[0 * (NL) + l] = p0; f[1 * (NL) + l] = p1; f[2 * (NL) + l] = p2; \
        f[3 * (NL) + l] = -lam * g0; f[4 * (NL) + l] = -lam * g1; f[5 * (NL) + l] = -lam * g2; \
        f[6 * (NL) + l] = -mu * g0; f[7 * (NL) + l] = -mu * g1; f[8 * (NL) + l] = -mu * g2; \
    } \
}

/* geodesic + reduced length m'' = -K |v|^2 m (vv[l] = |v|^2) */
#define DEFINE_RHS_XM(NAME, NL) \
static inline void NAME(const rd2oc_geo_t *s, const double *vv, const double *y, double *f) \
{ \
    const double A0 = s->A[0], A1 = s->A[1], A2 = s->A[2], detA = A0 * A1 * A2; \
    for (int l = 0; l < (NL); ++l) { \
        double g0 = A0 * y[0 * (NL) + l], g1 = A1 * y[1 * (NL) + l], g2 = A2 * y[2 * (NL) + l]; \
        double p0 = y[3 * (NL) + l], p1 = y[4 * (NL) + l], p2 = y[5 * (NL) + l]; \
        double inv = 1.0 / (g0 * g0 + g1 * g1 + g2 * g2); \
        double lam = (A0 * p0 * p0 + A1 * p1 * p1 + A2 * p2 * p2) * inv; \
        f[0 * (NL) + l] = p0; f[1 * (NL) + l] = p1; f[2 * (NL) + l] = p2; \
        f[3 * (NL) + l] = -lam * g0; f[4 * (NL) + l] = -lam * g1; f[5 * (NL) + l] = -lam * g2; \
        f[6 * (NL) + l] = y[7 * (NL) + l]; \
        f[7 * (NL) + l] = -(detA * inv * inv * vv[l]) * y[6 * (NL) + l]; \
    } \
}

/* One step of size h[l] per lane of the DOP853 8th-order solution. The stage lines are
   generated from the tableau (nonzero coefficients only, in index order). */
#define DEFINE_RK8_STEP(NAME, NL, D, RHS) \
static void NAME(const rd2oc_geo_t *s, const double *vv, const double *h, double *y) \
{ \
    double K[12][(D) * (NL)]; \
    double Y[(D) * (NL)]; \
    RHS(s, vv, y, K[0]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A1_0 * K[0][i])); \
    RHS(s, vv, Y, K[1]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A2_0 * K[0][i] + A2_1 * K[1][i])); \
    RHS(s, vv, Y, K[2]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A3_0 * K[0][i] + A3_2 * K[2][i])); \
    RHS(s, vv, Y, K[3]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A4_0 * K[0][i] + A4_2 * K[2][i] + A4_3 * K[3][i])); \
    RHS(s, vv, Y, K[4]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A5_0 * K[0][i] + A5_3 * K[3][i] + A5_4 * K[4][i])); \
    RHS(s, vv, Y, K[5]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A6_0 * K[0][i] + A6_3 * K[3][i] + A6_4 * K[4][i] + A6_5 * K[5][i])); \
    RHS(s, vv, Y, K[6]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A7_0 * K[0][i] + A7_3 * K[3][i] + A7_4 * K[4][i] + A7_5 * K[5][i] + A7_6 * K[6][i])); \
    RHS(s, vv, Y, K[7]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A8_0 * K[0][i] + A8_3 * K[3][i] + A8_4 * K[4][i] + A8_5 * K[5][i] + A8_6 * K[6][i] + A8_7 * K[7][i])); \
    RHS(s, vv, Y, K[8]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A9_0 * K[0][i] + A9_3 * K[3][i] + A9_4 * K[4][i] + A9_5 * K[5][i] + A9_6 * K[6][i] + A9_7 * K[7][i] + A9_8 * K[8][i])); \
    RHS(s, vv, Y, K[9]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A10_0 * K[0][i] + A10_3 * K[3][i] + A10_4 * K[4][i] + A10_5 * K[5][i] + A10_6 * K[6][i] + A10_7 * K[7][i] + A10_8 * K[8][i] + A10_9 * K[9][i])); \
    RHS(s, vv, Y, K[10]); \
    LANE_LOOP(NL, D, Y[i] = y[i] + h[l] * (A11_0 * K[0][i] + A11_3 * K[3][i] + A11_4 * K[4][i] + A11_5 * K[5][i] + A11_6 * K[6][i] + A11_7 * K[7][i] + A11_8 * K[8][i] + A11_9 * K[9][i] + A11_10 * K[10][i])); \
    RHS(s, vv, Y, K[11]); \
    LANE_LOOP(NL, D, y[i] += h[l] * (B0 * K[0][i] + B5 * K[5][i] + B6 * K[6][i] + B7 * K[7][i] + B8 * K[8][i] + B9 * K[9][i] + B10 * K[10][i] + B11 * K[11][i])); \
}

DEFINE_RHS_X(rhs_x_1, 1)
DEFINE_RHS_XW(rhs_xw_1, 1)
DEFINE_RHS_XM(rhs_xm_1, 1)
DEFINE_RHS_X(rhs_x_L, LW)
DEFINE_RHS_XW(rhs_xw_L, LW)
DEFINE_RHS_XM(rhs_xm_L, LW)
DEFINE_RK8_STEP(step_x_1, 1, 6, rhs_x_1)
DEFINE_RK8_STEP(step_xw_1, 1, 9, rhs_xw_1)
DEFINE_RK8_STEP(step_xm_1, 1, 8, rhs_xm_1)
DEFINE_RK8_STEP(step_x_L, LW, 6, rhs_x_L)
DEFINE_RK8_STEP(step_xw_L, LW, 9, rhs_xw_L)
DEFINE_RK8_STEP(step_xm_L, LW, 8, rhs_xm_L)

static int mode_dim(int mode) { return mode == MODE_W ? 9 : mode == MODE_M ? 8 : 6; }

static void step_lanes(const rd2oc_geo_t *s, int mode, const double *vv, const double *h, double *y)
{
    switch (mode) {
    case MODE_W: step_xw_L(s, vv, h, y); break;
    case MODE_M: step_xm_L(s, vv, h, y); break;
    default: step_x_L(s, vv, h, y); break;
    }
}

/* ------------------------------------------------------------------ helpers */

static inline double dot3(const double *a, const double *b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

static inline void cross3(const double *a, const double *b, double *c)
{
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}

/* Equal steps for a geodesic of length L: n = ceil(rate * L), at least 1, at most MAX_STEPS;
   1 for a non-finite L (garbage in, NaN out, quickly). */
static int64_t n_steps(const rd2oc_geo_t *s, double L)
{
    double r = s->rate * L;
    if (!isfinite(r)) return 1;
    if (r > MAX_STEPS) r = MAX_STEPS;
    int64_t n = (int64_t)ceil(r);
    return n < 1 ? 1 : n;
}

/* n equal steps of one geodesic (state st, contiguous, layout as one lane). */
static void integrate_one(const rd2oc_geo_t *s, int mode, double vv, double *st, int64_t n)
{
    double h = 1.0 / (double)n;
    switch (mode) {
    case MODE_W: for (int64_t i = 0; i < n; ++i) step_xw_1(s, &vv, &h, st); break;
    case MODE_M: for (int64_t i = 0; i < n; ++i) step_xm_1(s, &vv, &h, st); break;
    default: for (int64_t i = 0; i < n; ++i) step_x_1(s, &vv, &h, st); break;
    }
}

/* Put the point back on the surface and the vectors back into its tangent plane. */
static void settle(const rd2oc_geo_t *s, int mode, double *st)
{
    const double *A = s->A;
    double g[3], f = -1.0, gg = 0.0;
    for (int k = 0; k < 3; ++k) {
        g[k] = A[k] * st[k];
        f += g[k] * st[k];
        gg += g[k] * g[k];
    }
    double t = f / (2.0 * gg);
    for (int k = 0; k < 3; ++k) st[k] -= t * g[k];
    gg = 0.0;
    for (int k = 0; k < 3; ++k) {
        g[k] = A[k] * st[k];
        gg += g[k] * g[k];
    }
    double dp = dot3(g, st + 3) / gg;
    for (int k = 0; k < 3; ++k) st[3 + k] -= dp * g[k];
    if (mode == MODE_W) {
        double dw = dot3(g, st + 6) / gg;
        for (int k = 0; k < 3; ++k) st[6 + k] -= dw * g[k];
    }
}

/* Lanes: a lane holds one geodesic being integrated; idle lanes integrate a parked state
   (a point of the surface at rest, h = 0), which changes nothing. */
typedef struct {
    double y[DMAX * LW];
    double vv[LW], h[LW];
    int64_t left[LW];   /* steps left; 0 when idle */
    int mode, D;
} lanes_t;

static void lanes_init(lanes_t *L, const rd2oc_geo_t *s, int mode)
{
    memset(L, 0, sizeof *L);
    L->mode = mode;
    L->D = mode_dim(mode);
    for (int l = 0; l < LW; ++l) L->y[l] = 1.0 / sqrt(s->A[0]);  /* (a, 0, 0), p = 0 */
    if (mode == MODE_M)
        for (int l = 0; l < LW; ++l) L->y[7 * LW + l] = 1.0;
}

static void lanes_load(lanes_t *L, int l, const double *st, double vv, int64_t n)
{
    for (int k = 0; k < L->D; ++k) L->y[k * LW + l] = st[k];
    L->vv[l] = vv;
    L->h[l] = 1.0 / (double)n;
    L->left[l] = n;
}

static void lanes_park(lanes_t *L, int l)
{
    for (int k = 3; k < L->D; ++k) L->y[k * LW + l] = 0.0;
    L->h[l] = 0.0;
    L->left[l] = 0;
}

static void lanes_get(const lanes_t *L, int l, double *st)
{
    for (int k = 0; k < L->D; ++k) st[k] = L->y[k * LW + l];
}

/* Step all lanes until at least one finishes; returns a bit mask of the finished lanes. */
static int lanes_run(lanes_t *L, const rd2oc_geo_t *s)
{
    int64_t m = 0;
    for (int l = 0; l < LW; ++l)
        if (L->left[l] > 0 && (m == 0 || L->left[l] < m)) m = L->left[l];
    if (m == 0) return 0;
    for (int64_t i = 0; i < m; ++i) step_lanes(s, L->mode, L->vv, L->h, L->y);
    int done = 0;
    for (int l = 0; l < LW; ++l)
        if (L->left[l] > 0) {
            L->left[l] -= m;
            if (L->left[l] == 0) done |= 1 << l;
        }
    return done;
}

/* ---------------------------------------------------------------- Exp, transport */

typedef struct {
    int mode;
    const double *x, *v, *w;       /* inputs, (n, 3); w for MODE_W */
    double *y, *vel, *wout, *m1;   /* outputs, nullable */
} expjob_t;

static void exp_start(const expjob_t *J, int64_t i, double *st, double *vv)
{
    memcpy(st, J->x + 3 * i, 3 * sizeof(double));
    memcpy(st + 3, J->v + 3 * i, 3 * sizeof(double));
    if (J->mode == MODE_W) memcpy(st + 6, J->w + 3 * i, 3 * sizeof(double));
    if (J->mode == MODE_M) {
        st[6] = 0.0;
        st[7] = 1.0;
    }
    *vv = dot3(st + 3, st + 3);
}

static void exp_finish(const rd2oc_geo_t *s, const expjob_t *J, int64_t i, double *st, int moved)
{
    if (moved) settle(s, J->mode, st);
    else if (J->mode == MODE_M) st[6] = 1.0;  /* m(1) of the zero vector: the limit */
    if (J->y) memcpy(J->y + 3 * i, st, 3 * sizeof(double));
    if (J->vel) memcpy(J->vel + 3 * i, st + 3, 3 * sizeof(double));
    if (J->wout) memcpy(J->wout + 3 * i, st + 6, 3 * sizeof(double));
    if (J->m1) J->m1[i] = st[6];
}

static void run_exp(const rd2oc_geo_t *s, const expjob_t *J, int64_t n)
{
    double st[DMAX], vv;
    if (n == 1) {
        exp_start(J, 0, st, &vv);
        if (vv != 0.0) integrate_one(s, J->mode, vv, st, n_steps(s, sqrt(vv)));
        exp_finish(s, J, 0, st, vv != 0.0);
        return;
    }
    lanes_t L;
    int64_t item[LW];
    lanes_init(&L, s, J->mode);
    int64_t next = 0;
    for (;;) {
        for (int l = 0; l < LW; ++l) {
            while (L.left[l] == 0 && next < n) {
                int64_t i = next++;
                exp_start(J, i, st, &vv);
                if (vv != 0.0) {
                    lanes_load(&L, l, st, vv, n_steps(s, sqrt(vv)));
                    item[l] = i;
                } else {
                    exp_finish(s, J, i, st, 0);
                }
            }
        }
        int done = lanes_run(&L, s);
        if (!done) break;
        for (int l = 0; l < LW; ++l)
            if (done & (1 << l)) {
                lanes_get(&L, l, st);
                exp_finish(s, J, item[l], st, 1);
                lanes_park(&L, l);
            }
    }
}

/* ------------------------------------------------------------------------- Log */

/* One Newton shot: state between integrations. */
typedef struct {
    const double *x, *y;   /* base point, target */
    double nx[3];          /* unit normal at x */
    double tol, switch_tol;
    double v[3], L;        /* current iterate and its length */
    double m1;             /* m(1) of the last evaluated iterate */
    int coarse;            /* quarter steps */
    int coarse_only;       /* quarter steps throughout (continuation's intermediate targets) */
    int64_t max_iter, it, nfull;
    double Lfull;
    double best_res;       /* smallest full-step residual so far */
    int stall;             /* full-step iterations since best_res last halved */
} shot_t;

/* SHOT_REJECTED: not converged yet, but so close that its end is known to be unacceptable
   (past a conjugate point, or at least log_radius long). */
enum { SHOT_RUN = 1, SHOT_CONVERGED = 2, SHOT_FAILED = 3, SHOT_REJECTED = 4 };

static void shot_init(shot_t *S, const rd2oc_geo_t *s, const double *x, const double *nx,
                      const double *y, const double *v, double tol, double switch_tol,
                      int64_t max_iter, int coarse_only)
{
    S->x = x;
    S->y = y;
    memcpy(S->nx, nx, sizeof S->nx);
    memcpy(S->v, v, sizeof S->v);
    S->L = sqrt(dot3(v, v));
    S->tol = tol;
    S->switch_tol = switch_tol;
    S->max_iter = max_iter;
    S->coarse_only = coarse_only;
    S->coarse = coarse_only || n_steps(s, S->L) >= 4;
    S->it = 0;
    S->nfull = 0;
    S->Lfull = 0.0;
    S->m1 = 0.0;
    S->best_res = INFINITY;
    S->stall = 0;
}

/* The integration the shot needs next: initial state (x, v, m = 0, m' = 1), |v|^2, steps. */
static int64_t shot_next(const rd2oc_geo_t *s, shot_t *S, double *st, double *vv)
{
    int64_t n;
    if (S->coarse) {
        n = (n_steps(s, S->L) + 3) / 4;
    } else {
        if (S->nfull == 0 || S->L > S->Lfull * 1.001) {
            S->Lfull = S->L;
            S->nfull = n_steps(s, S->L);
        }
        n = S->nfull;
    }
    memcpy(st, S->x, 3 * sizeof(double));
    memcpy(st + 3, S->v, 3 * sizeof(double));
    st[6] = 0.0;
    st[7] = 1.0;
    *vv = S->L * S->L;
    return n;
}

/* Take the settled end state of the integration of S->v; decide or update v. */
static int shot_update(const rd2oc_geo_t *s, shot_t *S, const double *st)
{
    const double *A = s->A;
    const double *y = S->y;
    int full = !S->coarse || S->coarse_only;
    S->it += 1;
    S->m1 = st[6];
    double r[3] = {y[0] - st[0], y[1] - st[1], y[2] - st[2]};
    double res = sqrt(dot3(r, r));
    if (full && res <= S->tol) return SHOT_CONVERGED;
    if (S->it >= S->max_iter || !(fabs(S->m1) > 1e-300)) return SHOT_FAILED;
    if (full && !S->coarse_only) {
        if (res < 0.5 * S->best_res) {
            S->best_res = res;
            S->stall = 0;
        } else if (++S->stall >= STALL_ITER) {
            return SHOT_FAILED;
        }
    }
    /* end frame: T along the geodesic, N = n(Exp(v)) x T */
    double p = sqrt(dot3(st + 3, st + 3));
    double T[3] = {st[3] / p, st[4] / p, st[5] / p};
    double ny[3] = {A[0] * st[0], A[1] * st[1], A[2] * st[2]};
    double gy = sqrt(dot3(ny, ny));
    for (int k = 0; k < 3; ++k) ny[k] /= gy;
    double N[3];
    cross3(ny, T, N);
    double L = S->L;
    double da = dot3(r, T), db = dot3(r, N) / S->m1;
    /* trust region: turn the direction by at most TRUST_ANGLE, change the length by at most half */
    double lim = 1.0;
    if (fabs(db) > TRUST_ANGLE * L) lim = TRUST_ANGLE * L / fabs(db);
    if (fabs(da) > 0.5 * L && 0.5 * L / fabs(da) < lim) lim = 0.5 * L / fabs(da);
    if (!S->coarse_only && lim == 1.0 && res <= S->switch_tol) {
        /* Newton's end is within about |d| of v (plus the quarter-step error while coarse) */
        if (S->m1 <= -REJECT_M1) return SHOT_REJECTED;
        if (fabs(S->m1) >= REJECT_M1_LENGTH &&
            L - 10.0 * sqrt(da * da + db * db) >= (1.0 + REJECT_LENGTH_REL) * s->log_radius)
            return SHOT_REJECTED;
    }
    double e[3] = {S->v[0] / L, S->v[1] / L, S->v[2] / L}, ep[3];
    cross3(S->nx, e, ep);
    for (int k = 0; k < 3; ++k) S->v[k] += lim * (da * e[k] + db * ep[k]);
    S->L = sqrt(dot3(S->v, S->v));
    if (!(S->L > 0.0) || !(S->L < 4.0 * s->log_radius)) return SHOT_FAILED;
    if (full && !S->coarse_only && lim == 1.0 && res <= S->switch_tol) {
        /* a small residual (so tangent to the surface to second order), and Newton's
           remainder after this correction, about |D2 Exp| |d|^2 / 2, is below tol */
        double d2 = da * da + db * db;
        if (ACCEPT_SAFETY * s->kappa * (1.0 + s->kappa * L) * d2 <= S->tol) return SHOT_CONVERGED;
    }
    if (S->coarse && !S->coarse_only && (res <= S->switch_tol || S->it >= S->max_iter / 2)) S->coarse = 0;
    return SHOT_RUN;
}

/* Runs a shot to its end; returns SHOT_CONVERGED, SHOT_FAILED or SHOT_REJECTED. */
static int shoot_scalar(const rd2oc_geo_t *s, shot_t *S)
{
    for (;;) {
        double st[8], vv;
        int64_t n = shot_next(s, S, st, &vv);
        integrate_one(s, MODE_M, vv, st, n);
        settle(s, MODE_M, st);
        int r = shot_update(s, S, st);
        if (r != SHOT_RUN) return r;
    }
}

/* The first-order guess for Log_x(t): tangent projection of the chord, with the length of
   the arc of the normal section's osculating circle at x. Returns 0 when the chord is normal. */
static int chord_guess(const rd2oc_geo_t *s, const double *x, const double *nx, double gx,
                       const double *t, double *v)
{
    const double *A = s->A;
    double d[3] = {t[0] - x[0], t[1] - x[1], t[2] - x[2]};
    double chord = sqrt(dot3(d, d));
    double dn = dot3(d, nx);
    double e[3] = {d[0] - dn * nx[0], d[1] - dn * nx[1], d[2] - dn * nx[2]};
    double te = sqrt(dot3(e, e));
    if (!(te > 1e-12 * chord)) return 0;
    for (int k = 0; k < 3; ++k) e[k] /= te;
    double kap = (A[0] * e[0] * e[0] + A[1] * e[1] * e[1] + A[2] * e[2] * e[2]) / gx;
    double q = 0.5 * kap * chord;
    double L = q < 1.0 ? 2.0 * asin(q) / kap : 1.5707963267948966 * chord;
    for (int k = 0; k < 3; ++k) v[k] = L * e[k];
    return 1;
}

/* Fallback when the shot from the chord fails: continuation along the targets
   t(lam) = x + lam (y - x) scaled radially onto the surface, lam from 0 to 1, each shot
   started from the previous solution (intermediate ones at quarter steps to 1e-6); the lam
   step halves on failure and doubles on success. Every intermediate solution must stay
   minimizing (m(1) > 0, |v| < log_radius), else it gives up. Returns 1 with v = Log_x(y)
   on success. */
static int continuation(const rd2oc_geo_t *s, const double *x, const double *nx, double gx,
                        const double *y, double chord, double *v, double *m1, int64_t *iters)
{
    const double *A = s->A;
    double lam = 0.0, dl = 0.25;
    double vp[3] = {0.0, 0.0, 0.0}, cp = 0.0;
    for (int tries = 0; tries < CONT_MAX_TRIES && lam < 1.0; ++tries) {
        double lt = lam + dl < 1.0 ? lam + dl : 1.0;
        int last = lt == 1.0;
        double t[3], g[3];
        for (int k = 0; k < 3; ++k) t[k] = last ? y[k] : x[k] + lt * (y[k] - x[k]);
        if (!last) {
            double f = A[0] * t[0] * t[0] + A[1] * t[1] * t[1] + A[2] * t[2] * t[2];
            if (!(f > 1e-6)) return 0;  /* the chord passes (almost) through the centre */
            f = 1.0 / sqrt(f);
            for (int k = 0; k < 3; ++k) t[k] *= f;
        }
        for (int k = 0; k < 3; ++k) g[k] = t[k] - x[k];
        double ct = sqrt(dot3(g, g));
        int ok = 1;
        if (cp == 0.0) ok = chord_guess(s, x, nx, gx, t, v);
        else for (int k = 0; k < 3; ++k) v[k] = vp[k] * (ct / cp);
        if (ok) {
            shot_t S;
            if (last) shot_init(&S, s, x, nx, t, v, s->tol_rel * chord + s->tol_abs, s->switch_rel * chord, s->max_iter, 0);
            else shot_init(&S, s, x, nx, t, v, 1e-6 * ct, 0.0, CONT_ITER, 1);
            int r = shoot_scalar(s, &S);
            int conv = r == SHOT_CONVERGED;
            *iters += S.it;
            memcpy(v, S.v, sizeof S.v);
            *m1 = S.m1;
            /* a converged shot past a conjugate point or log_radius: the targets have left the
               ball where Log is unique, and y (further along) most likely too */
            if (r == SHOT_REJECTED || (conv && !(S.m1 > 0.0 && S.L < s->log_radius))) return 0;
            ok = conv;
        }
        if (ok) {
            lam = lt;
            memcpy(vp, v, sizeof vp);
            cp = ct;
            dl *= 2.0;
        } else {
            dl *= 0.5;
            if (dl < 1.0 / 1024.0) return 0;
        }
    }
    return lam == 1.0;
}

/* A lower bound of the distance from x to y on the surface, which lies outside the open ball
   of radius r = the smallest semi-axis around the centre (each bound is checked in the tests):
   - the shortest path from x to y outside that ball: the chord if it misses the ball, else
     the two tangent segments and the arc between them;
   - r times the angle between x / axes and y / axes: the linear map x -> r x / axes takes
     the surface onto the sphere of radius r and shortens every curve. */
static double lower_bound(const rd2oc_geo_t *s, const double *x, const double *y)
{
    const double *A = s->A;
    double amax = A[0] > A[1] ? A[0] : A[1];
    if (A[2] > amax) amax = A[2];
    double r = 1.0 / sqrt(amax);
    double c[3], u[3], w[3];
    cross3(x, y, c);
    double phi = atan2(sqrt(dot3(c, c)), dot3(x, y));
    double rx = sqrt(dot3(x, x)), ry = sqrt(dot3(y, y));
    double ax = rx > r ? acos(r / rx) : 0.0, ay = ry > r ? acos(r / ry) : 0.0;
    double d[3] = {y[0] - x[0], y[1] - x[1], y[2] - x[2]};
    double wrap = sqrt(dot3(d, d));
    if (phi > ax + ay)
        wrap = sqrt(fmax(rx * rx - r * r, 0.0)) + sqrt(fmax(ry * ry - r * r, 0.0)) + r * (phi - ax - ay);
    for (int k = 0; k < 3; ++k) {
        double sa = sqrt(A[k]);
        u[k] = x[k] * sa;
        w[k] = y[k] * sa;
    }
    cross3(u, w, c);
    double scaled = r * atan2(sqrt(dot3(c, c)), dot3(u, w));
    return wrap > scaled ? wrap : scaled;
}

/* Per pair: set up the shot from the chord, or decide at once (returns a LOG_* status then,
   -1 when a shot is needed). */
static int log_begin(const rd2oc_geo_t *s, const double *x, const double *y, shot_t *S, double *v)
{
    const double *A = s->A;
    double d[3] = {y[0] - x[0], y[1] - x[1], y[2] - x[2]};
    v[0] = v[1] = v[2] = 0.0;
    if (d[0] == 0.0 && d[1] == 0.0 && d[2] == 0.0) return LOG_OK;
    double chord = sqrt(dot3(d, d));
    if (chord >= s->log_radius) return LOG_CHORD_FAR;
    double nx[3] = {A[0] * x[0], A[1] * x[1], A[2] * x[2]};
    double gx = sqrt(dot3(nx, nx));
    for (int k = 0; k < 3; ++k) nx[k] /= gx;
    if (!chord_guess(s, x, nx, gx, y, v)) return LOG_DEGENERATE;
    if (lower_bound(s, x, y) >= (1.0 + FAR_REL) * s->log_radius) return LOG_FAR;
    shot_init(S, s, x, nx, y, v, s->tol_rel * chord + s->tol_abs, s->switch_rel * chord, s->max_iter, 0);
    return -1;
}

/* Per pair, after the shot from the chord (r: its SHOT_* end): accept, or fall back to
   continuation. */
static int log_end(const rd2oc_geo_t *s, shot_t *S, int r, double *v, double *m1, int64_t *iters)
{
    *iters = S->it;
    memcpy(v, S->v, sizeof S->v);
    *m1 = S->m1;
    if (r == SHOT_CONVERGED && S->m1 > 0.0 && S->L < s->log_radius) return LOG_OK;
    int status = r == SHOT_FAILED ? LOG_NO_CONVERGENCE : !(S->m1 > 0.0) ? LOG_NOT_MINIMIZING : LOG_TOO_LONG;
    const double *x = S->x, *y = S->y;
    double d[3] = {y[0] - x[0], y[1] - x[1], y[2] - x[2]};
    double gx = sqrt(s->A[0] * s->A[0] * x[0] * x[0] + s->A[1] * s->A[1] * x[1] * x[1] + s->A[2] * s->A[2] * x[2] * x[2]);
    double vc[3], mc = 0.0;
    if (continuation(s, x, S->nx, gx, y, sqrt(dot3(d, d)), vc, &mc, iters)) {
        memcpy(v, vc, sizeof vc);
        *m1 = mc;
        return LOG_OK;
    }
    return status;
}

/* ------------------------------------------------------------------ exported */

/* Number of integration steps for a geodesic of length L (for tests and benchmarks). */
RD2OC_EXPORT int64_t rd2oc_geo_steps(const rd2oc_geo_t *s, double L) { return n_steps(s, L); }

/* out[i] = the lower bound of dist(x[i], y[i]) that LOG_FAR uses (for messages and tests). */
RD2OC_EXPORT void rd2oc_geo_lower_bound(const rd2oc_geo_t *s, int64_t n, const double *x, const double *y, double *out)
{
    for (int64_t i = 0; i < n; ++i) out[i] = lower_bound(s, x + 3 * i, y + 3 * i);
}

/* y[i] = Exp_x[i](v[i]); vel[i] (nullable) = velocity at t = 1. Arrays (n, 3). */
RD2OC_EXPORT void rd2oc_geo_exp(const rd2oc_geo_t *s, int64_t n, const double *x, const double *v,
                                double *y, double *vel)
{
    expjob_t J = {MODE_X, x, v, NULL, y, vel, NULL, NULL};
    run_exp(s, &J, n);
}

/* y[i] (nullable) = Exp_x[i](v[i]); wout[i] = w[i] transported along t -> Exp_x[i](t v[i]). */
RD2OC_EXPORT void rd2oc_geo_exp_transport(const rd2oc_geo_t *s, int64_t n, const double *x, const double *v,
                                          const double *w, double *y, double *wout)
{
    expjob_t J = {MODE_W, x, v, w, y, NULL, wout, NULL};
    run_exp(s, &J, n);
}

/* Exp with the reduced-length equation: y, vel (nullable) and m(1) (nullable). */
RD2OC_EXPORT void rd2oc_geo_exp_jacobi(const rd2oc_geo_t *s, int64_t n, const double *x, const double *v,
                                       double *y, double *vel, double *m1)
{
    expjob_t J = {MODE_M, x, v, NULL, y, vel, NULL, m1};
    run_exp(s, &J, n);
}

/* v[i] = Log_x[i](y[i]) with status[i] (LOG_*), Newton iterations iters[i] and m1[i] (both
   nullable). Where status[i] != LOG_OK, v[i] is the last iterate (for messages only).
   Returns the number of pairs whose status is not LOG_OK. */
RD2OC_EXPORT int64_t rd2oc_geo_log(const rd2oc_geo_t *s, int64_t n, const double *x, const double *y,
                                   double *v, int32_t *status, int32_t *iters, double *m1)
{
    int64_t bad = 0;
    shot_t S[LW];
    if (n == 1) {  /* one pair: no lanes */
        int64_t its = 0;
        double m = 1.0;
        int code = log_begin(s, x, y, &S[0], v);
        if (code < 0) code = log_end(s, &S[0], shoot_scalar(s, &S[0]), v, &m, &its);
        status[0] = code;
        if (iters) iters[0] = (int32_t)its;
        if (m1) m1[0] = m;
        return code != LOG_OK;
    }
    int64_t item[LW];
    lanes_t L;
    lanes_init(&L, s, MODE_M);
    int64_t next = 0;
    for (;;) {
        for (int l = 0; l < LW; ++l) {
            while (L.left[l] == 0 && next < n) {
                int64_t i = next++;
                int st0 = log_begin(s, x + 3 * i, y + 3 * i, &S[l], v + 3 * i);
                if (st0 >= 0) {
                    status[i] = st0;
                    if (iters) iters[i] = 0;
                    if (m1) m1[i] = 1.0;
                    bad += st0 != LOG_OK;
                    continue;
                }
                double st[8], vv;
                int64_t ns = shot_next(s, &S[l], st, &vv);
                lanes_load(&L, l, st, vv, ns);
                item[l] = i;
            }
        }
        int done = lanes_run(&L, s);
        if (!done) break;
        for (int l = 0; l < LW; ++l) {
            if (!(done & (1 << l))) continue;
            double st[8], vv;
            lanes_get(&L, l, st);
            settle(s, MODE_M, st);
            int r = shot_update(s, &S[l], st);
            if (r == SHOT_RUN) {
                int64_t ns = shot_next(s, &S[l], st, &vv);
                lanes_load(&L, l, st, vv, ns);
                continue;
            }
            int64_t i = item[l], its;
            double m;
            int code = log_end(s, &S[l], r, v + 3 * i, &m, &its);
            status[i] = code;
            if (iters) iters[i] = (int32_t)its;
            if (m1) m1[i] = m;
            bad += code != LOG_OK;
            lanes_park(&L, l);
        }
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
