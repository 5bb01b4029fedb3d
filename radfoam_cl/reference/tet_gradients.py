"""Float64 reference gradients of the tet field's render, for tests only.

Independent of the kernel's backward: segments come from the brute-force clipping of
``tet_render`` (3D plane intersections, 3D barycentric coordinates, no projected walk),
the segment integral's moments from adaptive quadrature, and the effect of each
segment's transmittance on what lies behind it from an explicit suffix sum (the kernel
recovers it from the final colour instead). Reverse mode is written out by hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import quad

from .tet_render import raw_vertex_colours, ray_tet_intervals, softplus


def segment_terms(a: float, b: float) -> dict:
    """psi, zeta and the moments m1, m2 of T(x) = exp(-(a x + (b - a) x^2 / 2))."""
    delta = b - a

    def transmittance(x):
        return np.exp(-(a * x + 0.5 * delta * x * x))

    options = {"epsabs": 1e-14, "epsrel": 1e-12, "limit": 200}
    psi = quad(transmittance, 0.0, 1.0, **options)[0]
    m1 = quad(lambda x: x * transmittance(x), 0.0, 1.0, **options)[0]
    m2 = quad(lambda x: x * x * transmittance(x), 0.0, 1.0, **options)[0]
    return {"psi": psi, "zeta": float(np.exp(-0.5 * (a + b))), "m1": m1, "m2": m2}


@dataclass
class _Segment:
    tet: int
    face_in: int  # opposite-vertex index of the entry face, -1 = the ray origin
    face_out: int
    t_in: float
    t_out: float


def _segments(points, tets, origin, direction, tolerance=1e-9, near=0.0):
    """The ray's pieces beyond ``near`` in order, each with its own tet's bounding faces
    (generic rays: every piece is exactly one tet's interval). A piece cut at ``near``
    starts at a fixed point in space, as one starting at the origin does (face -1)."""
    t_min, t_max, face_min, face_max = ray_tet_intervals(
        points, tets, origin, direction, return_faces=True
    )
    hit = np.nonzero(np.isfinite(t_max) & (t_max > t_min + tolerance))[0]
    order = hit[np.argsort(t_min[hit])]
    return [
        _Segment(
            int(k),
            int(face_min[k]) if t_min[k] >= near else -1,
            int(face_max[k]),
            max(float(t_min[k]), near),
            float(t_max[k]),
        )
        for k in order
        if t_max[k] > near
    ]


def _plane_t(a, b, c, origin, direction):
    normal = np.cross(b - a, c - a)
    return normal @ (a - origin) / (normal @ direction)


def _plane_t_backward(a, b, c, origin, direction, grad_t):
    """Gradients of t = n.(a - o) / n.d, n = (b - a) x (c - a), w.r.t. a, b, c."""
    normal = np.cross(b - a, c - a)
    den = normal @ direction
    t = normal @ (a - origin) / den
    grad_normal = grad_t * ((a - origin) - t * direction) / den
    grad_b = np.cross(c - a, grad_normal)
    grad_c = np.cross(grad_normal, b - a)
    grad_a = -(grad_b + grad_c) + grad_t * normal / den
    return grad_a, grad_b, grad_c


def _barycentric(v, x):
    matrix = (v[1:] - v[0]).T
    rest = np.linalg.solve(matrix, x - v[0])
    return np.concatenate([[1.0 - rest.sum()], rest]), matrix


def _barycentric_backward(v, lam, matrix, grad_lam):
    """lam = bary(x; v): returns dL/dx (3,) and dL/dv (4, 3) given dL/dlam (4,)."""
    u = np.linalg.solve(matrix.T, grad_lam[1:] - grad_lam[0])
    return u, -lam[:, None] * u[None, :]


def ray_gradients(
    points,
    density_raw,
    sh,
    tets,
    origin,
    direction,
    grad_rgb,
    grad_alpha,
    grad_depth,
    background=(0.0, 0.0, 0.0),
    grad_depth_sq=0.0,
    near=0.0,
    near_gradient_distance=0.0,
):
    """Gradients of <grad_rgb, rgb> + grad_alpha*alpha + grad_depth*depth +
    grad_depth_sq*depth_sq for one ray (no early termination): (points (N, 3),
    density_raw (N,), sh (N, K, 3)). depth_sq treats t^2 as linear along each segment,
    as tet_render.render_ray does. ``near_gradient_distance`` rho > 0: each segment's
    share scaled by min(1, (t_mid / rho)^2), t_mid the middle of its (near-cut) interval
    (cl/common.h near_gradient_scale; no longer the gradient of anything)."""
    points = np.asarray(points, np.float64)
    origin = np.asarray(origin, np.float64)
    direction = np.asarray(direction, np.float64)
    direction = direction / np.linalg.norm(direction)
    basis, raw_colour = raw_vertex_colours(sh, direction)
    colour = np.maximum(raw_colour, 0.0)
    sigma = softplus(density_raw)
    grad_rgb = np.asarray(grad_rgb, np.float64)

    # Forward, keeping everything the reverse pass needs.
    records = []
    transmittance = 1.0
    for seg in _segments(points, tets, origin, direction, near=near):
        ids = tets[seg.tet]
        v = points[ids]
        ends = []
        for t in (seg.t_in, seg.t_out):
            lam, matrix = _barycentric(v, origin + t * direction)
            ends.append((lam, matrix))
        (lam_in, m_in), (lam_out, m_out) = ends
        sigma0, sigma1 = lam_in @ sigma[ids], lam_out @ sigma[ids]
        colour0, colour1 = lam_in @ colour[ids], lam_out @ colour[ids]
        length = seg.t_out - seg.t_in
        terms = segment_terms(sigma0 * length, sigma1 * length)
        psi, zeta = terms["psi"], terms["zeta"]
        seg_colour = colour0 * (1 - psi) + colour1 * (psi - zeta)
        seg_depth = seg.t_in - seg.t_out * zeta + length * psi
        seg_depth_sq = seg.t_in**2 * (1 - psi) + seg.t_out**2 * (psi - zeta)
        records.append(
            dict(
                seg=seg,
                ids=ids,
                v=v,
                lam_in=lam_in,
                m_in=m_in,
                lam_out=lam_out,
                m_out=m_out,
                sigma0=sigma0,
                sigma1=sigma1,
                colour0=colour0,
                colour1=colour1,
                length=length,
                terms=terms,
                T=transmittance,
                seg_colour=seg_colour,
                seg_depth=seg_depth,
                seg_depth_sq=seg_depth_sq,
            )
        )
        transmittance *= zeta
    final_t = transmittance

    grad_points = np.zeros_like(points)
    grad_sigma = np.zeros(len(points))
    grad_colour = np.zeros((len(points), 3))
    # Behind segment i: sum_{j>i} T_j (g.C_j + g_d D_j) + T_final (g.bg - g_alpha).
    behind = final_t * (grad_rgb @ np.asarray(background, np.float64) - grad_alpha)
    for r in reversed(records):
        seg, ids, terms, T = r["seg"], r["ids"], r["terms"], r["T"]
        psi, zeta, m1, m2 = terms["psi"], terms["zeta"], terms["m1"], terms["m2"]
        length, c0, c1 = r["length"], r["colour0"], r["colour1"]
        gc, gd, gq = T * grad_rgb, T * grad_depth, T * grad_depth_sq
        psi_a, psi_b = -(m1 - 0.5 * m2), -0.5 * m2
        q0, q1 = seg.t_in**2, seg.t_out**2  # the second moment's "colour" at the ends
        # d/da, d/db of C_seg, D_seg; zeta's effect on everything behind: -behind / 2.
        grad_a = (
            gc @ ((c1 - c0) * psi_a + c1 * zeta / 2)
            + gd * (seg.t_in * zeta / 2 + length * (psi_a + zeta / 2))
            + gq * ((q1 - q0) * psi_a + q1 * zeta / 2)
            - behind / 2
        )
        grad_b = (
            gc @ ((c1 - c0) * psi_b + c1 * zeta / 2)
            + gd * (seg.t_in * zeta / 2 + length * (psi_b + zeta / 2))
            + gq * ((q1 - q0) * psi_b + q1 * zeta / 2)
            - behind / 2
        )
        behind += T * (
            grad_rgb @ r["seg_colour"]
            + grad_depth * r["seg_depth"]
            + grad_depth_sq * r["seg_depth_sq"]
        )
        grad_sigma0, grad_sigma1 = grad_a * length, grad_b * length
        grad_c0, grad_c1 = gc * (1 - psi), gc * (psi - zeta)
        grad_length = grad_a * r["sigma0"] + grad_b * r["sigma1"] + gd * (psi - zeta)
        grad_t_in = -grad_length + gd * (1 - zeta) + gq * (1 - psi) * 2 * seg.t_in
        grad_t_out = grad_length + gq * (psi - zeta) * 2 * seg.t_out
        if near_gradient_distance > 0:
            scale = min(1.0, (0.5 * (seg.t_in + seg.t_out) / near_gradient_distance) ** 2)
            grad_sigma0, grad_sigma1, grad_t_in, grad_t_out = (
                scale * x for x in (grad_sigma0, grad_sigma1, grad_t_in, grad_t_out)
            )
            grad_c0, grad_c1 = scale * grad_c0, scale * grad_c1

        for lam, matrix, g_sig, g_col, g_t, face in (
            (r["lam_in"], r["m_in"], grad_sigma0, grad_c0, grad_t_in, seg.face_in),
            (r["lam_out"], r["m_out"], grad_sigma1, grad_c1, grad_t_out, seg.face_out),
        ):
            grad_sigma[ids] += lam * g_sig
            grad_colour[ids] += lam[:, None] * g_col[None, :]
            grad_lam = g_sig * sigma[ids] + colour[ids] @ g_col
            grad_x, grad_v = _barycentric_backward(r["v"], lam, matrix, grad_lam)
            grad_points[ids] += grad_v
            if face < 0:
                continue  # the ray origin: t = 0 does not move
            g_t += grad_x @ direction
            corners = [j for j in range(4) if j != face]
            ga, gb, gcorner = _plane_t_backward(*r["v"][corners], origin, direction, g_t)
            grad_points[ids[corners]] += np.stack([ga, gb, gcorner])

    x = np.asarray(density_raw, np.float64)
    grad_density = grad_sigma / (1.0 + np.exp(-x))
    grad_raw_colour = grad_colour * (raw_colour > 0)
    grad_sh = np.einsum("k,nc->nkc", basis, grad_raw_colour)
    return grad_points, grad_density, grad_sh


def render_gradients(
    points,
    density_raw,
    sh,
    tets,
    origins,
    directions,
    grad_rgb,
    grad_alpha,
    grad_depth,
    background=(0.0, 0.0, 0.0),
    grad_depth_sq=None,
    near=0.0,
    near_gradient_distance=0.0,
):
    """Sum of ray_gradients over rays: the vector-Jacobian product of render_rays
    (``near_gradient_distance`` > 0: its scaled variant, see ray_gradients)."""
    total = None
    for i in range(len(origins)):
        grads = ray_gradients(
            points,
            density_raw,
            sh,
            tets,
            origins[i],
            directions[i],
            grad_rgb[i],
            grad_alpha[i],
            grad_depth[i],
            background,
            0.0 if grad_depth_sq is None else grad_depth_sq[i],
            near,
            near_gradient_distance,
        )
        total = grads if total is None else tuple(t + g for t, g in zip(total, grads, strict=True))
    return total
