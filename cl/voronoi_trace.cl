/* Voronoi field: the published Radiant Foam model (DESIGN.md section 5).
 *
 * Cell i is the set of points nearer to site p_i than to any other; its faces are the
 * bisector planes with its Delaunay neighbours (CSR adjacency).  Density and colour
 * are constant per cell.  A ray starts in the cell of the site nearest its origin and
 * leaves each cell through the nearest bisector plane ahead; a cell with no plane
 * ahead (unbounded, on the hull) ends the walk and is not integrated, so the
 * background shows through.
 *
 * Forward and backward share cell_exit() and voronoi_segment(), so the backward
 * re-walk crosses the same cells and stops at the same step.
 */

#ifdef DEPTH_QUANTILES
#include "depth_quantiles.h"
#endif

typedef struct {
    float4 origin, dir;
    float basis[SH_K];
} CellRay;

/* The nearest bisector plane ahead of a ray in cell `cell`, excluding the plane to
 * `previous` (the one it entered through).  t = ((m - o).n) / (n.d) with m the face
 * midpoint and n = p_j - p_i; the smallest t is found by cross-multiplication (both
 * denominators positive), so only the winner is divided. */
typedef struct {
    int next;    /* the neighbour across the exit plane, -1 when none lies ahead */
    float t;     /* distance along the ray of the exit */
    float denom; /* n.d > 0 of the exit plane */
} CellExit;

INLINE CellExit cell_exit(int cell, int previous, float4 site, const CellRay *ray,
                          __global const float4 *points,       // [N]
                          __global const int *adjacency_start, // [N + 1]
                          __global const int *adjacency) {     // [E]
    CellExit e;
    e.next = -1;
    float best_num = 0.0f, best_denom = 1.0f;
    int end = adjacency_start[cell + 1];
    for (int k = adjacency_start[cell]; k < end; ++k) {
        int j = adjacency[k];
        if (j == previous) continue;
        float4 other = points[j];
        float nx = other.x - site.x, ny = other.y - site.y, nz = other.z - site.z;
        float denom = nx * ray->dir.x + ny * ray->dir.y + nz * ray->dir.z;
        if (!(denom > 0.0f)) continue;
        float mx = 0.5f * (other.x + site.x) - ray->origin.x;
        float my = 0.5f * (other.y + site.y) - ray->origin.y;
        float mz = 0.5f * (other.z + site.z) - ray->origin.z;
        float num = mx * nx + my * ny + mz * nz;
        if (e.next < 0 || num * best_denom < best_num * denom) {
            e.next = j;
            best_num = num;
            best_denom = denom;
        }
    }
    e.t = best_num / best_denom;
    e.denom = best_denom;
    return e;
}

/* A constant-density segment of optical thickness x: alpha = 1 - zeta, zeta = e^-x,
 * psi = (1 - zeta) / x its mean transmittance, and the differences the depth moments
 * need, by series where they would cancel. */
typedef struct {
    float alpha, zeta;
    float psi_minus_zeta;
    float one_minus_psi;
    float b_over_x; /* (psi - zeta) / x = -dpsi/dx */
} CellSegment;

INLINE CellSegment voronoi_segment(float x) {
    CellSegment s;
    s.alpha = one_minus_exp_neg(x);
    s.zeta = exp_neg(-x);
    if (x < 0.1f) {
        s.b_over_x = 0.5f - x * (0.333333333f - x * (0.125f - x * (0.0333333333f -
                     x * 0.00694444444f)));
        s.psi_minus_zeta = x * s.b_over_x;
        s.one_minus_psi = x * (0.5f - x * (0.166666667f - x * (0.0416666667f -
                          x * (0.00833333333f - x * 0.00138888889f))));
    } else {
        float psi = s.alpha / x;
        s.psi_minus_zeta = psi - s.zeta;
        s.one_minus_psi = 1.0f - psi;
        s.b_over_x = s.psi_minus_zeta / x;
    }
    return s;
}

