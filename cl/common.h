/* Shared helpers for every radfoam_cl stage.
 *
 * Compile-time options (passed by radfoam_cl/device.py as -D):
 *   SH_DEGREE   0..3, spherical-harmonic degree of the colour field
 *
 * PoCL (PyPI build, LLVM 14) turns fma/mad/fmin/fmax/dot/cross into slow library
 * calls, so everything here is written with plain arithmetic and ternaries.
 */
#ifndef RADFOAM_COMMON_H
#define RADFOAM_COMMON_H

/* Contraction into FMA would make a*b - c*d differ between two tets that test the
 * same edge; the traversal's watertightness relies on bit-identical edge tests. */
#pragma OPENCL FP_CONTRACT OFF

/* Every helper is inlined: PoCL's LLVM otherwise keeps the large ones (step_geometry,
 * the segment integral) as calls that pass their struct results through the stack,
 * and cannot drop what a caller does not use (the forward has no use for the
 * integral's moments). */
#ifdef PLAIN_INLINE /* Oclgrind (device.py): its interpreter lacks an intrinsic inlining emits */
#define INLINE static inline
#else
#define INLINE inline __attribute__((always_inline))
#endif

/* Intel's OpenCL CPU runtime vectorizes a kernel across work-items itself, and its
 * vectorizer miscompiles the scalar backward: rays stopped by max_steps got wrong
 * gradients where one vector of work-items mixed rays starting inside a cell with rays
 * entering through the hull (benchmarks/README.md, session 27; CL_CONFIG_CPU_
 * VECTORIZER_MODE=1 gave the right sums). Its cl_intel_vec_len_hint extension takes
 * that vectorizer off per kernel (a length of 1); other compilers never see it. */
#ifdef cl_intel_vec_len_hint
#define NO_WORK_ITEM_VECTORIZER __attribute__((intel_vec_len_hint(1)))
#else
#define NO_WORK_ITEM_VECTORIZER
#endif

#ifndef SH_DEGREE
#define SH_DEGREE 0
#endif
#define SH_K ((SH_DEGREE + 1) * (SH_DEGREE + 1))

typedef struct {
    float x, y;
} vec2;

