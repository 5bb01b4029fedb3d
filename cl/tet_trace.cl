/* Tet field: hull entry, traversal, forward integration and its backward pass
 * (DESIGN.md section 4).
 *
 * Every ray is walked tet to tet through shared faces.  Vertices are translated to
 * the ray origin and projected on a plane orthogonal to the ray; the exit face of a
 * tet then follows from the signs of 2D edge cross products, each edge's value being
 * computed from the same two projected endpoints in every tet, so two tets can never
 * disagree about which side of an edge the ray passes (the walk is watertight).
 *
 * Forward and backward share step_geometry(), so the backward re-trace crosses exactly
 * the cells the forward crossed, with bit-identical segment end points.
 */

#ifdef DEPTH_QUANTILES
#include "depth_quantiles.h"
#endif

/* The walk's decisions, as macros over the float type T and its int type IT: the
 * scalar walk instantiates them with (float, int), the packet walk (below, -DLANES)
 * with vector types, so both choose exit faces and weigh face points with one code.
 *
 * Face weights: the barycentrics `lam` of the point where the ray crosses face (a, b,
 * c), from its three edge crosses clamped at 0 (`raw`, summing to `sum`); all zero (a
 * face the ray only grazes): the centroid. */
#define DEFINE_FACE_WEIGHTS(NAME, T, IT)                                                 \
    INLINE void NAME(T cross_bc, T cross_ca, T cross_ab, T *raw, T *sum, T *lam) {      \
        raw[0] = cross_bc > 0.0f ? cross_bc : (T)(0.0f);                                \
        raw[1] = cross_ca > 0.0f ? cross_ca : (T)(0.0f);                                \
        raw[2] = cross_ab > 0.0f ? cross_ab : (T)(0.0f);                                \
        *sum = raw[0] + raw[1] + raw[2];                                                \
        IT positive = *sum > 0.0f;                                                      \
        T inv = 1.0f / *sum;                                                            \
        for (int k = 0; k < 3; ++k) lam[k] = positive ? raw[k] * inv : (T)(1.0f / 3.0f); \
    }

/* DESIGN.md 4.1: at most two sign tests pick the exit face (N, X, Y) from the crosses
 * of the new vertex N with the entry face's vertices a, b, c: `drop` (the index in the
 * entry face of the vertex not on the exit face), and the indices of X and Y. */
#define DEFINE_EXIT_CHOICE(NAME, T, IT)                                                  \
    INLINE void NAME(T cross_na, T cross_nb, T cross_nc, IT *drop, IT *x, IT *y) {      \
        IT s_a = cross_na >= 0.0f, s_b = cross_nb >= 0.0f, s_c = cross_nc >= 0.0f;      \
        *drop = s_a ? (s_b ? (IT)(0) : (IT)(2)) : (s_c ? (IT)(1) : (IT)(0));            \
        *x = *drop == 0 ? (IT)(1) : (*drop == 1 ? (IT)(2) : (IT)(0));                   \
        *y = *drop == 0 ? (IT)(2) : (*drop == 1 ? (IT)(0) : (IT)(1));                   \
    }

DEFINE_FACE_WEIGHTS(face_weights, float, int)
DEFINE_EXIT_CHOICE(exit_choice, float, int)

/* A tet vertex as the ray sees it. */
typedef struct {
    int id;
    vec2 q;        /* projection on (e1, e2) of vertex - origin */
    float z;       /* distance along the ray of the vertex's foot point */
    float sigma;   /* activated density */
    float4 colour; /* clamped SH colour along the ray */
    int unclamped; /* bit c set where colour channel c was not clamped at 0 */
} RayVertex;

typedef struct {
    float4 origin, dir, e1, e2;
    float basis[SH_K];
} Ray;

INLINE RayVertex make_vertex(int id, const Ray *ray,
                             __global const float4 *points,  // [N]
                             __global const float *sigma,    // [N]
                             __global const float *sh) {     // [N, SH_K, 3]
    RayVertex v;
    float4 p = points[id] - ray->origin;
    v.id = id;
    v.q.x = ray->e1.x * p.x + ray->e1.y * p.y + ray->e1.z * p.z;
    v.q.y = ray->e2.x * p.x + ray->e2.y * p.y + ray->e2.z * p.z;
    v.z = ray->dir.x * p.x + ray->dir.y * p.y + ray->dir.z * p.z;
    v.sigma = sigma[id];
    float4 raw = sh_colour(sh, id, ray->basis);
    v.colour = clamp_colour(raw);
    v.unclamped = (raw.x > 0.0f ? 1 : 0) | (raw.y > 0.0f ? 2 : 0) | (raw.z > 0.0f ? 4 : 0);
    return v;
}

INLINE float vertex_cross(const RayVertex *a, const RayVertex *b) {
    return edge_cross(a->q, a->id, b->q, b->id);
}

/* Where the ray crosses face (a, b, c), given its three edge crosses.  A face the ray
 * only grazes (all crosses zero) gets the centroid; its segment has zero length. */
typedef struct {
    float lam[3];
    float weight[3]; /* the clamped crosses the barycentrics were normalized from */
    float weight_sum;
    float t;
    float sigma;
    float4 colour;
} FacePoint;

INLINE FacePoint face_point(const RayVertex *a, const RayVertex *b, const RayVertex *c,
                            float cross_bc, float cross_ca, float cross_ab) {
    FacePoint f;
    face_weights(cross_bc, cross_ca, cross_ab, f.weight, &f.weight_sum, f.lam);
    float wa = f.lam[0], wb = f.lam[1], wc = f.lam[2];
    f.t = wa * a->z + wb * b->z + wc * c->z;
    f.sigma = wa * a->sigma + wb * b->sigma + wc * c->sigma;
    f.colour = wa * a->colour + wb * b->colour + wc * c->colour;
    return f;
}

/* Accumulated pixel state. */
typedef struct {
    float transmittance;
    float4 colour;
    float depth;
    float depth_sq; /* second moment of the termination distance (see segment_depth_sq) */
    float near;     /* nothing nearer than this is composited (clip_to_near) */
#ifdef DEPTH_QUANTILES
    Quantiles quantiles;
#endif
} Pixel;

/* A segment's share of the second moment sum_i T_i int w t^2: t^2 is taken linear
 * along the segment, like a colour whose end values are t_in^2 and t_out^2 (exact in
 * the limit of thin segments; the distortion regularizer only needs a spread measure
 * that the backward pass differentiates exactly). */
INLINE float segment_depth_sq(float t_in, float t_out, SegmentIntegral s) {
    return t_in * t_in * s.one_minus_psi + t_out * t_out * s.psi_minus_zeta;
}

/* Parts of a segment nearer than `near` are cut off: behind the ray origin (near = 0;
 * walked only by rays whose start had to be found from the hull, see hull_entry), or
 * nearer than a near distance (the trainer's train_near option).  Sigma and colour are linear in t along a segment, so the cut
 * is exact.  Returns the cut fraction. */
INLINE float clip_to_near(float near, float *t_in, float t_out, float *sigma_in,
                          float sigma_out, float4 *colour_in, float4 colour_out) {
    if (*t_in >= near) return 0.0f;
    float f = (near - *t_in) / (t_out - *t_in);
    *sigma_in += (sigma_out - *sigma_in) * f;
    *colour_in += (colour_out - *colour_in) * f;
    *t_in = near;
    return f;
}

INLINE void composite_segment(Pixel *px, float t_in, float t_out, float sigma_in,
                              float sigma_out, float4 colour_in, float4 colour_out) {
    if (t_out <= px->near) return;
    clip_to_near(px->near, &t_in, t_out, &sigma_in, sigma_out, &colour_in, colour_out);
    float length = clamp0(t_out - t_in);
    SegmentIntegral s = segment_integral(sigma_in * length, sigma_out * length);
    float4 seg_colour = s.one_minus_psi * colour_in + s.psi_minus_zeta * colour_out;
    /* t_in - t_out zeta + D psi, rearranged to avoid cancellation. */
    float seg_depth = t_in * s.one_minus_zeta + length * s.psi_minus_zeta;
    px->colour += px->transmittance * seg_colour;
    px->depth += px->transmittance * seg_depth;
    px->depth_sq += px->transmittance * segment_depth_sq(t_in, t_out, s);
#ifdef DEPTH_QUANTILES
    quantiles_cross(&px->quantiles, px->transmittance, px->transmittance * s.zeta, t_in, length,
                    sigma_in, sigma_out);
#endif
    px->transmittance *= s.zeta;
}

/* Outward faces of a positively oriented tet: face k is opposite vertex k. */
__constant int FACE_VERTS[4][3] = {{1, 2, 3}, {0, 3, 2}, {0, 1, 3}, {0, 2, 1}};

INLINE int slot_of(int4 tv, int id) {
    return tv.x == id ? 0 : (tv.y == id ? 1 : (tv.z == id ? 2 : (tv.w == id ? 3 : -1)));
}

INLINE int tet_vertex(int4 tv, int slot) {
    return slot == 0 ? tv.x : (slot == 1 ? tv.y : (slot == 2 ? tv.z : tv.w));
}

INLINE void init_ray(Ray *ray, __global const float4 *origins, __global const float4 *dirs,
                     int gid) {
    ray->origin = origins[gid];
    ray->origin.w = 0.0f;
    ray->dir = dirs[gid];
    ray->dir.w = 0.0f;
    ray_basis(ray->dir, &ray->e1, &ray->e2);
    sh_basis(ray->dir, ray->basis);
}

/* Signed volume of (p0, p1, p2, p3), times 6. */
INLINE float orient3(float4 p0, float4 p1, float4 p2, float4 p3) {
    float4 u = p1 - p0, v = p2 - p0, w = p3 - p0;
    return u.x * (v.y * w.z - v.z * w.y) - u.y * (v.x * w.z - v.z * w.x) +
           u.z * (v.x * w.y - v.y * w.x);
}

INLINE float4 cross3(float4 a, float4 b) {
    return (float4)(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x, 0.0f);
}

/* Walk state: the face through which the ray entered the current tet, ordered so
 * its three edge crosses are positive, and the entry point on it. */
typedef struct {
    int tet;
    RayVertex face[3];
    FacePoint entry;
} WalkState;

/* The start tet of a ray whose origin lies inside the mesh: its four vertices, the
 * barycentrics of the origin, and the exit face. */
typedef struct {
    RayVertex v[4];
    float4 p[4];     /* vertex - origin */
    float volume[4]; /* clamped volumes with vertex k replaced by the origin */
    float volume_sum;
    float lam[4];
    float sigma0;
    float4 colour0;
    int exit_face;
    FacePoint exit;
    int next;
} StartInside;

INLINE StartInside start_inside_geometry(const Ray *ray, int tet,
                                         __global const float4 *points,
                                         __global const float *sigma,
                                         __global const float *sh,
                                         __global const int4 *tets,
                                         __global const int4 *neighbors) {
    StartInside s;
    int4 tv = tets[tet];
    for (int k = 0; k < 4; ++k) {
        s.v[k] = make_vertex(tet_vertex(tv, k), ray, points, sigma, sh);
        s.p[k] = points[s.v[k].id] - ray->origin;
    }
    /* Barycentrics of the origin: volumes with vertex k replaced by the origin. */
    float4 zero = (float4)(0.0f);
    s.volume[0] = clamp0(orient3(zero, s.p[1], s.p[2], s.p[3]));
    s.volume[1] = clamp0(orient3(s.p[0], zero, s.p[2], s.p[3]));
    s.volume[2] = clamp0(orient3(s.p[0], s.p[1], zero, s.p[3]));
    s.volume[3] = clamp0(orient3(s.p[0], s.p[1], s.p[2], zero));
    s.volume_sum = s.volume[0] + s.volume[1] + s.volume[2] + s.volume[3];
    float inv = s.volume_sum > 0.0f ? 1.0f / s.volume_sum : 0.0f;
    s.sigma0 = 0.0f;
    s.colour0 = (float4)(0.0f);
    for (int k = 0; k < 4; ++k) {
        s.lam[k] = s.volume_sum > 0.0f ? s.volume[k] * inv : 0.25f;
        s.sigma0 += s.lam[k] * s.v[k].sigma;
        s.colour0 += s.lam[k] * s.v[k].colour;
    }

    /* Exit face: the outward face whose three edge crosses are all non-negative. */
    int best = 0;
    float best_score = -INFINITY;
    float crosses[4][3];
    for (int k = 0; k < 4; ++k) {
        const RayVertex *a = &s.v[FACE_VERTS[k][0]];
        const RayVertex *b = &s.v[FACE_VERTS[k][1]];
        const RayVertex *c = &s.v[FACE_VERTS[k][2]];
        crosses[k][0] = vertex_cross(b, c);
        crosses[k][1] = vertex_cross(c, a);
        crosses[k][2] = vertex_cross(a, b);
        float score = min_f(crosses[k][0], min_f(crosses[k][1], crosses[k][2]));
        if (score >= 0.0f) {
            best = k;
            break;
        }
        if (score > best_score) {
            best_score = score;
            best = k;
        }
    }
    s.exit_face = best;
    s.exit = face_point(&s.v[FACE_VERTS[best][0]], &s.v[FACE_VERTS[best][1]],
                        &s.v[FACE_VERTS[best][2]], crosses[best][0], crosses[best][1],
                        crosses[best][2]);
    s.next = tet_vertex(neighbors[tet], best);
    return s;
}

/* Enter the walk at the start tet's exit face.  The exit is not clamped to t >= 0:
 * with the origin on the tet's boundary it can lie (a rounding error) behind it, and
 * the walk must then go on from there. */
INLINE void enter_from_inside(WalkState *st, const StartInside *s) {
    for (int k = 0; k < 3; ++k) st->face[k] = s->v[FACE_VERTS[s->exit_face][k]];
    st->entry = s->exit;
    st->tet = s->next;
}

/* Entry through hull face `face` (outward-ordered) of `tet` for a ray from outside.
 * t may be negative for a start found from the hull (see hull_entry). */
INLINE void enter_from_hull(WalkState *st, const Ray *ray, int tet, int face,
                            __global const float4 *points, __global const float *sigma,
                            __global const float *sh, __global const int4 *tets) {
    int4 tv = tets[tet];
    /* Reverse the outward order so the entry face's crosses are positive. */
    st->face[0] = make_vertex(tet_vertex(tv, FACE_VERTS[face][0]), ray, points, sigma, sh);
    st->face[1] = make_vertex(tet_vertex(tv, FACE_VERTS[face][2]), ray, points, sigma, sh);
    st->face[2] = make_vertex(tet_vertex(tv, FACE_VERTS[face][1]), ray, points, sigma, sh);
    st->entry = face_point(&st->face[0], &st->face[1], &st->face[2],
                           vertex_cross(&st->face[1], &st->face[2]),
                           vertex_cross(&st->face[2], &st->face[0]),
                           vertex_cross(&st->face[0], &st->face[1]));
    st->tet = tet;
}

/* One step through st->tet, geometry only: the new vertex, the exit face (N, X, Y)
 * and the point where the ray leaves. */
typedef struct {
    RayVertex n;
    int drop;      /* index in st->face of the vertex not on the exit face */
    int x, y;      /* indices in st->face of X and Y */
    FacePoint exit;
    float t_out;   /* exit.t, never before the entry point */
    int next;      /* next tet; -1 past the hull, -2 on a broken mesh */
} Step;

/* st->face[k] for a run-time k, by selects: indexing the private array with a run-time
 * value would force the whole walk state out of registers. */
