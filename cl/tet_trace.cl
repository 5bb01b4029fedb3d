/* Tet field: hull entry, traversal and forward integration (DESIGN.md section 4).
 *
 * Every ray is walked tet to tet through shared faces.  Vertices are translated to
 * the ray origin and projected on a plane orthogonal to the ray; the exit face of a
 * tet then follows from the signs of 2D edge cross products, each edge's value being
 * computed from the same two projected endpoints in every tet, so two tets can never
 * disagree about which side of an edge the ray passes (the walk is watertight).
 */

/* A tet vertex as the ray sees it. */
typedef struct {
    int id;
    vec2 q;      /* projection on (e1, e2) of vertex - origin */
    float z;     /* distance along the ray of the vertex's foot point */
    float sigma; /* activated density */
    float4 colour; /* clamped SH colour along the ray */
} RayVertex;

typedef struct {
    float4 origin, dir, e1, e2;
    float basis[SH_K];
} Ray;

inline RayVertex make_vertex(int id, const Ray *ray,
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
    v.colour = clamp_colour(sh_colour(sh, id, ray->basis));
    return v;
}

inline float vertex_cross(const RayVertex *a, const RayVertex *b) {
    return edge_cross(a->q, a->id, b->q, b->id);
}

/* Where the ray crosses face (a, b, c), given its three edge crosses.  A face the ray
 * only grazes (all crosses zero) gets the centroid; its segment has zero length. */
typedef struct {
    float lam[3];
    float t;
    float sigma;
    float4 colour;
} FacePoint;

inline FacePoint face_point(const RayVertex *a, const RayVertex *b, const RayVertex *c,
                            float cross_bc, float cross_ca, float cross_ab) {
    FacePoint f;
    float wa = clamp0(cross_bc), wb = clamp0(cross_ca), wc = clamp0(cross_ab);
    float sum = wa + wb + wc;
    if (sum > 0.0f) {
        float inv = 1.0f / sum;
        wa *= inv;
        wb *= inv;
        wc *= inv;
    } else {
        wa = wb = wc = 1.0f / 3.0f;
    }
    f.lam[0] = wa;
    f.lam[1] = wb;
    f.lam[2] = wc;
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
} Pixel;

/* Integrate one segment into the pixel.  Parts behind the ray origin (t < 0, walked
 * only by rays whose start had to be found from the hull, see hull_entry) are cut off;
 * sigma and colour are linear in t along a segment, so the cut is exact. */
inline void composite_segment(Pixel *px, float t_in, float t_out, float sigma_in,
                              float sigma_out, float4 colour_in, float4 colour_out) {
    if (t_out <= 0.0f) return;
    if (t_in < 0.0f) {
        float f = -t_in / (t_out - t_in);
        sigma_in += (sigma_out - sigma_in) * f;
        colour_in += (colour_out - colour_in) * f;
        t_in = 0.0f;
    }
    float length = clamp0(t_out - t_in);
    SegmentIntegral s = segment_integral(sigma_in * length, sigma_out * length);
    float weight_in = s.one_minus_psi;
    float weight_out = s.psi_minus_zeta;
    float4 seg_colour = weight_in * colour_in + weight_out * colour_out;
    /* t_in - t_out zeta + D psi, rearranged to avoid cancellation. */
    float seg_depth = t_in * s.one_minus_zeta + length * s.psi_minus_zeta;
    px->colour += px->transmittance * seg_colour;
    px->depth += px->transmittance * seg_depth;
    px->transmittance *= s.zeta;
}

/* Outward faces of a positively oriented tet: face k is opposite vertex k. */
__constant int FACE_VERTS[4][3] = {{1, 2, 3}, {0, 3, 2}, {0, 1, 3}, {0, 2, 1}};

inline int slot_of(int4 tv, int id) {
    return tv.x == id ? 0 : (tv.y == id ? 1 : (tv.z == id ? 2 : (tv.w == id ? 3 : -1)));
}

inline int tet_vertex(int4 tv, int slot) {
    return slot == 0 ? tv.x : (slot == 1 ? tv.y : (slot == 2 ? tv.z : tv.w));
}

inline void init_ray(Ray *ray, __global const float4 *origins, __global const float4 *dirs,
                     int gid) {
    ray->origin = origins[gid];
    ray->origin.w = 0.0f;
    ray->dir = dirs[gid];
    ray->dir.w = 0.0f;
    ray_basis(ray->dir, &ray->e1, &ray->e2);
    sh_basis(ray->dir, ray->basis);
}

/* Signed volume of (p0, p1, p2, p3), times 6. */
inline float orient3(float4 p0, float4 p1, float4 p2, float4 p3) {
    float4 u = p1 - p0, v = p2 - p0, w = p3 - p0;
    return u.x * (v.y * w.z - v.z * w.y) - u.y * (v.x * w.z - v.z * w.x) +
           u.z * (v.x * w.y - v.y * w.x);
}

