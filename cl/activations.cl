/* Field activations evaluated once per render rather than once per step. */

/* sigma = softplus(density_raw), DESIGN.md section 3. */
__kernel void activate_density(const int n_points,
                               __global const float *density_raw,  // [N]
                               __global float *sigma) {            // [N]
    int gid = get_global_id(0);
    if (gid >= n_points) return;
    sigma[gid] = softplus(density_raw[gid]);
}
