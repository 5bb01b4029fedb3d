/* Per-point stages that follow either field's backward pass (cl/tet_trace.cl,
 * cl/voronoi_trace.cl): the fixed-point gradient sums turned into float gradients of
 * the parameters, and the densification statistics summed over iterations. */

/* Fixed-point sums -> float gradients of the parameters (softplus chained on sigma). */
__kernel void finalize_gradients(const int n_points,
                                 __global const float *density_raw,   // [N]
                                 __global const long *grad_points_fx, // [N, 4]
                                 __global const long *grad_sigma_fx,  // [N]
                                 __global const long *grad_sh_fx,     // [N, SH_K, 3]
                                 const float unscale,  // 1 / (grad_scale * 2^30)
                                 __global float4 *grad_points,        // [N]
                                 __global float *grad_density_raw,    // [N]
                                 __global float *grad_sh,             // [N, SH_K, 3]
                                 __global float *contribution) {      // [N] sum of weights
    int gid = get_global_id(0);
    if (gid >= n_points) return;
    size_t i = (size_t)gid;
    contribution[i] = (float)grad_points_fx[4 * i + 3] * (1.0f / FIXED_POINT_SCALE);
    grad_points[i] = (float4)((float)grad_points_fx[4 * i + 0] * unscale,
                              (float)grad_points_fx[4 * i + 1] * unscale,
                              (float)grad_points_fx[4 * i + 2] * unscale, 0.0f);
    float rho = density_raw[i];
    float dsigma_drho = 1.0f / (1.0f + exp(-rho));
    grad_density_raw[i] = (float)grad_sigma_fx[i] * unscale * dsigma_drho;
    for (int k = 0; k < SH_K * 3; ++k)
        grad_sh[i * (SH_K * 3) + k] = (float)grad_sh_fx[i * (SH_K * 3) + k] * unscale;
}

/* Densification statistics, summed over iterations: per point, the norm of its
 * position gradient (where the model is wrong), the compositing weight it received and
 * the number of iterations in which it received any (where it is seen). */
__kernel void accumulate_point_stats(const int n_points,
                                     __global const float4 *grad_points,  // [N]
                                     __global const float *contribution,  // [N]
                                     __global float4 *stats) {  // [N] error, weight, seen, 0
    int gid = get_global_id(0);
    if (gid >= n_points) return;
    float4 g = grad_points[gid];
    float weight = contribution[gid];
    float4 s = stats[gid];
    s.x += SQRT(g.x * g.x + g.y * g.y + g.z * g.z);
    s.y += weight;
    s.z += weight > 0.0f ? 1.0f : 0.0f;
    stats[gid] = s;
}