INLINE float min_f(float a, float b) { return a < b ? a : b; }
INLINE float max_f(float a, float b) { return a > b ? a : b; }
INLINE float clamp0(float a) { return a > 0.0f ? a : 0.0f; }
INLINE float dot3(float4 a, float4 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

/* The factor on the gradients of the ray segment [t_in, t_out]: min(1, (t_mid / rho)^2),
 * inv_rho_sq = 1 / rho^2 (0: off). Cells right in front of a camera cover much of its
 * image and little of any other's, so that camera's rays would push them hardest and
 * they would grow into floaters that explain its pixels alone; scaled down, the views
 * that see them from afar decide ("Floaters No More", Philip and Deschaintre 2023).
 * A scaled gradient, not the gradient of a loss: the forward is unchanged. A macro over
 * the type, so the packet backward uses the same expression in lanes. */
#define DEFINE_NEAR_GRADIENT_SCALE(NAME, T)                                             \
    INLINE T NAME(float inv_rho_sq, T t_in, T t_out) {                                  \
        T t = 0.5f * (t_in + t_out);                                                    \
        T s = inv_rho_sq > 0.0f ? t * t * inv_rho_sq : (T)(1.0f);                       \
        return s < 1.0f ? s : (T)(1.0f);                                                \
    }
DEFINE_NEAR_GRADIENT_SCALE(near_gradient_scale, float)

/* 2D cross product: signed doubled area of the triangle (origin, a, b). */
INLINE float cross2(vec2 a, vec2 b) { return a.x * b.y - a.y * b.x; }

/* Value of a zero cross product after the tie-break below: tiny, so it weighs nothing
 * as a barycentric coordinate, but normal (not flushed to zero). */
#define TIE_VALUE 1e-30f

/* The same, with the operands in a fixed order (lower vertex id first), so the edge
 * (u, v) gets exactly the same value, up to sign, in every tet that tests it.
 *
 * An exact zero (the ray passes through the projected edge, e.g. through a vertex
 * that projects to (0, 0)) is broken by simulation of simplicity: the ray is moved by
 * (eps, eps^2) in the projection plane, so the zero takes the sign of the first
 * non-vanishing term, eps (u.y - v.y) + eps^2 (v.x - u.x).  Unlike "zero counts as
 * positive", this is a real perturbation of the ray, so the signs of all edges stay
 * mutually consistent and the walk cannot cycle around a vertex.  Both terms vanish
 * only when the edge projects to a point (the ray runs along it); that case falls
 * back to a fixed sign and relies on the step cap. */
#define DEFINE_EDGE_CROSS(NAME, T, IT)                                                   \
    INLINE T NAME(T ax, T ay, IT ida, T bx, T by, IT idb) {                             \
        IT flip = ida > idb;                                                            \
        T ux = flip ? bx : ax, uy = flip ? by : ay;                                     \
        T vx = flip ? ax : bx, vy = flip ? ay : by;                                     \
        T c = ux * vy - uy * vx;                                                        \
        T first = uy - vy, second = vx - ux;                                            \
        T tie = first != 0.0f ? first : (second != 0.0f ? second : (T)(1.0f));          \
        c = c == 0.0f ? (tie > 0.0f ? (T)(TIE_VALUE) : (T)(-TIE_VALUE)) : c;            \
        return flip ? -c : c;                                                           \
    }
/* A macro over the float type T and its int type IT, so the packet walk (LANES rays in
 * vector lanes, tet_trace.cl) tests edges with exactly this code. */
DEFINE_EDGE_CROSS(edge_cross_xy, float, int)

INLINE float edge_cross(vec2 qa, int ida, vec2 qb, int idb) {
    return edge_cross_xy(qa.x, qa.y, ida, qb.x, qb.y, idb);
}

/* Orthonormal basis (e1, e2) with e1 x e2 = d for a unit d, without branches on the
 * hot path (Duff et al. 2017, "Building an orthonormal basis, revisited"). */
#define DEFINE_RAY_BASIS(NAME, T)                                                        \
    INLINE void NAME(T dx, T dy, T dz, T *e1, T *e2) { /* e1, e2: [3] */                \
        T sgn = dz >= 0.0f ? (T)(1.0f) : (T)(-1.0f);                                    \
        T a = -1.0f / (sgn + dz);                                                       \
        T b = dx * dy * a;                                                              \
        e1[0] = 1.0f + sgn * dx * dx * a;                                               \
        e1[1] = sgn * b;                                                                \
        e1[2] = -sgn * dx;                                                              \
        e2[0] = b;                                                                      \
        e2[1] = sgn + dy * dy * a;                                                      \
        e2[2] = -dy;                                                                    \
    }
DEFINE_RAY_BASIS(ray_basis_xyz, float)

INLINE void ray_basis(float4 d, float4 *e1, float4 *e2) {
    float u[3], v[3];
    ray_basis_xyz(d.x, d.y, d.z, u, v);
    *e1 = (float4)(u[0], u[1], u[2], 0.0f);
    *e2 = (float4)(v[0], v[1], v[2], 0.0f);
}

/* Real SH basis, 3DGS sign convention, evaluated at a unit direction (x, y, z).  A
 * macro over the float type T, so the packet walk (LANES rays in vector lanes) uses
 * this very code with T a vector type. */
#define DEFINE_SH_BASIS(NAME, T)                                                         \
    INLINE void NAME(T x, T y, T z, T *basis) {                                         \
        basis[0] = (T)(0.28209479f);                                                    \
        SH_BASIS_DEGREE1(T)                                                             \
        SH_BASIS_DEGREE2(T)                                                             \
        SH_BASIS_DEGREE3(T)                                                             \
    }
#if SH_DEGREE >= 1
#define SH_BASIS_DEGREE1(T)                                                              \
    basis[1] = -0.48860251f * y;                                                        \
    basis[2] = 0.48860251f * z;                                                         \
    basis[3] = -0.48860251f * x;
#else
#define SH_BASIS_DEGREE1(T)
#endif
#if SH_DEGREE >= 2
#define SH_BASIS_DEGREE2(T)                                                              \
    T xx = x * x, yy = y * y, zz = z * z;                                               \
    basis[4] = 1.09254843f * x * y;                                                     \
    basis[5] = -1.09254843f * y * z;                                                    \
    basis[6] = 0.31539157f * (2.0f * zz - xx - yy);                                     \
    basis[7] = -1.09254843f * x * z;                                                    \
    basis[8] = 0.54627422f * (xx - yy);
#else
#define SH_BASIS_DEGREE2(T)
#endif
#if SH_DEGREE >= 3
#define SH_BASIS_DEGREE3(T)                                                              \
    basis[9] = -0.59004359f * y * (3.0f * xx - yy);                                     \
    basis[10] = 2.89061144f * x * y * z;                                                \
    basis[11] = -0.45704580f * y * (4.0f * zz - xx - yy);                               \
    basis[12] = 0.37317633f * z * (2.0f * zz - 3.0f * xx - 3.0f * yy);                  \
    basis[13] = -0.45704580f * x * (4.0f * zz - xx - yy);                               \
    basis[14] = 1.44530572f * z * (xx - yy);                                            \
    basis[15] = -0.59004359f * x * (xx - 3.0f * yy);
#else
#define SH_BASIS_DEGREE3(T)
#endif
DEFINE_SH_BASIS(sh_basis_xyz, float)

INLINE void sh_basis(float4 d, float *basis) { sh_basis_xyz(d.x, d.y, d.z, basis); }

/* Vertex colour seen along the ray: max(0, 0.5 + sum_k Y_k sh_k), per channel.
 * Also returns the unclamped value so the backward pass can tell where the clamp bit.
 * Four partial sums: one running sum would chain SH_K dependent additions (at SH 3
 * the longest latency chain of a forward step). */
INLINE float4 sh_colour(__global const float *sh,  // [N, SH_K, 3]
                        int vertex, const float *basis) {
    __global const float *coeffs = sh + (size_t)vertex * (SH_K * 3);
    float4 partial[4] = {(float4)(0.0f), (float4)(0.0f), (float4)(0.0f), (float4)(0.0f)};
#pragma unroll
    for (int k = 0; k < SH_K; ++k) {
        float4 c = (float4)(coeffs[3 * k + 0], coeffs[3 * k + 1], coeffs[3 * k + 2], 0.0f);
        partial[k % 4] += basis[k] * c;
    }
    float4 sum = (partial[0] + partial[1]) + (partial[2] + partial[3]);
    return (float4)(0.5f + sum.x, 0.5f + sum.y, 0.5f + sum.z, 0.0f);
}

INLINE float4 clamp_colour(float4 c) {
    return (float4)(clamp0(c.x), clamp0(c.y), clamp0(c.z), 0.0f);
}

/* ---- Square roots -----------------------------------------------------------------
 * PoCL's sqrt is a library call, and a call keeps a work-group's loop over work-items
 * from vectorizing: an elementwise kernel (Adam) then runs one element per call. Where
 * the device is built with clang (CLANG_BUILTINS, set by the host for PoCL), the
 * builtin is LLVM's sqrt intrinsic: the same correctly rounded root, inline. */
#ifndef CLANG_BUILTINS
#define CLANG_BUILTINS 0
#endif
#if CLANG_BUILTINS
#define SQRT(x) __builtin_sqrtf(x)
#else
#define SQRT(x) sqrt(x)
#endif

/* ---- Fast exponentials ----------------------------------------------------------
 * PoCL's exp/expm1 are SLEEF library calls; the segment integral needs several per
 * step, which dominated the trace.  These inline versions are accurate to ~2e-7
 * relative on the range they are used on (x <= 0). */

/* The bodies below are macros over a type T (float or float4), its int type IT and
 * the conversions, so the quadrature can evaluate four nodes in one vector register
 * with exactly the scalar code (the four exponentials of a thin segment, each a
 * dependent polynomial chain, were a third of the forward pass one after another). */

/* e^x for x <= 0 (clamped below at -87, where e^x ~ 1.6e-38 is treated as zero-ish):
 * Cody-Waite reduction r = x - n ln2, |r| <= ln2 / 2, n rounded to nearest (t <= 0),
 * then a polynomial times 2^n built in the exponent bits. */
#define DEFINE_EXP_NEG(NAME, T, IT, TO_INT, TO_FLOAT, AS_FLOAT)                        \
    INLINE T NAME(T x) {                                                                \
        x = x > (T)(-87.0f) ? x : (T)(-87.0f);                                          \
        IT n = TO_INT(x * 1.44269504f - 0.5f);                                          \
        T nf = TO_FLOAT(n);                                                             \
        T r = (x - nf * 0.693145752f) - nf * 1.42860677e-06f;                           \
        T p = 1.0f + r * (1.0f + r * (0.5f + r * (0.166666667f + r * (0.0416666667f +   \
                  r * (0.00833333333f + r * 0.00138888889f)))));                        \
        return p * AS_FLOAT((n + 127) << 23);                                           \
    }

/* 1 - e^-f for f >= 0, without cancellation for small f and without a branch: with
 * x = -f = n ln2 + r, e^x - 1 = 2^n (e^r - 1) + (2^n - 1), and e^r - 1 is the
 * polynomial of exp_neg less its constant term, so for n = 0 (f < ln2 / 2) no two
 * terms cancel. */
#define DEFINE_ONE_MINUS_EXP_NEG(NAME, T, IT, TO_INT, TO_FLOAT, AS_FLOAT)              \
    INLINE T NAME(T f) {                                                                \
        T x = -f > (T)(-87.0f) ? -f : (T)(-87.0f);                                      \
        IT n = TO_INT(x * 1.44269504f - 0.5f);                                          \
        T nf = TO_FLOAT(n);                                                             \
        T r = (x - nf * 0.693145752f) - nf * 1.42860677e-06f;                           \
        T q = r * (1.0f + r * (0.5f + r * (0.166666667f + r * (0.0416666667f +          \
                  r * (0.00833333333f + r * (0.00138888889f + r * 0.000198412698f))))));\
        T scale = AS_FLOAT((n + 127) << 23);                                            \
        return (1.0f - scale) - scale * q;                                              \
    }

DEFINE_EXP_NEG(exp_neg, float, int, convert_int, convert_float, as_float)
DEFINE_EXP_NEG(exp_neg4, float4, int4, convert_int4, convert_float4, as_float4)
DEFINE_ONE_MINUS_EXP_NEG(one_minus_exp_neg, float, int, convert_int, convert_float, as_float)
DEFINE_ONE_MINUS_EXP_NEG(one_minus_exp_neg4, float4, int4, convert_int4, convert_float4,
                         as_float4)

INLINE float sum4(float4 v) { return (v.x + v.y) + (v.z + v.w); }

/* ---- Closed-form segment integral (DESIGN.md section 4.2) ----------------------
 * Along a segment, sigma is linear; a = sigma0*D, b = sigma1*D, delta = b - a and
 * T(x) = exp(-(a x + delta x^2 / 2)) on x in [0, 1].  We need
 *   psi   = int_0^1 T,  one_minus_psi = int_0^1 (1 - T)   (kept separately: when the
 *           segment is nearly transparent 1 - psi must not come from a subtraction)
 *   zeta  = T(1)
 * and, for the backward pass, the moments (segment_integral_moments below).
 *
 * Gauss-Legendre on [0, 1], node count by optical thickness (errors measured against
 * adaptive quadrature in float64):
 *   max(a, b) <= 1:        4 nodes  (abs error < 1e-7)   -- the common, thin case
 *   (a + b) / 2 <= 4:      8 nodes  (< 1e-8)
 *   thicker: T falls below e^-20 at x_m (root of a x + delta x^2/2 = 20), beyond which
 *   it is negligible; 16 nodes on [0, min(1, x_m)] (< 1e-12 for the worst case, a
 *   pure exponential of 20 e-foldings over the support).
 * Nodes and weights are for [0, 1]. */
__constant float GL4_X[4] = {0.0694318442f, 0.330009478f, 0.669990522f, 0.930568156f};
__constant float GL4_W[4] = {0.173927423f, 0.326072577f, 0.326072577f, 0.173927423f};
__constant float GL8_X[8] = {
    0.019855071751231856f, 0.10166676129318664f, 0.2372337950418355f,
    0.4082826787521751f,   0.5917173212478249f,  0.7627662049581645f,
    0.8983332387068134f,   0.9801449282487681f};
__constant float GL8_W[8] = {
    0.05061426814518813f, 0.11119051722668724f, 0.15685332293894363f,
    0.18134189168918100f, 0.18134189168918100f, 0.15685332293894363f,
    0.11119051722668724f, 0.05061426814518813f};
__constant float GL16_X[16] = {
    0.005299532504175031f, 0.0277124884633837f, 0.06718439880608412f,
    0.1222977958224985f,   0.19106187779867811f, 0.2709916111713863f,
    0.35919822461037054f,  0.4524937450811813f,  0.5475062549188188f,
    0.6408017753896295f,   0.7290083888286136f,  0.8089381222013219f,
    0.8777022041775016f,   0.9328156011939159f,  0.9722875115366163f,
    0.994700467495825f};
__constant float GL16_W[16] = {
    0.013576229705877048f, 0.031126761969323948f, 0.04757925584124642f,
    0.062314485627766946f, 0.07479799440828838f,  0.08457825969750124f,
    0.09130170752246176f,  0.0947253052275342f,   0.0947253052275342f,
    0.09130170752246176f,  0.08457825969750124f,  0.07479799440828838f,
    0.062314485627766946f, 0.04757925584124642f,  0.031126761969323948f,
    0.013576229705877048f};

/* Where a thick segment's T falls below e^-20 (the root x_m of a x + delta x^2 / 2 =
 * 20, capped at 1), for thicknesses above 20; else 1.  A macro over the float type, for
 * the packet walk's lanes too. */
#define DEFINE_SUPPORT_END(NAME, T)                                                      \
    INLINE T NAME(T a, T half_delta, T thickness) {                                     \
        T disc = a * a + 80.0f * half_delta;                                            \
        disc = disc > 0.0f ? disc : (T)(0.0f);                                          \
        T x_cut = 40.0f / (a + sqrt(disc));                                             \
        x_cut = x_cut < 1.0f ? x_cut : (T)(1.0f);                                       \
        return thickness > 20.0f ? x_cut : (T)(1.0f);                                   \
    }
DEFINE_SUPPORT_END(support_end, float)

typedef struct {
    float psi;            /* int_0^1 T */
    float one_minus_psi;  /* int_0^1 (1 - T), accurate when T ~ 1 */
    float zeta;           /* T(1) */
    float one_minus_zeta; /* 1 - T(1), accurate when T ~ 1 */
    float psi_minus_zeta; /* psi - zeta, from whichever pair does not cancel */
} SegmentIntegral;

/* The segment integral plus the moments m1 = int x T, m2 = int x^2 T (DESIGN.md 4.3),
 * in one pass over the nodes.
 * Forward and backward both go through it, so they stop rays at the same step. */
/* Constants i*4 .. i*4+3 (vload4 from __constant memory is a library call on PoCL). */
INLINE float4 load4(__constant const float *values, int i) {
    return (float4)(values[4 * i], values[4 * i + 1], values[4 * i + 2], values[4 * i + 3]);
}

INLINE float4 gauss_all(__constant const float *nodes, __constant const float *weights, int n,
                        float a, float half_delta) {
    float4 acc = (float4)(0.0f), m1 = (float4)(0.0f), m2 = (float4)(0.0f);
    for (int i = 0; i < n / 4; ++i) {
        float4 x = load4(nodes, i), w = load4(weights, i);
        float4 omt = one_minus_exp_neg4((a + half_delta * x) * x);
        acc += w * omt;
        float4 wt = w * (1.0f - omt);
        m1 += wt * x;
        m2 += wt * x * x;
    }
    return (float4)(sum4(acc), sum4(m1), sum4(m2), 0.0f);
}

INLINE SegmentIntegral segment_integral_moments(float a, float b, float2 *moments) {
    SegmentIntegral s;
    float half_delta = 0.5f * (b - a);
    float thickness = 0.5f * (a + b);
    s.one_minus_zeta = one_minus_exp_neg(thickness);
    s.zeta = exp_neg(-thickness);
    if (thickness <= 4.0f) {
        float4 r = (a <= 1.0f && b <= 1.0f) ? gauss_all(GL4_X, GL4_W, 4, a, half_delta)
                                            : gauss_all(GL8_X, GL8_W, 8, a, half_delta);
        s.one_minus_psi = r.x;
        s.psi = 1.0f - r.x;
        s.psi_minus_zeta = s.one_minus_zeta - r.x;
        *moments = (float2)(r.y, r.z);
    } else {
        float x_max = support_end(a, half_delta, thickness);
        float4 acc = (float4)(0.0f), m1 = (float4)(0.0f), m2 = (float4)(0.0f);
        for (int i = 0; i < 4; ++i) {
            float4 x = load4(GL16_X, i) * x_max, w = load4(GL16_W, i);
            float4 wt = w * exp_neg4(-(a + half_delta * x) * x);
            acc += wt;
            m1 += wt * x;
            m2 += wt * x * x;
        }
        s.psi = sum4(acc) * x_max;
        s.one_minus_psi = 1.0f - s.psi;
        s.psi_minus_zeta = s.psi - s.zeta;
        *moments = (float2)(sum4(m1) * x_max, sum4(m2) * x_max);
    }
    return s;
}

/* The forward's segment integral: the same code path as the backward's (so the two
 * agree bit for bit); the unused moments are dead code the compiler removes. */
INLINE SegmentIntegral segment_integral(float a, float b) {
    float2 unused;
    return segment_integral_moments(a, b, &unused);
}

/* ---- Gradient accumulation -------------------------------------------------------
 * Gradients are summed in 64-bit fixed point: integer addition is associative, so the
 * result does not depend on the order in which work-items happen to add (float atomics
 * would make every backward pass, and so training, non-reproducible).  Callers scale
 * the incoming gradients to |g| <= 1 first.  A non-finite or out-of-range contribution
 * is counted in status[0] / status[1] and the host raises: never silently dropped. */
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#ifndef CLANG_ATOMICS
#define CLANG_ATOMICS 0
#endif
#define FIXED_POINT_SCALE 1073741824.0f /* 2^30 */
/* 2^51: far below overflow of the sums (a contribution is at most 2^30 after the
 * callers' scaling; a packet work-item's table sums a few hundred of them). */
#define FIXED_POINT_LIMIT 2.25e15f

/* One contribution in fixed point; 0 for a zero, and for a non-finite or out-of-range
 * value, which is counted in status instead. */
INLINE long to_fixed(float value, __global int *status) {  // [2] non-finite, overflow
    if (value == 0.0f) return 0;
    float scaled = value * FIXED_POINT_SCALE;
    /* One comparison rejects NaN, infinities and out-of-range values alike. */
    if (!(scaled > -FIXED_POINT_LIMIT && scaled < FIXED_POINT_LIMIT)) {
        bool finite = scaled - scaled == 0.0f; /* NaN for NaN and for infinities */
        atomic_inc(&status[finite ? 1 : 0]);
        return 0;
    }
    /* Round half away from zero with a plain cast: convert_long_rte is a slow library
     * call on PoCL, and was most of the backward pass's time. */
    return (long)(scaled + (scaled >= 0.0f ? 0.5f : -0.5f));
}

INLINE void atomic_add_long(volatile __global long *target, long fixed) {
#if CLANG_ATOMICS
    /* The host defines this for clang-built devices (PoCL): inline, relaxed order
     * (integer sums need no ordering), the same sums. */
    __atomic_fetch_add(target, fixed, __ATOMIC_RELAXED);
#else
    atom_add(target, fixed);
#endif
}

INLINE void atomic_add_fixed(volatile __global long *target, float value,
                             __global int *status) {  // [2] non-finite, overflow
    long fixed = to_fixed(value, status);
    if (fixed != 0) atomic_add_long(target, fixed);
}

/* Where a backward pass sums its per-point gradients (fixed point). */
typedef struct {
    __global long *points;  // [N, 4] fixed point; w: compositing weight received
    __global long *sigma;   // [N]
    __global long *sh;      // [N, SH_K, 3]
    __global int *status;   // [2]
} GradTargets;

/* One point's share of a ray's gradients, written once: position, the compositing
 * weight it received, sigma, and its SH coefficients through the colour seen along
 * the ray (colour = max(0, 0.5 + sum_k Y_k sh_k): where the clamp bit, nothing flows;
 * bit c of `unclamped` is set where channel c was not clamped). */
INLINE void flush_point_gradients(const GradTargets *out, int point, float4 position,
                                  float weight, float sigma, float4 colour, int unclamped,
                                  const float *basis) {  // [SH_K] of the ray's direction
    size_t id = (size_t)point;
    atomic_add_fixed(&out->points[4 * id + 0], position.x, out->status);
    atomic_add_fixed(&out->points[4 * id + 1], position.y, out->status);
    atomic_add_fixed(&out->points[4 * id + 2], position.z, out->status);
    atomic_add_fixed(&out->points[4 * id + 3], weight, out->status);
    atomic_add_fixed(&out->sigma[id], sigma, out->status);
    float gr = (unclamped & 1) ? colour.x : 0.0f;
    float gg = (unclamped & 2) ? colour.y : 0.0f;
    float gb = (unclamped & 4) ? colour.z : 0.0f;
    __global long *sh_grad = out->sh + id * (SH_K * 3);
    for (int k = 0; k < SH_K; ++k) {
        atomic_add_fixed(&sh_grad[3 * k + 0], basis[k] * gr, out->status);
        atomic_add_fixed(&sh_grad[3 * k + 1], basis[k] * gg, out->status);
        atomic_add_fixed(&sh_grad[3 * k + 2], basis[k] * gb, out->status);
    }
}

/* A forward pass's result for ray `gid`: rgb with the background behind what is left
 * of the transmittance, and that transmittance in w. */
INLINE void store_ray_output(int gid, float4 colour, float transmittance, float depth,
                             float depth_sq, int steps, float4 background,
                             __global float4 *out_colour,  // [R]
                             __global float *out_depth,    // [R]
                             __global float *out_depth_sq, // [R]
                             __global int *out_steps) {    // [R]
    float4 result = colour + transmittance * background;
    result.w = transmittance;
    out_colour[gid] = result;
    out_depth[gid] = depth;
    out_depth_sq[gid] = depth_sq;
    out_steps[gid] = steps;
}

/* Softplus, the density activation: log(1 + e^x), linear past 20. */
INLINE float softplus(float x) { return x > 20.0f ? x : log1p(exp(x)); }

#endif
