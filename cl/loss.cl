/* Photometric loss L = (1 - lambda) L1 + lambda (1 - SSIM) (or SmoothL1 for L1) and its gradient
 * (DESIGN.md section 6), on an h x w prediction against a window of a larger target.
 *
 * SSIM follows 3DGS: per channel, separable 11-tap Gaussian (sigma 1.5) with zero
 * padding, population moments, C1 = 0.01^2, C2 = 0.03^2, mean over every pixel and
 * channel.  Its gradient is three more blurs of per-pixel terms (the blur is
 * self-adjoint).  Planes are [n_planes, h, w] float arrays.  The h rows may hold
 * several images of equal size stacked (blocks, see gaussian_blur): SSIM is then the
 * mean of their SSIMs.
 */

#define SSIM_RADIUS 5
#define SSIM_C1 0.0001f
#define SSIM_C2 0.0009f
#define MOMENT_PLANES 15 /* per channel: x, y, x^2, y^2, x*y */
#define GRADIENT_PLANES 9 /* per channel: alpha, beta, gamma */

INLINE float4 target_pixel(__global const float4 *target, int target_width, int2 offset,
                           int col, int row) {
    return target[(size_t)(row + offset.y) * target_width + (col + offset.x)];
}

INLINE float channel(float4 v, int c) { return c == 0 ? v.x : (c == 1 ? v.y : v.z); }

__kernel void ssim_moments(const int width, const int height, const int target_width,
                           const int2 offset,
                           __global const float4 *pred,    // [h*w] rgb (+ unused w)
                           __global const float4 *target,  // [H*W] rgb (+ unused w)
                           __global float *planes) {       // [15, h, w]
    int gid = get_global_id(0);
    int n = width * height;
    if (gid >= n) return;
    float4 x = pred[gid];
    float4 y = target_pixel(target, target_width, offset, gid % width, gid / width);
    for (int c = 0; c < 3; ++c) {
        float xc = channel(x, c), yc = channel(y, c);
        __global float *p = planes + (size_t)(5 * c) * n + gid;
        p[0] = xc;
        p[n] = yc;
        p[2 * n] = xc * xc;
        p[3 * n] = yc * yc;
        p[4 * n] = xc * yc;
    }
}

/* One separable pass of the Gaussian over one line of one plane: a row (along_rows)
 * or a column; a work-item per line, so no pixel pays for index divisions (one
 * work-item per pixel did four, and the blurs were most of the loss's time). The rows
 * form independent images of block_height rows each (patches of several views
 * stacked; block_height = height for one image): zero padding at every block's edge.
 * Each output sums its in-range taps in the order k = -R .. R. */
__kernel void gaussian_blur(const int width, const int height, const int block_height,
                            const int n_planes, const int along_rows,
                            __constant const float *weights,  // [11]
                            __global const float *src,        // [n_planes, h, w]
                            __global float *dst) {            // [n_planes, h, w]
    int gid = get_global_id(0);
    int lines = along_rows ? height : width;
    if (gid >= lines * n_planes) return;
    int plane = gid / lines, line = gid - plane * lines;
    size_t base = (size_t)plane * width * height;
    if (along_rows) {
        __global const float *in = src + base + (size_t)line * width;
        __global float *out = dst + base + (size_t)line * width;
        for (int col = 0; col < width; ++col) {
            int first = max(-SSIM_RADIUS, -col), last = min(SSIM_RADIUS, width - 1 - col);
            float acc = 0.0f;
            for (int k = first; k <= last; ++k) acc += weights[k + SSIM_RADIUS] * in[col + k];
            out[col] = acc;
        }
    } else {
        __global const float *in = src + base + line;
        __global float *out = dst + base + line;
        for (int row = 0; row < height; ++row) {
            int top = row - row % block_height;
            int first = max(-SSIM_RADIUS, top - row);
            int last = min(SSIM_RADIUS, top + block_height - 1 - row);
            float acc = 0.0f;
            for (int k = first; k <= last; ++k)
                acc += weights[k + SSIM_RADIUS] * in[(size_t)(row + k) * width];
            out[(size_t)row * width] = acc;
        }
    }
}

/* Per pixel: the SSIM map and the terms whose blurs give its gradient; the loss terms
 * (sum over channels of |x - y|, S and (x - y)^2) for the partial sums. */