typedef struct {
    float transmittance;
    float4 colour;
    float depth;
    float depth_sq;
#ifdef DEPTH_QUANTILES
    Quantiles quantiles;
#endif
} CellPixel;

/* Composite [t_in, t_out] of a cell (t_in already cut at the near distance). */
INLINE CellSegment composite_cell(CellPixel *px, float t_in, float t_out, float sigma,
                                  float4 colour) {
    float length = clamp0(t_out - t_in);
    CellSegment s = voronoi_segment(sigma * length);
    float weight = px->transmittance;
    px->colour += (weight * s.alpha) * colour;
    px->depth += weight * (t_in * s.alpha + length * s.psi_minus_zeta);
    px->depth_sq += weight * (t_in * t_in * s.one_minus_psi + t_out * t_out * s.psi_minus_zeta);
#ifdef DEPTH_QUANTILES
    quantiles_cross(&px->quantiles, weight, weight * s.zeta, t_in, length, sigma, sigma);
#endif
    px->transmittance *= s.zeta;
    return s;
}

INLINE void init_cell_ray(CellRay *ray, __global const float4 *origins,
                          __global const float4 *dirs, int gid) {
    ray->origin = origins[gid];
    ray->origin.w = 0.0f;
    ray->dir = dirs[gid];
    ray->dir.w = 0.0f;
    sh_basis(ray->dir, ray->basis);
}

INLINE float4 cell_colour(__global const float *sh, int cell, const CellRay *ray,
                          int *unclamped) {
    float4 raw = sh_colour(sh, cell, ray->basis);
    *unclamped = (raw.x > 0.0f ? 1 : 0) | (raw.y > 0.0f ? 2 : 0) | (raw.z > 0.0f ? 4 : 0);
    return clamp_colour(raw);
}

__kernel void voronoi_trace_forward(const int n_rays,
                                    __global const float4 *points,        // [N] xyz, w unused
                                    __global const float *sigma,          // [N] softplus(density_raw)
                                    __global const float *sh,             // [N, SH_K, 3]
                                    __global const int *adjacency_start,  // [N + 1] CSR offsets
                                    __global const int *adjacency,        // [E] Delaunay neighbours
                                    __global const float4 *ray_origins,   // [R]
                                    __global const float4 *ray_dirs,      // [R] unit length
                                    __global const int *start_cell,       // [R] nearest site, -1 = none
                                    const float4 background,
                                    const float transmittance_threshold, const int max_steps,
                                    const float near,
                                    __global float4 *out_colour,   // [R] rgb + T*background, T
                                    __global float *out_depth,     // [R]
                                    __global float *out_depth_sq,  // [R]
                                    __global int *out_steps        // [R]
#ifdef DEPTH_QUANTILES
                                    ,
                                    __global const float2 *quantile_levels,  // [R] descending
                                    __global float4 *out_quantiles  // [R] D0, D1, sigma there
#endif
) {
    int gid = get_global_id(0);
    if (gid >= n_rays) return;
    CellRay ray;
    init_cell_ray(&ray, ray_origins, ray_dirs, gid);
    CellPixel px;
    px.transmittance = 1.0f;
    px.colour = (float4)(0.0f);
    px.depth = 0.0f;
    px.depth_sq = 0.0f;
#ifdef DEPTH_QUANTILES
    quantiles_init(&px.quantiles, quantile_levels, gid);
#endif
    int cell = start_cell[gid], previous = -1, steps = 0;
    float t_in = 0.0f;
    while (cell >= 0 && steps < max_steps && px.transmittance >= transmittance_threshold) {
        float4 site = points[cell];
        CellExit e = cell_exit(cell, previous, site, &ray, points, adjacency_start, adjacency);
        if (e.next < 0) break;
        float t_out = e.t > t_in ? e.t : t_in;
        if (t_out > near) {
            int unclamped;
            float4 colour = cell_colour(sh, cell, &ray, &unclamped);
            composite_cell(&px, t_in > near ? t_in : near, t_out, sigma[cell], colour);
        }
        previous = cell;
        cell = e.next;
        t_in = t_out;
        ++steps;
    }
    store_ray_output(gid, px.colour, px.transmittance, px.depth, px.depth_sq, steps, background,
                     out_colour, out_depth, out_depth_sq, out_steps);
#ifdef DEPTH_QUANTILES
    quantiles_store(&px.quantiles, out_quantiles, gid);
#endif
}