INLINE RayVertex pick_vertex(const WalkState *st, int k) {
    return k == 0 ? st->face[0] : (k == 1 ? st->face[1] : st->face[2]);
}

INLINE Step step_geometry(const WalkState *st, const Ray *ray,
                          __global const float4 *points, __global const float *sigma,
                          __global const float *sh, __global const int4 *tets,
                          __global const int4 *neighbors) {
    Step s;
    int4 tv = tets[st->tet];
    int id_a = st->face[0].id, id_b = st->face[1].id, id_c = st->face[2].id;
    int slot_n = -1;
    for (int k = 0; k < 4; ++k) {
        int id = tet_vertex(tv, k);
        if (id != id_a && id != id_b && id != id_c) slot_n = k;
    }
    if (slot_n < 0) {
        s.next = -2;
        s.t_out = st->entry.t;
        return s;
    }
    s.n = make_vertex(tet_vertex(tv, slot_n), ray, points, sigma, sh);

    exit_choice(vertex_cross(&s.n, &st->face[0]), vertex_cross(&s.n, &st->face[1]),
                vertex_cross(&s.n, &st->face[2]), &s.drop, &s.x, &s.y);
    RayVertex x = pick_vertex(st, s.x), y = pick_vertex(st, s.y);
    s.exit = face_point(&s.n, &x, &y, vertex_cross(&x, &y), vertex_cross(&y, &s.n),
                        vertex_cross(&s.n, &x));
    s.t_out = s.exit.t > st->entry.t ? s.exit.t : st->entry.t;
    int id_drop = s.drop == 0 ? id_a : (s.drop == 1 ? id_b : id_c);
    s.next = tet_vertex(neighbors[st->tet], slot_of(tv, id_drop));
    return s;
}

INLINE void advance(WalkState *st, const Step *s) {
    RayVertex x = pick_vertex(st, s->x), y = pick_vertex(st, s->y);
    st->face[0] = s->n;
    st->face[1] = x;
    st->face[2] = y;
    st->entry = s->exit;
    st->entry.t = s->t_out;
    st->tet = s->next;
}

/* Does the ray leave `tet` through a face whose edge crosses are all positive?  False
 * only when the origin sits on the tet's boundary in a way the tie-break resolves
 * into a neighbouring tet (an origin on an edge, moving along it). */
INLINE bool has_exit_face(int tet, float4 o, float4 e1, float4 e2,
                          __global const float4 *points, __global const int4 *tets) {
    int4 tv = tets[tet];
    vec2 q[4];
    int id[4];
    for (int k = 0; k < 4; ++k) {
        id[k] = tet_vertex(tv, k);
        float4 p = points[id[k]] - o;
        q[k].x = e1.x * p.x + e1.y * p.y + e1.z * p.z;
        q[k].y = e2.x * p.x + e2.y * p.y + e2.z * p.z;
    }
    for (int f = 0; f < 4; ++f) {
        int a = FACE_VERTS[f][0], b = FACE_VERTS[f][1], c = FACE_VERTS[f][2];
        if (edge_cross(q[a], id[a], q[b], id[b]) >= 0.0f &&
            edge_cross(q[b], id[b], q[c], id[c]) >= 0.0f &&
            edge_cross(q[c], id[c], q[a], id[a]) >= 0.0f)
            return true;
    }
    return false;
}

/* The hull face through which a ray from outside enters the mesh first (outward faces
 * winding negatively around it), -1 if it misses; `whole_line`: also behind the origin.
 * Brute force over the faces. */
INLINE int nearest_hull_face(float4 o, float4 d, float4 e1, float4 e2, bool whole_line,
                             int n_hull_faces,
                             __global const float4 *points,      // [N]
                             __global const int4 *hull_faces) {  // [H] (v0, v1, v2, code)
    float best_t = INFINITY;
    int best = -1;
    for (int h = 0; h < n_hull_faces; ++h) {
        int4 f = hull_faces[h];
        float4 pa = points[f.x] - o, pb = points[f.y] - o, pc = points[f.z] - o;
        vec2 qa = {e1.x * pa.x + e1.y * pa.y + e1.z * pa.z, e2.x * pa.x + e2.y * pa.y + e2.z * pa.z};
        vec2 qb = {e1.x * pb.x + e1.y * pb.y + e1.z * pb.z, e2.x * pb.x + e2.y * pb.y + e2.z * pb.z};
        vec2 qc = {e1.x * pc.x + e1.y * pc.y + e1.z * pc.z, e2.x * pc.x + e2.y * pc.y + e2.z * pc.z};
        /* Entering means the outward order (a, b, c) winds negatively around the ray. */
        float w_a = edge_cross(qc, f.z, qb, f.y);
        float w_b = edge_cross(qa, f.x, qc, f.z);
        float w_c = edge_cross(qb, f.y, qa, f.x);
        if (w_a < 0.0f || w_b < 0.0f || w_c < 0.0f) continue;
        float sum = w_a + w_b + w_c;
        float za = d.x * pa.x + d.y * pa.y + d.z * pa.z;
        float zb = d.x * pb.x + d.y * pb.y + d.z * pb.z;
        float zc = d.x * pc.x + d.y * pc.y + d.z * pc.z;
        float t = (w_a * za + w_b * zb + w_c * zc) / sum;
        if ((whole_line || t >= 0.0f) && t < best_t) {
            best_t = t;
            best = h;
        }
    }
    return best;
}

/* Where each ray starts walking.  A ray whose origin lies in a tet starts there.  A ray
 * from outside enters through the nearest hull face in front of it, or misses.  A
 * located ray whose tet has no exit face (degenerate start) walks the whole line from
 * its hull entry instead, and integrates only from t = 0 on.
 * Brute force over hull faces; a camera outside the hull sees few of them. */
__kernel void hull_entry(const int n_rays, const int n_hull_faces,
                         __global const float4 *points,       // [N]
                         __global const int4 *tets,           // [T]
                         __global const int4 *hull_faces,     // [H] (v0, v1, v2, tet*4+face), outward
                         __global const float4 *ray_origins,  // [R]
                         __global const float4 *ray_dirs,     // [R]
                         __global const int *inside_tet,      // [R], or [1] with stride 0: tet holding the origin, -1 if none
                         const int inside_stride,  /* 0: every ray's origin is the one located */
                         __global int *start_tet,             // [R] out: tet, -1 = miss
                         __global int *start_face) {          // [R] out: entry face, -1 = inside
    int gid = get_global_id(0);
    if (gid >= n_rays) return;
    float4 o = ray_origins[gid];
    float4 d = ray_dirs[gid];
    o.w = 0.0f;
    d.w = 0.0f;
    float4 e1, e2;
    ray_basis(d, &e1, &e2);
    int located = inside_tet[gid * inside_stride];
    if (located >= 0 && has_exit_face(located, o, e1, e2, points, tets)) {
        start_tet[gid] = located;
        start_face[gid] = -1;
        return;
    }
    int best = nearest_hull_face(o, d, e1, e2, located >= 0, n_hull_faces, points, hull_faces);
    if (best < 0) {
        start_tet[gid] = -1;
        start_face[gid] = -1;
    } else {
        int code = hull_faces[best].w;
        start_tet[gid] = code >> 2;
        start_face[gid] = code & 3;
    }
}

/* The barycentric coordinates of `position` in `tet` (volumes with the position in
 * place of vertex k over the tet's): an inverted tet (points moved since the mesh was
 * built) gets them as well as any; false for a flat one, which has none. */
INLINE bool barycentrics(int tet, float4 position, __global const float4 *points,
                         __global const int4 *tets, float lam[4]) {
    int4 tv = tets[tet];
    float4 p[4]; /* vertices relative to the position: no digits lost to large coordinates */
    for (int k = 0; k < 4; ++k) p[k] = points[tet_vertex(tv, k)] - position;
    float4 zero = (float4)(0.0f);
    float volume = orient3(p[0], p[1], p[2], p[3]);
    if (volume == 0.0f || !isfinite(volume)) return false;
    float inv = 1.0f / volume;
    lam[0] = orient3(zero, p[1], p[2], p[3]) * inv;
    lam[1] = orient3(p[0], zero, p[2], p[3]) * inv;
    lam[2] = orient3(p[0], p[1], zero, p[3]) * inv;
    lam[3] = orient3(p[0], p[1], p[2], zero) * inv;
    return true;
}

INLINE int smallest_of(const float lam[4]) {
    int k = 0;
    for (int j = 1; j < 4; ++j)
        if (lam[j] < lam[k]) k = j;
    return k;
}

/* A barycentric coordinate this far below 0 still counts as inside: float rounding. */
#define LOCATE_TOLERANCE 1e-5f

/* The tet holding `position`, -1 outside the mesh, by every tet in turn: the one whose
 * smallest barycentric coordinate there is largest (lowest index on ties), if it is
 * inside within LOCATE_TOLERANCE. */
INLINE int scan_tets(float4 position, int n_tets, __global const float4 *points,
                     __global const int4 *tets) {
    int best = -1;
    float best_lam = -INFINITY;
    for (int tet = 0; tet < n_tets; ++tet) {
        float lam[4];
        if (!barycentrics(tet, position, points, tets, lam)) continue;
        float smallest = lam[smallest_of(lam)];
        if (smallest > best_lam) {
            best_lam = smallest;
            best = tet;
        }
    }
    return best_lam >= -LOCATE_TOLERANCE ? best : -1;
}

/* The start tet of rays from `position` (a camera centre), located on the device so a
 * training step needs no host work or wait for it (the host's DelaunayMesh.locate
 * stays for everything else).  A visibility walk from tet `first_tet`: across the face
 * the position lies farthest beyond, until it lies beyond none (found).  It walks the
 * points' current positions, which the trace kernels see: the tet found holds the
 * origin as they walk it (the host locates in the positions the mesh was built on,
 * which the points have moved from since).  In a Delaunay mesh such a walk always
 * ends; in one whose points moved since, or under float rounding, it may circle, so
 * after `max_steps`, at a flat tet, or past a hull face (outside the mesh, or a wrong
 * turn in an inverted tet), every tet is tried (scan_tets: -1 outside), as the host's
 * box search backs its walk.  One work-item. */
__kernel void locate_position(const float4 position, const int first_tet, const int n_tets,
                              const int max_steps,
                              __global const float4 *points,    // [N]
                              __global const int4 *tets,        // [T]
                              __global const int4 *neighbors,   // [T]
                              __global int *located) {          // [1] out: tet, -1 outside
    if (get_global_id(0) != 0) return;
    float4 q = position;
    q.w = 0.0f;
    int tet = first_tet;
    for (int step = 0; step < max_steps && tet >= 0; ++step) {
        float lam[4];
        if (!barycentrics(tet, q, points, tets, lam)) break;
        int face = smallest_of(lam);
        if (lam[face] >= -LOCATE_TOLERANCE) {
            located[0] = tet;
            return;
        }
        int4 nb = neighbors[tet];
        tet = face == 0 ? nb.x : (face == 1 ? nb.y : (face == 2 ? nb.z : nb.w));
    }
    located[0] = scan_tets(q, n_tets, points, tets);
}

/* Starts the walk of ray `gid`.  Returns false for a ray that misses the mesh. */
INLINE bool start_walk(WalkState *st, Pixel *px, int *steps, const Ray *ray, int tet, int face,
                       __global const float4 *points, __global const float *sigma,
                       __global const float *sh, __global const int4 *tets,
                       __global const int4 *neighbors) {
    if (tet < 0) return false;
    if (face < 0) {
        StartInside s = start_inside_geometry(ray, tet, points, sigma, sh, tets, neighbors);
        composite_segment(px, 0.0f, s.exit.t, s.sigma0, s.exit.sigma, s.colour0, s.exit.colour);
        enter_from_inside(st, &s);
        *steps = 1;
    } else {
        enter_from_hull(st, ray, tet, face, points, sigma, sh, tets);
        *steps = 0;
    }
    return true;
}

__kernel void tet_trace_forward(const int n_rays,
                                __global const float4 *points,       // [N] xyz, w unused
                                __global const float *sigma,         // [N] softplus(density_raw)
                                __global const float *sh,            // [N, SH_K, 3]
                                __global const int4 *tets,           // [T]
                                __global const int4 *neighbors,      // [T]
                                __global const float4 *ray_origins,  // [R]
                                __global const float4 *ray_dirs,     // [R] unit length
                                __global const int *start_tet,       // [R] -1 = miss
                                __global const int *start_face,      // [R] -1 = origin inside
                                const float4 background,
                                const float transmittance_threshold, const int max_steps,
                                const float near,  /* distance along each ray composited from */
                                __global float4 *out_colour,  // [R] rgb + T*background, T
                                __global float *out_depth,    // [R]
                                __global float *out_depth_sq, // [R] sum T int w t^2
                                __global int *out_steps       // [R]
#ifdef DEPTH_QUANTILES
                                ,
                                __global const float2 *quantile_levels,  // [R] descending
                                __global float4 *out_quantiles  // [R] D0, D1, sigma there
#endif
) {
    int gid = get_global_id(0);
    if (gid >= n_rays) return;

    Pixel px;
    px.transmittance = 1.0f;
    px.colour = (float4)(0.0f);
    px.depth = 0.0f;
    px.depth_sq = 0.0f;
    px.near = near;
#ifdef DEPTH_QUANTILES
    quantiles_init(&px.quantiles, quantile_levels, gid);
#endif
    int steps = 0;
    Ray ray;
    init_ray(&ray, ray_origins, ray_dirs, gid);
    WalkState st;
    if (start_walk(&st, &px, &steps, &ray, start_tet[gid], start_face[gid], points, sigma, sh,
                   tets, neighbors)) {
        while (st.tet >= 0 && steps < max_steps &&
               px.transmittance >= transmittance_threshold) {
            Step s = step_geometry(&st, &ray, points, sigma, sh, tets, neighbors);
            if (s.next == -2) break;
            composite_segment(&px, st.entry.t, s.t_out, st.entry.sigma, s.exit.sigma,
                              st.entry.colour, s.exit.colour);
            advance(&st, &s);
            ++steps;
        }
    }
    store_ray_output(gid, px.colour, px.transmittance, px.depth, px.depth_sq, steps, background,
                     out_colour, out_depth, out_depth_sq, out_steps);
#ifdef DEPTH_QUANTILES
    quantiles_store(&px.quantiles, out_quantiles, gid);
#endif
}

#if defined(LANES) && LANES > 1
/* ---- Packets: LANES rays per work-item, in the lanes of vector registers ----------
 * For CPU devices (the host builds this with -DLANES=16 there, Device.packet_lanes): a
 * CPU runs a work-item's walk as scalar code, and PoCL cannot put work-items in vector
 * lanes when their walks take different numbers of steps.  Here one work-item walks
 * LANES rays in lock step, each value of the walk a vector with one lane per ray; a
 * lane whose ray has finished (left the mesh, faded, hit the step cap) is masked off
 * and the packet goes on while any lane is live.  Each lane loads its vertex's row
 * (pack_vertex_rows), and its tet's row (tet_rows), and transposes put the values in
 * lanes.  The edge tests, exit choice, face weights, ray and SH bases, exponentials and
 * thick-segment support are the scalar walk's own macros instantiated for the lane
 * type, and every other expression is written in the scalar walk's order, so the
 * images are the scalar kernel's bit for bit (tests/test_render.py).  The start of
 * each ray (the tet holding its origin, or its hull entry) is the scalar code, run
 * lane by lane.  The backward's packets are at the end of this file. */