__kernel void ssim_terms(const int width, const int height, const int target_width,
                         const int2 offset,
                         __global const float4 *pred,           // [h*w]
                         __global const float4 *target,         // [H*W]
                         __global const float *blurred_moments, // [15, h, w]
                         __global float *gradient_planes,       // [9, h, w]
                         __global float4 *pixel_terms) {        // [h*w] l1, ssim, sse, huber
    int gid = get_global_id(0);
    int n = width * height;
    if (gid >= n) return;
    float4 x = pred[gid];
    float4 y = target_pixel(target, target_width, offset, gid % width, gid / width);
    float l1 = 0.0f, ssim = 0.0f, sse = 0.0f, huber = 0.0f;
    for (int c = 0; c < 3; ++c) {
        __global const float *m = blurred_moments + (size_t)(5 * c) * n + gid;
        float mu_x = m[0], mu_y = m[n];
        float var_x = m[2 * n] - mu_x * mu_x;
        float var_y = m[3 * n] - mu_y * mu_y;
        float cov = m[4 * n] - mu_x * mu_y;
        float a1 = 2.0f * mu_x * mu_y + SSIM_C1, a2 = 2.0f * cov + SSIM_C2;
        float b1 = mu_x * mu_x + mu_y * mu_y + SSIM_C1, b2 = var_x + var_y + SSIM_C2;
        float s = (a1 * a2) / (b1 * b2);
        float ds_dmu = s * (2.0f * mu_y / a1 - 2.0f * mu_x / b1);
        float beta = -2.0f * s / b2;  /* 2 dS/dvar_x */
        float gamma = 2.0f * s / a2;  /* dS/dcov */
        __global float *g = gradient_planes + (size_t)(3 * c) * n + gid;
        g[0] = ds_dmu - beta * mu_x - gamma * mu_y;
        g[n] = beta;
        g[2 * n] = gamma;
        float diff = channel(x, c) - channel(y, c);
        float magnitude = diff > 0.0f ? diff : -diff;
        l1 += magnitude;
        sse += diff * diff;
        huber += magnitude < 1.0f ? 0.5f * diff * diff : magnitude - 0.5f;
        ssim += s;
    }
    pixel_terms[gid] = (float4)(l1, ssim, sse, huber);
}

/* dL/dx per pixel and channel: (1 - lambda) dE/dx / N - lambda dmeanS/dx with
 * dmeanS/dx = (G*alpha + x G*beta + y G*gamma) / N and E the data term: |x - y| (L1),
 * or with smooth_l1 the official code's SmoothL1 (Huber, beta 1: (x - y)^2 / 2 below 1,
 * |x - y| - 1/2 above).  dL/dalpha = 0. */
__kernel void loss_gradient(const int width, const int height, const int target_width,
                            const int2 offset, const float ssim_weight, const int smooth_l1,
                            __global const float4 *pred,             // [h*w]
                            __global const float4 *target,           // [H*W]
                            __global const float *blurred_gradient,  // [9, h, w]
                            __global float4 *grad_colour) {          // [h*w]
    int gid = get_global_id(0);
    int n = width * height;
    if (gid >= n) return;
    float4 x = pred[gid];
    float4 y = target_pixel(target, target_width, offset, gid % width, gid / width);
    float inv_n = 1.0f / (3.0f * (float)n);
    float out[3];
    for (int c = 0; c < 3; ++c) {
        __global const float *g = blurred_gradient + (size_t)(3 * c) * n + gid;
        float xc = channel(x, c), yc = channel(y, c);
        float dssim = (g[0] + xc * g[n] + yc * g[2 * n]) * inv_n;
        float diff = xc - yc;
        float sign = diff > 0.0f ? 1.0f : (diff < 0.0f ? -1.0f : 0.0f);
        float data = (smooth_l1 && diff * sign < 1.0f) ? diff : sign;
        out[c] = (1.0f - ssim_weight) * data * inv_n - ssim_weight * dssim;
    }
    grad_colour[gid] = (float4)(out[0], out[1], out[2], 0.0f);
}

/* Work-group partial sums of float4 terms (the host adds the few partials in float64).
 * No early return: every work-item must reach the barriers. */
__kernel void partial_sums(const int n,
                           __global const float4 *terms,  // [n]
                           __local float4 *scratch,       // [local size]
                           __global float4 *partials) {   // [groups]
    int gid = get_global_id(0), lid = get_local_id(0), size = get_local_size(0);
    scratch[lid] = gid < n ? terms[gid] : (float4)(0.0f);
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int stride = size / 2; stride > 0; stride /= 2) {
        if (lid < stride) scratch[lid] += scratch[lid + stride];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) partials[get_group_id(0)] = scratch[0];
}

/* Distortion regularizer (ours, not in DESIGN.md; TrainConfig.distortion_weight): per
 * ray, the spread of the compositing weights along it relative to their mean depth,
 *   R = (alpha E2 - E1^2) / (E1^2 + eps^2),
 * E1 = sum T int w t (the rendered depth), E2 = sum T int w t^2 (depth_sq), alpha the
 * opacity: alpha E2 - E1^2 = (1/2) sum_ij w_i w_j (t_i - t_j)^2 tends to zero for a
 * thin surface and grows with haze spread in front of it, in units of the depth (the
 * same penalty near and far).  Writes weight * dR/d(E1, E2) and adds weight * dR/dalpha
 * to the photometric gradient's w (dL/dalpha). */
