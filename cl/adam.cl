/* Adam, exactly as torch.optim.Adam (DESIGN.md section 6):
 *   m <- b1 m + (1 - b1) g;  v <- b2 v + (1 - b2) g^2
 *   p <- p - lr (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)
 * Parameters are rows of `row_length` floats; the first `head_length` of each row use
 * lr_head and the rest lr_tail (SH: the DC coefficients vs the higher bands).
 * relative_above > 0 makes the step relative for parameters above it: the rate is
 * multiplied by max(1, p / relative_above). Raw density is sigma itself once it is large
 * (softplus), and the sigma a surface needs grows as the cells shrink (~5 / cell size);
 * a relative step reaches it in a number of steps that does not depend on the scale,
 * as a step in log(sigma) would, while small densities keep the additive step (where
 * softplus is already exponential, the additive step is the relative one).
 * row_scale (or NULL) multiplies each row's rate: positions step in units of their
 * point's spacing, so a point among cells a hundred times larger than the median moves
 * as many cells per step as any other (TrainConfig.position_step_by_spacing). */

__kernel void adam_step(const int n,               /* number of floats */
                        const int row_length, const int head_length,
                        __global float *param,     // [n]
                        __global const float *grad,  // [n]
                        __global float *moment1,   // [n]
                        __global float *moment2,   // [n]
                        const float lr_head, const float lr_tail, const float beta1,
                        const float beta2,
                        /* 1 - beta, rounded from double: 1.0f - 0.999f is off by 1e-5
                         * relative, which the bias correction would not cancel. */
                        const float one_minus_beta1, const float one_minus_beta2,
                        const float eps,
                        const float bias_correction1,  /* 1 - beta1^t */
                        const float bias_correction2,  /* 1 - beta2^t */
                        const float relative_above,  /* 0: plain Adam */
                        const float decay,           /* 0: none */
                        /* ceil(2^32 / row_length) (unused for rows of 1): the row by a
                         * multiply-high, as an integer division per float was half the
                         * kernel's time on a CPU (no vector divide). */
                        const uint row_magic,
                        __global const float *row_scale) {  // [n / row_length] or NULL
    int gid = get_global_id(0);
    if (gid >= n) return;
    /* The high word of gid * row_magic overshoots floor(gid / row_length) by at most one
     * for any 32-bit gid. (mul_hi is a library call on PoCL, as sqrt is: see SQRT.) */
    int row = row_length == 1 ? gid : (int)(((ulong)(uint)gid * (ulong)row_magic) >> 32);
    row -= row * row_length > gid;
    float g = grad[gid];
    float m = beta1 * moment1[gid] + one_minus_beta1 * g;
    float v = beta2 * moment2[gid] + one_minus_beta2 * g * g;
    moment1[gid] = m;
    moment2[gid] = v;
    float lr = gid - row * row_length < head_length ? lr_head : lr_tail;
    float p = param[gid];
    if (relative_above > 0.0f && p > relative_above) lr *= p / relative_above;
    if (row_scale) lr *= row_scale[row];
    float denom = SQRT(v / bias_correction2) + eps;
    param[gid] = p - lr * ((m / bias_correction1) / denom + decay);
}