#if LANES == 8
typedef float8 floatL;
typedef int8 intL;
#define VLOAD_L vload8
#define VSTORE_L vstore8
#define CONVERT_INT_L convert_int8
#define CONVERT_FLOAT_L convert_float8
#define AS_FLOAT_L as_float8
#elif LANES == 16
typedef float16 floatL;
typedef int16 intL;
#define VLOAD_L vload16
#define VSTORE_L vstore16
#define CONVERT_INT_L convert_int16
#define CONVERT_FLOAT_L convert_float16
#define AS_FLOAT_L as_float16
#else
#error "LANES must be 8 or 16"
#endif

/* A lane vector and its elements. PyPI's PoCL compiles vstoreN / vloadN to private
 * arrays, and select(), as calls to its library (perf: _cl_vstore8, _cl_vload8,
 * _cl_select, ~6% of a training step's samples); a union store and element reads
 * stay in registers. */
typedef union {
    intL v;
    int s[LANES];
} IntLanes;
typedef union {
    floatL v;
    float s[LANES];
} FloatLanes;

/* Vector loads by pointer, which must be aligned: LANES floats of a vertex row (rows
 * are VERTEX_ROW long, a multiple of LANES) and the 8 ints of a tet row, each at a
 * multiple of the vector's length from the start of a buffer, which OpenCL aligns to
 * at least 128 bytes (CL_DEVICE_MEM_BASE_ADDR_ALIGN covers long16). */
#define LOAD_ALIGNED_L(p) (*(__global const floatL *)(p))
#define LOAD_ALIGNED_INT8(p) (*(__global const int8 *)(p))

/* row[0 .. LANES) += add, for a row of private memory at any 4-byte boundary (a table
 * slot's block). With clang, memcpy is an unaligned vector load and store and `add`
 * stays in registers; a union would put it through memory in halves, which the load
 * of the whole vector then waits for (a store-forwarding stall: perf put 14% of the
 * backward's samples on that add). */
INLINE void add_to_row_lanes(float *row, floatL add) {
#if CLANG_BUILTINS
    floatL sum;
    __builtin_memcpy(&sum, row, sizeof(floatL));
    sum += add;
    __builtin_memcpy(row, &sum, sizeof(floatL));
#else
    VSTORE_L(VLOAD_L(0, row) + add, 0, row);
#endif
}

/* any() of a lane mask as an OR reduction of its elements (their sign bits): PoCL's
 * any() on 16 lanes is a chain of extracts with an early-exit branch per pair of lanes
 * (about 40 instructions), and the packet kernels ask it at every step, the backward's
 * fixed-point conversion once per value block. */
INLINE bool any_lanes(intL mask) {
#if LANES == 16
    int8 folded8 = mask.lo | mask.hi;
#else
    int8 folded8 = mask;
#endif
    int4 folded4 = folded8.lo | folded8.hi;
    int2 folded2 = folded4.lo | folded4.hi;
    return (folded2.x | folded2.y) < 0;
}

/* rows[i] element l -> rows[l] element i, in log2(LANES) stages: stage S swaps bit S of
 * the row index with bit S of the element index (rows i and i + S trade the halves of
 * each pair of S-element groups). Vector literals of swizzles: shuffles, in portable
 * OpenCL C. The stages below 8 keep to groups of 8 elements, so they alone transpose
 * 8 rows within each group of 8 elements (transpose_groups_of_8). */
#define TRANSPOSE_STAGE(T, ROWS, S, LOW, HIGH)            \
    _Pragma("unroll") for (int i = 0; i < (ROWS); ++i) {  \
        if (i & (S)) continue;                            \
        T a = rows[i], b = rows[i + (S)];                 \
        rows[i] = LOW;                                    \
        rows[i + (S)] = HIGH;                             \
    }
#if LANES == 16
#define TRANSPOSE_WITHIN_8(T, ROWS)                                                           \
    TRANSPOSE_STAGE(T, ROWS, 4, (T)(a.s0123, b.s0123, a.s89ab, b.s89ab),                      \
                    (T)(a.s4567, b.s4567, a.scdef, b.scdef))                                  \
    TRANSPOSE_STAGE(T, ROWS, 2, (T)(a.s01, b.s01, a.s45, b.s45, a.s89, b.s89, a.scd, b.scd), \
                    (T)(a.s23, b.s23, a.s67, b.s67, a.sab, b.sab, a.sef, b.sef))              \
    TRANSPOSE_STAGE(T, ROWS, 1,                                                               \
                    (T)(a.s0, b.s0, a.s2, b.s2, a.s4, b.s4, a.s6, b.s6, a.s8, b.s8, a.sa,     \
                        b.sa, a.sc, b.sc, a.se, b.se),                                        \
                    (T)(a.s1, b.s1, a.s3, b.s3, a.s5, b.s5, a.s7, b.s7, a.s9, b.s9, a.sb,     \
                        b.sb, a.sd, b.sd, a.sf, b.sf))
#else
#define TRANSPOSE_WITHIN_8(T, ROWS)                                                            \
    TRANSPOSE_STAGE(T, ROWS, 4, (T)(a.lo, b.lo), (T)(a.hi, b.hi))                              \
    TRANSPOSE_STAGE(T, ROWS, 2, (T)(a.s01, b.s01, a.s45, b.s45), (T)(a.s23, b.s23, a.s67, b.s67)) \
    TRANSPOSE_STAGE(T, ROWS, 1, (T)(a.s0, b.s0, a.s2, b.s2, a.s4, b.s4, a.s6, b.s6),           \
                    (T)(a.s1, b.s1, a.s3, b.s3, a.s5, b.s5, a.s7, b.s7))
#endif
INLINE void transpose_lanes(floatL *rows) {  // [LANES]
#if LANES == 16
    TRANSPOSE_STAGE(floatL, LANES, 8, (floatL)(a.lo, b.lo), (floatL)(a.hi, b.hi))
#endif
    TRANSPOSE_WITHIN_8(floatL, LANES)
}

/* rows[i] element 8g + l -> rows[l] element 8g + i, for rows i, l < 8 and each group g. */
INLINE void transpose_groups_of_8(intL *rows) {  // [8]
    TRANSPOSE_WITHIN_8(intL, 8)
}
#undef TRANSPOSE_WITHIN_8
#undef TRANSPOSE_STAGE

/* Each point's row of the packet walks' vertex loads (pack_vertex_rows): position,
 * density and SH coefficients side by side, padded to whole blocks of LANES floats.
 * A lane then loads its vertex in VERTEX_ROW / LANES vector loads, and a transpose
 * per block turns them into one vector per value, where separate arrays cost one
 * scalar load and insert per value and lane (at SH 1: 16 loads instead of 256). */
#define VERTEX_VALUES (4 + 3 * SH_K)
#define VERTEX_ROW (((VERTEX_VALUES + LANES - 1) / LANES) * LANES)

__kernel void pack_vertex_rows(const int n_points,
                               __global const float4 *points,  // [N] xyz
                               __global const float *sigma,    // [N]
                               __global const float *sh,       // [N, SH_K, 3]
                               __global float *rows) {         // [N, VERTEX_ROW]
    int i = get_global_id(0);
    if (i >= n_points) return;
    float4 p = points[i];
    __global float *row = rows + (size_t)i * VERTEX_ROW;
    row[0] = p.x;
    row[1] = p.y;
    row[2] = p.z;
    row[3] = sigma[i];
    __global const float *coefficients = sh + (size_t)i * (3 * SH_K);
    for (int j = 0; j < 3 * SH_K; ++j) row[4 + j] = coefficients[j];
    for (int j = VERTEX_VALUES; j < VERTEX_ROW; ++j) row[j] = 0.0f;
}

DEFINE_EDGE_CROSS(edge_cross_lanes, floatL, intL)
DEFINE_FACE_WEIGHTS(face_weights_lanes, floatL, intL)
DEFINE_EXIT_CHOICE(exit_choice_lanes, floatL, intL)
DEFINE_SUPPORT_END(support_end_lanes, floatL)
DEFINE_RAY_BASIS(ray_basis_lanes, floatL)
DEFINE_SH_BASIS(sh_basis_lanes, floatL)
DEFINE_EXP_NEG(exp_neg_lanes, floatL, intL, CONVERT_INT_L, CONVERT_FLOAT_L, AS_FLOAT_L)
DEFINE_NEAR_GRADIENT_SCALE(near_gradient_scale_lanes, floatL)
DEFINE_ONE_MINUS_EXP_NEG(one_minus_exp_neg_lanes, floatL, intL, CONVERT_INT_L,
                         CONVERT_FLOAT_L, AS_FLOAT_L)

INLINE floatL clamp0_lanes(floatL a) { return a > 0.0f ? a : (floatL)(0.0f); }

/* Each lane's tet row (tet_rows: the tet's four vertices, then its four neighbours)
 * in lanes: value[j] holds element j of every lane's row. Loaded 8 ints a lane (at 16
 * lanes two lanes' rows to a vector: lane l and lane l + 8), then transposed. */
INLINE void load_tet_lanes(__global const int *tet_rows, intL tet, intL *value) {  // [T, 8]; [8]
    IntLanes ids;
    ids.v = tet;
#pragma unroll
    for (int l = 0; l < 8; ++l) {
        __global const int *row = tet_rows + 8 * (size_t)ids.s[l];
#if LANES == 16
        value[l] = (intL)(LOAD_ALIGNED_INT8(row), LOAD_ALIGNED_INT8(tet_rows + 8 * (size_t)ids.s[l + 8]));
#else
        value[l] = LOAD_ALIGNED_INT8(row);
#endif
    }
    transpose_groups_of_8(value);
}

/* A ray vertex (RayVertex) in lanes. */
typedef struct {
    intL id;
    floatL qx, qy, z, sigma, r, g, b;
    intL unclamped; /* RayVertex.unclamped (the backward's) */
} VertexL;

typedef struct {
    floatL ox, oy, oz, dx, dy, dz, e1x, e1y, e1z, e2x, e2y, e2z;
    floatL basis[SH_K];
} RayL;

/* make_vertex, in lanes: projection, density, clamped SH colour (sh_colour's order),
 * from the vertices' rows (pack_vertex_rows). */
INLINE VertexL make_vertex_lanes(intL id, const RayL *ray,
                                 __global const float *vertex_rows) {  // [N, VERTEX_ROW]
    VertexL v;
    v.id = id;
    IntLanes ids;
    ids.v = id;
    floatL value[VERTEX_ROW]; /* value i of every lane's vertex */
#pragma unroll
    for (int b = 0; b < VERTEX_ROW / LANES; ++b) {
#pragma unroll
        for (int l = 0; l < LANES; ++l)
            value[b * LANES + l] =
                LOAD_ALIGNED_L(vertex_rows + (size_t)ids.s[l] * VERTEX_ROW + b * LANES);
        transpose_lanes(value + b * LANES);
    }
    floatL px = value[0] - ray->ox, py = value[1] - ray->oy, pz = value[2] - ray->oz;
    v.qx = ray->e1x * px + ray->e1y * py + ray->e1z * pz;
    v.qy = ray->e2x * px + ray->e2y * py + ray->e2z * pz;
    v.z = ray->dx * px + ray->dy * py + ray->dz * pz;
    v.sigma = value[3];
    floatL partial[3][4];
#pragma unroll
    for (int c = 0; c < 3; ++c)
#pragma unroll
        for (int j = 0; j < 4; ++j) partial[c][j] = (floatL)(0.0f);
#pragma unroll
    for (int k = 0; k < SH_K; ++k)
#pragma unroll
        for (int c = 0; c < 3; ++c) partial[c][k % 4] += ray->basis[k] * value[4 + 3 * k + c];
    floatL raw[3];
#pragma unroll
    for (int c = 0; c < 3; ++c)
        raw[c] = 0.5f + ((partial[c][0] + partial[c][1]) + (partial[c][2] + partial[c][3]));
    v.r = clamp0_lanes(raw[0]);
    v.g = clamp0_lanes(raw[1]);
    v.b = clamp0_lanes(raw[2]);
    v.unclamped = (raw[0] > 0.0f ? (intL)(1) : (intL)(0)) | (raw[1] > 0.0f ? (intL)(2) : (intL)(0)) |
                  (raw[2] > 0.0f ? (intL)(4) : (intL)(0));
    return v;
}

INLINE floatL vertex_cross_lanes(const VertexL *a, const VertexL *b) {
    return edge_cross_lanes(a->qx, a->qy, a->id, b->qx, b->qy, b->id);
}

INLINE VertexL pick_lanes(intL k, const VertexL *v0, const VertexL *v1, const VertexL *v2) {
    VertexL v;
    intL is0 = k == 0, is1 = k == 1;
#define PICK_FIELD(F) v.F = is0 ? v0->F : (is1 ? v1->F : v2->F)
    PICK_FIELD(id);
    PICK_FIELD(qx);
    PICK_FIELD(qy);
    PICK_FIELD(z);
    PICK_FIELD(sigma);
    PICK_FIELD(r);
    PICK_FIELD(g);
    PICK_FIELD(b);
    PICK_FIELD(unclamped);
#undef PICK_FIELD
    return v;
}

/* A face point (FacePoint, forward part) in lanes. */
typedef struct {
    floatL t, sigma, r, g, b;
    floatL lam[3], weight[3], weight_sum; /* the backward's, as in FacePoint */
} FacePointL;

INLINE FacePointL face_point_lanes(const VertexL *a, const VertexL *b, const VertexL *c,
                                   floatL cross_bc, floatL cross_ca, floatL cross_ab) {
    FacePointL f;
    face_weights_lanes(cross_bc, cross_ca, cross_ab, f.weight, &f.weight_sum, f.lam);
    floatL wa = f.lam[0], wb = f.lam[1], wc = f.lam[2];
    f.t = wa * a->z + wb * b->z + wc * c->z;
    f.sigma = wa * a->sigma + wb * b->sigma + wc * c->sigma;
    f.r = wa * a->r + wb * b->r + wc * c->r;
    f.g = wa * a->g + wb * b->g + wc * c->g;
    f.b = wa * a->b + wb * b->b + wc * c->b;
    return f;
}

typedef struct {
    floatL transmittance, r, g, b, depth, depth_sq, near;
} PixelL;

/* gauss_all in lanes: the sums of 1 - T and of the moments x T, x^2 T over n nodes,
 * node i into partial sum i % 4 (gauss_all's float4 over four nodes). */
INLINE void gauss_lanes(__constant const float *nodes, __constant const float *weights, int n,
                        floatL a, floatL half_delta, floatL *sum, floatL *m1, floatL *m2) {
    floatL acc[4], mom1[4], mom2[4];
    for (int j = 0; j < 4; ++j) acc[j] = mom1[j] = mom2[j] = (floatL)(0.0f);
    for (int i = 0; i < n; ++i) {
        float x = nodes[i], w = weights[i];
        floatL omt = one_minus_exp_neg_lanes((a + half_delta * x) * x);
        acc[i % 4] += w * omt;
        floatL wt = w * (1.0f - omt);
        mom1[i % 4] += wt * x;
        mom2[i % 4] += wt * x * x;
    }
    *sum = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    *m1 = (mom1[0] + mom1[1]) + (mom1[2] + mom1[3]);
    *m2 = (mom2[0] + mom2[1]) + (mom2[2] + mom2[3]);
}

