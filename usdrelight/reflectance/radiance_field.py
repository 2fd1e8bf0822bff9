"""The captured radiance of the scene under one lighting condition i, queried at scene points.

Paper section 5.2.1: the radiance of a scene point comes "from either I_i (when visible in I_i) or
LL_i (when not visible in I_i)". Here LL_i is used in its back-projected form (the per-triangle
atlas of the radiance stage, carried by the proxy meshes' st), and rays that leave the scene read
the probe's distant radiance (its lat-long map where the position map says *distant*).

Also: cosine-weighted hemisphere gathering of irradiance at points (Embree), for the initial
estimate ρ_d = L_r / ∫ L_i cos θ dω (eq. 2), and the seen distant radiance's nearest-seen extension
into the directions the sphere did not see (:func:`filled_distant_map`). The fit of those
directions to the surfaces the sphere saw lit is sky/sky_fit.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.io.color import REC709_LUMINANCE
from usdrelight.radiance.backprojection import ViewImage
from usdrelight.radiance.latlong_registration import OCCLUSION_MARGIN
from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.optics import latlong
from usdrelight.optics.camera import project_points
from usdrelight.optics.image_sampling import bilinear_sample

#: Hemisphere samples per point for the initial estimate (stratified, cosine-weighted).
DEFAULT_HEMISPHERE_SAMPLES = 1024  # Monte Carlo budget, not tuned


@dataclass
class Atlas:
    """A back-projected radiance atlas and where each triangle's corners lie in it."""

    radiance: np.ndarray  # (h, w, 3) float32
    known: np.ndarray  # (h, w) bool
    corner_st: np.ndarray  # (T, 3, 2) USD st (origin bottom-left) of each global triangle's corners

    def lookup(self, triangle: np.ndarray, barycentric: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Radiance (n, 3) and known (n,) at points given by triangle ids and barycentrics (u, v)."""
        corners = self.corner_st[triangle]  # (n, 3, 2)
        u, v = barycentric[:, :1], barycentric[:, 1:]
        st = corners[:, 0] * (1 - u - v) + corners[:, 1] * u + corners[:, 2] * v
        height, width = self.known.shape
        pixels = np.stack([st[:, 0] * width, (1.0 - st[:, 1]) * height], axis=1)
        return bilinear_sample(self.radiance, pixels, self.known)

    def triangle_values(self, values: np.ndarray) -> np.ndarray:
        """(T, 3) ``values`` (per-triangle means, NaN where none) with each NaN row that has a proxy
        replaced by the atlas at the triangle's centroid (a filled triangle's texels are uniform)."""
        values = np.array(values, dtype=np.float64)
        missing = np.flatnonzero(~np.all(np.isfinite(values), axis=1) & np.all(np.isfinite(self.corner_st), axis=(1, 2)))
        if missing.size:
            centroid, known = self.lookup(missing, np.full((missing.size, 2), 1.0 / 3.0))
            values[missing[known]] = centroid[known]
        return values


@dataclass
class SidedAtlas:
    """An atlas whose unmeasured texels on some triangles read a radiance that depends on the side
    they are seen from, instead of the radiance stage's fill (:func:`unmeasured_radiance`).

    The fill continues a surface's measured neighbours (backprojection.fill_unknown): right for a
    strip of wall just outside the probe's view, wrong for a face turned away from every
    camera, which it lights like its lit neighbours. One value per triangle cannot hold both sides
    of a wall or a box face (one lit by the room, the other by the outdoors or the box's inside):
    the side is the one the looking point is on.
    """

    atlas: Atlas  # every texel valued (the fill where unmeasured)
    measured: np.ndarray  # (h, w) bool: the texels a camera or the sphere measured
    front: np.ndarray  # (T, 3) unmeasured radiance seen from the side the face normal points to (NaN: the fill)
    back: np.ndarray  # (T, 3) the same from the other side

    def __post_init__(self):
        self._measured = Atlas(self.atlas.radiance, self.measured, self.atlas.corner_st)
        self._replaced = np.all(np.isfinite(self.front), axis=1) & np.all(np.isfinite(self.back), axis=1)

    def lookup(self, triangle: np.ndarray, barycentric: np.ndarray, front_side: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`Atlas.lookup`; ``front_side`` (n,) bool: the looking point is on the normal's side
        (None: the fill everywhere)."""
        values, known = self.atlas.lookup(triangle, barycentric)
        if front_side is None:
            return values, known
        index = np.flatnonzero(self._replaced[triangle])
        if index.size:
            measured_values, measured = self._measured.lookup(triangle[index], barycentric[index])
            side = np.where(np.asarray(front_side)[index, None], self.front[triangle[index]], self.back[triangle[index]])
            values[index] = np.where(measured[:, None], measured_values, side)
            known[index] = True
        return values, known


@dataclass
class DistantRadiance:
    """The probe's lat-long map restricted to the directions it saw as distant (world axes)."""

    radiance: np.ndarray  # (H, W, 3) float32
    valid: np.ndarray  # (H, W) bool (distant and valid)
    up_axis: str = "Y"
    # an estimate of the directions the sphere did not see (sky_fit.fit_unseen_sky's map on the same
    # grid, read where ``valid`` is False) and of a compact source among them (a sun: its unit
    # direction, towards it, and its irradiance (3,) on a plane facing it); None: the nearest-seen
    # extrapolation (:func:`filled_distant_map`) and no source
    unseen: np.ndarray | None = None
    source_direction: np.ndarray | None = None
    source_irradiance: np.ndarray | None = None

    def lookup(self, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        height, width = self.valid.shape
        pixels = latlong.directions_to_latlong_pixels(directions, width, height, up_axis=self.up_axis)
        # nearest texel: the mask must not bleed into geometry directions
        x = np.clip(pixels[:, 0].astype(np.int64), 0, width - 1)
        y = np.clip(pixels[:, 1].astype(np.int64), 0, height - 1)
        return self.radiance[y, x], self.valid[y, x]


@dataclass
class RadianceField:
    """Radiance of scene points under one lighting condition (view first, then atlas, then distant)."""

    scene: SceneMesh
    caster: RayCaster
    view: ViewImage | None
    atlas: Atlas | None
    distant: DistantRadiance | None

    def surface_radiance(self, points: np.ndarray, triangle: np.ndarray, barycentric: np.ndarray,
                         viewers: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(n, 3) radiance, (n,) known, (n,) source (1 view, 2 atlas, 0 unknown) at surface points;
        ``viewers`` (n, 3): where each point is looked at from (the side a :class:`SidedAtlas` reads)."""
        n = len(points)
        values = np.zeros((n, 3), dtype=np.float32)
        source = np.zeros(n, dtype=np.uint8)
        if self.view is not None and n:
            seen, view_values = self.view_radiance(points)
            values[seen], source[seen] = view_values[seen], 1
        remaining = np.flatnonzero(source == 0)
        if self.atlas is not None and remaining.size:
            if isinstance(self.atlas, SidedAtlas) and viewers is not None:
                towards = np.asarray(viewers, dtype=np.float64)[remaining] - points[remaining]
                front = np.einsum("ij,ij->i", towards, self.scene.face_normals[triangle[remaining]]) > 0
                atlas_values, known = self.atlas.lookup(triangle[remaining], barycentric[remaining], front)
            else:
                atlas_values, known = self.atlas.lookup(triangle[remaining], barycentric[remaining])
            values[remaining[known]], source[remaining[known]] = atlas_values[known], 2
        return values, source > 0, source

    def view_radiance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) seen by the input view (in frame, unoccluded) and its radiance (n, 3) there."""
        view = self.view
        pixels, in_front = project_points(points, view.intrinsics, view.camera_rotation, view.camera_center)
        segment = points - view.camera_center
        length = np.linalg.norm(segment, axis=1)
        check = np.flatnonzero(in_front & (length > 0))
        blocked = self.caster.occluded(np.broadcast_to(view.camera_center, (check.size, 3)),
                                       segment[check] / length[check, None], length[check] * (1.0 - OCCLUSION_MARGIN))
        visible = np.zeros(len(points), dtype=bool)
        visible[check[~blocked]] = True
        values, sampled = bilinear_sample(view.radiance, np.where(visible[:, None], pixels, np.nan), view.valid)
        return visible & sampled, values

    def incoming(self, origins: np.ndarray, directions: np.ndarray, t_min: float
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Radiance (n, 3) arriving at ``origins`` from ``directions`` and whether it is known (n,)."""
        hits = self.caster.intersect(origins, directions, t_min=t_min)
        values = np.zeros((len(origins), 3), dtype=np.float32)
        known = np.zeros(len(origins), dtype=bool)
        index = np.flatnonzero(hits.hit)
        if index.size:
            surface, surface_known, _ = self.surface_radiance(hits.points[index], hits.triangle[index],
                                                              hits.barycentric[index], origins[index])
            values[index], known[index] = surface, surface_known
        escaped = np.flatnonzero(~hits.hit)
        if escaped.size and self.distant is not None:
            far, far_known = self.distant.lookup(directions[escaped])
            values[escaped], known[escaped] = far, far_known
        return values, known


def cosine_hemisphere(normals: np.ndarray, samples: int, rng: np.random.Generator) -> np.ndarray:
    """(n, samples, 3) cosine-distributed unit directions about each normal (stratified per point)."""
    side = int(np.ceil(np.sqrt(samples)))
    i, j = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    u1 = ((i.ravel()[:samples] + rng.random((len(normals), samples))) / side)
    u2 = ((j.ravel()[:samples] + rng.random((len(normals), samples))) / side)
    radius = np.sqrt(u1)
    phi = 2.0 * np.pi * u2
    local = np.stack([radius * np.cos(phi), radius * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - u1))], axis=-1)
    tangent, bitangent = tangent_frames(normals)
    return (local[..., :1] * tangent[:, None] + local[..., 1:2] * bitangent[:, None] + local[..., 2:] * normals[:, None])


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit tangent and bitangent (n, 3) of each unit normal (n, 3): (tangent, bitangent, normal)
    is a right-handed orthonormal frame."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    tangent = np.cross(normals, helper)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return tangent, np.cross(normals, tangent)


def irradiance(field: RadianceField, points: np.ndarray, normals: np.ndarray, *,
               samples: int = DEFAULT_HEMISPHERE_SAMPLES, seed: int = 0, t_min: float = 1e-4
               ) -> tuple[np.ndarray, np.ndarray]:
    """E(p) = ∫_Ω L_i(p, ω) cos θ dω ≈ π · mean of L_i over cosine-distributed ω (eq. 2's denominator).

    Unknown incoming radiance is left out and the estimate renormalised over the known samples
    (reported as the known fraction): treating it as zero would bias albedos up.
    returns : irradiance (n, 3), known fraction (n,)
    """
    rng = np.random.default_rng(seed)
    directions = cosine_hemisphere(normals, samples, rng).reshape(-1, 3)
    origins = np.repeat(points, samples, axis=0)
    values, known = field.incoming(origins, directions, t_min)
    values = values.reshape(len(points), samples, 3)
    known = known.reshape(len(points), samples)
    count = known.sum(axis=1)
    mean = np.where(count[:, None] > 0, (values * known[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None], np.nan)
    return np.pi * mean, count / samples


def _sample_triangle_points(corners: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Uniform points on triangles (n, 3, 3): points (n, 3) and their barycentrics (n, 2)."""
    barycentric = _uniform_barycentrics(len(corners), rng)
    return _interpolate(corners, barycentric), barycentric


def irradiance_importance(field: RadianceField, points: np.ndarray, normals: np.ndarray, triangle_power: np.ndarray,
                          *, samples: int = 2048, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """E(p) = ∫ L cos θ dω, split into the scene's surfaces and the distant radiance.

    Surfaces (area form, next-event estimation): E_s = Σ_k L(x_k) cos θ_p cos θ_x V / (d² p(x_k)) /
    K with points x_k drawn on triangles in proportion to their power L̄_t A_t (``triangle_power``),
    uniformly within a triangle (p = L̄_t / Σ L̄A). A small bright emitter -- the ceiling light --
    then gets most samples instead of <1% of a cosine hemisphere's (the same reason the paper
    importance-samples its textured area lights, section 5.2.3).
    Distant: an explicit sum over the probe's distant lat-long pixels, E_d = Σ_j L_j cos θ_j Ω_j V_j.
    Both are deterministic for a fixed seed. returns : E (n, 3), fraction of power-weighted
    surface samples whose radiance was known (n,), fraction of E (luminance) that comes from sky
    directions the sphere did not see (extrapolated) (n,)
    """
    rng = np.random.default_rng(seed)
    scene, caster = field.scene, field.caster
    power = np.where(np.isfinite(triangle_power), triangle_power, 0.0)
    probability = power / power.sum()
    count = len(points)
    # all points' samples at once (k points x samples rays per Embree call, in blocks of points)
    triangles = rng.choice(scene.triangle_count, size=(count, samples), p=probability)
    targets, barycentric = _sample_triangle_points(scene.triangle_vertices[triangles.ravel()], rng)
    targets = targets.reshape(count, samples, 3)
    offset = targets - points[:, None, :]
    distance = np.linalg.norm(offset, axis=2)
    direction = offset / distance[..., None]
    cos_p = np.einsum("nsj,nj->ns", direction, normals)
    cos_x = np.abs(np.einsum("nsj,nsj->ns", scene.face_normals[triangles], direction))
    origins = np.broadcast_to(points[:, None, :], offset.shape).reshape(-1, 3)
    front = (cos_p > 0).ravel()
    visible = np.zeros(count * samples, dtype=bool)
    check = np.flatnonzero(front)
    visible[check] = ~caster.occluded(origins[check], direction.reshape(-1, 3)[check],
                                      distance.ravel()[check] * (1.0 - OCCLUSION_MARGIN), t_min=1e-4)
    radiance, known, _ = field.surface_radiance(targets.reshape(-1, 3), triangles.ravel(), barycentric, origins)
    density = (probability[triangles] / scene.areas[triangles]).ravel()  # p(x) per unit area
    weight = np.where(visible & known, (cos_p * cos_x / np.maximum(distance**2, 1e-12)).ravel() / density, 0.0)
    total = (weight[:, None] * radiance).reshape(count, samples, 3).sum(axis=1) / samples
    chosen = probability[triangles]
    known_fraction = (known.reshape(count, samples) * chosen).sum(axis=1) / np.maximum(chosen.sum(axis=1), 1e-300)
    if field.distant is not None:
        distant, extrapolated = _distant_irradiance(field, points, normals)
        total += distant
    else:
        extrapolated = np.zeros((len(points), 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        extrapolated_fraction = np.nan_to_num((extrapolated @ REC709_LUMINANCE) / (total @ REC709_LUMINANCE))
    return total, known_fraction, extrapolated_fraction


#: Resolution of the (filled) distant map integrated explicitly for irradiance.
DISTANT_INTEGRATION_WIDTH = 128  # quadrature budget, not tuned


def filled_distant_map(distant: DistantRadiance, width: int = DISTANT_INTEGRATION_WIDTH) -> tuple[np.ndarray, np.ndarray]:
    """The distant radiance everywhere on a width x width/2 lat-long grid, and where it was seen.

    A point on a wall sees the sky through a window in directions the sphere did not (parallax):
    the sphere's distant radiance is box-downsampled, then extrapolated into unseen directions from
    the nearest seen ones (repeated neighbour averaging). Sky brightness varies smoothly; a sun the
    sphere did not see cannot be recovered this way (see the materials stage's outlier rejection).
    returns : radiance (h, w, 3), seen (h, w) bool
    """
    source_height, source_width = distant.valid.shape
    factor = max(1, source_width // width)
    height = source_height // factor
    width = source_width // factor
    valid = distant.valid[: height * factor, : width * factor].reshape(height, factor, width, factor)
    radiance = distant.radiance[: height * factor, : width * factor].reshape(height, factor, width, factor, 3)
    count = valid.sum(axis=(1, 3))
    seen = count > 0
    if distant.unseen is not None:  # an estimate of the unseen directions: the block's mean over all its pixels
        unseen = distant.unseen[: height * factor, : width * factor].reshape(height, factor, width, factor, 3)
        return np.where(valid[..., None], radiance, unseen).mean(axis=(1, 3)), seen
    total = (radiance * valid[..., None]).sum(axis=(1, 3))
    filled = np.where(seen[..., None], total / np.maximum(count, 1)[..., None], 0.0)
    known = seen.copy()
    if not known.any():
        return filled, seen
    for _ in range(width):  # grows by one pixel per pass (longitude wraps around)
        if known.all():
            break
        neighbours = np.zeros_like(filled)
        weights = np.zeros(known.shape)
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            shifted_known = np.roll(known, dx, axis=1)
            shifted_values = np.roll(filled, dx, axis=1)
            if dy:
                shifted_known = np.roll(shifted_known, dy, axis=0)
                shifted_values = np.roll(shifted_values, dy, axis=0)
                edge = 0 if dy > 0 else -1
                shifted_known[edge] = False  # no wrap across the poles
            neighbours += shifted_values * shifted_known[..., None]
            weights += shifted_known
        grow = ~known & (weights > 0)
        filled[grow] = neighbours[grow] / weights[grow][:, None]
        known = known | grow
    return filled, seen


def sky_visibility(caster: RayCaster, points: np.ndarray, normals: np.ndarray, width: int, *, up_axis: str = "Y",
                   pixels: np.ndarray | None = None, t_min: float = 1e-4, coarse: bool = False
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The open sky each point sees, on a width x width/2 lat-long grid (pixel centres).

    points, normals : (n, 3) world; pixels : optional (m,) flat row-major pixel ids to test (default
    all). Pixel j irradiates point i with E_ij = L_j cos θ_ij Ω_j V_ij (V: the ray from the point
    towards the pixel's centre leaves the scene).
    coarse : test a grid of half the width first, then only the pixels within one coarse pixel of
        an open coarse one (~4x fewer rays in a room lit through windows). An opening that no
        coarse ray from a point finds (one narrower than 2 pixels of ``width`` seen from it) is
        missed for that point.
    returns : point index (k,), pixel index (k,), weight cos θ Ω (k,) of the unoccluded pairs
    """
    height = width // 2
    if pixels is None:
        pixels = np.arange(width * height)
    pixels = np.asarray(pixels, dtype=np.int64)
    rows, columns = np.divmod(pixels, width)
    directions = latlong.latlong_pixels_to_directions(np.stack([columns + 0.5, rows + 0.5], axis=1), width, height,
                                                      up_axis=up_axis)
    solid_angle = latlong.latlong_pixel_solid_angles(width, height)[rows]
    cos_p = normals @ directions.T  # (n, m)
    candidate = cos_p > 0
    if coarse and width >= 4:
        half = width // 2
        coarse_point, coarse_pixel, _ = sky_visibility(caster, points, normals, half, up_axis=up_axis, t_min=t_min)
        found = np.zeros((len(points), half // 2, half), dtype=bool)
        found.reshape(len(points), -1)[coarse_point, coarse_pixel] = True
        near = found.copy()
        for dy in (-1, 0, 1):  # one coarse pixel around every open one (longitude wraps)
            shifted = np.roll(found, dy, axis=1)
            if dy:
                shifted[:, 0 if dy > 0 else -1] = False
            for dx in (-1, 0, 1):
                near |= np.roll(shifted, dx, axis=2)
        candidate &= near[:, np.minimum(rows // 2, half // 2 - 1), columns // 2]
    # every remaining (point, sky direction) pair in one occlusion query
    point_index, direction_index = np.nonzero(candidate)
    open_sky = ~caster.occluded(points[point_index], directions[direction_index], np.inf, t_min=t_min)
    point_index, direction_index = point_index[open_sky], direction_index[open_sky]
    weight = cos_p[point_index, direction_index] * solid_angle[direction_index]
    return point_index, pixels[direction_index], weight


def _distant_irradiance(field: RadianceField, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    filled, seen = filled_distant_map(field.distant)
    height, width = filled.shape[:2]
    lit = np.flatnonzero(np.any(filled > 0, axis=2).ravel())
    point_index, pixel_index, weight = (sky_visibility(field.caster, points, normals, width,
                                                       up_axis=field.distant.up_axis, pixels=lit) if lit.size else
                                        (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0)))
    contribution = filled.reshape(-1, 3)[pixel_index] * weight[:, None]
    result = np.zeros((len(points), 3))
    extrapolated = np.zeros((len(points), 3))
    np.add.at(result, point_index, contribution)
    unseen_rows = ~seen.ravel()[pixel_index]
    np.add.at(extrapolated, point_index[unseen_rows], contribution[unseen_rows])
    source = field.distant.source_direction
    if source is not None:  # the compact source (a guess: the sphere did not see it): E⊥ max(0, n·d) V
        source = np.asarray(source, dtype=np.float64)
        cos_p = normals @ source
        lit = np.flatnonzero(cos_p > 0)
        lit = lit[~field.caster.occluded(points[lit], np.broadcast_to(source, (lit.size, 3)), np.inf, t_min=1e-4)]
        sun = cos_p[lit, None] * np.asarray(field.distant.source_irradiance, dtype=np.float64)[None]
        result[lit] += sun
        extrapolated[lit] += sun
    return result, extrapolated




def _uniform_barycentrics(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) uniform points (u, v) of the unit triangle u, v ≥ 0, u + v ≤ 1 (the weights of
    corners 1 and 2)."""
    s, r = np.sqrt(rng.random(n)), rng.random(n)
    return np.stack([s * (1.0 - r), s * r], axis=1)


def _interpolate(corners: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
    """(n, k) (1 - u - v) c0 + u c1 + v c2 of corners (n, 3, k) at barycentrics (n, 2) (u, v): world
    points of triangles, or a triangle's barycentrics of points given in those of its sub-triangles."""
    u, v = barycentric[:, 0:1], barycentric[:, 1:2]
    return corners[:, 0] * (1.0 - u - v) + corners[:, 1] * u + corners[:, 2] * v