/* Walk state: the face through which the ray entered the current tet, ordered so
 * its three edge crosses are positive, and the field at the entry point. */
typedef struct {
    int tet;
    RayVertex face[3];
    float t_in, sigma_in;
    float4 colour_in;
} WalkState;

/* First segment of a ray whose origin lies in `tet`: from the origin to the exit face.
 * Returns the neighbour across the exit face (-1 past the hull). */
inline int start_inside(WalkState *st, Pixel *px, const Ray *ray, int tet,
                        __global const float4 *points, __global const float *sigma,
                        __global const float *sh, __global const int4 *tets,
                        __global const int4 *neighbors) {
    int4 tv = tets[tet];
    RayVertex v[4];
    v[0] = make_vertex(tv.x, ray, points, sigma, sh);
    v[1] = make_vertex(tv.y, ray, points, sigma, sh);
    v[2] = make_vertex(tv.z, ray, points, sigma, sh);
    v[3] = make_vertex(tv.w, ray, points, sigma, sh);

    /* Barycentrics of the origin: volumes with vertex k replaced by the origin. */
    float4 p[4];
    for (int k = 0; k < 4; ++k) p[k] = points[tet_vertex(tv, k)] - ray->origin;
    float4 zero = (float4)(0.0f);
    float lam[4];
    lam[0] = clamp0(orient3(zero, p[1], p[2], p[3]));
    lam[1] = clamp0(orient3(p[0], zero, p[2], p[3]));
    lam[2] = clamp0(orient3(p[0], p[1], zero, p[3]));
    lam[3] = clamp0(orient3(p[0], p[1], p[2], zero));
    float lam_sum = lam[0] + lam[1] + lam[2] + lam[3];
    float inv = lam_sum > 0.0f ? 1.0f / lam_sum : 0.0f;
    float sigma0 = 0.0f;
    float4 colour0 = (float4)(0.0f);
    for (int k = 0; k < 4; ++k) {
        float w = lam_sum > 0.0f ? lam[k] * inv : 0.25f;
        sigma0 += w * v[k].sigma;
        colour0 += w * v[k].colour;
    }

    /* Exit face: the outward face whose three edge crosses are all non-negative. */
    int best = 0;
    float best_score = -INFINITY;
    float crosses[4][3];
    for (int k = 0; k < 4; ++k) {
        const RayVertex *a = &v[FACE_VERTS[k][0]];
        const RayVertex *b = &v[FACE_VERTS[k][1]];
        const RayVertex *c = &v[FACE_VERTS[k][2]];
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
    const RayVertex *a = &v[FACE_VERTS[best][0]];
    const RayVertex *b = &v[FACE_VERTS[best][1]];
    const RayVertex *c = &v[FACE_VERTS[best][2]];
    FacePoint exit = face_point(a, b, c, crosses[best][0], crosses[best][1], crosses[best][2]);
    composite_segment(px, 0.0f, exit.t, sigma0, exit.sigma, colour0, exit.colour);

    st->face[0] = *a;
    st->face[1] = *b;
    st->face[2] = *c;
    /* Not clamped: with the origin on the tet's boundary the exit can lie (a rounding
     * error) behind it, and the walk must then go on from there. */
    st->t_in = exit.t;
    st->sigma_in = exit.sigma;
    st->colour_in = exit.colour;
    int4 nb = neighbors[tet];
    return tet_vertex(nb, best);
}

/* Entry through hull face `face` (outward-ordered) of `tet` for a ray from outside. */
inline void start_outside(WalkState *st, const Ray *ray, int tet, int face,
                          __global const float4 *points, __global const float *sigma,
                          __global const float *sh, __global const int4 *tets) {
    int4 tv = tets[tet];
    /* Reverse the outward order so the entry face's crosses are positive. */
    RayVertex a = make_vertex(tet_vertex(tv, FACE_VERTS[face][0]), ray, points, sigma, sh);
    RayVertex b = make_vertex(tet_vertex(tv, FACE_VERTS[face][2]), ray, points, sigma, sh);
    RayVertex c = make_vertex(tet_vertex(tv, FACE_VERTS[face][1]), ray, points, sigma, sh);
    FacePoint entry =
        face_point(&a, &b, &c, vertex_cross(&b, &c), vertex_cross(&c, &a), vertex_cross(&a, &b));
    st->face[0] = a;
    st->face[1] = b;
    st->face[2] = c;
    st->t_in = entry.t; /* negative only for a start found from the hull */
    st->sigma_in = entry.sigma;
    st->colour_in = entry.colour;
    st->tet = tet;
}

/* One step through st->tet: integrate to the exit face, move the state onto it.
 * Returns the next tet (-1 past the hull, -2 on a broken mesh). */
inline int walk_step(WalkState *st, Pixel *px, const Ray *ray,
                     __global const float4 *points, __global const float *sigma,
                     __global const float *sh, __global const int4 *tets,
                     __global const int4 *neighbors) {
    int4 tv = tets[st->tet];
    int id_a = st->face[0].id, id_b = st->face[1].id, id_c = st->face[2].id;
    int slot_n = -1;
    for (int k = 0; k < 4; ++k) {
        int id = tet_vertex(tv, k);
        if (id != id_a && id != id_b && id != id_c) slot_n = k;
    }
    if (slot_n < 0) return -2;
    RayVertex n = make_vertex(tet_vertex(tv, slot_n), ray, points, sigma, sh);

    /* DESIGN.md 4.1: at most two sign tests pick the exit face (N, X, Y); Z is dropped. */
    bool s_a = vertex_cross(&n, &st->face[0]) >= 0.0f;
    bool s_b = vertex_cross(&n, &st->face[1]) >= 0.0f;
    bool s_c = vertex_cross(&n, &st->face[2]) >= 0.0f;
    int drop = s_a ? (s_b ? 0 : 2) : (s_c ? 1 : 0);
    RayVertex x = st->face[drop == 0 ? 1 : (drop == 1 ? 2 : 0)];
    RayVertex y = st->face[drop == 0 ? 2 : (drop == 1 ? 0 : 1)];
    int id_drop = st->face[drop].id;

    FacePoint exit =
        face_point(&n, &x, &y, vertex_cross(&x, &y), vertex_cross(&y, &n), vertex_cross(&n, &x));
    float t_out = exit.t > st->t_in ? exit.t : st->t_in;
    composite_segment(px, st->t_in, t_out, st->sigma_in, exit.sigma, st->colour_in,
                      exit.colour);

    st->face[0] = n;
    st->face[1] = x;
    st->face[2] = y;
    st->t_in = t_out;
    st->sigma_in = exit.sigma;
    st->colour_in = exit.colour;
    int4 nb = neighbors[st->tet];
    return tet_vertex(nb, slot_of(tv, id_drop));
}

/* Does the ray leave `tet` through a face whose edge crosses are all positive?  False
 * only when the origin sits on the tet's boundary in a way the tie-break resolves
 * into a neighbouring tet (an origin on an edge, moving along it). */
inline bool has_exit_face(int tet, float4 o, float4 e1, float4 e2,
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
                         __global const int *inside_tet,      // [R] tet holding the origin, -1 if none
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
    int located = inside_tet[gid];
    if (located >= 0 && has_exit_face(located, o, e1, e2, points, tets)) {
        start_tet[gid] = located;
        start_face[gid] = -1;
        return;
    }
    bool whole_line = located >= 0;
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
    if (best < 0) {
        start_tet[gid] = -1;
        start_face[gid] = -1;
    } else {
        int code = hull_faces[best].w;
        start_tet[gid] = code >> 2;
        start_face[gid] = code & 3;
    }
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
                                __global float4 *out_rgba,   // [R] rgb + T*background, alpha
                                __global float *out_depth,   // [R]
                                __global int *out_steps) {   // [R]
    int gid = get_global_id(0);
    if (gid >= n_rays) return;

    Pixel px;
    px.transmittance = 1.0f;
    px.colour = (float4)(0.0f);
    px.depth = 0.0f;
    int steps = 0;

    int tet = start_tet[gid];
    if (tet >= 0) {
        Ray ray;
        init_ray(&ray, ray_origins, ray_dirs, gid);
        WalkState st;
        int face = start_face[gid];
        int next;
        if (face < 0) {
            next = start_inside(&st, &px, &ray, tet, points, sigma, sh, tets, neighbors);
            steps = 1;
        } else {
            start_outside(&st, &ray, tet, face, points, sigma, sh, tets);
            next = tet;
        }
        while (next >= 0 && steps < max_steps && px.transmittance >= transmittance_threshold) {
            st.tet = next;
            next = walk_step(&st, &px, &ray, points, sigma, sh, tets, neighbors);
            ++steps;
        }
    }
    float4 rgba = px.colour + px.transmittance * background;
    rgba.w = 1.0f - px.transmittance;
    out_rgba[gid] = rgba;
    out_depth[gid] = px.depth;
    out_steps[gid] = steps;
}

/* Segment integral alone, for tests against quadrature. */
__kernel void eval_segment_integral(const int n,
                                    __global const float *thickness_in,   // [n] a
                                    __global const float *thickness_out,  // [n] b
                                    __global float4 *out) {  // [n] psi, 1-psi, zeta, psi-zeta
    int gid = get_global_id(0);
    if (gid >= n) return;
    SegmentIntegral s = segment_integral(thickness_in[gid], thickness_out[gid]);
    out[gid] = (float4)(s.psi, s.one_minus_psi, s.zeta, s.psi_minus_zeta);
}
