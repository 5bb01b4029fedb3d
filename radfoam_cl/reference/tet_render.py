"""Float64 reference renderer of the tet field, for tests only.

Deliberately shares nothing with the kernel's traversal: each ray is clipped against
every tet's four face planes in 3D, the interval end points are merged into one
sorted list of break points, the field on each piece comes from any tet covering it,
and each piece is integrated by adaptive quadrature of the emission integral
(sigma T c and t sigma T, not the closed form the kernel uses).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import quad, quad_vec

SH_C0 = 0.28209479
SH_C1 = 0.48860251
SH_C2 = (1.09254843, -1.09254843, 0.31539157, -1.09254843, 0.54627422)
SH_C3 = (-0.59004359, 2.89061144, -0.45704580, 0.37317633, -0.45704580, 1.44530572, -0.59004359)


def softplus(x):
    x = np.asarray(x, dtype=np.float64)
    return np.where(x > 20.0, x, np.log1p(np.exp(np.minimum(x, 20.0))))


def sh_basis(direction: np.ndarray, degree: int) -> np.ndarray:
    """Real SH basis (3DGS convention) at a unit direction, (K,)."""
    x, y, z = direction
    basis = [SH_C0]
    if degree >= 1:
        basis += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        basis += [
            SH_C2[0] * x * y,
            SH_C2[1] * y * z,
            SH_C2[2] * (2 * zz - xx - yy),
            SH_C2[3] * x * z,
            SH_C2[4] * (xx - yy),
        ]
    if degree >= 3:
        basis += [
            SH_C3[0] * y * (3 * xx - yy),
            SH_C3[1] * x * y * z,
            SH_C3[2] * y * (4 * zz - xx - yy),
            SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            SH_C3[4] * x * (4 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3 * yy),
        ]
    return np.array(basis)


def raw_vertex_colours(sh: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(SH basis (K,), unclamped colour 0.5 + sum_k Y_k sh_k of every vertex (N, 3))."""
    sh = np.asarray(sh, np.float64)
    degree = int(round(np.sqrt(sh.shape[1]))) - 1
    basis = sh_basis(direction, degree)
    return basis, 0.5 + np.einsum("k,nkc->nc", basis, sh)


