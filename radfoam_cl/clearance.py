"""Free space in front of the training cameras and between them
(TrainConfig.camera_clearance).

New views are taken where the training cameras are and between them, and what such a
camera sees right in front of its lens is empty: a camera does not sit inside an
object. Without a rule for that space, the views from across the scene paint what lies
behind it (a far floor) onto cells beside the training cameras. Those cells lie outside
the nearby cameras' frusta, so no view contradicts them, and a new camera between the
training cameras then looks through them or sits in them (benchmarks/README.md,
sessions 18-20).

The cleared space: along the camera graph (each camera joined to its nearest ones), what
the cameras at either end of a segment would see from there (their frusta moved along
it) out to a depth, and a small ball around each point of the graph. Only what they
would see: the ground under a low camera, outside every view from there, stays out.
"""

from __future__ import annotations

import numpy as np

# Each camera is joined to this many nearest cameras...
NEIGHBOURS = 6
# ...unless the segment is longer than this many times the median nearest-camera
# distance: then the two are not neighbours on one capture path, and the line between
# them may pass through the scene.
LONGEST_SEGMENT = 2.5
# The ball around the graph (the camera's body): this share of the cleared depth.
BALL_SHARE = 0.25


def camera_graph(centres: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points along the camera graph no more than ``spacing`` apart: every camera centre,
    and points on each segment to one of its NEIGHBOURS nearest cameras. Returns (S, 3)
    positions and (S, 2) the cameras at the ends of each one's segment (a camera's own
    centre: itself twice)."""
    from scipy.spatial import cKDTree

    centres = np.asarray(centres, dtype=np.float64)
    own = np.repeat(np.arange(len(centres))[:, None], 2, axis=1)
    if len(centres) < 2:
        return centres.copy(), own
    k = min(NEIGHBOURS, len(centres) - 1)
    distance, index = cKDTree(centres).query(centres, k=k + 1)
    distance, index = distance[:, 1:], index[:, 1:]
    longest = LONGEST_SEGMENT * float(np.median(distance[:, 0]))
    positions, ends = [centres], [own]
    for a in range(len(centres)):
        for b, length in zip(index[a], distance[a], strict=True):
            if (a > b and a in index[b]) or length > longest or length == 0.0:
                continue  # sampled from b already; too long; the same place
            steps = int(np.ceil(length / spacing))
            fractions = np.arange(1, steps)[:, None] / steps
            positions.append(centres[a] + fractions * (centres[b] - centres[a]))
            ends.append(np.tile([a, b], (len(fractions), 1)))
    return np.concatenate(positions), np.concatenate(ends)


def view_frusta(cameras) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What each camera sees, from the rays that bound its view (camera_frame_rays):
    (C, 3, 3) world-to-camera rotations; (C, 4) the bounds of x / z and y / z over those
    rays (the image rectangle of a pinhole camera), NaN for a camera with rays at or
    behind its image plane (a wide fisheye, a panorama); and (C,) the cosine of its
    widest ray from the optical axis, which bounds what those see."""
    rotations, bounds, cosines = [], [], []
    for camera in cameras:
        rotation = camera.c2w[:3, :3]
        local = camera_frame_rays(camera)  # x right, y down, z forward
        local = local / np.linalg.norm(local, axis=1, keepdims=True)
        z = local[:, 2]
        if (z > 1e-6).all():
            x, y = local[:, 0] / z, local[:, 1] / z
            bounds.append([x.min(), x.max(), y.min(), y.max()])
        else:
            bounds.append([np.nan] * 4)
        rotations.append(rotation.T)
        cosines.append(float(z.min()))
    return np.array(rotations), np.array(bounds), np.array(cosines)


def camera_frame_rays(camera) -> np.ndarray:
    """(R, 3) camera-frame directions that bound the camera's rays: a pinhole camera's
    four corner pixels (its bounds and widest ray; its every ray, Camera.rays, would
    take seconds for a few hundred photos of a few megapixels), a ray table whole."""
    if camera.ray_table is not None:
        return np.asarray(camera.ray_table, dtype=np.float64)
    x = (np.array([0.5, camera.width - 0.5]) - camera.cx) / camera.fx
    y = (np.array([0.5, camera.height - 0.5]) - camera.cy) / camera.fy
    xs, ys = np.meshgrid(x, y)
    return np.stack([xs.ravel(), ys.ravel(), np.ones(4)], axis=1)