/* segment_integral_moments in lanes, each lane on its own node tier; a tier is
 * evaluated only when a live lane needs it.  (The forward leaves the moments unused,
 * and the compiler drops them.) */
INLINE void segment_integral_lanes(floatL a, floatL b, intL live, floatL *one_minus_psi,
                                   floatL *psi_minus_zeta, floatL *zeta,
                                   floatL *one_minus_zeta, floatL *m1, floatL *m2) {
    floatL half_delta = 0.5f * (b - a);
    floatL thickness = 0.5f * (a + b);
    *one_minus_zeta = one_minus_exp_neg_lanes(thickness);
    *zeta = exp_neg_lanes(-thickness);
    intL thin = (a <= 1.0f) & (b <= 1.0f);
    intL moderate = thickness <= 4.0f;
    intL middle = moderate & ~thin;
    floatL r = (floatL)(0.0f), r1 = r, r2 = r, t, t1, t2;
    if (any_lanes(live & thin)) {
        gauss_lanes(GL4_X, GL4_W, 4, a, half_delta, &t, &t1, &t2);
        r = thin ? t : r;
        r1 = thin ? t1 : r1;
        r2 = thin ? t2 : r2;
    }
    if (any_lanes(live & middle)) {
        gauss_lanes(GL8_X, GL8_W, 8, a, half_delta, &t, &t1, &t2);
        r = middle ? t : r;
        r1 = middle ? t1 : r1;
        r2 = middle ? t2 : r2;
    }
    *one_minus_psi = r;
    *psi_minus_zeta = *one_minus_zeta - r;
    *m1 = r1;
    *m2 = r2;
    intL thick = ~moderate;
    if (any_lanes(live & thick)) {
        floatL x_max = support_end_lanes(a, half_delta, thickness);
        floatL acc[4], mom1[4], mom2[4];
        for (int j = 0; j < 4; ++j) acc[j] = mom1[j] = mom2[j] = (floatL)(0.0f);
        for (int i = 0; i < 16; ++i) {
            floatL x = GL16_X[i] * x_max;
            floatL wt = GL16_W[i] * exp_neg_lanes(-(a + half_delta * x) * x);
            acc[i % 4] += wt;
            mom1[i % 4] += wt * x;
            mom2[i % 4] += wt * x * x;
        }
        floatL psi = ((acc[0] + acc[1]) + (acc[2] + acc[3])) * x_max;
        *one_minus_psi = thick ? 1.0f - psi : *one_minus_psi;
        *psi_minus_zeta = thick ? psi - *zeta : *psi_minus_zeta;
        *m1 = thick ? ((mom1[0] + mom1[1]) + (mom1[2] + mom1[3])) * x_max : *m1;
        *m2 = thick ? ((mom2[0] + mom2[1]) + (mom2[2] + mom2[3])) * x_max : *m2;
    }
}

/* composite_segment, in lanes: only live lanes change. */
INLINE void composite_lanes(PixelL *px, intL live, floatL t_in, floatL t_out,
                            const FacePointL *in, const FacePointL *out) {
    live &= t_out > px->near;
    floatL sigma_in = in->sigma, r_in = in->r, g_in = in->g, b_in = in->b;
    /* clip_to_near */
    intL cut = t_in < px->near;
    floatL f = (px->near - t_in) / (t_out - t_in);
    sigma_in = cut ? sigma_in + (out->sigma - sigma_in) * f : sigma_in;
    r_in = cut ? r_in + (out->r - r_in) * f : r_in;
    g_in = cut ? g_in + (out->g - g_in) * f : g_in;
    b_in = cut ? b_in + (out->b - b_in) * f : b_in;
    t_in = cut ? px->near : t_in;
    floatL length = clamp0_lanes(t_out - t_in);
    floatL one_minus_psi, psi_minus_zeta, zeta, one_minus_zeta;
    floatL unused_m1, unused_m2;
    segment_integral_lanes(sigma_in * length, out->sigma * length, live, &one_minus_psi,
                           &psi_minus_zeta, &zeta, &one_minus_zeta, &unused_m1, &unused_m2);
    floatL t = px->transmittance;
    floatL seg_r = one_minus_psi * r_in + psi_minus_zeta * out->r;
    floatL seg_g = one_minus_psi * g_in + psi_minus_zeta * out->g;
    floatL seg_b = one_minus_psi * b_in + psi_minus_zeta * out->b;
    floatL seg_depth = t_in * one_minus_zeta + length * psi_minus_zeta;
    floatL seg_depth_sq = t_in * t_in * one_minus_psi + t_out * t_out * psi_minus_zeta;
    px->r = live ? px->r + t * seg_r : px->r;
    px->g = live ? px->g + t * seg_g : px->g;
    px->b = live ? px->b + t * seg_b : px->b;
    px->depth = live ? px->depth + t * seg_depth : px->depth;
    px->depth_sq = live ? px->depth_sq + t * seg_depth_sq : px->depth_sq;
    px->transmittance = live ? t * zeta : t;
}

/* Walk state of a packet, lane l of every field being ray l's WalkState. */
typedef struct {
    intL tet;
    VertexL face[3];
    FacePointL entry;
} WalkStateL;

INLINE VertexL select_vertex(intL keep_new, const VertexL *fresh, const VertexL *old) {
    VertexL v;
#define SELECT_FIELD(F) v.F = keep_new ? fresh->F : old->F
    SELECT_FIELD(id);
    SELECT_FIELD(qx);
    SELECT_FIELD(qy);
    SELECT_FIELD(z);
    SELECT_FIELD(sigma);
    SELECT_FIELD(r);
    SELECT_FIELD(g);
    SELECT_FIELD(b);
    SELECT_FIELD(unclamped);
#undef SELECT_FIELD
    return v;
}

/* target = fresh (at distance fresh_t) where keep_new, field by field in place: a copy
 * of the whole struct (384 bytes at 8 lanes) became a memcpy call on PoCL. */
INLINE void select_face_point(intL keep_new, const FacePointL *fresh, floatL fresh_t,
                              FacePointL *target) {
    target->t = keep_new ? fresh_t : target->t;
#define SELECT_FIELD(F) target->F = keep_new ? fresh->F : target->F
    SELECT_FIELD(sigma);
    SELECT_FIELD(r);
    SELECT_FIELD(g);
    SELECT_FIELD(b);
    SELECT_FIELD(weight_sum);
    for (int k = 0; k < 3; ++k) {
        SELECT_FIELD(lam[k]);
        SELECT_FIELD(weight[k]);
    }
#undef SELECT_FIELD
}

/* Lane l of each value of the scalar walks' starts, collected in private arrays before
 * they are loaded into vectors. */
typedef struct {
    int tet[LANES], id[3][LANES], unclamped[3][LANES];
    float q_x[3][LANES], q_y[3][LANES], z[3][LANES], sigma[3][LANES], colour[3][3][LANES];
    float entry_t[LANES], entry_sigma[LANES], entry_colour[3][LANES];
    float entry_lam[3][LANES], entry_weight[3][LANES], entry_weight_sum[LANES];
} WalkStaging;

INLINE void stage_walk(WalkStaging *ws, int l, bool live, const WalkState *st) {
    /* A lane without a walk walks tet 0 unseen: any valid ids do. */
    ws->tet[l] = live ? st->tet : 0;
    for (int k = 0; k < 3; ++k) {
        const RayVertex *v = &st->face[k];
        ws->id[k][l] = live ? v->id : 0;
        ws->unclamped[k][l] = live ? v->unclamped : 0;
        ws->q_x[k][l] = live ? v->q.x : 0.0f;
        ws->q_y[k][l] = live ? v->q.y : 0.0f;
        ws->z[k][l] = live ? v->z : 0.0f;
        ws->sigma[k][l] = live ? v->sigma : 0.0f;
        ws->colour[k][0][l] = live ? v->colour.x : 0.0f;
        ws->colour[k][1][l] = live ? v->colour.y : 0.0f;
        ws->colour[k][2][l] = live ? v->colour.z : 0.0f;
        ws->entry_lam[k][l] = live ? st->entry.lam[k] : 0.0f;
        ws->entry_weight[k][l] = live ? st->entry.weight[k] : 0.0f;
    }
    ws->entry_weight_sum[l] = live ? st->entry.weight_sum : 0.0f;
    ws->entry_t[l] = live ? st->entry.t : 0.0f;
    ws->entry_sigma[l] = live ? st->entry.sigma : 0.0f;
    ws->entry_colour[0][l] = live ? st->entry.colour.x : 0.0f;
    ws->entry_colour[1][l] = live ? st->entry.colour.y : 0.0f;
    ws->entry_colour[2][l] = live ? st->entry.colour.z : 0.0f;
}

INLINE WalkStateL load_walk(const WalkStaging *ws) {
    WalkStateL st;
    st.tet = VLOAD_L(0, ws->tet);
    for (int k = 0; k < 3; ++k) {
        st.face[k].id = VLOAD_L(0, ws->id[k]);
        st.face[k].unclamped = VLOAD_L(0, ws->unclamped[k]);
        st.face[k].qx = VLOAD_L(0, ws->q_x[k]);
        st.face[k].qy = VLOAD_L(0, ws->q_y[k]);
        st.face[k].z = VLOAD_L(0, ws->z[k]);
        st.face[k].sigma = VLOAD_L(0, ws->sigma[k]);
        st.face[k].r = VLOAD_L(0, ws->colour[k][0]);
        st.face[k].g = VLOAD_L(0, ws->colour[k][1]);
        st.face[k].b = VLOAD_L(0, ws->colour[k][2]);
        st.entry.lam[k] = VLOAD_L(0, ws->entry_lam[k]);
        st.entry.weight[k] = VLOAD_L(0, ws->entry_weight[k]);
    }
    st.entry.weight_sum = VLOAD_L(0, ws->entry_weight_sum);
    st.entry.t = VLOAD_L(0, ws->entry_t);
    st.entry.sigma = VLOAD_L(0, ws->entry_sigma);
    st.entry.r = VLOAD_L(0, ws->entry_colour[0]);
    st.entry.g = VLOAD_L(0, ws->entry_colour[1]);
    st.entry.b = VLOAD_L(0, ws->entry_colour[2]);
    return st;
}

/* A packet's rays: with tile_width > 0 the rays are a window's pixels in row-major
 * order, tile_width wide, and packet lanes take TILE_W x TILE_H tiles of it instead of
 * LANES pixels of one row: neighbouring pixels cross the same cells, so the lanes of a
 * tile stay together longer and share more vertices in the backward's gradient table
 * (benchmarks/README.md). Each band of TILE_H rows is its whole tiles, left to right,
 * then the columns left over at its right edge (width not a multiple of TILE_W), row by
 * row; rows past the last whole band keep their order. A bijection of [0, n_rays):
 * every ray is still traced once, by the same scalar arithmetic, so results do not
 * depend on it. */
#define TILE_W 4
#define TILE_H (LANES / TILE_W)

INLINE int packet_ray(int index, int n_rays, int tile_width) {
    if (index >= n_rays) index = n_rays - 1; /* lanes past the end repeat the last ray */
    if (tile_width <= 0) return index;
    int band = tile_width * TILE_H;
    if (index >= (n_rays / band) * band) return index;
    int band_index = index / band, in_band = index - band_index * band;
    int tiles = tile_width / TILE_W, tiled = tiles * LANES;
    int row, col;
    if (in_band < tiled) {
        int tile = in_band / LANES, lane = in_band - tile * LANES;
        row = lane / TILE_W;
        col = tile * TILE_W + lane % TILE_W;
    } else {
        int left_over = tile_width - tiles * TILE_W, rest = in_band - tiled;
        row = rest / left_over;
        col = tiles * TILE_W + rest % left_over;
    }
    return band_index * band + row * tile_width + col;
}

/* The rays `ids` of a packet's lanes (packet_ray), with init_ray's basis and SH basis,
 * in lanes. */
INLINE RayL load_rays(const int *ids, __global const float4 *origins,  // ids: [LANES]
                      __global const float4 *dirs) {
    float values[6][LANES];
    for (int l = 0; l < LANES; ++l) {
        float4 o = origins[ids[l]], d = dirs[ids[l]];
        values[0][l] = o.x;
        values[1][l] = o.y;
        values[2][l] = o.z;
        values[3][l] = d.x;
        values[4][l] = d.y;
        values[5][l] = d.z;
    }
    RayL ray;
    ray.ox = VLOAD_L(0, values[0]);
    ray.oy = VLOAD_L(0, values[1]);
    ray.oz = VLOAD_L(0, values[2]);
    ray.dx = VLOAD_L(0, values[3]);
    ray.dy = VLOAD_L(0, values[4]);
    ray.dz = VLOAD_L(0, values[5]);
    floatL e1[3], e2[3];
    ray_basis_lanes(ray.dx, ray.dy, ray.dz, e1, e2);
    ray.e1x = e1[0];
    ray.e1y = e1[1];
    ray.e1z = e1[2];
    ray.e2x = e2[0];
    ray.e2y = e2[1];
    ray.e2z = e2[2];
    sh_basis_lanes(ray.dx, ray.dy, ray.dz, ray.basis);
    return ray;
}

/* step_geometry, in lanes (a finished lane walks tet 0, its results unused). */
typedef struct {
    VertexL n, x, y; /* the new vertex and the exit face's other two */
    intL drop, xk, yk;
    FacePointL exit;
    floatL t_out;
    intL next;
    intL broken; /* the tet holds the entry face's vertices only: a broken mesh */
} StepL;

INLINE StepL step_lanes(const WalkStateL *st, intL live, const RayL *ray,
                        __global const float *vertex_rows,  // [N, VERTEX_ROW]
                        __global const int *tet_rows) {     // [T, 8]
    StepL s;
    intL tet = live ? st->tet : (intL)(0);
    intL row[8];
    load_tet_lanes(tet_rows, tet, row);
    intL t0 = row[0], t1 = row[1], t2 = row[2], t3 = row[3];
    intL id_a = st->face[0].id, id_b = st->face[1].id, id_c = st->face[2].id;
#define IS_NEW(T) (((T) != id_a) & ((T) != id_b) & ((T) != id_c))
    intL new0 = IS_NEW(t0), new1 = IS_NEW(t1), new2 = IS_NEW(t2), new3 = IS_NEW(t3);
#undef IS_NEW
    /* The last new slot's vertex, as the scalar loop finds it. */
    intL id_n = new3 ? t3 : (new2 ? t2 : (new1 ? t1 : t0));
    s.broken = ~(new0 | new1 | new2 | new3);
    s.n = make_vertex_lanes(id_n, ray, vertex_rows);
    exit_choice_lanes(vertex_cross_lanes(&s.n, &st->face[0]),
                      vertex_cross_lanes(&s.n, &st->face[1]),
                      vertex_cross_lanes(&s.n, &st->face[2]), &s.drop, &s.xk, &s.yk);
    s.x = pick_lanes(s.xk, &st->face[0], &st->face[1], &st->face[2]);
    s.y = pick_lanes(s.yk, &st->face[0], &st->face[1], &st->face[2]);
    s.exit = face_point_lanes(&s.n, &s.x, &s.y, vertex_cross_lanes(&s.x, &s.y),
                              vertex_cross_lanes(&s.y, &s.n), vertex_cross_lanes(&s.n, &s.x));
    s.t_out = s.exit.t > st->entry.t ? s.exit.t : st->entry.t;
    intL id_drop = s.drop == 0 ? id_a : (s.drop == 1 ? id_b : id_c);
    s.next = id_drop == t0 ? row[4] : (id_drop == t1 ? row[5] : (id_drop == t2 ? row[6] : row[7]));
    return s;
}