__kernel void distortion_gradient(const int n,
                                  __global const float4 *traced_colour,  // [n] rgb, T
                                  __global const float *traced_depth,    // [n] E1
                                  __global const float *traced_depth_sq, // [n] E2
                                  const float weight,  /* lambda / pixels (a mean) */
                                  const float eps_sq,
                                  __global float4 *grad_colour,          // [n] w += dR/dalpha
                                  __global float *grad_depth,            // [n] out
                                  __global float *grad_depth_sq,         // [n] out
                                  __global float *value) {               // [n] R, out
    int gid = get_global_id(0);
    if (gid >= n) return;
    float alpha = 1.0f - traced_colour[gid].w;
    float e1 = traced_depth[gid], e2 = traced_depth_sq[gid];
    float spread = alpha * e2 - e1 * e1;
    float inv = 1.0f / (e1 * e1 + eps_sq);
    value[gid] = spread * inv;
    grad_depth_sq[gid] = weight * alpha * inv;
    grad_depth[gid] = weight * (-2.0f * e1 * (1.0f + spread * inv) * inv);
    grad_colour[gid].w += weight * e2 * inv;
}

/* Depth-quantile regularizer (the official code's; TrainConfig.quantile_weight): per
 * ray |D(q0) - D(q1)|, the distance between the depths at which the transmittance
 * falls to two random levels (cl/depth_quantiles.h).  It pulls each ray's weight
 * together along it: a surface, not a haze.  A ray that does not reach both levels
 * (it leaves the foam first) adds nothing. */

/* A counter-based hash (a PCG output permutation of an LCG step): independent uniform
 * levels per (seed, ray) without a generator's state on the device. */
INLINE uint hash_uint(uint x) {
    uint state = x * 747796405u + 2891336453u;
    uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

INLINE float hash_unit(uint x) { /* in (0, 1) */
    return ((float)(hash_uint(x) >> 8) + 0.5f) * (1.0f / 16777216.0f);
}

__kernel void draw_quantile_levels(const int n, const uint seed,
                                   __global float2 *levels) {  // [n] descending, out
    int gid = get_global_id(0);
    if (gid >= n) return;
    uint base = hash_uint(seed ^ hash_uint((uint)gid));
    float a = hash_unit(base), b = hash_unit(base ^ 0x9e3779b9u);
    levels[gid] = a > b ? (float2)(a, b) : (float2)(b, a);
}

__kernel void quantile_gradient(const int n,
                                __global const float4 *traced_quantiles, // [n] D0, D1, sigma
                                const float weight,  /* lambda / rays (a mean) */
                                __global float2 *grad_quantile_depth,    // [n] out
                                __global float *value) {                 // [n] |D0 - D1|, out
    int gid = get_global_id(0);
    if (gid >= n) return;
    float4 q = traced_quantiles[gid];
    bool reached = q.x >= 0.0f && q.y >= 0.0f; /* unreached: -1 */
    float gap = q.y - q.x;
    float sign = gap > 0.0f ? 1.0f : (gap < 0.0f ? -1.0f : 0.0f);
    value[gid] = reached ? (gap > 0.0f ? gap : -gap) : 0.0f;
    grad_quantile_depth[gid] = reached ? (float2)(-weight * sign, weight * sign) : (float2)(0.0f);
}

/* Pixel footprint sampling: a crop traced with S rays per pixel (S consecutive blocks
 * of n rays, block s at sub-pixel offset s) is compared to the target through the
 * mean of its S colours, as a box-filtered photograph integrates its pixel; the
 * gradient of that mean reaches each of the S rays divided by S. */
__kernel void mean_of_samples(const int n, const int n_samples,
                              __global const float4 *colours,  // [S*n] rgb (+ w)
                              __global float4 *mean) {         // [n]
    int gid = get_global_id(0);
    if (gid >= n) return;
    float4 sum = (float4)(0.0f);
    for (int s = 0; s < n_samples; ++s) sum += colours[(size_t)s * n + gid];
    mean[gid] = sum / (float)n_samples;
}

__kernel void spread_to_samples(const int n, const int n_samples,
                                __global const float4 *grad_mean,  // [n] dL/dmean
                                __global float4 *grad_colours) {   // [S*n] dL/dcolour
    int gid = get_global_id(0);
    if (gid >= n) return;
    float4 g = grad_mean[gid] / (float)n_samples;
    for (int s = 0; s < n_samples; ++s) grad_colours[(size_t)s * n + gid] = g;
}