class CameraClearance:
    """The cleared space of ``cameras`` out to ``depth``: the points within ``depth`` of
    a point of the camera graph and in the view of a camera at either end of its
    segment (that camera's frustum moved there), or within BALL_SHARE of ``depth`` of
    it. Built once per run (the cameras' rays, the graph); ``mask`` per mesh."""

    def __init__(self, cameras, depth: float):
        from scipy.spatial import cKDTree

        self.depth = float(depth)
        self.rotations, self.bounds, self.cosines = view_frusta(cameras)
        centres = np.array([camera.centre for camera in cameras]).reshape(-1, 3)
        # Graph points at most a tenth of the depth apart: none is missed by more than
        # a twentieth of it.
        self.tree = None  # no graph for no depth: nothing is cleared
        if self.depth > 0.0 and len(centres):
            self.positions, self.ends = camera_graph(centres, self.depth / 10.0)
            self.tree = cKDTree(self.positions)

    def mask(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which of ``points`` lie in the cleared space."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        mask = np.zeros(len(points), dtype=bool)
        if len(points) == 0 or self.tree is None:
            return mask
        # The few points near the graph first, then each one's graph points in reach.
        distance, _ = self.tree.query(points, k=1, distance_upper_bound=self.depth)
        candidates = np.nonzero(np.isfinite(distance))[0]
        if len(candidates) == 0:
            return mask
        near = self.tree.query_ball_point(points[candidates], self.depth)
        counts = np.array([len(found) for found in near])
        point = np.repeat(candidates, counts)
        sample = np.concatenate([np.asarray(found, dtype=np.int64) for found in near])
        offset = points[point] - self.positions[sample]
        inside = np.linalg.norm(offset, axis=1) <= BALL_SHARE * self.depth
        for end in range(2):
            inside |= self._in_view(self.ends[sample, end], offset)
        mask[point[inside]] = True
        return mask

    def _in_view(self, camera: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """Whether each offset from a graph point is in the view of ``camera`` there."""
        x, y, z = np.einsum("nij,nj->ni", self.rotations[camera], offset).T
        box = self.bounds[camera]
        with np.errstate(invalid="ignore"):
            in_frame = (
                (z > 0)
                & (x >= box[:, 0] * z) & (x <= box[:, 1] * z)
                & (y >= box[:, 2] * z) & (y <= box[:, 3] * z)
            )  # fmt: skip
        in_cone = z >= np.linalg.norm(offset, axis=1) * self.cosines[camera]
        return np.where(np.isnan(box[:, 0]), in_cone, in_frame)


# A point is in a swept view's free space when it is nearer than the surface that view
# saw at its pixel by this many of the sweep's plane spacings, in inverse depth (the
# depths' own resolution: 4 spacings put a far floor's free space out to ~70% of its
# distance and a near surface's to ~93% on the suite's 360-degree scenes) ...
FREE_SPACE_PLANES = 4.0
# ... in at least this many views: one view's wrong depth does not carve a surface away.
FREE_SPACE_VOTES = 2
# The surface a pixel saw is the nearest consistent depth within this many pixels of it
# (working resolution): a point beside an object's silhouette is not carved through the
# background behind it.
FREE_SPACE_RADIUS = 2


class StereoFreeSpace:
    """The space the plane-sweep stereo views (data/stereo.py) saw through: points
    nearer than the consistent surface at their pixel, in at least FREE_SPACE_VOTES of
    the views. Only where a view has a consistent depth: an untextured surface, or a
    pixel the views disagree on, carves nothing. ``mask`` per mesh, as CameraClearance."""

    def __init__(
        self,
        depth_views,
        inverse_depth_step: float,
        planes: float = FREE_SPACE_PLANES,
        votes: int = FREE_SPACE_VOTES,
        radius: int = FREE_SPACE_RADIUS,
    ):
        from scipy.ndimage import maximum_filter

        self.margin = float(planes) * float(inverse_depth_step)
        self.votes = int(votes)
        self.views = []
        for view in depth_views:
            seen = np.isfinite(view.depth)
            inverse = np.where(seen, 1.0 / np.where(seen, view.depth, 1.0), -np.inf)
            nearest = maximum_filter(inverse, size=2 * radius + 1, mode="nearest")
            self.views.append((view, np.where(seen, nearest, np.nan)))

    def mask(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which of ``points`` lie in the swept views' free space."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        votes = np.zeros(len(points), dtype=np.int32)
        for view, surface_inverse in self.views:
            surface, z = view.sample(surface_inverse, points)
            with np.errstate(invalid="ignore", divide="ignore"):
                votes += 1.0 / z - surface > self.margin  # NaN (not seen): no vote
        return votes >= self.votes
