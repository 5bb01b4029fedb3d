"""Float64 reference of the Voronoi field (DESIGN.md section 5), written for clarity.

Independent of the kernel's traversal: the cell sequence along a ray comes from brute
force over *all* sites (the ray starts in the nearest site's cell; in cell i the exit
is the nearest bisector plane with any other site j that the ray moves towards), not
from a Delaunay adjacency. Density and colour are constant per cell; a segment of
optical thickness x = sigma * length contributes alpha = 1 - e^-x. A cell with no
plane ahead (an unbounded hull cell) ends the walk and is not integrated.

Gradients (``render_gradients``) are central finite differences of this reference:
the cell sequence is locally constant, so the composited result is smooth in every
parameter between the (measure-zero) events where a ray changes cells.
"""

from __future__ import annotations

import numpy as np

from .tet_render import softplus, vertex_colours


def cell_segments(points, origin, direction, max_steps=100_000):
    """[(cell, t_in, t_out)] along the ray (unit ``direction``), from t = 0."""
    cell = int(np.argmin(np.linalg.norm(points - origin, axis=1)))
    t_in, segments = 0.0, []
    while len(segments) < max_steps:
        normal = points - points[cell]
        denom = normal @ direction
        ahead = denom > 1e-12 * np.linalg.norm(normal, axis=1)
        if not ahead.any():
            break
        mid = 0.5 * (points + points[cell]) - origin
        t = np.full(len(points), np.inf)
        t[ahead] = np.einsum("ij,ij->i", mid[ahead], normal[ahead]) / denom[ahead]
        following = int(np.argmin(t))
        t_out = max(float(t[following]), t_in)
        segments.append((cell, t_in, t_out))
        cell, t_in = following, t_out
    return segments


def segment_terms(x: float) -> tuple[float, float, float, float]:
    """(alpha, zeta, psi - zeta, 1 - psi) of a constant-density segment of optical
    thickness x: psi = int_0^1 e^{-x u} du is its mean transmittance."""
    alpha = -np.expm1(-x)
    zeta = np.exp(-x)
    if x < 1e-4:  # series: the differences below cancel in float64 too
        return alpha, zeta, x / 2 - x * x / 3, x / 2 - x * x / 6
    psi = alpha / x
    return alpha, zeta, psi - zeta, 1.0 - psi


def render_ray(
    points,
    density_raw,
    sh,
    origin,
    direction,
    background=(0, 0, 0),
    transmittance_threshold=1e-4,
    near=0.0,
    far=np.inf,
):
    """(rgb (3,), alpha, depth, depth_sq) of one ray: front-to-back compositing of
    colour c * alpha, depth t_in alpha + D (psi - zeta) and second moment
    t_in^2 (1 - psi) + t_out^2 (psi - zeta) (t^2 linear along the segment, as the tet
    field takes it), from ``near`` to ``far``."""
    points = np.asarray(points, np.float64)
    direction = np.asarray(direction, np.float64)
    direction = direction / np.linalg.norm(direction)
    origin = np.asarray(origin, np.float64)
    sigma = softplus(np.asarray(density_raw, np.float64))
    colours = vertex_colours(np.asarray(sh, np.float64), direction)
    transmittance, rgb, depth, depth_sq = 1.0, np.zeros(3), 0.0, 0.0
    for cell, t_in, t_out in cell_segments(points, origin, direction):
        if transmittance < transmittance_threshold:
            break
        if t_in >= far:
            break
        t_out = min(t_out, far)
        if t_out <= near:
            continue
        t_in = max(t_in, near)
        length = t_out - t_in
        alpha, zeta, psi_minus_zeta, one_minus_psi = segment_terms(sigma[cell] * length)
        rgb += transmittance * alpha * colours[cell]
        depth += transmittance * (t_in * alpha + length * psi_minus_zeta)
        depth_sq += transmittance * (t_in**2 * one_minus_psi + t_out**2 * psi_minus_zeta)
        transmittance *= zeta
    rgb = rgb + transmittance * np.asarray(background, np.float64)
    return rgb, 1.0 - transmittance, depth, depth_sq


def render_rays(
    points,
    density_raw,
    sh,
    origins,
    directions,
    background=(0, 0, 0),
    transmittance_threshold=1e-4,
    near=0.0,
):
    """Reference for ``render_rays`` on a Voronoi foam: rgb (R, 3), alpha, depth,
    depth_sq (R,)."""
    results = [
        render_ray(points, density_raw, sh, o, d, background, transmittance_threshold, near)
        for o, d in zip(origins, directions, strict=True)
    ]
    return (
        np.array([r[0] for r in results]).reshape(-1, 3),
        np.array([r[1] for r in results]),
        np.array([r[2] for r in results]),
        np.array([r[3] for r in results]),
    )


def weighted_outputs(points, density_raw, sh, origins, directions, weights, near=0.0):
    """sum of weights * (rgb, alpha, depth, depth_sq): a scalar whose gradient is the
    vector-Jacobian product with that cotangent. ``weights``: (grad_rgb (R, 3),
    grad_alpha (R,), grad_depth (R,), grad_depth_sq (R,))."""
    rgb, alpha, depth, depth_sq = render_rays(
        points, density_raw, sh, origins, directions, transmittance_threshold=0.0, near=near
    )
    grad_rgb, grad_alpha, grad_depth, grad_depth_sq = weights
    return float(
        (grad_rgb * rgb).sum()
        + (grad_alpha * alpha).sum()
        + (grad_depth * depth).sum()
        + (grad_depth_sq * depth_sq).sum()
    )


def render_gradients(points, density_raw, sh, origins, directions, weights, near=0.0, h=1e-6):
    """Central differences of ``weighted_outputs``: (grad_points (N, 3),
    grad_density_raw (N,), grad_sh (N, K, 3))."""
    arrays = [np.array(a, np.float64) for a in (points, density_raw, sh)]
    grads = [np.zeros_like(a) for a in arrays]

    def value():
        return weighted_outputs(*arrays, origins, directions, weights, near)

    for array, grad in zip(arrays, grads, strict=True):
        flat, out = array.reshape(-1), grad.reshape(-1)
        for k in range(flat.size):
            keep = flat[k]
            flat[k] = keep + h
            plus = value()
            flat[k] = keep - h
            minus = value()
            flat[k] = keep
            out[k] = (plus - minus) / (2 * h)
    return tuple(grads)