#ifdef WITH_OBJECTS
#include "objects.h"

/* ---- Inserted objects (render time, forward only) ----------------------------------
 * As in tet_trace.cl: the foam is composited up to the nearest object, whose material
 * continues the ray (branches on a stack) from the cell holding the hit point.  An
 * unbounded cell is not integrated; an object inside one is still met. */

/* Walk from `cell` compositing up to t_stop; returns the cell holding the point at
 * t_stop, or -2 if the walk ended (or faded) before it. */
INLINE int walk_cells_until(CellPixel *px, int *steps, const CellRay *ray, int cell,
                            float t_stop, float near, float transmittance_threshold,
                            int max_steps, __global const float4 *points,
                            __global const float *sigma, __global const float *sh,
                            __global const int *adjacency_start,
                            __global const int *adjacency) {
    int previous = -1;
    float t_in = 0.0f;
    while (cell >= 0 && *steps < max_steps && px->transmittance >= transmittance_threshold) {
        float4 site = points[cell];
        CellExit e = cell_exit(cell, previous, site, ray, points, adjacency_start, adjacency);
        if (e.next < 0) return isinf(t_stop) ? -2 : cell;
        float t_out = e.t > t_in ? e.t : t_in;
        bool reached = t_out >= t_stop;
        if (reached) t_out = t_stop;
        if (t_out > near) {
            int unclamped;
            float4 colour = cell_colour(sh, cell, ray, &unclamped);
            composite_cell(px, t_in > near ? t_in : near, t_out, sigma[cell], colour);
        }
        *steps += 1;
        if (reached) return cell;
        previous = cell;
        cell = e.next;
        t_in = t_out;
    }
    return -2;
}

__kernel void voronoi_trace_forward_objects(
    const int n_rays,
    __global const float4 *points,        // [N] xyz, w unused
    __global const float *sigma,          // [N] softplus(density_raw)
    __global const float *sh,             // [N, SH_K, 3]
    __global const int *adjacency_start,  // [N + 1] CSR offsets
    __global const int *adjacency,        // [E] Delaunay neighbours
    __global const float4 *ray_origins,   // [R]
    __global const float4 *ray_dirs,      // [R] unit length
    __global const int *start_cell,       // [R] nearest site, -1 = none
    const float4 background, const float transmittance_threshold, const int max_steps,
    const float near,
    const int n_hull_faces,               /* unused: every point lies in some cell */
    __global const int4 *hull_faces,      // [H] unused
    const int n_objects,
    __global const float4 *objects,       // [n_objects * OBJECT_STRIDE] (objects.h)
    const int max_bounces,
    const float surface_epsilon,
    __global float4 *out_colour,   // [R] rgb + (background share) * background, that share
    __global float *out_depth,     // [R] along the primary ray, up to the first object
    __global float *out_depth_sq,  // [R]
    __global int *out_steps) {     // [R] cells visited by all branches
    int gid = get_global_id(0);
    if (gid >= n_rays) return;
    Branch stack[BRANCH_STACK];
    int top = 0;
    float4 o = ray_origins[gid], d = ray_dirs[gid];
    o.w = 0.0f;
    d.w = 0.0f;
    push_branch(stack, &top, o, d, (float4)(1.0f, 1.0f, 1.0f, 0.0f), start_cell[gid], 0);
    float4 colour = (float4)(0.0f);
    float4 background_share = (float4)(0.0f);
    float depth = 0.0f, depth_sq = 0.0f;
    int steps = 0;
    bool primary = true;
    while (top > 0) {
        Branch b = stack[--top];
        CellRay ray;
        ray.origin = b.origin;
        ray.dir = b.dir;
        sh_basis(ray.dir, ray.basis);
        ObjectHit hit = nearest_object(objects, n_objects, ray.origin, ray.dir,
                                       primary ? 0.0f : surface_epsilon);
        CellPixel px;
        px.transmittance = 1.0f;
        px.colour = (float4)(0.0f);
        px.depth = 0.0f;
        px.depth_sq = 0.0f;
        int stopped = walk_cells_until(&px, &steps, &ray, b.cell, hit.t, primary ? near : 0.0f,
                                       transmittance_threshold, max_steps, points, sigma, sh,
                                       adjacency_start, adjacency);
        colour += b.weight * px.colour;
        colour.w = 0.0f;
        if (primary) {
            depth = px.depth;
            depth_sq = px.depth_sq;
            primary = false;
        }
        float4 weight = b.weight * px.transmittance;
        if (stopped == -2) {
            background_share += weight;
            continue;
        }
        float strongest = max_f(weight.x, max_f(weight.y, weight.z));
        if (strongest < transmittance_threshold || b.bounces >= max_bounces) continue;
        float4 p = ray.origin + hit.t * ray.dir;
        p.w = 0.0f;
        meet_surface(objects + hit.object * OBJECT_STRIDE, p, ray.dir, weight, stopped,
                     b.bounces + 1, stack, &top, &colour);
    }
    store_object_output(gid, colour, background_share, depth, depth_sq, steps, background,
                        out_colour, out_depth, out_depth_sq, out_steps);
}
#endif /* WITH_OBJECTS */