def vertex_colours(sh: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Clamped colour of every vertex seen along ``direction``, (N, 3)."""
    return np.maximum(0.0, raw_vertex_colours(sh, direction)[1])


def segment_psi(a: float, b: float) -> tuple[float, float, float]:
    """(psi, 1 - psi, zeta) of T(x) = exp(-(a x + (b - a) x^2 / 2)) by adaptive quadrature."""
    delta = b - a

    def exponent(x):
        return a * x + 0.5 * delta * x * x

    psi = quad(lambda x: np.exp(-exponent(x)), 0.0, 1.0, epsabs=1e-13, epsrel=1e-12, limit=200)[0]
    one_minus = quad(
        lambda x: -np.expm1(-exponent(x)), 0.0, 1.0, epsabs=1e-13, epsrel=1e-12, limit=200
    )[0]
    return psi, one_minus, float(np.exp(-0.5 * (a + b)))


PARALLEL_TOLERANCE = 1e-10


def ray_tet_intervals(
    points: np.ndarray,
    tets: np.ndarray,
    origin: np.ndarray,
    direction: np.ndarray,
    return_faces: bool = False,
):
    """Parameter interval [t_min, t_max] (t >= 0) of the ray inside each tet, by clipping
    against the four face planes; empty intervals have t_min > t_max. With
    ``return_faces``, also the index (opposite vertex) of the face that sets each bound,
    -1 where t_min is the ray origin."""
    v = points[tets]  # (T, 4, 3)
    t_min = np.zeros(len(tets))
    t_max = np.full(len(tets), np.inf)
    face_min = np.full(len(tets), -1)
    face_max = np.full(len(tets), -1)
    for k in range(4):
        others = [j for j in range(4) if j != k]
        a, b, c = v[:, others[0]], v[:, others[1]], v[:, others[2]]
        normal = np.cross(b - a, c - a)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        # Orient each face normal toward the opposite vertex (inside).
        side = np.einsum("ij,ij->i", normal, v[:, k] - a)
        normal *= np.where(side < 0, -1.0, 1.0)[:, None]
        distance = np.einsum("ij,ij->i", normal, origin - a)  # >= 0 inside
        rate = normal @ direction
        # A ray (nearly) in the face's plane, e.g. along an edge: decide by the side it
        # is on, never by dividing two rounding errors.
        parallel = np.abs(rate) < PARALLEL_TOLERANCE
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cross = -distance / rate
        entering = ~parallel & (rate > 0) & (t_cross > t_min)
        leaving = ~parallel & (rate < 0) & (t_cross < t_max)
        parallel_out = parallel & (distance < -PARALLEL_TOLERANCE)
        t_min = np.where(entering, t_cross, t_min)
        face_min = np.where(entering, k, face_min)
        t_max = np.where(leaving, t_cross, t_max)
        face_max = np.where(leaving, k, face_max)
        t_max = np.where(parallel_out, -np.inf, t_max)
    if return_faces:
        return t_min, t_max, face_min, face_max
    return t_min, t_max


def barycentric(tet_vertices: np.ndarray, x: np.ndarray) -> np.ndarray:
    matrix = (tet_vertices[1:] - tet_vertices[0]).T
    rest = np.linalg.solve(matrix, x - tet_vertices[0])
    return np.concatenate([[1.0 - rest.sum()], rest])


@dataclass
class ReferenceSegment:
    t_in: float
    t_out: float
    tet: int


def ray_segments(
    points, tets, origin, direction, tolerance=1e-9, near=0.0, far=np.inf
) -> list[ReferenceSegment]:
    """Pieces of the ray inside the mesh between ``near`` and ``far``, in order, each
    with a tet that covers it."""
    v = points[tets]
    volume = np.abs(np.linalg.det(v[:, 1:] - v[:, :1]))
    usable = volume > 1e-12 * volume.max()
    t_min, t_max = ray_tet_intervals(points, tets, origin, direction)
    hit = usable & (t_max >= t_min - tolerance) & np.isfinite(t_max)
    if not hit.any():
        return []
    breaks = np.unique(np.concatenate([t_min[hit], t_max[hit]]))
    segments = []
    hit_index = np.nonzero(hit)[0]
    for t0, t1 in zip(breaks[:-1], breaks[1:], strict=True):
        if t1 - t0 <= tolerance:
            continue
        mid = 0.5 * (t0 + t1)
        margin = np.minimum(mid - t_min[hit_index], t_max[hit_index] - mid)
        best = int(np.argmax(margin))
        if margin[best] < 0.5 * (t1 - t0) - tolerance:
            continue  # a gap between tets (only outside a non-convex mesh)
        if t1 > near and t0 < far:
            segments.append(
                ReferenceSegment(max(float(t0), near), min(float(t1), far), int(hit_index[best]))
            )
    return segments


def render_ray(
    points,
    density_raw,
    sh,
    tets,
    origin,
    direction,
    background=(0, 0, 0),
    transmittance_threshold=1e-4,
    with_depth_sq=False,
    near=0.0,
    far=np.inf,
):
    """(rgb (3,), alpha, depth) of one ray, and with ``with_depth_sq`` its depth's second
    moment sum_i T_i int w t^2 with t^2 linear along each segment (as the kernel's
    segment_depth_sq); only the ray between ``near`` and ``far`` is composited; float64
    throughout."""
    points = np.asarray(points, np.float64)
    origin = np.asarray(origin, np.float64)
    direction = np.asarray(direction, np.float64)
    direction = direction / np.linalg.norm(direction)
    sigma = softplus(density_raw)
    colours = vertex_colours(np.asarray(sh, np.float64), direction)
    transmittance = 1.0
    rgb = np.zeros(3)
    depth = depth_sq = 0.0
    for seg in ray_segments(points, tets, origin, direction, near=near, far=far):
        if transmittance < transmittance_threshold:
            break
        ids = tets[seg.tet]
        lam_in = barycentric(points[ids], origin + seg.t_in * direction)
        lam_out = barycentric(points[ids], origin + seg.t_out * direction)
        sigma0, sigma1 = lam_in @ sigma[ids], lam_out @ sigma[ids]
        colour0, colour1 = lam_in @ colours[ids], lam_out @ colours[ids]
        length = seg.t_out - seg.t_in
        a, b = sigma0 * length, sigma1 * length

        def emission(x, a=a, b=b, c0=colour0, c1=colour1, t_in=seg.t_in, length=length):
            density = a + (b - a) * x  # sigma(x) * length
            transmit = np.exp(-(a * x + 0.5 * (b - a) * x * x))
            weight = density * transmit
            colour = c0 + (c1 - c0) * x
            return np.concatenate([weight * colour, [weight * (t_in + length * x)]])

        integral = quad_vec(emission, 0.0, 1.0, epsabs=1e-12, epsrel=1e-10, limit=400)[0]
        rgb += transmittance * integral[:3]
        depth += transmittance * integral[3]
        psi, one_minus_psi, zeta = segment_psi(a, b)
        depth_sq += transmittance * (seg.t_in**2 * one_minus_psi + seg.t_out**2 * (psi - zeta))
        transmittance *= np.exp(-0.5 * (a + b))
    rgb = rgb + transmittance * np.asarray(background, np.float64)
    if with_depth_sq:
        return rgb, 1.0 - transmittance, depth, depth_sq
    return rgb, 1.0 - transmittance, depth


def render_rays(
    points,
    density_raw,
    sh,
    tets,
    origins,
    directions,
    background=(0, 0, 0),
    transmittance_threshold=1e-4,
    with_depth_sq=False,
    near=0.0,
):
    """Reference for ``radfoam_cl.render_rays``: (rgb (R, 3), alpha (R,), depth (R,)),
    and depth_sq (R,) with ``with_depth_sq``; composited beyond ``near``."""
    results = [
        render_ray(
            points, density_raw, sh, tets, o, d, background, transmittance_threshold, True, near
        )
        for o, d in zip(origins, directions, strict=True)
    ]
    rgb = np.array([r[0] for r in results]).reshape(-1, 3)
    alpha = np.array([r[1] for r in results])
    depth = np.array([r[2] for r in results])
    if with_depth_sq:
        return rgb, alpha, depth, np.array([r[3] for r in results])
    return rgb, alpha, depth


def point_contributions(points, density_raw, tets, origins, directions) -> np.ndarray:
    """Per point, the compositing weight it receives (no transmittance cut-off): each
    segment's weight T (1 - zeta) goes half to its entry point's and half to its exit
    point's barycentrics. The kernel's backward pass reports the same sums."""
    points = np.asarray(points, np.float64)
    sigma = softplus(np.asarray(density_raw, np.float64))
    contribution = np.zeros(len(points))
    for origin, direction in zip(origins, directions, strict=True):
        origin = np.asarray(origin, np.float64)
        direction = np.asarray(direction, np.float64) / np.linalg.norm(direction)
        transmittance = 1.0
        for seg in ray_segments(points, tets, origin, direction):
            ids = tets[seg.tet]
            lam_in = barycentric(points[ids], origin + seg.t_in * direction)
            lam_out = barycentric(points[ids], origin + seg.t_out * direction)
            length = seg.t_out - seg.t_in
            zeta = np.exp(-0.5 * length * (lam_in + lam_out) @ sigma[ids])
            contribution[ids] += 0.5 * transmittance * (1.0 - zeta) * (lam_in + lam_out)
            transmittance *= zeta
    return contribution
