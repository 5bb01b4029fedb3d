/* Analytic objects inserted into a foam at render time: spheres and planes (optionally
 * bounded to discs or rectangles) that are mirrors, glass or opaque.  Field-neutral:
 * intersection, normals and what each material does to a ray.
 *
 * An object is OBJECT_STRIDE float4s (radfoam_cl/objects.py packs them):
 *   [0] centre (sphere) or a point of the plane; w: sphere radius, or disc radius
 *   [1] plane normal (unit; it points to the outside, the air, for glass); w: unused
 *   [2] rectangle axis u (unit, in the plane); w: half extent along u
 *   [3] rectangle axis v (unit, in the plane); w: half extent along v
 *   [4] colour (opaque) or tint (mirror, glass); w: index of refraction (glass)
 *   [5] second checker colour (opaque); w: checker cell size, 0 for a plain colour
 *   [6] x: shape (OBJECT_*), y: material (MATERIAL_*)
 */
#define OBJECT_STRIDE 7
#define OBJECT_SPHERE 0
#define OBJECT_PLANE 1
#define OBJECT_DISC 2
#define OBJECT_RECTANGLE 3
#define MATERIAL_OPAQUE 0
#define MATERIAL_MIRROR 1
#define MATERIAL_GLASS 2

typedef struct {
    float t;      /* distance along the ray; INFINITY: no hit */
    int object;   /* index of the object hit, -1: none */
} ObjectHit;

INLINE float sphere_hit(float4 centre_radius, float4 o, float4 d, float t_min) {
    float4 oc = o - centre_radius;
    oc.w = 0.0f;
    float b = dot3(oc, d);
    float c = dot3(oc, oc) - centre_radius.w * centre_radius.w;
    float disc = b * b - c;
    if (disc < 0.0f) return INFINITY;
    float s = sqrt(disc);
    float t0 = -b - s, t1 = -b + s;
    return t0 > t_min ? t0 : (t1 > t_min ? t1 : INFINITY);
}

INLINE float plane_hit(__global const float4 *obj, int shape, float4 o, float4 d, float t_min) {
    float4 n = obj[1];
    float denom = dot3(n, d);
    if (denom == 0.0f) return INFINITY;
    float4 rel = obj[0] - o;
    float t = dot3(rel, n) / denom;
    if (!(t > t_min)) return INFINITY;
    float4 off = o + t * d - obj[0];
    off.w = 0.0f;
    if (shape == OBJECT_DISC && dot3(off, off) > obj[0].w * obj[0].w) return INFINITY;
    if (shape == OBJECT_RECTANGLE) {
        float u = dot3(off, obj[2]), v = dot3(off, obj[3]);
        if (u < -obj[2].w || u > obj[2].w || v < -obj[3].w || v > obj[3].w) return INFINITY;
    }
    return t;
}

/* The nearest object along the ray beyond t_min (a small distance, so that a ray
 * leaving a surface does not hit it again where it starts). */
INLINE ObjectHit nearest_object(__global const float4 *objects,  // [n_objects * STRIDE]
                                int n_objects, float4 o, float4 d, float t_min) {
    ObjectHit hit;
    hit.t = INFINITY;
    hit.object = -1;
    for (int i = 0; i < n_objects; ++i) {
        __global const float4 *obj = objects + i * OBJECT_STRIDE;
        int shape = (int)obj[6].x;
        float t = shape == OBJECT_SPHERE ? sphere_hit(obj[0], o, d, t_min)
                                         : plane_hit(obj, shape, o, d, t_min);
        if (t < hit.t) {
            hit.t = t;
            hit.object = i;
        }
    }
    return hit;
}

INLINE float4 object_normal(__global const float4 *obj, float4 p) {
    if ((int)obj[6].x == OBJECT_SPHERE) {
        float4 n = (p - obj[0]) / obj[0].w;
        n.w = 0.0f;
        return n;
    }
    return obj[1];
}

/* An opaque object's colour at p: plain, or a 3D checker of cells of size obj[5].w. */
INLINE float4 opaque_colour(__global const float4 *obj, float4 p) {
    float cell = obj[5].w;
    if (!(cell > 0.0f)) return obj[4];
    int parity = (int)floor(p.x / cell) + (int)floor(p.y / cell) + (int)floor(p.z / cell);
    return (parity & 1) ? obj[5] : obj[4];
}