/* ---- Backward ----------------------------------------------------------------------
 * Per segment: dL/dx through the segment's own terms and through zeta scaling what
 * lies behind (recovered from the forward's final sums), then dL/dsigma = dL/dx * D
 * and the gradients of its two ends.  An end is a bisector crossing at
 * t = ((m - o).n)/(n.d): dt/dp_i = (x - p_i)/(n.d), dt/dp_j = (p_j - x)/(n.d) with
 * x = o + t d.  A cell's gradients are summed in registers until the crossing that
 * ends it is complete (the next segment adds its share), then written once. */

typedef struct {
    float4 position;
    float sigma;
    float4 colour;
    float weight;
    int unclamped;
} CellGrad;

INLINE CellGrad zero_cell_grad(void) {
    CellGrad g;
    g.position = (float4)(0.0f);
    g.sigma = 0.0f;
    g.colour = (float4)(0.0f);
    g.weight = 0.0f;
    g.unclamped = 0;
    return g;
}

INLINE void flush_cell(const GradTargets *out, int id, const CellGrad *g, const CellRay *ray) {
    flush_point_gradients(out, id, g->position, g->weight, g->sigma, g->colour, g->unclamped,
                          ray->basis);
}

/* A plane the ray crosses at an angle whose cosine is below this counts as crossed at
 * that cosine in the gradient.  dt/dp grows as 1/cos^2 (the crossing point slides
 * along the plane), and a nearly parallel plane would otherwise send one ray's
 * gradient past the fixed-point range (it stopped a training run). */
#define GRAZING_COSINE 1e-2f

/* And a crossing's gradient to either site is clipped to this norm (in the backward's
 * scaled units, where one pixel's colour gradient is O(1)).  dL/dt carries the cell's
 * density: at the face of a small, dense cell a site's gradient reaches millions, past
 * the fixed-point range, which stopped default-preset runs at the Voronoi field's
 * densest stage.  Gradient clipping per contribution; healthy crossings stay far
 * below it. */
#define CROSSING_GRADIENT_LIMIT 1e5f

INLINE float4 clamp_norm(float4 v, float limit) {
    float norm_sq = v.x * v.x + v.y * v.y + v.z * v.z;
    return norm_sq > limit * limit ? v * (limit / SQRT(norm_sq)) : v;
}

