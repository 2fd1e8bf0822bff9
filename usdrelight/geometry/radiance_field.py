"""The captured radiance of the scene under one lighting condition i, queried at scene points.

Paper section 5.2.1: the radiance of a scene point comes "from either I_i (when visible in I_i) or
LL_i (when not visible in I_i)". Here LL_i is used in its back-projected form (the per-triangle
atlas of the radiance stage, carried by the proxy meshes' st), and rays that leave the scene read
the probe's distant radiance (its lat-long map where the position map says *distant*).

Also: cosine-weighted hemisphere gathering of irradiance at points (Embree), for the initial
estimate ρ_d = L_r / ∫ L_i cos θ dω (eq. 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.images.color import REC709_LUMINANCE
from usdrelight.geometry.backprojection import ViewImage
from usdrelight.geometry.probe_registration import OCCLUSION_MARGIN
from usdrelight.geometry.raycast import RayCaster
from usdrelight.geometry.scene_mesh import SceneMesh
from usdrelight.optics import latlong
from usdrelight.optics.camera import project_points
from usdrelight.optics.probe_sampling import bilinear_sample

#: Hemisphere samples per point for the initial estimate (stratified, cosine-weighted).
DEFAULT_HEMISPHERE_SAMPLES = 1024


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
DISTANT_INTEGRATION_WIDTH = 128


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
    total = (radiance * valid[..., None]).sum(axis=(1, 3))
    seen = count > 0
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
    if lit.size == 0:
        return np.zeros((len(points), 3)), np.zeros((len(points), 3))
    point_index, pixel_index, weight = sky_visibility(field.caster, points, normals, width,
                                                      up_axis=field.distant.up_axis, pixels=lit)
    contribution = filled.reshape(-1, 3)[pixel_index] * weight[:, None]
    result = np.zeros((len(points), 3))
    extrapolated = np.zeros((len(points), 3))
    np.add.at(result, point_index, contribution)
    unseen_rows = ~seen.ravel()[pixel_index]
    np.add.at(extrapolated, point_index[unseen_rows], contribution[unseen_rows])
    return result, extrapolated


# =============================================================================================
# the sky the sphere did not see, inferred from the surfaces it lit (paper sections 4.4, 5.4)
# =============================================================================================

#: Width of the coarse lat-long grid (height = width / 2) of the unseen sky's unknowns: 5.6° cells.
#: Coarser cells blur a sun's window patch.
SKY_FIT_GRID_WIDTH = 64
#: Candidate penalty weights (relative to the data term's mean diagonal): smoothness (first
#: differences between cells) and ridge (shrinkage towards 0), chosen by cross-validation.
SKY_FIT_SMOOTHNESS = (1e-4, 1e-2)
SKY_FIT_RIDGE = (0.0, 1e-2, 1e-1)
#: Folds of the cross-validation when the caller gives no grouping (or a single group).
SKY_FIT_FOLDS = 5
#: Surface-light samples per observation point (irradiance_importance): on most patches the unseen
#: sky is a small share of the irradiance, and E_s's Monte Carlo error must stay below it.
SKY_FIT_SURFACE_SAMPLES = 512
#: Observations whose surface irradiance is known for less than this share of its power are left out.
SKY_FIT_MIN_KNOWN = 0.8


#: Compact source (a sun the grid smears, :func:`_compact_source_search`): coarse candidates (integration
#: grid pixels) given a joint solve, per ranking; refinement levels (7 x 7 directions each, the
#: step a third of the previous one, from a third of an integration pixel: 0.94°, 0.31°, 0.10°)
#: and the candidates of each given a joint solve. It is kept when it lowers the cross-validated
#: error by SKY_SOURCE_MIN_CV_GAIN, or, not raising it, lowers the fit's relative RMS residual by
#: the share SKY_SOURCE_MIN_GAIN and the amount SKY_SOURCE_MIN_DROP, or carries most of the light of
#: the patches it lights (SKY_SOURCE_MIN_CARRIED).
SKY_SOURCE_CANDIDATES = 8
SKY_SOURCE_REFINE_LEVELS = 3
SKY_SOURCE_REFINE_SOLVES = 8
SKY_SOURCE_MIN_CV_GAIN = 0.2
SKY_SOURCE_MIN_GAIN = 0.1
SKY_SOURCE_MIN_DROP = 0.02
#: ... or, not raising it, carries at least this share of the unseen light of the rows it lights (a
#: sun's window patch is lit mostly by the sun; a spurious point fitted to a residual carries little).
SKY_SOURCE_MIN_CARRIED = 0.5
#: Shrinkage of the source's amplitude in the cross-validation, relative to its column's squared
#: norm over all rows. A source that lights one plane only (a sun's window patch on one wall) is
#: unconstrained when that plane is held out; without shrinkage a single row lit by its edge set
#: the amplitude.
SKY_SOURCE_CV_RIDGE = 1e-2
#: Subdivision of an observed patch for the compact source's columns (4² points, 8² per triangle of
#: OBSERVATION_PATCHES² patches): a sun's window patch has sharp edges across the triangles, and a
#: coarse quadrature's error in a patch's lit share biases the amplitude (relative residuals weigh
#: an over-predicted dim patch more than an under-predicted bright one).
SKY_SOURCE_SUBDIVISION = 4
#: A row whose points the kept source lights in a share within (this, 1 - this) is an edge row.
SKY_SOURCE_EDGE = 0.05


@dataclass
class SkyFit:
    """The distant radiance in every direction: seen pixels as the sphere saw them, the rest fitted."""

    radiance: np.ndarray  # (H, W, 3) float32, the probe's lat-long grid
    seen: np.ndarray  # (H, W) bool: the sphere saw the pixel as distant
    observations: int  # surface patches that constrained the fit
    weights: tuple[float, float]  # the chosen (smoothness, ridge) (nan: no observations, smooth extension)
    residual: float  # relative RMS of (fitted - observed) irradiance over the observations
    residual_nearest: float  # the same with the nearest-seen extrapolation (filled_distant_map)
    # a compact source (the sun) in the unseen directions, not part of ``radiance`` (rendered as a
    # directional light, relight.lighting_scene): its direction (3,) unit, towards it (None: none
    # kept), and its irradiance E⊥ (3,) on a plane facing it (radiance · sr)
    source_direction: np.ndarray | None = None
    source_irradiance: np.ndarray | None = None


def _bilinear_operator(width: int, grid_width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear interpolation of a grid_width x grid_width/2 lat-long grid (cell centres) at the
    pixel centres of a width x width/2 one, longitude wrapping, latitude clamped.

    returns : fine pixel (4 m,), coarse cell (4 m,), weight (4 m,) (flat row-major indices)
    """
    height, grid_height = width // 2, grid_width // 2
    rows, columns = np.divmod(np.arange(width * height), width)
    gx = (columns + 0.5) * grid_width / width - 0.5
    gy = np.clip((rows + 0.5) * grid_height / height - 0.5, 0.0, grid_height - 1.0)
    x0, y0 = np.floor(gx).astype(np.int64), np.minimum(np.floor(gy).astype(np.int64), grid_height - 2)
    fx, fy = gx - x0, gy - y0
    fine, coarse, weight = [], [], []
    for dy, dx, w in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        fine.append(rows * width + columns)
        coarse.append((y0 + dy) * grid_width + np.mod(x0 + dx, grid_width))
        weight.append(w)
    return np.concatenate(fine), np.concatenate(coarse), np.concatenate(weight)