INLINE float4 reflect_dir(float4 d, float4 n, float cos_i) {
    float4 r = d + 2.0f * cos_i * n;
    r.w = 0.0f;
    return r * rsqrt(dot3(r, r));
}

/* Fresnel reflectance of unpolarized light at a dielectric interface, eta =
 * n_incident / n_transmitted, n the unit normal on the ray's side (cos_i = -d.n > 0);
 * `refracted` receives the transmitted direction (Snell's law) unless the reflection
 * is total (then 1 is returned). */
INLINE float fresnel_refract(float4 d, float4 n, float cos_i, float eta, float4 *refracted) {
    float sin2_t = eta * eta * (1.0f - cos_i * cos_i);
    if (sin2_t >= 1.0f) return 1.0f;
    float cos_t = sqrt(1.0f - sin2_t);
    float rs = (eta * cos_i - cos_t) / (eta * cos_i + cos_t);
    float rp = (cos_i - eta * cos_t) / (cos_i + eta * cos_t);
    float4 t = eta * d + (eta * cos_i - cos_t) * n;
    t.w = 0.0f;
    *refracted = t * rsqrt(dot3(t, t));
    return 0.5f * (rs * rs + rp * rp);
}

/* ---- Branches of a ray among objects -------------------------------------------------
 * A field's forward-with-objects kernel keeps the rays still to walk on a small stack:
 * each starts in a known cell (the one holding its origin) with a weight per colour
 * channel, the product of the transmittances, reflectances and tints on its way. */

#define BRANCH_STACK 16

typedef struct {
    float4 origin, dir;
    float4 weight; /* per colour channel */
    int cell;      /* cell holding the origin; -1: outside the mesh (tet field) */
    int face;      /* the primary ray's entry face (tet field), else -1 */
    int bounces;   /* surfaces met so far */
} Branch;

INLINE bool push_branch(Branch *stack, int *top, float4 origin, float4 dir, float4 weight,
                        int cell, int bounces) {
    if (*top >= BRANCH_STACK) return false; /* a full stack drops the branch (black) */
    Branch b;
    b.origin = origin;
    b.dir = dir;
    b.weight = weight;
    b.cell = cell;
    b.face = -1;
    b.bounces = bounces;
    stack[(*top)++] = b;
    return true;
}

/* What the object does to a ray arriving along `dir` at p with `weight`: an opaque
 * object adds its colour; a mirror continues the reflected ray; glass continues the
 * refracted and the reflected ray, split by the Fresnel reflectance.  New branches
 * start in `cell`, the cell holding p. */
INLINE void meet_surface(__global const float4 *obj, float4 p, float4 dir, float4 weight,
                         int cell, int bounces, Branch *stack, int *top, float4 *colour) {
    int material = (int)obj[6].y;
    if (material == MATERIAL_OPAQUE) {
        float4 albedo = opaque_colour(obj, p);
        albedo.w = 0.0f;
        *colour += weight * albedo;
        return;
    }
    float4 n = object_normal(obj, p);
    float cos_i = -dot3(n, dir);
    bool entering = cos_i > 0.0f;
    if (!entering) {
        n = -n;
        cos_i = -cos_i;
    }
    float4 tinted = weight * obj[4];
    tinted.w = 0.0f;
    float4 reflected = reflect_dir(dir, n, cos_i);
    if (material == MATERIAL_MIRROR) {
        push_branch(stack, top, p, reflected, tinted, cell, bounces);
        return;
    }
    float ior = obj[4].w;
    float4 refracted;
    float reflectance = fresnel_refract(dir, n, cos_i, entering ? 1.0f / ior : ior, &refracted);
    if (reflectance < 1.0f)
        push_branch(stack, top, p, refracted, tinted * (1.0f - reflectance), cell, bounces);
    push_branch(stack, top, p, reflected, tinted * reflectance, cell, bounces);
}

/* rgb (with the background times its share), and in w the background's share (its
 * mean over the channels): alpha is what is not background. */
INLINE void store_object_output(int gid, float4 colour, float4 background_share, float depth,
                                float depth_sq, int steps, float4 background,
                                __global float4 *out_colour,  // [R]
                                __global float *out_depth,    // [R]
                                __global float *out_depth_sq, // [R]
                                __global int *out_steps) {    // [R]
    float4 result = colour + background_share * background;
    result.w = (background_share.x + background_share.y + background_share.z) / 3.0f;
    out_colour[gid] = result;
    out_depth[gid] = depth;
    out_depth_sq[gid] = depth_sq;
    out_steps[gid] = steps;
}
