"""Observations of the estimated surfaces under one lighting: the rows of the unseen-sky fit.

Each observation is a patch of an estimated triangle (quarters of it, :data:`OBSERVATION_PATCHES`;
on a scan a whole estimation patch) whose radiance the lighting's atlas measured: its quadrature
points, normals, measured radiance and group (the cross-validation folds of
sky/sky_fit.fit_unseen_sky). :func:`unmeasured_radiance` gives the texels nothing measured
the radiance the renderer will give them under a fit (ρ Ē / π, on the side they are seen from).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.reflectance.radiance_field import (Atlas, RadianceField, _interpolate, _uniform_barycentrics,
                                                irradiance_importance)
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.sky.sky_fit import _source_columns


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
OBSERVATION_LOOKUPS = 256  # Monte Carlo budget, not tuned
#: A patch is observed when at least this share of its look-ups was measured.
OBSERVATION_MIN_MEASURED = 0.9  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)
#: Each estimated triangle offers the fit the patches of its n-fold subdivision (n² of them), each
#: observed on its own: a triangle measured only in part (e.g. one the view frames in part, with
#: the rest only the probe's blurrier texels, or none) still constrains the sky through the
#: patches measured all over.
OBSERVATION_PATCHES = 2  # quadrature budget, not tuned
#: Subdivision of an observed patch into n² sub-triangles whose centroids carry its geometry:
#: a quadrature of the patch's mean sky visibility (a window's light has sharp edges; random
#: points would add their sampling error to the fit, stratified ones much less). 2² per quarter
#: triangle (16 per triangle) rendered the sample within 0.3 % (per triangle) of 3² (36), at 60 % of
#: the cost.
OBSERVATION_SUBDIVISION = 2  # quadrature budget, not tuned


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
#: Quadrature of :func:`unmeasured_radiance` (subdivision², centroids) and surface-light samples per
#: point: an unmeasured triangle's radiance only enters the fit through its neighbours' irradiance
#: integrals, which average its Monte Carlo error further.
UNMEASURED_SUBDIVISION = 2  # quadrature budget, not tuned
UNMEASURED_SURFACE_SAMPLES = 128  # Monte Carlo budget, not tuned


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