/* advance(), for the live lanes only: the others keep the state they stopped in. */
INLINE void advance_lanes(WalkStateL *st, const StepL *s, intL live) {
    VertexL x = s->x, y = s->y;
    st->face[0] = select_vertex(live, &s->n, &st->face[0]);
    st->face[1] = select_vertex(live, &x, &st->face[1]);
    st->face[2] = select_vertex(live, &y, &st->face[2]);
    select_face_point(live, &s->exit, s->t_out, &st->entry);
    st->tet = live ? s->next : st->tet;
}

__kernel void tet_trace_forward_packet(const int n_rays,
                                       __global const float4 *points,       // [N] xyz
                                       __global const float *sigma,         // [N]
                                       __global const float *sh,            // [N, SH_K, 3]
                                       __global const int4 *tets,           // [T]
                                       __global const int4 *neighbors,      // [T]
                                       __global const float4 *ray_origins,  // [R]
                                       __global const float4 *ray_dirs,     // [R] unit
                                       __global const int *start_tet,       // [R] -1 = miss
                                       __global const int *start_face,      // [R] -1 = inside
                                       const float4 background,
                                       const float transmittance_threshold,
                                       const int max_steps, const float near,
                                       __global float4 *out_colour,   // [R] rgb + T*bg, T
                                       __global float *out_depth,     // [R]
                                       __global float *out_depth_sq,  // [R]
                                       __global int *out_steps,       // [R]
                                       __global const float *vertex_rows,  // [N, VERTEX_ROW]
                                       __global const int *tet_rows,       // [T, 8]
                                       const int tile_width) {  /* packet_ray; 0: in order */
    int first = get_global_id(0) * LANES;
    if (first >= n_rays) return;

    /* Each lane's start, by the scalar code. */
    WalkStaging ws;
    float pixel[6][LANES]; /* transmittance, r, g, b, depth, depth_sq */
    int live_lanes[LANES], start_steps[LANES], ids[LANES];
    for (int l = 0; l < LANES; ++l) {
        int gid = ids[l] = packet_ray(first + l, n_rays, tile_width);
        Pixel px;
        px.transmittance = 1.0f;
        px.colour = (float4)(0.0f);
        px.depth = 0.0f;
        px.depth_sq = 0.0f;
        px.near = near;
        int steps = 0;
        Ray ray;
        init_ray(&ray, ray_origins, ray_dirs, gid);
        WalkState st;
        bool live = start_walk(&st, &px, &steps, &ray, start_tet[gid], start_face[gid], points,
                               sigma, sh, tets, neighbors);
        live = live && first + l < n_rays;
        stage_walk(&ws, l, live, &st);
        live_lanes[l] = live ? -1 : 0;
        start_steps[l] = steps;
        pixel[0][l] = px.transmittance;
        pixel[1][l] = px.colour.x;
        pixel[2][l] = px.colour.y;
        pixel[3][l] = px.colour.z;
        pixel[4][l] = px.depth;
        pixel[5][l] = px.depth_sq;
    }
    RayL ray = load_rays(ids, ray_origins, ray_dirs);
    WalkStateL st = load_walk(&ws);
    PixelL px;
    px.transmittance = VLOAD_L(0, pixel[0]);
    px.r = VLOAD_L(0, pixel[1]);
    px.g = VLOAD_L(0, pixel[2]);
    px.b = VLOAD_L(0, pixel[3]);
    px.depth = VLOAD_L(0, pixel[4]);
    px.depth_sq = VLOAD_L(0, pixel[5]);
    px.near = (floatL)(near);
    intL steps = VLOAD_L(0, start_steps);
    intL live = VLOAD_L(0, live_lanes);

    /* The scalar walk's loop, per lane. */
    live &= (st.tet >= 0) & (steps < max_steps) & (px.transmittance >= transmittance_threshold);
    while (any_lanes(live)) {
        StepL s = step_lanes(&st, live, &ray, vertex_rows, tet_rows);
        live &= ~s.broken;
        composite_lanes(&px, live, st.entry.t, s.t_out, &st.entry, &s.exit);
        advance_lanes(&st, &s, live);
        steps = live ? steps + 1 : steps;
        live &= (st.tet >= 0) & (steps < max_steps) &
                (px.transmittance >= transmittance_threshold);
    }

    float out[6][LANES];
    int out_n[LANES];
    VSTORE_L(px.transmittance, 0, out[0]);
    VSTORE_L(px.r, 0, out[1]);
    VSTORE_L(px.g, 0, out[2]);
    VSTORE_L(px.b, 0, out[3]);
    VSTORE_L(px.depth, 0, out[4]);
    VSTORE_L(px.depth_sq, 0, out[5]);
    VSTORE_L(steps, 0, out_n);
    for (int l = 0; l < LANES && first + l < n_rays; ++l)
        store_ray_output(ids[l], (float4)(out[1][l], out[2][l], out[3][l], 0.0f), out[0][l],
                         out[4][l], out[5][l], out_n[l], background, out_colour, out_depth,
                         out_depth_sq, out_steps);
}
#endif /* LANES */

#ifdef WITH_OBJECTS
#include "objects.h"

/* ---- Inserted objects (render time, forward only) ----------------------------------
 * A ray composites the foam up to the nearest object along it; there a mirror
 * reflects it and glass splits it into a reflected and a refracted branch (Fresnel
 * weights), and each branch walks on from the cell holding the hit point (no point
 * location: the walk is in it) with the carried weight, the product of the
 * transmittances and reflectances on its way.  Branches wait on a small stack;
 * one stops after max_bounces surfaces, when its weight falls below the
 * transmittance threshold, at an opaque object (its colour), or when it leaves
 * everything (the background behind what is left of its transmittance). */

/* Walk `ray` from (tet, face) compositing into px up to distance t_stop (an object)
 * or until the ray leaves the mesh or fades.  Returns the tet where t_stop was
 * reached, -1 if that point is outside the mesh, or -2 if t_stop was not reached. */
INLINE int walk_until(Pixel *px, int *steps, const Ray *ray, int tet, int face, float t_stop,
                      float transmittance_threshold, int max_steps,
                      __global const float4 *points, __global const float *sigma,
                      __global const float *sh, __global const int4 *tets,
                      __global const int4 *neighbors) {
    if (tet < 0) return isinf(t_stop) ? -2 : -1;
    WalkState st;
    if (face < 0) {
        StartInside s = start_inside_geometry(ray, tet, points, sigma, sh, tets, neighbors);
        *steps += 1;
        if (s.exit.t >= t_stop) {
            float f = s.exit.t > 0.0f ? t_stop / s.exit.t : 0.0f;
            composite_segment(px, 0.0f, t_stop, s.sigma0, s.sigma0 + (s.exit.sigma - s.sigma0) * f,
                              s.colour0, s.colour0 + (s.exit.colour - s.colour0) * f);
            return tet;
        }
        composite_segment(px, 0.0f, s.exit.t, s.sigma0, s.exit.sigma, s.colour0, s.exit.colour);
        enter_from_inside(&st, &s);
    } else {
        enter_from_hull(&st, ray, tet, face, points, sigma, sh, tets);
        if (st.entry.t >= t_stop) return -1; /* the object is in front of the mesh */
    }
    while (st.tet >= 0 && *steps < max_steps && px->transmittance >= transmittance_threshold) {
        Step s = step_geometry(&st, ray, points, sigma, sh, tets, neighbors);
        if (s.next == -2) return -2;
        if (s.t_out >= t_stop) {
            float span = s.t_out - st.entry.t;
            float f = span > 0.0f ? (t_stop - st.entry.t) / span : 0.0f;
            composite_segment(px, st.entry.t, t_stop, st.entry.sigma,
                              st.entry.sigma + (s.exit.sigma - st.entry.sigma) * f,
                              st.entry.colour, st.entry.colour + (s.exit.colour - st.entry.colour) * f);
            *steps += 1;
            return st.tet;
        }
        composite_segment(px, st.entry.t, s.t_out, st.entry.sigma, s.exit.sigma, st.entry.colour,
                          s.exit.colour);
        advance(&st, &s);
        *steps += 1;
    }
    /* Left the mesh (or stopped): an object beyond it is still hit. */
    return (st.tet < 0 && !isinf(t_stop)) ? -1 : -2;
}

