"""Float64 reference of the depth quantiles (cl/depth_quantiles.h), for tests only.

D(q) is where the transmittance along a ray falls to q: the optical depth from ``near``,
tau(t) = int sigma, reaches -ln q. Here the ray's density pieces come from the fields'
own references (tet_render's brute-force clipping with 3D barycentrics; voronoi_render's
brute-force cell sequence), tau is summed piece by piece, and the crossing is found by
bracketing root search (scipy's brentq), not by the kernel's closed-form root.
Gradients are central finite differences of a weighted sum of the depths: D is smooth
in every parameter while the piece sequence stays the same.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq

from .tet_render import barycentric, ray_segments, softplus
from .voronoi_render import cell_segments


def tet_pieces(points, density_raw, tets, origin, direction, near=0.0):
    """[(t_in, t_out, sigma_in, sigma_out)] of the tet field along the ray."""
    sigma = softplus(np.asarray(density_raw, np.float64))
    pieces = []
    for seg in ray_segments(points, tets, origin, direction, near=near):
        ids = tets[seg.tet]
        lam_in = barycentric(points[ids], origin + seg.t_in * direction)
        lam_out = barycentric(points[ids], origin + seg.t_out * direction)
        pieces.append((seg.t_in, seg.t_out, lam_in @ sigma[ids], lam_out @ sigma[ids]))
    return pieces


def voronoi_pieces(points, density_raw, origin, direction, near=0.0):
    """The same for the Voronoi field (constant density per cell, the last unbounded
    cell not integrated)."""
    sigma = softplus(np.asarray(density_raw, np.float64))
    pieces = []
    for cell, t_in, t_out in cell_segments(points, origin, direction):
        if t_out <= near:
            continue
        pieces.append((max(t_in, near), t_out, sigma[cell], sigma[cell]))
    return pieces


def _tau_within(t, t_in, t_out, sigma_in, sigma_out) -> float:
    """Optical depth of the piece from t_in to t (density linear in t)."""
    s = t - t_in
    length = t_out - t_in
    slope = (sigma_out - sigma_in) / length if length > 0 else 0.0
    return sigma_in * s + 0.5 * slope * s * s


def quantile_depths(pieces, levels, transmittance_threshold=0.0) -> np.ndarray:
    """D for each transmittance level in ``levels``; NaN where the ray ends (or its walk
    stops at the threshold, as the kernels' does) before the transmittance gets there."""
    out = np.full(len(levels), np.nan)
    tau = 0.0
    for t_in, t_out, sigma_in, sigma_out in pieces:
        if np.exp(-tau) < transmittance_threshold:
            break
        piece_tau = _tau_within(t_out, t_in, t_out, sigma_in, sigma_out)
        piece = (t_in, t_out, sigma_in, sigma_out)
        for k, level in enumerate(levels):
            target = -np.log(level) - tau
            if np.isnan(out[k]) and 0.0 <= target <= piece_tau and t_out > t_in:

                def excess(t, target=target, piece=piece):
                    return _tau_within(t, *piece) - target

                out[k] = t_in if target == 0.0 else brentq(excess, t_in, t_out, xtol=1e-14)
        tau += piece_tau
    return out


def weighted_quantile_depths(pieces_of, params, rays, levels, weights) -> float:
    """sum over rays and levels of weights * D (unreached depths count 0): a scalar
    whose gradient is the VJP with that cotangent. ``pieces_of(params, origin,
    direction)`` gives a ray's pieces."""
    total = 0.0
    for (origin, direction), ray_levels, ray_weights in zip(rays, levels, weights, strict=True):
        depths = quantile_depths(pieces_of(params, origin, direction), ray_levels)
        total += float(np.nansum(ray_weights * depths))
    return total


def quantile_gradients(pieces_of, params, rays, levels, weights, h=1e-6):
    """Central differences of weighted_quantile_depths with respect to each array in
    ``params`` (a list of float64 arrays, perturbed in place and restored)."""
    grads = [np.zeros_like(a) for a in params]
    for array, grad in zip(params, grads, strict=True):
        flat, out = array.reshape(-1), grad.reshape(-1)
        for k in range(flat.size):
            keep = flat[k]
            flat[k] = keep + h
            plus = weighted_quantile_depths(pieces_of, params, rays, levels, weights)
            flat[k] = keep - h
            minus = weighted_quantile_depths(pieces_of, params, rays, levels, weights)
            flat[k] = keep
            out[k] = (plus - minus) / (2 * h)
    return grads