/* dL/dt of the crossing at t from cell `from` (site p_from) into `to` (p_to). */
INLINE void crossing_backward(float grad_t, float t, float denom, float4 p_from, float4 p_to,
                              const CellRay *ray, CellGrad *g_from, CellGrad *g_to) {
    float4 x = ray->origin + t * ray->dir;
    float4 n = p_to - p_from;
    float floor = GRAZING_COSINE * SQRT(n.x * n.x + n.y * n.y + n.z * n.z);
    float scale = grad_t / (denom > floor ? denom : floor);
    float4 from = clamp_norm(scale * (x - p_from), CROSSING_GRADIENT_LIMIT);
    float4 to = clamp_norm(scale * (p_to - x), CROSSING_GRADIENT_LIMIT);
    g_from->position += from;
    g_to->position += to;
    g_from->position.w = 0.0f;
    g_to->position.w = 0.0f;
}

__kernel void voronoi_trace_backward(const int n_rays,
                                     __global const float4 *points,        // [N]
                                     __global const float *sigma,          // [N]
                                     __global const float *sh,             // [N, SH_K, 3]
                                     __global const int *adjacency_start,  // [N + 1]
                                     __global const int *adjacency,        // [E]
                                     __global const float4 *ray_origins,   // [R]
                                     __global const float4 *ray_dirs,      // [R]
                                     __global const int *start_cell,       // [R]
                                     const float transmittance_threshold, const int max_steps,
                                     const float near,
                                     const float inv_near_gradient_sq,  // near_gradient_scale
                                     __global const float4 *out_colour,    // [R] forward output
                                     __global const float *out_depth,      // [R] forward output
                                     __global const float *out_depth_sq,   // [R] forward output
                                     __global const float4 *grad_colour,   // [R] dL/drgb, dL/dalpha
                                     __global const float *grad_depth,     // [R]
                                     __global const float *grad_depth_sq,  // [R]
                                     const float grad_scale,  // makes |incoming gradients| <= 1
                                     __global long *grad_points,  // [N, 4] fixed point, out
                                     __global long *grad_sigma,   // [N] fixed point, out
                                     __global long *grad_sh,      // [N, SH_K, 3] fixed point, out
                                     __global int *status         // [2] non-finite, overflow
#ifdef DEPTH_QUANTILES
                                     ,
                                     __global const float4 *out_quantiles,      // [R] forward output
                                     __global const float2 *grad_quantile_depth // [R] dL/dD0, dL/dD1
#endif
) {
    int gid = get_global_id(0);
    if (gid >= n_rays) return;
    int cell = start_cell[gid];
    if (cell < 0) return;
    CellRay ray;
    init_cell_ray(&ray, ray_origins, ray_dirs, gid);
    GradTargets out = {grad_points, grad_sigma, grad_sh, status};
    float4 g_in = grad_colour[gid] * grad_scale;
    float4 grad_rgb = (float4)(g_in.x, g_in.y, g_in.z, 0.0f);
    float grad_d = grad_depth[gid] * grad_scale;
    float grad_q = grad_depth_sq[gid] * grad_scale;
    float4 final = out_colour[gid];
    float4 final_rgb = (float4)(final.x, final.y, final.z, 0.0f);
    float final_depth = out_depth[gid], final_depth_sq = out_depth_sq[gid];
    float tail = -final.w * g_in.w; /* alpha = 1 - T_final */
#ifdef DEPTH_QUANTILES
    QuantileGrad quantiles;
    quantile_grad_init(&quantiles, out_quantiles, grad_quantile_depth, grad_scale, gid);
#endif

    CellPixel px;
    px.transmittance = 1.0f;
    px.colour = (float4)(0.0f);
    px.depth = 0.0f;
    px.depth_sq = 0.0f;
    int previous = -1, steps = 0;
    float t_in = 0.0f;
    float4 p_previous = (float4)(0.0f);
    CellGrad g_previous = zero_cell_grad();
    float pending_t = 0.0f, pending_denom = 1.0f; /* the crossing into `cell` */
    bool pending_moves = true; /* false: that crossing was clamped to the entry */
    while (steps < max_steps && px.transmittance >= transmittance_threshold) {
        float4 site = points[cell];
        site.w = 0.0f;
        CellExit e = cell_exit(cell, previous, site, &ray, points, adjacency_start, adjacency);
        if (e.next < 0) break;
        bool clamped = !(e.t > t_in);
        float t_out = clamped ? t_in : e.t;
        CellGrad g = zero_cell_grad();
        float grad_t_in = 0.0f, grad_t_out = 0.0f;
        if (t_out > near) {
            float4 colour = cell_colour(sh, cell, &ray, &g.unclamped);
            bool cut = !(t_in > near);
            float start = cut ? near : t_in;
            float length = clamp0(t_out - start);
            float cell_sigma = sigma[cell];
            float transmittance = px.transmittance;
            CellSegment s = composite_cell(&px, start, t_out, cell_sigma, colour);
            float behind = dot3(grad_rgb, final_rgb - px.colour) +
                           grad_d * (final_depth - px.depth) +
                           grad_q * (final_depth_sq - px.depth_sq) + tail;
            float d_psi_minus_zeta = s.zeta - s.b_over_x;
            float grad_x = transmittance * (dot3(grad_rgb, colour) * s.zeta +
                                            grad_d * (start * s.zeta + length * d_psi_minus_zeta) +
                                            grad_q * (start * start * s.b_over_x +
                                                      t_out * t_out * d_psi_minus_zeta)) -
                           behind;
#ifdef DEPTH_QUANTILES
            QuantileSegmentGrad qg =
                quantile_segment_backward(&quantiles, start, t_out, cell_sigma, cell_sigma);
            grad_x += qg.thickness;
#endif
            g.sigma = grad_x * length;
            g.colour = (transmittance * s.alpha) * grad_rgb;
            g.weight = transmittance * s.alpha;
            float grad_length = grad_x * cell_sigma + transmittance * grad_d * s.psi_minus_zeta;
            grad_t_out = grad_length + transmittance * grad_q * 2.0f * t_out * s.psi_minus_zeta;
            grad_t_in = cut ? 0.0f
                            : -grad_length + transmittance * grad_d * s.alpha +
                                  transmittance * grad_q * 2.0f * start * s.one_minus_psi;
#ifdef DEPTH_QUANTILES
            g.sigma += qg.sigma_in + qg.sigma_out;
            grad_t_out += qg.t_out;
            if (!cut) grad_t_in += qg.t_in;
#endif
            float scale = near_gradient_scale(inv_near_gradient_sq, start, t_out);
            g.sigma *= scale;
            g.colour *= scale;
            grad_t_in *= scale;
            grad_t_out *= scale;
        }
        if (previous >= 0) {
            if (pending_moves)
                crossing_backward(pending_t + grad_t_in, t_in, pending_denom, p_previous, site,
                                  &ray, &g_previous, &g);
            flush_cell(&out, previous, &g_previous, &ray);
        }
        /* A clamped exit (rounding put the plane behind the entry) does not move: its
         * distance is the entry's, not the plane's. */
        pending_moves = !clamped;
        pending_t = grad_t_out;
        pending_denom = e.denom;
        g_previous = g;
        p_previous = site;
        previous = cell;
        cell = e.next;
        t_in = t_out;
        ++steps;
    }
    if (previous >= 0) {
        /* The last crossing: into a cell the walk did not integrate. */
        CellGrad g_last = zero_cell_grad();
        float4 site = points[cell];
        site.w = 0.0f;
        if (pending_moves)
            crossing_backward(pending_t, t_in, pending_denom, p_previous, site, &ray,
                              &g_previous, &g_last);
        flush_cell(&out, previous, &g_previous, &ray);
        flush_cell(&out, cell, &g_last, &ray);
    }
}
