"""Float64 reference of rendering with inserted objects (radfoam_cl/objects.py), by
recursion: the foam is composited up to the nearest object (reference/tet_render.py with
a far distance), then the branch the material makes is rendered the same way from the
hit point. Written for clarity: the kernel keeps branches on a stack instead."""

from __future__ import annotations

import numpy as np

from ..objects import Glass, Mirror, Opaque, Plane, Sphere
from .tet_render import render_ray


def intersect(obj, origin, direction, t_min):
    """Distance to ``obj`` along the ray beyond t_min (inf if none)."""
    if isinstance(obj, Sphere):
        oc = origin - np.asarray(obj.center, np.float64)
        b = oc @ direction
        disc = b * b - (oc @ oc - obj.radius**2)
        if disc < 0:
            return np.inf
        for t in (-b - np.sqrt(disc), -b + np.sqrt(disc)):
            if t > t_min:
                return t
        return np.inf
    normal = np.asarray(obj.normal, np.float64)
    normal = normal / np.linalg.norm(normal)
    denom = normal @ direction
    if denom == 0:
        return np.inf
    t = (np.asarray(obj.point, np.float64) - origin) @ normal / denom
    if not t > t_min:
        return np.inf
    offset = origin + t * direction - np.asarray(obj.point, np.float64)
    if obj.radius is not None and offset @ offset > obj.radius**2:
        return np.inf
    if obj.size is not None:
        u = np.asarray(obj.u_axis, np.float64) if obj.u_axis is not None else None
        u = _in_plane_u(normal, u)
        v = np.cross(normal, u)
        half = np.asarray(obj.size, np.float64) / 2
        if abs(offset @ u) > half[0] or abs(offset @ v) > half[1]:
            return np.inf
    return t


def _in_plane_u(normal, u):
    if u is None:
        helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
        u = np.cross(normal, helper)
    else:
        u = u - (u @ normal) * normal
    return u / np.linalg.norm(u)


def normal_at(obj, point):
    if isinstance(obj, Sphere):
        return (point - np.asarray(obj.center, np.float64)) / obj.radius
    normal = np.asarray(obj.normal, np.float64)
    return normal / np.linalg.norm(normal)


def fresnel(d, n, eta):
    """(reflectance, refracted direction or None) at an interface, n facing the ray."""
    cos_i = -(n @ d)
    sin2_t = eta * eta * (1 - cos_i * cos_i)
    if sin2_t >= 1:
        return 1.0, None
    cos_t = np.sqrt(1 - sin2_t)
    rs = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    rp = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    t = eta * d + (eta * cos_i - cos_t) * n
    return 0.5 * (rs * rs + rp * rp), t / np.linalg.norm(t)


def tet_piece(points, density_raw, sh, tets):
    """The tet field's reference render of a ray up to ``far``: (rgb, alpha, depth)."""

    def piece(origin, direction, far):
        return render_ray(points, density_raw, sh, tets, origin, direction, (0, 0, 0), 0.0,
                          far=far)  # fmt: skip

    return piece


def voronoi_piece(points, density_raw, sh):
    """The same for the Voronoi field."""
    from .voronoi_render import render_ray as render_cells

    def piece(origin, direction, far):
        return render_cells(points, density_raw, sh, origin, direction, (0, 0, 0), 0.0,
                            far=far)[:3]  # fmt: skip

    return piece


def render_ray_with_objects(
    piece, origin, direction, objects, background=(0, 0, 0), max_bounces=8,
    surface_epsilon=1e-5,
):  # fmt: skip
    """(rgb (3,), alpha, depth) of one ray through a field whose reference render up to a
    distance is ``piece(origin, direction, far)`` (tet_piece, voronoi_piece): alpha is
    1 - the background's share (its mean over the channels), depth along the primary
    ray up to its first object."""
    background = np.asarray(background, np.float64)
    share = np.zeros(3)
    primary_depth = [0.0]

    def branch(o, d, weight, bounces, primary):
        nonlocal share
        hits = [intersect(obj, o, d, 0.0 if primary else surface_epsilon) for obj in objects]
        k = int(np.argmin(hits)) if hits else -1
        t_hit = hits[k] if hits else np.inf
        rgb, alpha, depth = piece(o, d, t_hit)
        if primary:
            primary_depth[0] = depth
        colour = weight * rgb
        w = weight * (1 - alpha)
        if not np.isfinite(t_hit):
            share = share + w
            return colour
        if bounces >= max_bounces:
            return colour
        obj, p = objects[k], o + t_hit * d
        material = obj.material
        if isinstance(material, Opaque):
            albedo = np.asarray(material.colour, np.float64)
            if material.checker > 0:
                parity = int(np.sum(np.floor(p / material.checker))) & 1
                albedo = np.asarray(material.colour2 if parity else material.colour, np.float64)
            return colour + w * albedo
        n = normal_at(obj, p)
        entering = n @ d < 0
        n = n if entering else -n
        reflected = d + 2 * (-(n @ d)) * n
        reflected /= np.linalg.norm(reflected)
        tint = np.asarray(material.tint, np.float64)
        if isinstance(material, Mirror):
            return colour + branch(p, reflected, w * tint, bounces + 1, False)
        assert isinstance(material, Glass)
        reflectance, refracted = fresnel(d, n, 1 / material.ior if entering else material.ior)
        out = colour + branch(p, reflected, w * tint * reflectance, bounces + 1, False)
        if refracted is not None:
            out = out + branch(p, refracted, w * tint * (1 - reflectance), bounces + 1, False)
        return out

    direction = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    rgb = branch(np.asarray(origin, np.float64), direction, np.ones(3), 0, True)
    return rgb + share * background, 1 - share.mean(), primary_depth[0]


__all__ = ["Glass", "Mirror", "Opaque", "Plane", "Sphere", "render_ray_with_objects",
           "tet_piece", "voronoi_piece"]  # fmt: skip
