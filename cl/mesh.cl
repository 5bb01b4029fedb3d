/* Mesh maintenance on the device: has any tet inverted since the last rebuild, and
 * putting the points of inverted tets back where the mesh was built. */

/* Flat interior tets (det ~ 0) are legitimate; only a clearly negative volume counts:
 * below -tolerance x the cube of the tet's root-mean-square edge. The mean of all six
 * edges, not one of them, so that which tets count does not depend on the order a
 * triangulator lists their vertices in (until session 28 the first edge set the
 * scale; qhull's first edges are shorter than ours, benchmarks/README.md). */
INLINE bool is_inverted(int4 t, __global const float4 *points, float tolerance) {
    float4 p0 = points[t.x], p1 = points[t.y], p2 = points[t.z], p3 = points[t.w];
    float4 u = p1 - p0, v = p2 - p0, w = p3 - p0;
    float det = u.x * (v.y * w.z - v.z * w.y) - u.y * (v.x * w.z - v.z * w.x) +
                u.z * (v.x * w.y - v.y * w.x);
    float4 x = p2 - p1, y = p3 - p1, z = p3 - p2;
    float mean_sq =
        (dot3(u, u) + dot3(v, v) + dot3(w, w) + dot3(x, x) + dot3(y, y) + dot3(z, z)) *
        (1.0f / 6.0f);
    return det < -tolerance * mean_sq * SQRT(mean_sq);
}

__kernel void count_inverted_tets(const int n_tets,
                                  __global const float4 *points,  // [N]
                                  __global const int4 *tets,      // [T]
                                  const float tolerance,          /* relative to rms edge^3 */
                                  __global int *count) {          // [1]
    int gid = get_global_id(0);
    if (gid >= n_tets) return;
    if (is_inverted(tets[gid], points, tolerance)) atomic_inc(count);
}

/* The vertices of inverted tets (every writer writes 1: no race on the result). */
__kernel void mark_inverted_vertices(const int n_tets,
                                     __global const float4 *points,  // [N]
                                     __global const int4 *tets,      // [T]
                                     const float tolerance,
                                     __global int *marked) {         // [N] 1 = marked, in/out
    int gid = get_global_id(0);
    if (gid >= n_tets) return;
    int4 t = tets[gid];
    if (!is_inverted(t, points, tolerance)) return;
    marked[t.x] = 1;
    marked[t.y] = 1;
    marked[t.z] = 1;
    marked[t.w] = 1;
}

/* Marked points go back to where the mesh was built, where every tet was positive,
 * and lose the momentum that moved them (the first Adam moment of their position). */
__kernel void restore_marked_points(const int n_points,
                                    __global const int *marked,          // [N]
                                    __global const float4 *mesh_points,  // [N] at the build
                                    __global float4 *points,             // [N]
                                    __global float4 *position_moment1) { // [N] Adam m
    int gid = get_global_id(0);
    if (gid >= n_points || !marked[gid]) return;
    points[gid] = mesh_points[gid];
    position_moment1[gid] = (float4)(0.0f);
}