__kernel void tet_trace_forward_objects(
    const int n_rays,
    __global const float4 *points,       // [N] xyz, w unused
    __global const float *sigma,         // [N] softplus(density_raw)
    __global const float *sh,            // [N, SH_K, 3]
    __global const int4 *tets,           // [T]
    __global const int4 *neighbors,      // [T]
    __global const float4 *ray_origins,  // [R]
    __global const float4 *ray_dirs,     // [R] unit length
    __global const int *start_tet,       // [R] -1 = miss
    __global const int *start_face,      // [R] -1 = origin inside
    const float4 background, const float transmittance_threshold, const int max_steps,
    const float near,
    const int n_hull_faces,
    __global const int4 *hull_faces,     // [H] (v0, v1, v2, tet*4+face), outward
    const int n_objects,
    __global const float4 *objects,      // [n_objects * OBJECT_STRIDE] (objects.h)
    const int max_bounces,
    const float surface_epsilon,         /* distance a branch skips before meeting objects */
    __global float4 *out_colour,  // [R] rgb + (background share) * background, background share
    __global float *out_depth,    // [R] along the primary ray, up to the first object
    __global float *out_depth_sq, // [R]
    __global int *out_steps) {    // [R] cells visited by all branches
    int gid = get_global_id(0);
    if (gid >= n_rays) return;
    Branch stack[BRANCH_STACK];
    int top = 0;
    float4 o = ray_origins[gid], d = ray_dirs[gid];
    o.w = 0.0f;
    d.w = 0.0f;
    push_branch(stack, &top, o, d, (float4)(1.0f, 1.0f, 1.0f, 0.0f), start_tet[gid], 0);
    stack[0].face = start_face[gid];
    float4 colour = (float4)(0.0f);
    float4 background_share = (float4)(0.0f); /* per channel */
    float depth = 0.0f, depth_sq = 0.0f;
    int steps = 0;
    bool primary = true;
    while (top > 0) {
        Branch b = stack[--top];
        Ray ray;
        ray.origin = b.origin;
        ray.dir = b.dir;
        ray_basis(ray.dir, &ray.e1, &ray.e2);
        sh_basis(ray.dir, ray.basis);
        int tet = b.cell, face = b.face;
        if (!primary && tet < 0) { /* from outside the mesh: enter through the hull */
            int h = nearest_hull_face(ray.origin, ray.dir, ray.e1, ray.e2, false, n_hull_faces,
                                      points, hull_faces);
            tet = h < 0 ? -1 : hull_faces[h].w >> 2;
            face = h < 0 ? -1 : hull_faces[h].w & 3;
        }
        ObjectHit hit = nearest_object(objects, n_objects, ray.origin, ray.dir,
                                       primary ? 0.0f : surface_epsilon);
        Pixel px;
        px.transmittance = 1.0f;
        px.colour = (float4)(0.0f);
        px.depth = 0.0f;
        px.depth_sq = 0.0f;
        px.near = primary ? near : 0.0f;
        int stopped = walk_until(&px, &steps, &ray, tet, face, hit.t, transmittance_threshold,
                                 max_steps, points, sigma, sh, tets, neighbors);
        colour += b.weight * px.colour;
        colour.w = 0.0f;
        if (primary) {
            depth = px.depth;
            depth_sq = px.depth_sq;
            primary = false;
        }
        float4 weight = b.weight * px.transmittance;
        if (stopped == -2) { /* reached no object: the background shows through */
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
 * DESIGN.md 4.3.  The ray is re-traced with step_geometry; per segment the loss
 * gradient reaches (sigma, colour) at the entry and exit points and the two distances.
 * Per-vertex gradients are summed in registers while the vertex stays on the walk's
 * face and written (atomically, fixed point) once, when it leaves. */

typedef struct {
    float4 position;
    float sigma;
    float4 colour;
    float weight; /* compositing weight received (densification statistics) */
} VertexGrad;

INLINE VertexGrad pick_grad(const VertexGrad *g, int k) {
    return k == 0 ? g[0] : (k == 1 ? g[1] : g[2]);
}

INLINE VertexGrad zero_grad(void) {
    VertexGrad g;
    g.position = (float4)(0.0f);
    g.sigma = 0.0f;
    g.colour = (float4)(0.0f);
    g.weight = 0.0f;
    return g;
}

INLINE void flush_vertex(const GradTargets *out, const RayVertex *v, const VertexGrad *g,
                         const Ray *ray) {
    flush_point_gradients(out, v->id, g->position, g->weight, g->sigma, g->colour,
                          v->unclamped, ray->basis);
}

INLINE float4 vec2_to_world(const Ray *ray, float gx, float gy, float gz) {
    return gx * ray->e1 + gy * ray->e2 + gz * ray->dir;
}

/* Pull the gradient of a face point (upstream: dL/dlam_k for the interpolated values and
 * dL/dt) back to the positions of its three vertices, through the normalized edge
 * crosses: lam_k = w_k / W, w_a = cross(q_b, q_c) (cyclic), t = sum lam_k z_k. */
INLINE void face_point_backward(const FacePoint *f, const RayVertex *v0, const RayVertex *v1,
                                const RayVertex *v2, const float *grad_lam, float grad_t,
                                const Ray *ray, VertexGrad *g0, VertexGrad *g1,
                                VertexGrad *g2) {
    if (!(f->weight_sum > 0.0f)) return;
    float z[3] = {v0->z, v1->z, v2->z};
    float gl[3];
    for (int k = 0; k < 3; ++k) gl[k] = grad_lam[k] + grad_t * z[k];
    float mean = f->lam[0] * gl[0] + f->lam[1] * gl[1] + f->lam[2] * gl[2];
    float inv = 1.0f / f->weight_sum;
    float gw[3];
    for (int k = 0; k < 3; ++k) gw[k] = f->weight[k] > 0.0f ? (gl[k] - mean) * inv : 0.0f;
    vec2 q0 = v0->q, q1 = v1->q, q2 = v2->q;
    /* w0 = cross(q1, q2), w1 = cross(q2, q0), w2 = cross(q0, q1). */
    /* d cross(a, b)/da = (b.y, -b.x), d cross(a, b)/db = (-a.y, a.x). */
    float g0x = gw[2] * q1.y - gw[1] * q2.y;
    float g0y = gw[1] * q2.x - gw[2] * q1.x;
    float g1x = gw[0] * q2.y - gw[2] * q0.y;
    float g1y = gw[2] * q0.x - gw[0] * q2.x;
    float g2x = gw[1] * q0.y - gw[0] * q1.y;
    float g2y = gw[0] * q1.x - gw[1] * q0.x;
    g0->position += vec2_to_world(ray, g0x, g0y, grad_t * f->lam[0]);
    g1->position += vec2_to_world(ray, g1x, g1y, grad_t * f->lam[1]);
    g2->position += vec2_to_world(ray, g2x, g2y, grad_t * f->lam[2]);
}

/* Pixel state of the backward re-trace: the forward's running sums, and what the loss
 * says about the final pixel. */
typedef struct {
    float transmittance;
    float4 colour;  /* C up to and including the current segment */
    float depth;
    float depth_sq;
    float4 grad_rgb;
    float grad_depth;
    float grad_depth_sq;
    float4 final_rgb; /* rgb with background, from the forward */
    float final_depth;
    float final_depth_sq;
    float near;
    float inv_near_gradient_sq; /* near_gradient_scale's 1 / rho^2; 0: off */
    float tail;       /* -T_final * dL/dalpha */
#ifdef DEPTH_QUANTILES
    QuantileGrad quantiles;
#endif
} BackPixel;

typedef struct {
    float sigma_in, sigma_out, t_in, t_out;
    float4 colour_in, colour_out;
    float half_weight; /* half the segment's compositing weight T (1 - zeta), per end */
} SegmentGrad;

INLINE SegmentGrad segment_backward(BackPixel *px, float t_in, float t_out, float sigma_in,
                                    float sigma_out, float4 colour_in, float4 colour_out) {
    SegmentGrad g;
    g.sigma_in = g.sigma_out = g.t_in = g.t_out = 0.0f;
    g.colour_in = g.colour_out = (float4)(0.0f);
    g.half_weight = 0.0f;
    if (t_out <= px->near) return g;
    float t_in_uncut = t_in, sigma_in_uncut = sigma_in;
    float4 colour_in_uncut = colour_in;
    float clipped =
        clip_to_near(px->near, &t_in, t_out, &sigma_in, sigma_out, &colour_in, colour_out);
    float length = clamp0(t_out - t_in);
    float a = sigma_in * length, b = sigma_out * length;
    float2 m;
    SegmentIntegral s = segment_integral_moments(a, b, &m);

    float transmittance = px->transmittance;
    g.half_weight = 0.5f * transmittance * s.one_minus_zeta;
    float4 seg_colour = s.one_minus_psi * colour_in + s.psi_minus_zeta * colour_out;
    float seg_depth = t_in * s.one_minus_zeta + length * s.psi_minus_zeta;
    px->colour += transmittance * seg_colour;
    px->depth += transmittance * seg_depth;
    px->depth_sq += transmittance * segment_depth_sq(t_in, t_out, s);
    px->transmittance *= s.zeta;
    /* dL/dzeta * dzeta/da: zeta scales everything behind this segment, and
     * dzeta/da = -zeta/2, so only the sum behind (not divided by T) is needed. */
    float behind = dot3(px->grad_rgb, px->final_rgb - px->colour) +
                   px->grad_depth * (px->final_depth - px->depth) +
                   px->grad_depth_sq * (px->final_depth_sq - px->depth_sq) + px->tail;

    float4 grad_c = transmittance * px->grad_rgb;
    float grad_d = transmittance * px->grad_depth;
    float psi_a = -(m.x - 0.5f * m.y), psi_b = -0.5f * m.y, half_zeta = 0.5f * s.zeta;
    float4 colour_step = colour_out - colour_in;
    float grad_a = dot3(grad_c, colour_step * psi_a + colour_out * half_zeta) +
                   grad_d * (t_in * half_zeta + length * (psi_a + half_zeta)) - 0.5f * behind;
    float grad_b = dot3(grad_c, colour_step * psi_b + colour_out * half_zeta) +
                   grad_d * (t_in * half_zeta + length * (psi_b + half_zeta)) - 0.5f * behind;
    /* The second moment is a colour with end values t_in^2, t_out^2 (segment_depth_sq). */
    float grad_q = transmittance * px->grad_depth_sq;
    float t_in_sq = t_in * t_in, t_out_sq = t_out * t_out;
    grad_a += grad_q * ((t_out_sq - t_in_sq) * psi_a + t_out_sq * half_zeta);
    grad_b += grad_q * ((t_out_sq - t_in_sq) * psi_b + t_out_sq * half_zeta);
#ifdef DEPTH_QUANTILES
    /* The thickness is (a + b) / 2. */
    QuantileSegmentGrad qg =
        quantile_segment_backward(&px->quantiles, t_in, t_out, sigma_in, sigma_out);
    grad_a += 0.5f * qg.thickness;
    grad_b += 0.5f * qg.thickness;
#endif
    float grad_length = grad_a * sigma_in + grad_b * sigma_out + grad_d * s.psi_minus_zeta;
    g.sigma_in = grad_a * length;
    g.sigma_out = grad_b * length;
    g.colour_in = grad_c * s.one_minus_psi;
    g.colour_out = grad_c * s.psi_minus_zeta;
    g.t_out = grad_length + grad_q * s.psi_minus_zeta * 2.0f * t_out;
    g.t_in = -grad_length + grad_d * s.one_minus_zeta + grad_q * s.one_minus_psi * 2.0f * t_in;
#ifdef DEPTH_QUANTILES
    g.sigma_in += qg.sigma_in;
    g.sigma_out += qg.sigma_out;
    g.t_in += qg.t_in;
    g.t_out += qg.t_out;
#endif
    if (clipped > 0.0f) {
        /* The cut point's values interpolate the uncut ends at f = (near - t_in) /
         * (t_out - t_in): dL/dsigma and dL/dcolour there go to both ends, and dL/df
         * moves the ends' distances (the cut itself stays at `near`). */
        float grad_f = g.sigma_in * (sigma_out - sigma_in_uncut) +
                       dot3(g.colour_in, colour_out - colour_in_uncut);
        float span = t_out - t_in_uncut;
        float grad_f_span = grad_f / (span * span);
        g.sigma_out += g.sigma_in * clipped;
        g.sigma_in *= 1.0f - clipped;
        g.colour_out += g.colour_in * clipped;
        g.colour_in *= 1.0f - clipped;
        g.t_in = grad_f_span * (px->near - t_out);
        g.t_out -= grad_f_span * (px->near - t_in_uncut);
    }
    float scale = near_gradient_scale(px->inv_near_gradient_sq, t_in, t_out);
    if (scale < 1.0f) {
        g.sigma_in *= scale;
        g.sigma_out *= scale;
        g.colour_in *= scale;
        g.colour_out *= scale;
        g.t_in *= scale;
        g.t_out *= scale;
    }
    return g;
}

/* dL/dlam for the three vertices of a face point, from dL/dsigma and dL/dcolour there. */
INLINE void grad_lam_of(const RayVertex *v0, const RayVertex *v1, const RayVertex *v2,
                        float grad_sigma, float4 grad_colour, float *out) {
    out[0] = grad_sigma * v0->sigma + dot3(grad_colour, v0->colour);
    out[1] = grad_sigma * v1->sigma + dot3(grad_colour, v1->colour);
    out[2] = grad_sigma * v2->sigma + dot3(grad_colour, v2->colour);
}

/* The segment's weight goes to the vertices by their barycentrics, half at each end:
 * summed over the vertices it is the pixel's alpha. */
INLINE void add_field_grad(VertexGrad *g, float lam, float grad_sigma, float4 grad_colour,
                           float half_weight) {
    g->sigma += lam * grad_sigma;
    g->colour += lam * grad_colour;
    g->weight += lam * half_weight;
}

/* The first segment of a ray starting inside: from the origin (barycentrics from
 * volumes) to the exit face.  Flushes the vertex not on the exit face; leaves the
 * exit face's gradients in face_grad and its pending point gradient in pending. */
INLINE void start_inside_backward(BackPixel *px, const StartInside *s, const Ray *ray,
                                  const GradTargets *out, VertexGrad *face_grad,
                                  float *pending_lam, float *pending_t) {
    VertexGrad vg[4];
    for (int k = 0; k < 4; ++k) vg[k] = zero_grad();
    SegmentGrad g =
        segment_backward(px, 0.0f, s->exit.t, s->sigma0, s->exit.sigma, s->colour0,
                         s->exit.colour);
    /* Origin end: lam_k = V_k / sum V, V_k = orient3 with vertex k replaced by 0. */
    float grad_lam[4];
    float mean = 0.0f;
    for (int k = 0; k < 4; ++k) {
        add_field_grad(&vg[k], s->lam[k], g.sigma_in, g.colour_in, g.half_weight);
        grad_lam[k] = g.sigma_in * s->v[k].sigma + dot3(g.colour_in, s->v[k].colour);
        mean += s->lam[k] * grad_lam[k];
    }
    if (s->volume_sum > 0.0f) {
        float inv = 1.0f / s->volume_sum;
        float4 zero = (float4)(0.0f);
        for (int k = 0; k < 4; ++k) {
            if (!(s->volume[k] > 0.0f)) continue;
            float gv = (grad_lam[k] - mean) * inv;
            float4 q[4];
            for (int j = 0; j < 4; ++j) q[j] = j == k ? zero : s->p[j];
            /* d orient3(q0..q3)/dq_j for u = q1-q0, v = q2-q0, w = q3-q0. */
            float4 u = q[1] - q[0], v = q[2] - q[0], w = q[3] - q[0];
            float4 d1 = cross3(v, w), d2 = cross3(w, u), d3 = cross3(u, v);
            float4 d[4] = {-(d1 + d2 + d3), d1, d2, d3};
            for (int j = 0; j < 4; ++j)
                if (j != k) vg[j].position += gv * d[j];
        }
    }
    /* Exit end. */
    int f = s->exit_face;
    const RayVertex *e0 = &s->v[FACE_VERTS[f][0]];
    const RayVertex *e1 = &s->v[FACE_VERTS[f][1]];
    const RayVertex *e2 = &s->v[FACE_VERTS[f][2]];
    for (int k = 0; k < 3; ++k)
        add_field_grad(&vg[FACE_VERTS[f][k]], s->exit.lam[k], g.sigma_out, g.colour_out,
                       g.half_weight);
    grad_lam_of(e0, e1, e2, g.sigma_out, g.colour_out, pending_lam);
    *pending_t = g.t_out;
    flush_vertex(out, &s->v[f], &vg[f], ray); /* vertex f is opposite the exit face */
    for (int k = 0; k < 3; ++k) face_grad[k] = vg[FACE_VERTS[f][k]];
}

/* The backward pixel of ray `gid`: the forward's results and the loss's gradients
 * (scaled into the fixed-point range). */
INLINE void init_back_pixel(BackPixel *px, int gid, float near, float inv_near_gradient_sq,
                            float grad_scale,
                            __global const float4 *out_colour,   // [R] forward output
                            __global const float *out_depth,     // [R] forward output
                            __global const float *out_depth_sq,  // [R] forward output
                            __global const float4 *grad_colour,  // [R] dL/drgb, dL/dalpha
                            __global const float *grad_depth,    // [R]
                            __global const float *grad_depth_sq) {  // [R]
    float4 g_in = grad_colour[gid] * grad_scale;
    px->transmittance = 1.0f;
    px->colour = (float4)(0.0f);
    px->depth = 0.0f;
    px->depth_sq = 0.0f;
    px->grad_rgb = (float4)(g_in.x, g_in.y, g_in.z, 0.0f);
    px->grad_depth = grad_depth[gid] * grad_scale;
    px->grad_depth_sq = grad_depth_sq[gid] * grad_scale;
    float4 final = out_colour[gid];
    px->final_rgb = (float4)(final.x, final.y, final.z, 0.0f);
    px->final_depth = out_depth[gid];
    px->final_depth_sq = out_depth_sq[gid];
    px->near = near;
    px->inv_near_gradient_sq = inv_near_gradient_sq;
    px->tail = -final.w * g_in.w; /* alpha = 1 - T_final */
}

/* The backward's start of a ray that enters the mesh (tet >= 0): the first segment of
 * a ray starting inside, with its gradients; the entry face's pending gradients.
 * Returns the step count so far. */
INLINE int start_backward(WalkState *st, BackPixel *px, VertexGrad *face_grad,
                          float *pending_lam, float *pending_t, const Ray *ray,
                          const GradTargets *out, int tet, int face,
                          __global const float4 *points, __global const float *sigma,
                          __global const float *sh, __global const int4 *tets,
                          __global const int4 *neighbors) {
    for (int k = 0; k < 3; ++k) pending_lam[k] = 0.0f;
    *pending_t = 0.0f;
    if (face < 0) {
        StartInside s = start_inside_geometry(ray, tet, points, sigma, sh, tets, neighbors);
        start_inside_backward(px, &s, ray, out, face_grad, pending_lam, pending_t);
        enter_from_inside(st, &s);
        return 1;
    }
    enter_from_hull(st, ray, tet, face, points, sigma, sh, tets);
    for (int k = 0; k < 3; ++k) face_grad[k] = zero_grad();
    return 0;
}

__kernel NO_WORK_ITEM_VECTORIZER void tet_trace_backward(const int n_rays,
                                 __global const float4 *points,       // [N]
                                 __global const float *sigma,         // [N]
                                 __global const float *sh,            // [N, SH_K, 3]
                                 __global const int4 *tets,           // [T]
                                 __global const int4 *neighbors,      // [T]
                                 __global const float4 *ray_origins,  // [R]
                                 __global const float4 *ray_dirs,     // [R]
                                 __global const int *start_tet,       // [R]
                                 __global const int *start_face,      // [R]
                                 const float transmittance_threshold, const int max_steps,
                                 const float near,
                                 const float inv_near_gradient_sq,  // near_gradient_scale
                                 __global const float4 *out_colour,   // [R] forward output
                                 __global const float *out_depth,     // [R] forward output
                                 __global const float *out_depth_sq,  // [R] forward output
                                 __global const float4 *grad_colour,  // [R] dL/drgb, dL/dalpha
                                 __global const float *grad_depth,    // [R]
                                 __global const float *grad_depth_sq, // [R]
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
    int tet = start_tet[gid];
    if (tet < 0) return;

    GradTargets out = {grad_points, grad_sigma, grad_sh, status};
    BackPixel px;
    init_back_pixel(&px, gid, near, inv_near_gradient_sq, grad_scale, out_colour, out_depth,
                    out_depth_sq, grad_colour, grad_depth, grad_depth_sq);
#ifdef DEPTH_QUANTILES
    quantile_grad_init(&px.quantiles, out_quantiles, grad_quantile_depth, grad_scale, gid);
#endif

    Ray ray;
    init_ray(&ray, ray_origins, ray_dirs, gid);
    WalkState st;
    VertexGrad face_grad[3];
    float pending_lam[3];
    float pending_t;
    int steps = start_backward(&st, &px, face_grad, pending_lam, &pending_t, &ray, &out, tet,
                               start_face[gid], points, sigma, sh, tets, neighbors);

    while (st.tet >= 0 && steps < max_steps && px.transmittance >= transmittance_threshold) {
        Step s = step_geometry(&st, &ray, points, sigma, sh, tets, neighbors);
        if (s.next == -2) break;
        SegmentGrad g = segment_backward(&px, st.entry.t, s.t_out, st.entry.sigma,
                                         s.exit.sigma, st.entry.colour, s.exit.colour);
        /* Entry point: finish its gradient (the previous segment left its part pending)
         * and pull it back to the entry face's vertices. */
        float lam_in[3];
        grad_lam_of(&st.face[0], &st.face[1], &st.face[2], g.sigma_in, g.colour_in, lam_in);
        for (int k = 0; k < 3; ++k) {
            add_field_grad(&face_grad[k], st.entry.lam[k], g.sigma_in, g.colour_in, g.half_weight);
            pending_lam[k] += lam_in[k];
        }
        face_point_backward(&st.entry, &st.face[0], &st.face[1], &st.face[2], pending_lam,
                            pending_t + g.t_in, &ray, &face_grad[0], &face_grad[1],
                            &face_grad[2]);
        /* Exit point, on (N, X, Y): field gradients now, the point's own gradient once
         * the next segment has added its share. */
        VertexGrad n_grad = zero_grad();
        VertexGrad gx = pick_grad(face_grad, s.x), gy = pick_grad(face_grad, s.y);
        add_field_grad(&n_grad, s.exit.lam[0], g.sigma_out, g.colour_out, g.half_weight);
        add_field_grad(&gx, s.exit.lam[1], g.sigma_out, g.colour_out, g.half_weight);
        add_field_grad(&gy, s.exit.lam[2], g.sigma_out, g.colour_out, g.half_weight);
        RayVertex vx = pick_vertex(&st, s.x), vy = pick_vertex(&st, s.y);
        grad_lam_of(&s.n, &vx, &vy, g.sigma_out, g.colour_out, pending_lam);
        pending_t = g.t_out;
        RayVertex v_drop = pick_vertex(&st, s.drop);
        VertexGrad g_drop = pick_grad(face_grad, s.drop);
        flush_vertex(&out, &v_drop, &g_drop, &ray);
        face_grad[0] = n_grad;
        face_grad[1] = gx;
        face_grad[2] = gy;
        advance(&st, &s);
        ++steps;
    }
    /* The last exit point, and the vertices still on the face. */
    face_point_backward(&st.entry, &st.face[0], &st.face[1], &st.face[2], pending_lam, pending_t,
                        &ray, &face_grad[0], &face_grad[1], &face_grad[2]);
    for (int k = 0; k < 3; ++k) flush_vertex(&out, &st.face[k], &face_grad[k], &ray);
}

#if defined(LANES) && LANES > 1
/* ---- The backward pass in packets ---------------------------------------------------
 * tet_trace_backward for LANES rays per work-item: the re-trace walks with step_lanes
 * (the packet forward's step), the segment's gradients and their pull-back to the
 * vertices are the scalar functions' expressions in lanes, and each vertex's gradient
 * goes through a per-work-item table (flush_lanes) in which every fixed-point
 * contribution is the scalar kernel's bit for bit (and the sums, being integer, too).
 * A lane whose ray stopped keeps its state, for the final flush after the loop. */

typedef struct {
    floatL px, py, pz, sigma, r, g, b, weight;
} VertexGradL;

INLINE VertexGradL zero_grad_lanes(void) {
    VertexGradL g;
    g.px = g.py = g.pz = g.sigma = g.r = g.g = g.b = g.weight = (floatL)(0.0f);
    return g;
}

INLINE VertexGradL select_grad(intL keep_new, const VertexGradL *fresh, const VertexGradL *old) {
    VertexGradL g;
#define SELECT_FIELD(F) g.F = keep_new ? fresh->F : old->F
    SELECT_FIELD(px);
    SELECT_FIELD(py);
    SELECT_FIELD(pz);
    SELECT_FIELD(sigma);
    SELECT_FIELD(r);
    SELECT_FIELD(g);
    SELECT_FIELD(b);
    SELECT_FIELD(weight);
#undef SELECT_FIELD
    return g;
}

INLINE VertexGradL pick_grad_lanes(intL k, const VertexGradL *g) {  // g: [3]
    intL is0 = k == 0, is1 = k == 1;
    VertexGradL second = select_grad(is1, &g[1], &g[2]);
    return select_grad(is0, &g[0], &second);
}

INLINE floatL dot3_lanes(floatL ax, floatL ay, floatL az, floatL bx, floatL by, floatL bz) {
    return ax * bx + ay * by + az * bz;
}

/* BackPixel in lanes. */
typedef struct {
    floatL transmittance, r, g, b, depth, depth_sq;
    floatL grad_r, grad_g, grad_b, grad_depth, grad_depth_sq;
    floatL final_r, final_g, final_b, final_depth, final_depth_sq, near, tail;
    float inv_near_gradient_sq; /* the same for every lane */
} BackPixelL;

typedef struct {
    floatL sigma_in, sigma_out, t_in, t_out, r_in, g_in, b_in, r_out, g_out, b_out;
    floatL half_weight;
} SegmentGradL;

/* segment_backward in lanes: only live lanes (whose segment ends beyond `near`) change
 * the pixel; the others get zero gradients. */
INLINE SegmentGradL segment_backward_lanes(BackPixelL *px, intL live, floatL t_in, floatL t_out,
                                           const FacePointL *in, const FacePointL *out) {
    live &= t_out > px->near;
    floatL sigma_in = in->sigma, sigma_out = out->sigma;
    floatL r_in = in->r, g_in = in->g, b_in = in->b;
    floatL t_in_uncut = t_in, sigma_in_uncut = sigma_in;
    floatL r_in_uncut = r_in, g_in_uncut = g_in, b_in_uncut = b_in;
    /* clip_to_near */
    intL cut = t_in < px->near;
    floatL f = (px->near - t_in) / (t_out - t_in);
    sigma_in = cut ? sigma_in + (sigma_out - sigma_in) * f : sigma_in;
    r_in = cut ? r_in + (out->r - r_in) * f : r_in;
    g_in = cut ? g_in + (out->g - g_in) * f : g_in;
    b_in = cut ? b_in + (out->b - b_in) * f : b_in;
    t_in = cut ? px->near : t_in;
    floatL clipped = cut ? f : (floatL)(0.0f);
    floatL length = clamp0_lanes(t_out - t_in);
    floatL a = sigma_in * length, b = sigma_out * length;
    floatL one_minus_psi, psi_minus_zeta, zeta, one_minus_zeta, m1, m2;
    segment_integral_lanes(a, b, live, &one_minus_psi, &psi_minus_zeta, &zeta, &one_minus_zeta,
                           &m1, &m2);

    floatL transmittance = px->transmittance;
    SegmentGradL g;
    g.half_weight = 0.5f * transmittance * one_minus_zeta;
    floatL seg_r = one_minus_psi * r_in + psi_minus_zeta * out->r;
    floatL seg_g = one_minus_psi * g_in + psi_minus_zeta * out->g;
    floatL seg_b = one_minus_psi * b_in + psi_minus_zeta * out->b;
    floatL seg_depth = t_in * one_minus_zeta + length * psi_minus_zeta;
    floatL seg_depth_sq = t_in * t_in * one_minus_psi + t_out * t_out * psi_minus_zeta;
    floatL colour_r = px->r + transmittance * seg_r;
    floatL colour_g = px->g + transmittance * seg_g;
    floatL colour_b = px->b + transmittance * seg_b;
    floatL depth = px->depth + transmittance * seg_depth;
    floatL depth_sq = px->depth_sq + transmittance * seg_depth_sq;
    px->r = live ? colour_r : px->r;
    px->g = live ? colour_g : px->g;
    px->b = live ? colour_b : px->b;
    px->depth = live ? depth : px->depth;
    px->depth_sq = live ? depth_sq : px->depth_sq;
    px->transmittance = live ? transmittance * zeta : transmittance;
    floatL behind = dot3_lanes(px->grad_r, px->grad_g, px->grad_b, px->final_r - colour_r,
                               px->final_g - colour_g, px->final_b - colour_b) +
                    px->grad_depth * (px->final_depth - depth) +
                    px->grad_depth_sq * (px->final_depth_sq - depth_sq) + px->tail;

    floatL gc_r = transmittance * px->grad_r, gc_g = transmittance * px->grad_g,
           gc_b = transmittance * px->grad_b;
    floatL grad_d = transmittance * px->grad_depth;
    floatL psi_a = -(m1 - 0.5f * m2), psi_b = -0.5f * m2, half_zeta = 0.5f * zeta;
    floatL step_r = out->r - r_in, step_g = out->g - g_in, step_b = out->b - b_in;
    floatL grad_a = dot3_lanes(gc_r, gc_g, gc_b, step_r * psi_a + out->r * half_zeta,
                               step_g * psi_a + out->g * half_zeta,
                               step_b * psi_a + out->b * half_zeta) +
                    grad_d * (t_in * half_zeta + length * (psi_a + half_zeta)) - 0.5f * behind;
    floatL grad_b = dot3_lanes(gc_r, gc_g, gc_b, step_r * psi_b + out->r * half_zeta,
                               step_g * psi_b + out->g * half_zeta,
                               step_b * psi_b + out->b * half_zeta) +
                    grad_d * (t_in * half_zeta + length * (psi_b + half_zeta)) - 0.5f * behind;
    floatL grad_q = transmittance * px->grad_depth_sq;
    floatL t_in_sq = t_in * t_in, t_out_sq = t_out * t_out;
    grad_a += grad_q * ((t_out_sq - t_in_sq) * psi_a + t_out_sq * half_zeta);
    grad_b += grad_q * ((t_out_sq - t_in_sq) * psi_b + t_out_sq * half_zeta);
    floatL grad_length = grad_a * sigma_in + grad_b * sigma_out + grad_d * psi_minus_zeta;
    g.sigma_in = grad_a * length;
    g.sigma_out = grad_b * length;
    g.r_in = gc_r * one_minus_psi;
    g.g_in = gc_g * one_minus_psi;
    g.b_in = gc_b * one_minus_psi;
    g.r_out = gc_r * psi_minus_zeta;
    g.g_out = gc_g * psi_minus_zeta;
    g.b_out = gc_b * psi_minus_zeta;
    g.t_out = grad_length + grad_q * psi_minus_zeta * 2.0f * t_out;
    g.t_in = -grad_length + grad_d * one_minus_zeta + grad_q * one_minus_psi * 2.0f * t_in;

    /* The near cut (segment_backward's `clipped > 0` branch). */
    intL was_cut = clipped > 0.0f;
    floatL grad_f = g.sigma_in * (sigma_out - sigma_in_uncut) +
                    dot3_lanes(g.r_in, g.g_in, g.b_in, out->r - r_in_uncut, out->g - g_in_uncut,
                               out->b - b_in_uncut);
    floatL span = t_out - t_in_uncut;
    floatL grad_f_span = grad_f / (span * span);
    floatL keep = 1.0f - clipped;
    g.sigma_out = was_cut ? g.sigma_out + g.sigma_in * clipped : g.sigma_out;
    g.sigma_in = was_cut ? g.sigma_in * keep : g.sigma_in;
    g.r_out = was_cut ? g.r_out + g.r_in * clipped : g.r_out;
    g.g_out = was_cut ? g.g_out + g.g_in * clipped : g.g_out;
    g.b_out = was_cut ? g.b_out + g.b_in * clipped : g.b_out;
    g.r_in = was_cut ? g.r_in * keep : g.r_in;
    g.g_in = was_cut ? g.g_in * keep : g.g_in;
    g.b_in = was_cut ? g.b_in * keep : g.b_in;
    g.t_in = was_cut ? grad_f_span * (px->near - t_out) : g.t_in;
    g.t_out = was_cut ? g.t_out - grad_f_span * (px->near - t_in_uncut) : g.t_out;

    if (px->inv_near_gradient_sq > 0.0f) { /* off: no multiplies */
        floatL scale = near_gradient_scale_lanes(px->inv_near_gradient_sq, t_in, t_out);
        g.sigma_in *= scale;
        g.sigma_out *= scale;
        g.r_in *= scale;
        g.g_in *= scale;
        g.b_in *= scale;
        g.r_out *= scale;
        g.g_out *= scale;
        g.b_out *= scale;
        g.t_in *= scale;
        g.t_out *= scale;
    }

    floatL zero = (floatL)(0.0f);
#define MASK_FIELD(F) g.F = live ? g.F : zero
    MASK_FIELD(sigma_in);
    MASK_FIELD(sigma_out);
    MASK_FIELD(t_in);
    MASK_FIELD(t_out);
    MASK_FIELD(r_in);
    MASK_FIELD(g_in);
    MASK_FIELD(b_in);
    MASK_FIELD(r_out);
    MASK_FIELD(g_out);
    MASK_FIELD(b_out);
    MASK_FIELD(half_weight);
#undef MASK_FIELD
    return g;
}

/* grad_lam_of's value for one vertex. */
INLINE floatL grad_lam_lanes(const VertexL *v, floatL grad_sigma, floatL gr, floatL gg,
                             floatL gb) {
    return grad_sigma * v->sigma + dot3_lanes(gr, gg, gb, v->r, v->g, v->b);
}

INLINE void add_field_grad_lanes(VertexGradL *g, floatL lam, floatL grad_sigma, floatL gr,
                                 floatL gg, floatL gb, floatL half_weight) {
    g->sigma += lam * grad_sigma;
    g->r += lam * gr;
    g->g += lam * gg;
    g->b += lam * gb;
    g->weight += lam * half_weight;
}

/* vec2_to_world's value added to a vertex's position gradient. */
INLINE void add_position_lanes(VertexGradL *g, const RayL *ray, floatL gx, floatL gy,
                               floatL gz) {
    g->px += gx * ray->e1x + gy * ray->e2x + gz * ray->dx;
    g->py += gx * ray->e1y + gy * ray->e2y + gz * ray->dy;
    g->pz += gx * ray->e1z + gy * ray->e2z + gz * ray->dz;
}

/* face_point_backward in lanes (lanes without weights, or not in `live`, unchanged). */
INLINE void face_point_backward_lanes(intL live, const FacePointL *f, const VertexL *v0,
                                      const VertexL *v1, const VertexL *v2,
                                      const floatL *grad_lam, floatL grad_t, const RayL *ray,
                                      VertexGradL *g) {  // g: [3]
    intL on = live & (f->weight_sum > 0.0f);
    floatL z[3] = {v0->z, v1->z, v2->z};
    floatL gl[3];
    for (int k = 0; k < 3; ++k) gl[k] = grad_lam[k] + grad_t * z[k];
    floatL mean = f->lam[0] * gl[0] + f->lam[1] * gl[1] + f->lam[2] * gl[2];
    floatL inv = 1.0f / f->weight_sum;
    floatL gw[3];
    for (int k = 0; k < 3; ++k) gw[k] = f->weight[k] > 0.0f ? (gl[k] - mean) * inv : (floatL)(0.0f);
    floatL g0x = gw[2] * v1->qy - gw[1] * v2->qy;
    floatL g0y = gw[1] * v2->qx - gw[2] * v1->qx;
    floatL g1x = gw[0] * v2->qy - gw[2] * v0->qy;
    floatL g1y = gw[2] * v0->qx - gw[0] * v2->qx;
    floatL g2x = gw[1] * v0->qy - gw[0] * v1->qy;
    floatL g2y = gw[0] * v1->qx - gw[1] * v0->qx;
    VertexGradL moved[3] = {g[0], g[1], g[2]};
    add_position_lanes(&moved[0], ray, g0x, g0y, grad_t * f->lam[0]);
    add_position_lanes(&moved[1], ray, g1x, g1y, grad_t * f->lam[1]);
    add_position_lanes(&moved[2], ray, g2x, g2y, grad_t * f->lam[2]);
    for (int k = 0; k < 3; ++k) g[k] = select_grad(on, &moved[k], &g[k]);
}

/* Per-vertex gradients summed in the work-item before they go to global memory.  The
 * rays of a packet are neighbouring pixels: they cross the same vertices, and the
 * contended 64-bit atomic adds of writing each vertex once per ray were most of the
 * backward's time.  A small direct-mapped table (slot = id mod GRAD_CACHE; point ids
 * are Morton-ordered, so a packet's vertices spread over the slots) holds each
 * vertex's sums in float; a slot is converted to fixed point and written out (one
 * atomic_add_fixed per nonzero sum: non-finite and out-of-range sums counted in
 * status) when another vertex needs it, and all of them at the end.  The sums in a
 * slot come in the order the work-item's rays drop the vertex, which depends only on
 * the rays, so the gradients are the same on every run and resume; they equal the
 * scalar kernel's (one fixed-point add per ray and vertex) to float rounding.  Until
 * session 20 the table summed each contribution in fixed point, the scalar kernel's
 * sums bit for bit; converting every contribution was a third of the backward's
 * time (benchmarks/README.md, backward history item 12). */
#ifndef GRAD_CACHE
#define GRAD_CACHE 512 /* floats: the footprint of 256 slots of fixed point */
#endif
#ifndef BACKWARD_PACKETS
#define BACKWARD_PACKETS 1 /* packets per work-item (tet_trace_backward_packet) */
#endif
#define GRAD_VALUES (5 + 3 * SH_K) /* position xyz, weight, sigma, SH coefficients */
/* A flush adds its values LANES at a time in blocks (transpose_lanes turns the lanes'
 * value vectors into one vector of values per lane); values past the last block go
 * one by one. A partial block is padded with zeros when it is more than a
 * quarter full (at 16 lanes: SH 0's 8 values are one block, SH 1's 17 one block and 1). */
#define GRAD_BLOCKS (GRAD_VALUES / LANES + (GRAD_VALUES % LANES > LANES / 4 ? 1 : 0))
#define GRAD_BLOCKED (GRAD_BLOCKS * LANES < GRAD_VALUES ? GRAD_BLOCKS * LANES : GRAD_VALUES)
#define GRAD_ROW (GRAD_BLOCKS * LANES > GRAD_VALUES ? GRAD_BLOCKS * LANES : GRAD_VALUES)

typedef struct {
    int id[GRAD_CACHE]; /* -1: empty */
    float sum[GRAD_CACHE][GRAD_ROW]; /* past GRAD_VALUES: padding, always 0 */
} GradCache;

/* A slot's sums into the global fixed-point sums (atomic_add_fixed: a non-finite or
 * out-of-range sum is counted in status, as a contribution would be). */
INLINE void cache_write_out(GradCache *cache, int slot, const GradTargets *out) {
    int id = cache->id[slot];
    if (id < 0) return;
    size_t point = (size_t)id;
    const float *sum = cache->sum[slot];
    __global int *status = out->status;
    for (int i = 0; i < 4; ++i) atomic_add_fixed(&out->points[4 * point + i], sum[i], status);
    atomic_add_fixed(&out->sigma[point], sum[4], status);
    __global long *sh_grad = out->sh + point * (SH_K * 3);
    for (int j = 0; j < 3 * SH_K; ++j) atomic_add_fixed(&sh_grad[j], sum[5 + j], status);
    cache->id[slot] = -1;
}

/* The table slot of `point`, written out and cleared first if another point holds it. */
INLINE float *cache_slot(GradCache *cache, const GradTargets *out, int point) {
    int slot = point & (GRAD_CACHE - 1);
    if (cache->id[slot] != point) {
        cache_write_out(cache, slot, out);
        cache->id[slot] = point;
        for (int i = 0; i < GRAD_ROW; ++i) cache->sum[slot][i] = 0.0f;
    }
    return cache->sum[slot];
}

/* flush_vertex for the lanes in `mask` into the table. The values are computed in lanes
 * (one vector per value), transposed into one vector per lane, and each live lane's
 * values added to its vertex's slot a block at a time. Dead lanes' values are never
 * read. */
INLINE void flush_lanes(GradCache *cache, const GradTargets *out, intL mask, const VertexL *v,
                        const VertexGradL *g, const RayL *ray) {
    if (!any_lanes(mask)) return;
    floatL zero = (floatL)(0.0f);
    floatL gr = (v->unclamped & 1) != 0 ? g->r : zero;
    floatL gg = (v->unclamped & 2) != 0 ? g->g : zero;
    floatL gb = (v->unclamped & 4) != 0 ? g->b : zero;
    floatL values[GRAD_ROW];
    values[0] = g->px;
    values[1] = g->py;
    values[2] = g->pz;
    values[3] = g->weight;
    values[4] = g->sigma;
    for (int k = 0; k < SH_K; ++k) {
        values[5 + 3 * k] = ray->basis[k] * gr;
        values[6 + 3 * k] = ray->basis[k] * gg;
        values[7 + 3 * k] = ray->basis[k] * gb;
    }
    for (int i = GRAD_VALUES; i < GRAD_ROW; ++i) values[i] = zero;
    for (int b = 0; b < GRAD_BLOCKS; ++b) transpose_lanes(values + b * LANES);
    /* The values past the blocks, one lane at a time. */
    FloatLanes rest[GRAD_VALUES - GRAD_BLOCKED + 1];
    for (int i = GRAD_BLOCKED; i < GRAD_VALUES; ++i) rest[i - GRAD_BLOCKED].v = values[i];
    IntLanes id, live;
    id.v = v->id;
    live.v = mask;
    for (int l = 0; l < LANES; ++l) {
        if (!live.s[l]) continue;
        float *sum = cache_slot(cache, out, id.s[l]);
        for (int b = 0; b < GRAD_BLOCKS; ++b)
            add_to_row_lanes(sum + b * LANES, values[b * LANES + l]);
        for (int i = GRAD_BLOCKED; i < GRAD_VALUES; ++i) sum[i] += rest[i - GRAD_BLOCKED].s[l];
    }
}

__kernel void tet_trace_backward_packet(const int n_rays,
                                        __global const float4 *points,       // [N]
                                        __global const float *sigma,         // [N]
                                        __global const float *sh,            // [N, SH_K, 3]
                                        __global const int4 *tets,           // [T]
                                        __global const int4 *neighbors,      // [T]
                                        __global const float4 *ray_origins,  // [R]
                                        __global const float4 *ray_dirs,     // [R]
                                        __global const int *start_tet,       // [R]
                                        __global const int *start_face,      // [R]
                                        const float transmittance_threshold,
                                        const int max_steps, const float near,
                                        const float inv_near_gradient_sq,
                                        __global const float4 *out_colour,   // [R] forward
                                        __global const float *out_depth,     // [R] forward
                                        __global const float *out_depth_sq,  // [R] forward
                                        __global const float4 *grad_colour,  // [R] rgb, alpha
                                        __global const float *grad_depth,    // [R]
                                        __global const float *grad_depth_sq, // [R]
                                        const float grad_scale,
                                        __global long *grad_points,  // [N, 4] fixed point
                                        __global long *grad_sigma,   // [N] fixed point
                                        __global long *grad_sh,      // [N, SH_K, 3] fixed pt
                                        __global int *status,        // [2]
                                        __global const float *vertex_rows,  // [N, VERTEX_ROW]
                                        __global const int *tet_rows,       // [T, 8]
                                        const int tile_width) {  /* packet_ray; 0: in order */
    /* BACKWARD_PACKETS neighbouring packets share one gradient table: the vertices
     * their rays have in common are written out once. */
    int first_packet = get_global_id(0) * BACKWARD_PACKETS;
    if (first_packet * LANES >= n_rays) return;
    GradTargets out = {grad_points, grad_sigma, grad_sh, status};
    GradCache cache;
    for (int i = 0; i < GRAD_CACHE; ++i) cache.id[i] = -1;

    for (int packet = first_packet; packet < first_packet + BACKWARD_PACKETS; ++packet) {
        int first = packet * LANES;
        if (first >= n_rays) break;
        /* Each lane's start, by the scalar code (start_backward flushes the first tet's
         * vertex of a ray starting inside). */
        WalkStaging ws;
        float pixel[18][LANES];
        float grads[3][8][LANES], pending[4][LANES];
        int started_lanes[LANES], start_steps[LANES], ids[LANES];
        for (int l = 0; l < LANES; ++l) {
            int gid = ids[l] = packet_ray(first + l, n_rays, tile_width);
            int tet = start_tet[gid];
            bool started = first + l < n_rays && tet >= 0;
            BackPixel px;
            init_back_pixel(&px, gid, near, inv_near_gradient_sq, grad_scale, out_colour,
                            out_depth, out_depth_sq, grad_colour, grad_depth, grad_depth_sq);
            Ray ray;
            init_ray(&ray, ray_origins, ray_dirs, gid);
            WalkState st;
            VertexGrad face_grad[3];
            float pending_lam[3] = {0.0f, 0.0f, 0.0f}, pending_t = 0.0f;
            int steps = 0;
            if (started)
                steps = start_backward(&st, &px, face_grad, pending_lam, &pending_t, &ray, &out,
                                       tet, start_face[gid], points, sigma, sh, tets, neighbors);
            else
                for (int k = 0; k < 3; ++k) face_grad[k] = zero_grad();
            stage_walk(&ws, l, started, &st);
            started_lanes[l] = started ? -1 : 0;
            start_steps[l] = steps;
            float values[18] = {px.transmittance, px.colour.x,      px.colour.y,
                                px.colour.z,      px.depth,         px.depth_sq,
                                px.grad_rgb.x,    px.grad_rgb.y,    px.grad_rgb.z,
                                px.grad_depth,    px.grad_depth_sq, px.final_rgb.x,
                                px.final_rgb.y,   px.final_rgb.z,   px.final_depth,
                                px.final_depth_sq, px.near,         px.tail};
            for (int i = 0; i < 18; ++i) pixel[i][l] = values[i];
            for (int k = 0; k < 3; ++k) {
                const VertexGrad *g = &face_grad[k];
                float gv[8] = {g->position.x, g->position.y, g->position.z, g->sigma,
                               g->colour.x,   g->colour.y,   g->colour.z,   g->weight};
                for (int i = 0; i < 8; ++i) grads[k][i][l] = gv[i];
                pending[k][l] = pending_lam[k];
            }
            pending[3][l] = pending_t;
        }
        RayL ray = load_rays(ids, ray_origins, ray_dirs);
        WalkStateL st = load_walk(&ws);
        BackPixelL px;
        px.transmittance = VLOAD_L(0, pixel[0]);
        px.r = VLOAD_L(0, pixel[1]);
        px.g = VLOAD_L(0, pixel[2]);
        px.b = VLOAD_L(0, pixel[3]);
        px.depth = VLOAD_L(0, pixel[4]);
        px.depth_sq = VLOAD_L(0, pixel[5]);
        px.grad_r = VLOAD_L(0, pixel[6]);
        px.grad_g = VLOAD_L(0, pixel[7]);
        px.grad_b = VLOAD_L(0, pixel[8]);
        px.grad_depth = VLOAD_L(0, pixel[9]);
        px.grad_depth_sq = VLOAD_L(0, pixel[10]);
        px.final_r = VLOAD_L(0, pixel[11]);
        px.final_g = VLOAD_L(0, pixel[12]);
        px.final_b = VLOAD_L(0, pixel[13]);
        px.final_depth = VLOAD_L(0, pixel[14]);
        px.final_depth_sq = VLOAD_L(0, pixel[15]);
        px.near = VLOAD_L(0, pixel[16]);
        px.tail = VLOAD_L(0, pixel[17]);
        px.inv_near_gradient_sq = inv_near_gradient_sq;
        VertexGradL face_grad[3];
        floatL pending_lam[3];
        for (int k = 0; k < 3; ++k) {
            face_grad[k].px = VLOAD_L(0, grads[k][0]);
            face_grad[k].py = VLOAD_L(0, grads[k][1]);
            face_grad[k].pz = VLOAD_L(0, grads[k][2]);
            face_grad[k].sigma = VLOAD_L(0, grads[k][3]);
            face_grad[k].r = VLOAD_L(0, grads[k][4]);
            face_grad[k].g = VLOAD_L(0, grads[k][5]);
            face_grad[k].b = VLOAD_L(0, grads[k][6]);
            face_grad[k].weight = VLOAD_L(0, grads[k][7]);
            pending_lam[k] = VLOAD_L(0, pending[k]);
        }
        floatL pending_t = VLOAD_L(0, pending[3]);
        intL steps = VLOAD_L(0, start_steps);
        intL started = VLOAD_L(0, started_lanes);

        intL live = started & (st.tet >= 0) & (steps < max_steps) &
                    (px.transmittance >= transmittance_threshold);
        while (any_lanes(live)) {
            StepL s = step_lanes(&st, live, &ray, vertex_rows, tet_rows);
            live &= ~s.broken;
            SegmentGradL g =
                segment_backward_lanes(&px, live, st.entry.t, s.t_out, &st.entry, &s.exit);
            /* Entry point: finish its gradient and pull it back to the entry face. */
            VertexGradL fg[3] = {face_grad[0], face_grad[1], face_grad[2]};
            floatL lam_in[3];
            for (int k = 0; k < 3; ++k) {
                add_field_grad_lanes(&fg[k], st.entry.lam[k], g.sigma_in, g.r_in, g.g_in, g.b_in,
                                     g.half_weight);
                lam_in[k] = pending_lam[k] +
                            grad_lam_lanes(&st.face[k], g.sigma_in, g.r_in, g.g_in, g.b_in);
            }
            face_point_backward_lanes(live, &st.entry, &st.face[0], &st.face[1], &st.face[2],
                                      lam_in, pending_t + g.t_in, &ray, fg);
            /* Exit point, on (N, X, Y). */
            VertexGradL n_grad = zero_grad_lanes();
            VertexGradL gx = pick_grad_lanes(s.xk, fg), gy = pick_grad_lanes(s.yk, fg);
            add_field_grad_lanes(&n_grad, s.exit.lam[0], g.sigma_out, g.r_out, g.g_out, g.b_out,
                                 g.half_weight);
            add_field_grad_lanes(&gx, s.exit.lam[1], g.sigma_out, g.r_out, g.g_out, g.b_out,
                                 g.half_weight);
            add_field_grad_lanes(&gy, s.exit.lam[2], g.sigma_out, g.r_out, g.g_out, g.b_out,
                                 g.half_weight);
            VertexL v_drop = pick_lanes(s.drop, &st.face[0], &st.face[1], &st.face[2]);
            VertexGradL g_drop = pick_grad_lanes(s.drop, fg);
            flush_lanes(&cache, &out, live, &v_drop, &g_drop, &ray);
            floatL next_lam[3] = {
                grad_lam_lanes(&s.n, g.sigma_out, g.r_out, g.g_out, g.b_out),
                grad_lam_lanes(&s.x, g.sigma_out, g.r_out, g.g_out, g.b_out),
                grad_lam_lanes(&s.y, g.sigma_out, g.r_out, g.g_out, g.b_out)};
            VertexGradL next_grad[3] = {n_grad, gx, gy};
            for (int k = 0; k < 3; ++k) {
                face_grad[k] = select_grad(live, &next_grad[k], &face_grad[k]);
                pending_lam[k] = live ? next_lam[k] : pending_lam[k];
            }
            pending_t = live ? g.t_out : pending_t;
            advance_lanes(&st, &s, live);
            steps = live ? steps + 1 : steps;
            live &= (st.tet >= 0) & (steps < max_steps) &
                    (px.transmittance >= transmittance_threshold);
        }
        /* The last exit point, and the vertices still on the face. */
        face_point_backward_lanes(started, &st.entry, &st.face[0], &st.face[1], &st.face[2],
                                  pending_lam, pending_t, &ray, face_grad);
        for (int k = 0; k < 3; ++k)
            flush_lanes(&cache, &out, started, &st.face[k], &face_grad[k], &ray);
    }
    for (int slot = 0; slot < GRAD_CACHE; ++slot) cache_write_out(&cache, slot, &out);
}
#endif /* LANES (backward) */
