/* Mesh maintenance on the device: has any tet inverted since the last rebuild? */

__kernel void count_inverted_tets(const int n_tets,
                                  __global const float4 *points,  // [N]
                                  __global const int4 *tets,      // [T]
                                  const float tolerance,          /* relative to edge^3 */
                                  __global int *count) {          // [1]
    int gid = get_global_id(0);
    if (gid >= n_tets) return;
    int4 t = tets[gid];
    float4 p0 = points[t.x];
    float4 u = points[t.y] - p0, v = points[t.z] - p0, w = points[t.w] - p0;
    float det = u.x * (v.y * w.z - v.z * w.y) - u.y * (v.x * w.z - v.z * w.x) +
                u.z * (v.x * w.y - v.y * w.x);
    float scale = u.x * u.x + u.y * u.y + u.z * u.z;
    scale = scale * sqrt(scale);
    /* Flat interior tets (det ~ 0) are legitimate; only a clearly negative volume counts. */
    if (det < -tolerance * scale) atomic_inc(count);
}