def _grid_differences(grid_width: int) -> np.ndarray:
    """(e, m) first differences between neighbouring cells of the coarse grid (longitude wraps; a
    longitude step is shorter by cos latitude, so its difference weighs 1 / cos latitude more)."""
    grid_height = grid_width // 2
    latitude = np.pi * (0.5 - (np.arange(grid_height) + 0.5) / grid_height)
    rows, columns = np.divmod(np.arange(grid_width * grid_height), grid_width)
    here = np.arange(grid_width * grid_height)
    east = rows * grid_width + (columns + 1) % grid_width
    south = here + grid_width
    has_south = rows + 1 < grid_height
    first = np.concatenate([here, here[has_south]])
    second = np.concatenate([east, south[has_south]])
    weight = np.concatenate([1.0 / np.maximum(np.cos(latitude[rows]), 0.1), np.ones(int(has_south.sum()))])
    difference = np.zeros((len(first), grid_width * grid_height))
    difference[np.arange(len(first)), first] = weight
    difference[np.arange(len(first)), second] = -weight
    return difference


def _nonnegative_solve(q: np.ndarray, c: np.ndarray, free: np.ndarray | None = None) -> np.ndarray:
    """argmin ½ xᵀ Q x − cᵀ x subject to x ≥ 0, Q symmetric positive definite.

    Block principal pivoting (Kim & Park 2011, "Fast nonnegative matrix factorization", alg. 2 on
    the normal equations): with y = Q x − c, the optimum has x ≥ 0, y ≥ 0, x · y = 0; every
    variable that breaks it swaps between the free and the zero set at once, with the single-swap
    safeguard that guarantees termination. ``free``: a starting guess of the positive variables
    (e.g. a neighbouring problem's solution > 0); default none. n = 0 gives an empty solution.
    Kept over scipy.optimize.nnls on the Cholesky factor: it stops at a slightly different active
    set (optimality conditions met far less tightly), and lsq_linear's BVLS is much slower.
    """
    n = len(c)
    if n == 0:
        return np.zeros(0)
    free = np.zeros(n, dtype=bool) if free is None else np.asarray(free, dtype=bool).copy()
    x = np.zeros(n)
    best, backup = n + 1, 3
    for _ in range(10 * n + 10):
        x[:] = 0.0
        if free.any():
            x[free] = np.linalg.solve(q[np.ix_(free, free)], c[free])
        y = q @ x - c
        tolerance = 1e-12 * max(float(np.abs(c).max()), 1e-300)
        infeasible = (free & (x < 0)) | (~free & (y < -tolerance))
        count = int(infeasible.sum())
        if count == 0:
            break
        if count < best:
            best, backup = count, 3
            free ^= infeasible
        elif backup > 0:
            backup -= 1
            free ^= infeasible
        else:
            free[np.flatnonzero(infeasible)[-1]] ^= True
    return np.maximum(x, 0.0)


def _source_columns(caster: RayCaster, points: np.ndarray, normals: np.ndarray, point_row: np.ndarray, row_count: int,
                    directions: np.ndarray, share: bool = False) -> np.ndarray:
    """(rows, m) Σ_x∈row max(0, n_x·d) V(x, d) of a distant point source in each direction d (one
    occlusion query for every point and direction); ``share``: Σ_x∈row [n_x·d > 0] V(x, d) instead."""
    cosine = normals @ directions.T
    point_index, direction_index = np.nonzero(cosine > 0)
    open_sky = ~caster.occluded(points[point_index], directions[direction_index], np.inf, t_min=1e-4)
    columns = np.zeros((row_count, len(directions)))
    np.add.at(columns, (point_row[point_index[open_sky]], direction_index[open_sky]),
              1.0 if share else cosine[point_index[open_sky], direction_index[open_sky]])
    return columns


