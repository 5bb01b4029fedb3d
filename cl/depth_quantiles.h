/* Depth quantiles (DEPTH_QUANTILES builds): per ray, the distances D_k at which the
 * transmittance falls to the levels q_k (two, descending), for the official code's
 * regularizer |D(q0) - D(q1)| (DESIGN.md section 5).  Shared by both fields: a
 * segment's density is linear in t from sigma_in to sigma_out (a Voronoi cell's is
 * constant, sigma_in == sigma_out).
 *
 * D_k is where the optical depth from the start, tau(t) = int sigma, reaches
 * -ln q_k, so for any parameter theta, dD_k/dtheta = -(dtau(D_k)/dtheta) / sigma(D_k):
 * the backward pass gives every segment before D_k the cotangent -g_k / sigma(D_k) on
 * its optical thickness, and the segment holding D_k that cotangent on the part of
 * its thickness before D_k.  sigma(D_k) therefore travels from the forward to the
 * backward pass with D_k. */

#define QUANTILE_COUNT 2
#define QUANTILE_UNREACHED -1.0f
/* sigma(D) in the backward's division is at least this: where a ray's quantile falls in
 * a nearly empty stretch, D moves far for a small change, and the fixed-point sums must
 * stay in range. */
#define QUANTILE_SIGMA_FLOOR 1e-6f

typedef struct {
    float level[QUANTILE_COUNT]; /* transmittance levels, descending */
    float depth[QUANTILE_COUNT]; /* QUANTILE_UNREACHED until the ray gets there */
    float sigma[QUANTILE_COUNT]; /* density at depth[k] */
} Quantiles;

INLINE void quantiles_init(Quantiles *q, __global const float2 *levels, int gid) {
    float2 l = levels[gid];
    q->level[0] = l.x;
    q->level[1] = l.y;
    for (int k = 0; k < QUANTILE_COUNT; ++k) {
        q->depth[k] = QUANTILE_UNREACHED;
        q->sigma[k] = 0.0f;
    }
}

/* The segment [t_in, t_in + length] took the transmittance from `before` to `after`:
 * record the quantiles it crossed.  Within it tau(x) = a x + (b - a) x^2 / 2 at
 * fraction x (a = sigma_in length, b = sigma_out length); tau(x) = ln(before / q) is
 * solved in the form that does not cancel. */
INLINE void quantiles_cross(Quantiles *q, float before, float after, float t_in, float length,
                            float sigma_in, float sigma_out) {
    for (int k = 0; k < QUANTILE_COUNT; ++k) {
        if (q->depth[k] != QUANTILE_UNREACHED || !(after < q->level[k])) continue;
        float a = sigma_in * length, b = sigma_out * length;
        float target = log(before / q->level[k]);
        target = target > 0.0f ? target : 0.0f;
        float root = sqrt(clamp0(a * a + 2.0f * (b - a) * target));
        float denom = a + root;
        float x = denom > 0.0f ? 2.0f * target / denom : 0.0f;
        x = x < 1.0f ? x : 1.0f;
        q->depth[k] = t_in + x * length;
        q->sigma[k] = sigma_in + (sigma_out - sigma_in) * x;
    }
}

INLINE void quantiles_store(const Quantiles *q, __global float4 *out, int gid) {
    out[gid] = (float4)(q->depth[0], q->depth[1], q->sigma[0], q->sigma[1]);
}

/* Backward: the cotangent each quantile puts on the optical depth before it, and
 * whether the re-walk has passed it. */
typedef struct {
    float depth[QUANTILE_COUNT];
    float cotangent[QUANTILE_COUNT]; /* -dL/dD_k / sigma(D_k); 0 when unreached */
    int passed[QUANTILE_COUNT];
} QuantileGrad;

INLINE void quantile_grad_init(QuantileGrad *q, __global const float4 *forward,
                               __global const float2 *grad_depth, float grad_scale, int gid) {
    float4 f = forward[gid];
    float2 g = grad_depth[gid] * grad_scale;
    q->depth[0] = f.x;
    q->depth[1] = f.y;
    float sigma[2] = {f.z, f.w};
    float grad[2] = {g.x, g.y};
    for (int k = 0; k < QUANTILE_COUNT; ++k) {
        bool reached = q->depth[k] != QUANTILE_UNREACHED;
        float s = sigma[k] > QUANTILE_SIGMA_FLOOR ? sigma[k] : QUANTILE_SIGMA_FLOOR;
        q->cotangent[k] = reached ? -grad[k] / s : 0.0f;
        q->passed[k] = !reached;
    }
}

/* Gradients of sum_k cotangent_k * tau(up to D_k) with respect to one segment's
 * density and end distances (t_in after any near cut, D_k fixed). */
typedef struct {
    float thickness; /* on the whole segment's optical thickness */
    float sigma_in, sigma_out, t_in, t_out; /* from the segments holding a D_k */
} QuantileSegmentGrad;

INLINE QuantileSegmentGrad quantile_segment_backward(QuantileGrad *q, float t_in, float t_out,
                                                     float sigma_in, float sigma_out) {
    QuantileSegmentGrad g = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
    float length = t_out - t_in;
    for (int k = 0; k < QUANTILE_COUNT; ++k) {
        if (q->passed[k]) continue;
        float c = q->cotangent[k];
        if (q->depth[k] > t_out) {
            g.thickness += c;
            continue;
        }
        q->passed[k] = 1;
        if (!(length > 0.0f)) continue;
        /* tau = sigma_in s + (sigma_out - sigma_in) s^2 / (2 length), s = D - t_in. */
        float s = q->depth[k] - t_in;
        float slope = (sigma_out - sigma_in) / length;
        float half_s_sq = 0.5f * s * s / length;
        g.sigma_in += c * (s - half_s_sq);
        g.sigma_out += c * half_s_sq;
        g.t_out -= c * slope * half_s_sq;
        g.t_in += c * (-(sigma_in + slope * s) + slope * half_s_sq);
    }
    return g;
}