def _compact_source_search(caster, distant, points, normals, group, rows, per_patch, scale, point_index, pixel_index,
                           weight, seen_fraction, fine_width, a_all, target_y, joint_system, quadrature=None):
    """The direction d of a compact source (a sun) among the unseen distant directions, and its
    column of the fit: a_g(d) = mean_x∈g max(0, n_x·d) V(x, d) / scale_g (its irradiance E⊥ on a plane
    facing it is the unknown; irradiance at x is E⊥ max(0, n·d) V(x, d)).

    A sun that the sphere did not see lights sharp window patches; a 5.6° grid cell, bilinear and
    smoothed, spreads it over a wider patch and the cross-validated penalties shrink it. Coarse: the
    integration grid's unseen pixel centres (their columns come free with the design's visibility
    pairs), ranked
    by a matched filter against the grid-only fit's residual and against the target, the best
    :data:`SKY_SOURCE_CANDIDATES` of each given a joint solve (grid + source). Fine: 7 x 7 exact
    directions around the best (ray cast on ``quadrature``'s points where given), ranked by the
    matched filter with the grid held at the last solution, the best :data:`SKY_SOURCE_REFINE_SOLVES`
    given a joint solve, the step divided by 3 per level. ``joint_system(column)``: the penalised
    normal equations (luminance). All rows and points are arrays: no per-point Python loop.
    returns : (direction (3,), column (rows,), lit share of each row's points (rows,)) or None when no
        unseen direction reaches an observation
    """
    fine_height = fine_width // 2
    n_active = a_all.shape[1]
    row_of_patch = np.full(len(per_patch), -1)
    row_of_patch[rows] = np.arange(rows.size)
    pair_row = row_of_patch[group[point_index]]
    keep = (pair_row >= 0) & (seen_fraction[pixel_index] < 0.5) & (weight > 0)
    if not keep.any():
        return None
    normaliser = per_patch[rows] * scale
    omega = latlong.latlong_pixel_solid_angles(fine_width, fine_height)[pixel_index[keep] // fine_width]
    pixels, column_of = np.unique(pixel_index[keep], return_inverse=True)
    coarse = np.zeros((rows.size, pixels.size))
    np.add.at(coarse, (pair_row[keep], column_of), weight[keep] / omega)  # cos θ V at the pixel centre
    coarse /= normaliser[:, None]

    def joint(column, free=None):
        q, linear = joint_system(column)
        x = _nonnegative_solve(q, linear, free)
        return x, float(np.sum((np.column_stack([a_all, column]) @ x - target_y) ** 2))

    q, linear = joint_system(None)
    grid_only = _nonnegative_solve(q, linear)
    norms = np.maximum(np.einsum("ij,ij->j", coarse, coarse), 1e-300)
    picks = []
    for residual in (target_y - a_all @ grid_only, target_y):
        gain = np.maximum(coarse.T @ residual, 0.0) ** 2 / norms
        picks.extend(np.argsort(gain)[::-1][:SKY_SOURCE_CANDIDATES].tolist())
    picks = np.unique(picks)
    solved = [joint(coarse[:, k]) for k in picks]
    best = int(np.argmin([error for _, error in solved]))
    solution = solved[best][0]
    pixel = pixels[picks[best]]
    direction = latlong.latlong_pixels_to_directions(
        np.array([[pixel % fine_width + 0.5, pixel // fine_width + 0.5]], dtype=np.float64), fine_width, fine_height,
        up_axis=distant.up_axis)[0]
    column = coarse[:, picks[best]]

    if quadrature is not None:  # a denser quadrature of the same patches for the exact columns
        points, normals, group = (np.asarray(a) for a in quadrature)
    observed = row_of_patch[group] >= 0
    observed_points, observed_normals = points[observed], normals[observed]
    observed_row = row_of_patch[group[observed]]
    normaliser = np.bincount(observed_row, minlength=rows.size) * scale
    height, width = distant.valid.shape
    step = (2.0 * np.pi / fine_width) / 3.0
    offsets = np.arange(-3, 4) * 1.0
    for _ in range(SKY_SOURCE_REFINE_LEVELS):
        tangent, bitangent = (axis[0] for axis in tangent_frames(direction[None]))
        u, v = np.meshgrid(np.tan(offsets * step), np.tan(offsets * step))
        directions = direction + u.reshape(-1, 1) * tangent + v.reshape(-1, 1) * bitangent
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        on_map = latlong.directions_to_latlong_pixels(directions, width, height, up_axis=distant.up_axis)
        seen = distant.valid[np.clip(on_map[:, 1].astype(np.int64), 0, height - 1),
                             np.clip(on_map[:, 0].astype(np.int64), 0, width - 1)]
        columns = _source_columns(caster, observed_points, observed_normals, observed_row, rows.size,
                                  directions) / normaliser[:, None]
        # the best candidates by a matched filter (the grid held at the last solution), then each
        # given a joint solve (grid + source): the matched filter alone favours directions next to
        # the last one
        residual = target_y - a_all @ solution[:n_active]
        dot = columns.T @ residual
        squared = np.einsum("ij,ij->j", columns, columns)
        usable = ~seen & (squared > 0)
        gain = np.where(usable, np.maximum(dot, 0.0) ** 2 / np.maximum(squared, 1e-300), -np.inf)
        errors = np.full(len(directions), np.inf)
        for k in np.argsort(-gain)[:SKY_SOURCE_REFINE_SOLVES]:
            if usable[k]:
                errors[k] = joint(columns[:, k], solution > 0)[1]
        k = int(np.argmin(errors))
        if np.isfinite(errors[k]):
            direction, column = directions[k], columns[:, k]
        step /= 3.0
    lit = _source_columns(caster, observed_points, observed_normals, observed_row, rows.size, direction[None],
                          share=True)[:, 0] / np.maximum(np.bincount(observed_row, minlength=rows.size), 1)
    return direction, column, lit


def keep_compact_source(cv_ratio: float, rms_before: float, rms_after: float, carried: float) -> bool:
    """Whether :func:`fit_unseen_sky` keeps the compact source it found: its cross-validated error
    ratio (with / without it), the fit's relative RMS residual without and with it, and the share of
    the unseen light of the patches it lights that it carries. Kept when it lowers the held-out
    error by SKY_SOURCE_MIN_CV_GAIN, or, not raising it, lowers the residual by the share
    SKY_SOURCE_MIN_GAIN and the amount SKY_SOURCE_MIN_DROP, or carries SKY_SOURCE_MIN_CARRIED."""
    if cv_ratio <= 1.0 - SKY_SOURCE_MIN_CV_GAIN:
        return True
    if cv_ratio > 1.0:
        return False
    explains = rms_after <= (1.0 - SKY_SOURCE_MIN_GAIN) * rms_before and rms_before - rms_after >= SKY_SOURCE_MIN_DROP
    return explains or carried >= SKY_SOURCE_MIN_CARRIED


def fit_unseen_sky(field: RadianceField, points: np.ndarray, normals: np.ndarray, group: np.ndarray,
                   radiance: np.ndarray, albedo: np.ndarray, triangle_power: np.ndarray, *,
                   fold: np.ndarray | None = None,
                   grid_width: int = SKY_FIT_GRID_WIDTH, integration_width: int = DISTANT_INTEGRATION_WIDTH,
                   samples: int = SKY_FIT_SURFACE_SAMPLES, seed: int = 0, compact_source: bool = True,
                   source_quadrature: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> SkyFit:
    """The distant radiance in the directions the sphere did not see as distant, from the diffuse
    surfaces of known albedo that it saw lit (paper section 4.4: the probe's radiance back-projected
    onto the geometry; section 5.2.1: eq. 2 read the other way round).

    A sphere sees the sky through a window only along the rays from its centre through the opening;
    each wall point sees it along others (parallax), and nothing else in the photo tells them apart.
    But the sphere also sees those walls: a Lambertian patch g of albedo ρ_g and mean radiance L_g
    receives Ē_g = π L_g / ρ_g on average, of which the scene's surfaces give E_s (their
    back-projected radiance, ``field.atlas``) and the seen sky E_seen. The rest comes from the unseen
    sky s, on a coarse lat-long grid (``grid_width``):

        Σ_k A_gk s_k = π L_g / ρ_g − mean_x∈g [E_s(x) + E_seen(x)],
        A_gk = mean_x∈g Σ_j cos θ_xj Ω_j V(x, j) (1 − f_j) B_jk

    with j the pixels of the integration grid, f_j the share of pixel j the sphere saw, B the
    bilinear interpolation of the coarse grid and V the visibility of each direction (ray casting).
    A patch is observed through many probe texels (L_g averages their noise); its sample points x
    average the geometry. Residuals are relative to π L_g / ρ_g: relative errors of a render.

    The solution is the non-negative least-squares one with two penalties: smoothness between
    neighbouring cells (anchored to the seen sky in the cells that hold some of it) and a ridge
    towards 0. The ridge matters where few patches constrain a direction: there the fit would
    otherwise put light that stands in for any model error (an albedo a little off, a strip of wall
    the probe could not measure), and light it onto the surfaces the probe did not see; towards 0,
    an unconstrained direction's error is bounded by the true radiance there. The weights are
    chosen by cross-validation over ``fold`` (leave one group out): with one group per plane, each
    candidate must predict a whole surface from the others, which is what the fit is for -- random
    folds interleave the held-out patches with their neighbours and always pick the weakest
    penalty. Directions that
    no observed point sees minimise the same penalties with the fitted cells given (the harmonic
    extension, decaying towards 0 with the ridge): no unbounded extrapolation.

    A sun the sphere did not see is a compact source the grid cannot hold: spread over a 5.6° cell,
    bilinear and smoothed, its sharp window patch blurs and the cross-validated penalties shrink it.
    With ``compact_source`` the model gets one more unknown, a distant point source of irradiance
    E⊥ ≥ 0 in a direction d
    among the unseen ones, unpenalised:

        Σ_k A_gk s_k + E⊥ a_g(d) = π L_g / ρ_g − mean_x∈g [E_s(x) + E_seen(x)],
        a_g(d) = mean_x∈g max(0, n_x·d) V(x, d)

    d by a coarse-to-fine search (:func:`_compact_source_search`, exact ray-cast visibility, on
    ``source_quadrature``'s denser points where given). It is kept when it lowers the
    leave-one-plane-out error by :data:`SKY_SOURCE_MIN_CV_GAIN`, or, not raising it, lowers the fit's
    relative RMS residual by :data:`SKY_SOURCE_MIN_GAIN` of it and by :data:`SKY_SOURCE_MIN_DROP`:
    the plane cross-validation alone may not vouch for a sun that lights one plane only (held out,
    no other plane predicts it, with or without the source). Rows it lights in part are left out
    of the final solve (below).
    Mitsuba renders it as a ``directional`` light (relight.lighting_scene), not as a texel of the map.

    field : the lighting's radiance (atlas for E_s; ``field.distant``: the seen distant radiance)
    points, normals : (n, 3) sample points on the observed patches (just off the surface) and their
        normals on the side the sphere saw; group : (n,) int, the patch of each point, in [0, g)
    radiance : (g, 3) mean back-projected radiance of each patch; albedo : (g, 3) its albedo as rendered
    triangle_power : (T,) importance of each triangle as a light for E_s (:func:`irradiance_importance`)
    fold : (g,) int, the cross-validation group of each patch (e.g. its plane); None: K random folds
    compact_source : also fit a distant point source (above); source_quadrature : (points, normals,
        group) a denser quadrature of the same patches for its columns (default: ``points``)
    returns : SkyFit on ``field.distant``'s grid
    """
    distant = field.distant
    if distant is None:
        raise ValueError("fit_unseen_sky: the field has no distant radiance")
    height, width = distant.valid.shape
    luminance = REC709_LUMINANCE

    # ---------------- the seen sky on the integration grid: seen share f and mean radiance ------
    factor = max(1, width // integration_width)
    fine_height, fine_width = height // factor, width // factor
    blocks = distant.valid[: fine_height * factor, : fine_width * factor].reshape(
        fine_height, factor, fine_width, factor)
    values = distant.radiance[: fine_height * factor, : fine_width * factor].reshape(
        fine_height, factor, fine_width, factor, 3)
    count = blocks.sum(axis=(1, 3)).ravel()
    seen_fraction = count / float(factor * factor)
    seen_mean = (values * blocks[..., None]).sum(axis=(1, 3)).reshape(-1, 3) / np.maximum(count, 1)[:, None]
    cells = grid_width * (grid_width // 2)
    fine_index, coarse_index, interpolation = _bilinear_operator(fine_width, grid_width)
    # anchors: a coarse cell holding seen pixels continues the seen sky (weight: its seen share)
    anchor_weight = np.zeros(cells)
    anchor_value = np.zeros((cells, 3))
    share = interpolation * seen_fraction[fine_index]
    np.add.at(anchor_weight, coarse_index, share)
    np.add.at(anchor_value, coarse_index, share[:, None] * seen_mean[fine_index])
    anchored = anchor_weight > 0
    anchor_value[anchored] /= anchor_weight[anchored, None]
    anchor_weight /= max(float(anchor_weight.max()), 1e-300)
    difference = _grid_differences(grid_width)

    # ---------------- observations: one row per patch -------------------------------------------
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    group = np.asarray(group, dtype=np.int64).reshape(-1)
    radiance = np.asarray(radiance, dtype=np.float64).reshape(-1, 3)
    albedo = np.asarray(albedo, dtype=np.float64).reshape(-1, 3)
    patches = len(radiance)
    if len(albedo) != patches or len(normals) != len(points) or len(group) != len(points) or \
            (group.size and (group.min() < 0 or group.max() >= patches)):
        raise ValueError("fit_unseen_sky: points, normals and group must have one row per point, radiance and "
                         "albedo one per patch, group values in [0, patches)")
    usable = np.all(np.isfinite(radiance), axis=1) & np.all(np.isfinite(albedo) & (albedo > 0), axis=1) & \
        (np.bincount(group, minlength=patches) > 0)
    total = np.pi * radiance / np.where(usable[:, None], albedo, 1.0)
    keep = usable[group]
    points, normals, group = points[keep], normals[keep], group[keep]
    per_patch = np.maximum(np.bincount(group, minlength=patches), 1).astype(np.float64)
    known_share = np.ones(patches)
    other = np.zeros((patches, 3))  # mean E_s + E_seen per patch
    if len(points):
        surfaces_only = RadianceField(field.scene, field.caster, field.view, field.atlas, None)
        surface, known, _ = irradiance_importance(surfaces_only, points, normals, triangle_power, samples=samples,
                                                  seed=seed)
        known_share = np.bincount(group, known, patches) / per_patch
        for c in range(3):
            other[:, c] = np.bincount(group, surface[:, c], patches) / per_patch
    point_index, pixel_index, weight = sky_visibility(field.caster, points, normals, fine_width,
                                                      up_axis=distant.up_axis, coarse=True)
    patch_of_pair = group[point_index]
    seen_part = (weight * seen_fraction[pixel_index] / per_patch[patch_of_pair])[:, None] * seen_mean[pixel_index]
    for c in range(3):
        other[:, c] += np.bincount(patch_of_pair, seen_part[:, c], patches)
    unseen_weight = weight * (1.0 - seen_fraction[pixel_index]) / per_patch[patch_of_pair]
    corners = coarse_index.reshape(4, -1).T  # (pixels, 4): _bilinear_operator lists corner by corner
    corner_weights = interpolation.reshape(4, -1).T
    design = np.zeros((patches, cells))
    for corner in range(4):
        np.add.at(design, (patch_of_pair, corners[pixel_index, corner]),
                  unseen_weight * corner_weights[pixel_index, corner])
    # patches whose surface irradiance is mostly unknown would blame the sky for it: left out
    usable &= known_share >= SKY_FIT_MIN_KNOWN
    rows = np.flatnonzero(usable)
    scale = np.maximum(total[rows] @ luminance, 1e-12)
    design_w = design[rows] / scale[:, None]
    target_w = (total[rows] - other[rows]) / scale[:, None]  # the unseen sky's share, relative
    residual_nearest = float("nan")
    if rows.size:
        nearest, nearest_seen = filled_distant_map(distant, width=fine_width)
        nearest_unseen = np.where(nearest_seen.ravel()[:, None], 0.0, nearest.reshape(-1, 3))
        predicted = np.zeros((patches, 3))
        contribution = (unseen_weight[:, None] * nearest_unseen[pixel_index])
        for c in range(3):
            predicted[:, c] = np.bincount(patch_of_pair, contribution[:, c], patches)
        residual_nearest = float(np.sqrt(np.mean((((predicted[rows] / scale[:, None]) - target_w) @ luminance) ** 2)))

    # ---------------- solve: non-negative, smooth, anchored, shrunk ---------------------------
    # Only the cells that some observation sees, or that hold seen sky, and their neighbours are
    # unknowns of the least-squares problem (a few hundred of the grid's cells); the others follow
    # from the same penalties with no data (below).
    seen_by_data = np.sqrt(np.einsum("ij,ij->j", design_w, design_w))
    active = (seen_by_data > 1e-6 * max(float(seen_by_data.max(initial=0.0)), 1e-300)) | anchored
    touching = np.abs(difference[:, active]).sum(axis=1) > 0
    active |= np.abs(difference[touching]).sum(axis=0) > 0  # one ring of neighbours
    inner = (np.abs(difference[:, ~active]).sum(axis=1) == 0)  # differences between active cells
    smooth = difference[np.ix_(inner, active)]
    n_active = int(active.sum())
    regular = smooth.T @ smooth + np.diag(anchor_weight[active])
    a_all = design_w[:, active]
    anchor_term = anchor_weight[active, None] * anchor_value[active]
    data_scale = max(float(np.einsum("ij,ij->", a_all, a_all)) / max(n_active, 1), 1e-300)
    identity = np.eye(n_active)

    def penalty(weights: tuple[float, float]) -> np.ndarray:
        return data_scale * (weights[0] * regular + (weights[1] + 1e-9) * identity)

    def system(a, target, weights, column, anchor, source_ridge=0.0):
        """Normal equations of the penalised problem; ``column``: the compact source's (unpenalised
        but for ``source_ridge``)."""
        if column is None:
            return a.T @ a + penalty(weights), a.T @ target + data_scale * weights[0] * anchor
        full = np.column_stack([a, column])
        q, linear = full.T @ full, full.T @ target
        q[:n_active, :n_active] += penalty(weights)
        q[-1, -1] += 1e-9 * data_scale + source_ridge
        linear[:n_active] += data_scale * weights[0] * anchor
        return q, linear

    def design_with(a, column):
        return a if column is None else np.column_stack([a, column])

    candidates = [(smoothness, ridge) for smoothness in SKY_FIT_SMOOTHNESS for ridge in SKY_FIT_RIDGE]
    source_direction, source_irradiance, source_column = None, np.zeros(3), None
    if rows.size and np.any(a_all):
        # cross-validation on the luminance (one solve per fold and weight pair instead of three)
        groups = np.asarray(fold)[rows] if fold is not None else None
        if groups is None or np.unique(groups).size < 2:
            groups = np.arange(rows.size) % SKY_FIT_FOLDS
        target_y, anchor_y = target_w @ luminance, anchor_term @ luminance

        def cross_validation(weights, column):
            q, linear = system(a_all, target_y, weights, column, anchor_y)
            start = _nonnegative_solve(q, linear) > 0
            # a fold whose training rows barely see the source cannot set its amplitude: shrunk
            # (SKY_SOURCE_CV_RIDGE), it predicts the held-out rows as the grid alone would
            source_ridge = 0.0 if column is None else SKY_SOURCE_CV_RIDGE * float(column @ column)
            squared = 0.0
            for held_out in np.unique(groups):
                held = groups == held_out
                q, linear = system(a_all[~held], target_y[~held], weights,
                                   None if column is None else column[~held], anchor_y, source_ridge)
                x = _nonnegative_solve(q, linear, start)
                squared += float(np.sum((design_with(a_all[held], None if column is None else column[held]) @ x
                                         - target_y[held]) ** 2))
            return squared, start

        scored = [cross_validation(weights, None) for weights in candidates]
        best = int(np.argmin([error for error, _ in scored]))
        chosen, start = candidates[best], scored[best][1]
        if compact_source:
            # a compact source (the sun) the grid smears: its direction by a coarse-to-fine search,
            # kept where the held-out planes are predicted better, or no worse and the residual drops
            # enough or the source carries most of the light of the patches it lights
            search = _compact_source_search(
                field.caster, distant, points, normals, group, rows, per_patch, scale, point_index, pixel_index,
                weight, seen_fraction, fine_width, a_all, target_y, lambda column: system(
                    a_all, target_y, chosen, column, anchor_y), source_quadrature)
            if search is not None:
                direction, column, lit_share = search
                with_source = [cross_validation(weights, column) for weights in candidates]
                best_source = int(np.argmin([error for error, _ in with_source]))

                def fitted(weights, column, free):
                    """(squared residual, solution) of the whole data."""
                    q, linear = system(a_all, target_y, weights, column, anchor_y)
                    x = _nonnegative_solve(q, linear, free)
                    return float(np.sum((design_with(a_all, column) @ x - target_y) ** 2)), x

                # RMS of the relative residual without and with the source
                before = np.sqrt(fitted(chosen, None, start)[0] / rows.size)
                squared, solution = fitted(candidates[best_source], column, with_source[best_source][1])
                after = np.sqrt(squared / rows.size)
                # the share of the unseen light of the rows it lights that the source carries
                lit_rows = column > 0
                carried = float(np.sum(column[lit_rows]) * solution[-1] / max(np.sum(target_y[lit_rows]), 1e-300))
                if keep_compact_source(with_source[best_source][0] / max(scored[best][0], 1e-300), before, after,
                                       carried):
                    chosen, start = candidates[best_source], with_source[best_source][1]
                    source_direction, source_column = direction, column
        whole = np.ones(rows.size, dtype=bool)
        if source_column is not None:
            # rows the source lights in part hinge on where its patch's edge falls (0.2° of d moves
            # it 1.2 cm at 3.5 m; the sun's disk and glow soften it): left out of the final solve, where
            # over-predicted edge rows would hold E⊥ down.
            edge = (lit_share > SKY_SOURCE_EDGE) & (lit_share < 1.0 - SKY_SOURCE_EDGE)
            if np.any(~edge & (source_column > 0)):
                whole = ~edge
        q, linear = system(a_all[whole], target_w[whole], chosen, None if source_column is None
                           else source_column[whole], anchor_term)  # (active [+1], 3)
        solution = np.stack([_nonnegative_solve(q, linear[:, c], start) for c in range(3)], axis=1)
        residual = float(np.sqrt(np.mean(((design_with(a_all, source_column) @ solution - target_w) @ luminance) ** 2)))
        sky_active = solution[:n_active]
        if source_column is not None:
            source_irradiance = solution[n_active]
    elif n_active:  # nothing observed sees the unseen sky: the smooth continuation of the seen sky
        chosen, residual = (float("nan"), float("nan")), float("nan")
        sky_active = np.stack([_nonnegative_solve(regular + 1e-9 * identity, anchor_term[:, c])
                               for c in range(3)], axis=1)
    else:  # no sky at all (a closed room): no observation sees a distant direction, none was seen
        chosen, residual = (float("nan"), float("nan")), float("nan")
        sky_active = np.zeros((0, 3))
    # the cells no observation sees: the minimum of the same penalties with the active cells given
    # (with no ridge the harmonic extension, bounded by the active values; a ridge decays it to 0;
    # with no active cell, 0 everywhere)
    sky = np.zeros((cells, 3))
    sky[active] = sky_active
    if n_active and not active.all():
        laplacian = difference.T @ difference
        outside = ~active
        ridge = chosen[1] / chosen[0] if np.isfinite(chosen[0]) and chosen[0] > 0 else 0.0
        screened = laplacian[np.ix_(outside, outside)] + (ridge + 1e-9) * np.eye(int(outside.sum()))
        sky[outside] = np.linalg.solve(screened, -laplacian[np.ix_(outside, active)] @ sky_active)
        sky = np.maximum(sky, 0.0)

    # ---------------- the map on the probe's grid: seen pixels kept, the rest interpolated ------
    full_index, full_coarse, full_weight = _bilinear_operator(width, grid_width)
    fitted = np.zeros((width * height, 3))
    np.add.at(fitted, full_index, full_weight[:, None] * sky[full_coarse])
    result = np.where(distant.valid.reshape(-1, 1), distant.radiance.reshape(-1, 3), fitted)
    return SkyFit(result.reshape(height, width, 3).astype(np.float32), distant.valid.copy(), int(rows.size), chosen,
                  residual, residual_nearest, source_direction, np.asarray(source_irradiance, dtype=np.float64))


@dataclass
class SurfaceObservations:
    """Patches of surfaces whose radiance an atlas measured (the rows of :func:`fit_unseen_sky`)."""

    points: np.ndarray  # (n, 3) sample points, just off the surface on the observed side
    normals: np.ndarray  # (n, 3) unit normals on the observed side
    group: np.ndarray  # (n,) the patch of each point
    radiance: np.ndarray  # (g, 3) mean measured radiance of each patch
    triangle: np.ndarray  # (g,) the triangle of each patch


#: Atlas look-ups per candidate patch: their mean is the patch's radiance (the noise of single
#: probe texels averages out).
OBSERVATION_LOOKUPS = 256
#: A patch is observed when at least this share of its look-ups was measured.
OBSERVATION_MIN_MEASURED = 0.9
#: Each estimated triangle offers the fit the patches of its n-fold subdivision (n² of them), each
#: observed on its own: a triangle measured only in part (e.g. one the view frames in part, with
#: the rest only the probe's blurrier texels, or none) still constrains the sky through the
#: patches measured all over.
OBSERVATION_PATCHES = 2
#: Subdivision of an observed patch into n² sub-triangles whose centroids carry its geometry:
#: a quadrature of the patch's mean sky visibility (a window's light has sharp edges; random
#: points would add their sampling error to the fit, stratified ones much less). 2² per quarter
#: triangle (16 per triangle) rendered the sample within 0.3 % (per triangle) of 3² (36), at 60 % of
#: the cost.
OBSERVATION_SUBDIVISION = 2


def subdivision_centroids(n: int) -> np.ndarray:
    """(n², 2) barycentrics (u, v) of the centroids of the n² sub-triangles of a triangle's
    n-fold subdivision: equal-area cells, so their mean is a quadrature of the triangle mean."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    up = (i + j) <= n - 1
    down = (i + j) <= n - 2
    return np.concatenate([np.stack([(i[up] + 1 / 3) / n, (j[up] + 1 / 3) / n], axis=1),
                           np.stack([(i[down] + 2 / 3) / n, (j[down] + 2 / 3) / n], axis=1)])


def quadrature_points(corners: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
    """(g · q, 3) the points of barycentrics (q, 2) (u, v) on each triangle of ``corners`` (g, 3, 3),
    triangle by triangle."""
    return _interpolate(np.repeat(corners, len(barycentric), axis=0), np.tile(barycentric, (len(corners), 1)))


def subdivision_triangles(n: int) -> np.ndarray:
    """(n², 3, 2) barycentrics (u, v) of the corners of the n² sub-triangles of a triangle's n-fold
    subdivision, in :func:`subdivision_centroids`' order (their centroids are its rows)."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    up = (i + j) <= n - 1
    down = (i + j) <= n - 2
    iu, ju, idn, jdn = i[up], j[up], i[down], j[down]
    upward = np.stack([np.stack([iu, ju], 1), np.stack([iu + 1, ju], 1), np.stack([iu, ju + 1], 1)], axis=1)
    downward = np.stack([np.stack([idn + 1, jdn], 1), np.stack([idn, jdn + 1], 1), np.stack([idn + 1, jdn + 1], 1)],
                        axis=1)
    return np.concatenate([upward, downward]).astype(np.float64) / n


def surface_observations(scene: SceneMesh, atlas: Atlas, triangles: np.ndarray, viewpoint: np.ndarray, *,
                         lookups: int = OBSERVATION_LOOKUPS, subdivision: int = OBSERVATION_SUBDIVISION,
                         patches: int = OBSERVATION_PATCHES, seed: int = 0,
                         units: np.ndarray | None = None) -> SurfaceObservations:
    """One patch per sub-triangle of each triangle's ``patches``-fold subdivision that ``atlas``
    measured (almost) all over: its radiance the mean of ``lookups`` uniform look-ups, its geometry
    the centroids of its own ``subdivision``² sub-triangles.

    atlas : its ``known`` says which texels were measured (e.g. only the probe's own)
    viewpoint : (3,) where the measurement was taken from (the sphere centre), or (len(triangles), 3)
        one per triangle (a capture probe's texels measured by its input view were taken from the
        camera); normals face it
    units : (T,) optional labels of the materials stage's estimation patches (render/bridge.
        estimation_patches): the triangles of ``triangles`` that share a label with others are one
        observed patch together (a scan's small triangles: observations per surface area, not per
        triangle), its look-ups and ``subdivision``² points spread over its triangles by area
        (:func:`_grouped_observations`); the others are subdivided as above.
    """
    triangles = np.asarray(triangles, dtype=np.int64)
    viewpoint = np.asarray(viewpoint, dtype=np.float64)
    if units is not None and triangles.size:
        label = np.asarray(units)[triangles]
        _, inverse, counts = np.unique(label, return_inverse=True, return_counts=True)
        grouped = counts[inverse.reshape(-1)] > 1
        if grouped.any():
            rng = np.random.default_rng(seed)
            single = _triangle_observations(scene, atlas, triangles[~grouped],
                                            viewpoint[~grouped] if viewpoint.ndim == 2 else viewpoint,
                                            lookups, subdivision, patches, rng)
            together = _grouped_observations(scene, atlas, triangles[grouped], inverse.reshape(-1)[grouped],
                                             viewpoint[grouped] if viewpoint.ndim == 2 else viewpoint,
                                             lookups, subdivision, rng, np.random.default_rng([seed, 1]))
            return SurfaceObservations(np.concatenate([single.points, together.points]),
                                       np.concatenate([single.normals, together.normals]),
                                       np.concatenate([single.group, together.group + len(single.radiance)]),
                                       np.concatenate([single.radiance, together.radiance]),
                                       np.concatenate([single.triangle, together.triangle]))
    return _triangle_observations(scene, atlas, triangles, viewpoint, lookups, subdivision, patches,
                                  np.random.default_rng(seed))


def _grouped_observations(scene: SceneMesh, atlas: Atlas, triangles: np.ndarray, unit: np.ndarray,
                          viewpoint: np.ndarray, lookups: int, subdivision: int, rng: np.random.Generator,
                          point_rng: np.random.Generator) -> SurfaceObservations:
    """One candidate patch per unit (``unit`` (n,): the unit of each of ``triangles``): ``lookups``
    uniform look-ups over its surface (a triangle drawn by area, then a uniform point on it),
    observed when OBSERVATION_MIN_MEASURED of them were measured; its geometry ``subdivision``²
    points drawn alike (stratified over the patch's cumulative area, ``point_rng``, so the look-ups
    -- and so which patches are observed -- do not depend on ``subdivision``); its triangle, for
    its albedo and its plane, is its largest."""
    _, unit = np.unique(unit, return_inverse=True)
    unit = unit.reshape(-1)
    count = int(unit.max()) + 1
    order = np.argsort(unit, kind="stable")
    triangles, unit = triangles[order], unit[order]
    viewpoint = viewpoint[order] if viewpoint.ndim == 2 else viewpoint
    areas = scene.areas[triangles].astype(np.float64)
    total = np.bincount(unit, areas, count)
    # each unit spans [u, u + 1) of a line: its triangles in turn, each as long as its area share
    unit_start = np.cumsum(total) - total
    position = unit + (np.cumsum(areas) - unit_start[unit]) / np.maximum(total[unit], 1e-300)  # each one's end

    def draw(per_unit: int, generator: np.random.Generator, stratified: bool) -> tuple[np.ndarray, np.ndarray]:
        offsets = generator.random((count, per_unit))
        if stratified:
            offsets = (np.arange(per_unit)[None] + offsets) / per_unit
        member = np.searchsorted(position, (np.arange(count)[:, None] + offsets).ravel(), side="right")
        member = np.minimum(member, len(triangles) - 1)
        return member, _uniform_barycentrics(member.size, generator)

    member, barycentric = draw(lookups, rng, False)
    values, known = atlas.lookup(triangles[member], barycentric)
    candidate = np.repeat(np.arange(count), lookups)
    measured = np.bincount(candidate[known], minlength=count)
    observed = measured >= OBSERVATION_MIN_MEASURED * lookups
    mean = np.stack([np.bincount(candidate[known], values[known, c], count) for c in range(3)], axis=1).astype(np.float64)
    mean /= np.maximum(measured, 1)[:, None]
    points_per_unit = subdivision * subdivision
    member, barycentric = draw(points_per_unit, point_rng, True)
    kept = np.repeat(observed, points_per_unit)
    member, barycentric = member[kept], barycentric[kept]
    points = _interpolate(scene.triangle_vertices[triangles[member]], barycentric)
    normals = scene.face_normals[triangles[member]].copy()
    toward = (viewpoint[member] if viewpoint.ndim == 2 else viewpoint[None]) - points
    normals[np.einsum("ij,ij->i", normals, toward) < 0] *= -1.0
    offset = 1e-4 * max(scene.scale, 1.0)
    largest = np.lexsort((-areas, unit))
    first = np.concatenate([[True], unit[largest][1:] != unit[largest][:-1]])
    representative = np.empty(count, dtype=np.int64)
    representative[unit[largest][first]] = triangles[largest][first]
    renumber = np.cumsum(observed) - 1
    return SurfaceObservations(points + offset * normals, normals, renumber[np.repeat(np.arange(count), points_per_unit)[kept]],
                               mean[observed], representative[observed])


def _triangle_observations(scene: SceneMesh, atlas: Atlas, triangles: np.ndarray, viewpoint: np.ndarray,
                           lookups: int, subdivision: int, patches: int,
                           rng: np.random.Generator) -> SurfaceObservations:
    """:func:`surface_observations` of triangles each on its own (its docstring's first paragraph)."""
    cells = subdivision_triangles(patches)  # (c, 3, 2) in the triangle's barycentrics
    # every (triangle, cell) pair is a candidate patch, triangle by triangle
    candidate_triangle = np.repeat(triangles, len(cells))
    candidate_cell = np.tile(np.arange(len(cells)), triangles.size)
    cell_of_lookup = np.repeat(candidate_cell, lookups)
    # uniform look-ups in each cell: a uniform point of the cell's (u, v) triangle
    barycentric = _interpolate(cells[cell_of_lookup], _uniform_barycentrics(len(cell_of_lookup), rng))
    values, known = atlas.lookup(np.repeat(candidate_triangle, lookups), barycentric)
    candidate = np.repeat(np.arange(candidate_triangle.size), lookups)
    count = np.bincount(candidate[known], minlength=candidate_triangle.size)
    observed = count >= OBSERVATION_MIN_MEASURED * lookups
    mean = np.stack([np.bincount(candidate[known], values[known, c], candidate_triangle.size) for c in range(3)],
                    axis=1).astype(np.float64)  # (an empty bincount is int)
    mean /= np.maximum(count, 1)[:, None]
    chosen, chosen_cell = candidate_triangle[observed], candidate_cell[observed]
    quadrature = subdivision_centroids(subdivision)  # within each patch
    patch_of_point = np.repeat(np.arange(chosen.size), len(quadrature))
    point_barycentric = _interpolate(cells[chosen_cell][patch_of_point], np.tile(quadrature, (chosen.size, 1)))
    points = _interpolate(scene.triangle_vertices[chosen][patch_of_point], point_barycentric)
    normals = scene.face_normals[chosen][patch_of_point].copy()
    if viewpoint.ndim == 2:
        viewpoint = np.repeat(viewpoint, len(cells), axis=0)[observed][patch_of_point]
    normals[np.einsum("ij,ij->i", normals, viewpoint - points) < 0] *= -1.0
    offset = 1e-4 * max(scene.scale, 1.0)
    return SurfaceObservations(points + offset * normals, normals, patch_of_point, mean[observed], chosen)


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


#: Quadrature of :func:`unmeasured_radiance` (subdivision², centroids) and surface-light samples per
#: point: an unmeasured triangle's radiance only enters the fit through its neighbours' irradiance
#: integrals, which average its Monte Carlo error further.
UNMEASURED_SUBDIVISION = 2
UNMEASURED_SURFACE_SAMPLES = 128


def unmeasured_radiance(field: RadianceField, triangles: np.ndarray, albedo: np.ndarray, triangle_power: np.ndarray,
                        *, source_direction: np.ndarray | None = None, source_irradiance: np.ndarray | None = None,
                        subdivision: int = UNMEASURED_SUBDIVISION, samples: int = UNMEASURED_SURFACE_SAMPLES,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The radiance a diffuse triangle of albedo ρ has under ``field``'s light, on each side:
    L = ρ Ē / π, Ē its mean irradiance over the centroids of its ``subdivision``² sub-triangles
    (:func:`irradiance_importance`: the field's surfaces and distant radiance, plus a compact
    source of irradiance E⊥ towards ``source_direction``, E⊥ max(0, n·d) V(x, d)).

    This is what one path-traced bounce gives the surface from its neighbours' radiance: for the
    texels no camera measured, it replaces a fill that copied lit neighbours onto a face turned away
    from the light (:class:`SidedAtlas`).

    triangles : (k,) global ids; albedo : (k, 3); triangle_power : (T,) as irradiance_importance's
    returns : radiance (k, 3) on the side the face normal points to, and (k, 3) on the other
    """
    scene = field.scene
    triangles = np.asarray(triangles, dtype=np.int64)
    if triangles.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    quadrature = subdivision_centroids(subdivision)
    corners = scene.triangle_vertices[triangles]
    points = quadrature_points(corners, quadrature)
    group = np.repeat(np.arange(triangles.size), len(quadrature))
    offset = 1e-4 * max(scene.scale, 1.0)
    sides = []
    for sign in (1.0, -1.0):
        normals = sign * scene.face_normals[triangles][group]
        lifted = points + offset * normals
        irradiance_at, _, _ = irradiance_importance(field, lifted, normals, triangle_power, samples=samples, seed=seed)
        total = np.stack([np.bincount(group, irradiance_at[:, c], triangles.size) for c in range(3)], axis=1)
        if source_direction is not None and source_irradiance is not None and np.any(np.asarray(source_irradiance) > 0):
            # Σ_x max(0, n·d) V(x, d) per triangle, as the fit's own column of the source
            lit = _source_columns(field.caster, lifted, normals, group, triangles.size,
                                  np.asarray(source_direction, dtype=np.float64)[None])[:, 0]
            total += np.outer(lit, np.asarray(source_irradiance, dtype=np.float64))
        sides.append(np.asarray(albedo, dtype=np.float64) * total / (len(quadrature) * np.pi))
    return sides[0], sides[1]
