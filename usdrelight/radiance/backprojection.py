"""Back-projection of probe radiance onto the geometry (paper section 4.4, exact).

Every texel of a per-triangle atlas (radiance/texel_atlas.py) is a world point P on its triangle. Its
radiance under lighting condition i comes from

1. the paired input view I_i, when it sees P (section 5.2.1: "from either I_i (when visible in
   I_i) or LL_i"): P projects inside the image and the segment camera -> P is unblocked;
2. else the probe LP_i, when the sphere sees P: Alhazen gives the reflection point x whose
   reflected ray reaches P, the segment x -> P must be unblocked, and the photo is sampled at x's
   pixel;
3. else it is *unknown* (alpha 0, source 0), never silently zero.

The view comes first because it resolves the surface far better: one of its pixels covers ~1 cm
of the sample's walls, while the sphere shows everything behind it in a thin ring at its rim,
where one probe pixel covers decimetres and mixes neighbouring surfaces. A relighting probe has
no view.

Unknown texels still need a value where the radiance is used as *light* (eq. 2's gather, the black
emitters of the renders): as zero they darken the irradiance of everything they face.
:func:`fill_unknown` gives each one an explicit estimate instead (the nearest known texels of its
own triangle under a capture probe, its known mean under a relighting probe;
for a triangle nothing saw, the mean of its neighbours across edges of the same mesh, coplanar
ones first), carried beside the measured radiance (the atlas's ``filled`` channels), never in
place of it: A still says unknown.

Unlike the paper, which looks texels up in the lat-long map LL_i through the position map, this
solves Alhazen per texel: the same exact mapping without a second resampling (and its blur).

Pixels that mix in the sky: a photo's pixel integrates its whole footprint (and the lens's
spread), so a pixel at the edge of a window mixes the sky, often 10-100x brighter, into the wall
beside it. A lamp's edge blurs onto the ceiling around it alike. Pixels within
:data:`MIXED_PIXEL_RADIUS` of a pixel whose centre ray (reflected on the sphere, or straight from
the view; :func:`pixel_surfaces`) sees another surface -- another mesh, a face beyond a crease, or
the sky (:func:`mixed_pixels`) -- are therefore not used for surfaces: a texel there interpolates
its other taps (:func:`_sample_without`), or, when all four are mixed, is unknown and filled from
its triangle's known texels (:func:`fill_unknown`), so the surface keeps its coverage (an unknown
strip along every window would darken the irradiance that eq. 2 divides by). Those texels stay
unknown, not read from the clean pixels of their own surface a pixel or two in: the triangles along
the edges are then measured over less than 90 % of their surface and leave the relight stage's sky
fit (surface_observations.OBSERVATION_MIN_MEASURED), which is better without them.

Texel size: a probe pixel seen from S subtends about (2 / r_px) rad on average over the sphere
(the disc of radius r_px pixels maps to ~4π sr: dω ≈ 4π / (π r_px²) = 4 / r_px² per pixel). A
surface at distance d from S therefore receives one probe sample per ~(2 d / r_px) of length
(more at grazing incidence); finer texels would pretend detail the probe cannot give. Texels are
sized to that footprint, times ``texel_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.radiance import texel_atlas as atlas_layout
from usdrelight.radiance.latlong_registration import OCCLUSION_MARGIN, ProbeView
from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh, edge_neighbours, planes, welded_corners
from usdrelight.optics.alhazen import solve_reflection_points
from usdrelight.optics.camera import Intrinsics, pixel_rays_world, project_points
from usdrelight.optics.mirror_sphere import reflect_pixels
from usdrelight.optics.image_sampling import bilinear_sample

SOURCE_UNKNOWN, SOURCE_PROBE, SOURCE_VIEW = 0, 1, 2
#: The atlas EXR's channels of :func:`fill_unknown`'s radiance (RGB, A and source are the measured).
FILLED_CHANNELS = ("filled.R", "filled.G", "filled.B", "filled.A")


@dataclass
class ViewImage:
    """An input view (radiance already exposure-corrected) and its camera."""

    radiance: np.ndarray  # (H, W, 3) float32
    valid: np.ndarray  # (H, W) bool
    intrinsics: Intrinsics
    camera_rotation: np.ndarray
    camera_center: np.ndarray


@dataclass
class Backprojection:
    atlas: atlas_layout.AtlasLayout
    radiance: np.ndarray  # (h, w, 3) float32 atlas, 0 where unknown
    source: np.ndarray  # (h, w) uint8: SOURCE_*
    triangle_radiance: np.ndarray  # (T, 3) float32 mean over known texels (NaN when none)
    triangle_source: np.ndarray  # (T,) uint8 majority source of the triangle's texels
    known_fraction: float  # fraction of texels with a known radiance
    filled_radiance: np.ndarray | None = None  # (h, w, 3) float32: radiance, unknown texels filled
    filled_valid: np.ndarray | None = None  # (h, w) bool: known or filled


def texel_world_sizes(scene: SceneMesh, sphere_center: np.ndarray, outline_radius_pixels: float,
                      texel_scale: float = 1.0) -> np.ndarray:
    """(T,) target texel size per triangle: the probe's footprint 2 d / r_px at its centroid."""
    distance = np.linalg.norm(scene.centroids - sphere_center, axis=1)
    return texel_scale * 2.0 * distance / max(outline_radius_pixels, 1.0)


def backproject(scene: SceneMesh, caster: RayCaster, probe: ProbeView, view: ViewImage | None, *,
                texel_scale: float = 1.0) -> Backprojection:
    atlas, texel_index, triangle, points = _texel_points(scene, probe, texel_scale)
    values = np.zeros((texel_index.size, 3), dtype=np.float32)
    source = np.zeros(texel_index.size, dtype=np.uint8)
    remaining = np.arange(texel_index.size)
    mesh = scene.mesh_of_triangle[triangle]
    if view is not None:
        from_view, view_values = _from_view(caster, view, points, mesh)
        values[from_view] = view_values[from_view]
        source[from_view] = SOURCE_VIEW
        remaining = np.flatnonzero(~from_view)
    from_probe, probe_values = _from_probe(caster, probe, points[remaining], mesh[remaining])
    values[remaining[from_probe]] = probe_values[from_probe]
    source[remaining[from_probe]] = SOURCE_PROBE
    # a surface the probe shows only in mixed pixels (a small lamp, a thin strip): unmixed from its
    # surround rather than lost (unmixed_probe_values). "Surface" is the plane (scene_mesh.planes),
    # not the triangle: a scan's small triangles mostly have no clean texel of their own, and
    # unmixing them (a division by coverages down to MIN_COVERAGE) amplified every bright neighbour
    # into them; on a plane the probe resolves elsewhere fill_unknown continues its clean texels.
    plane = planes(scene)
    resolved = np.bincount(plane[triangle[source > 0]], minlength=int(plane.max()) + 1) > 0
    unresolved = np.flatnonzero(~resolved[plane[triangle]])
    if unresolved.size:
        unmixed, ok = unmixed_probe_values(caster, probe, points[unresolved], mesh[unresolved])
        values[unresolved[ok]] = unmixed[ok]
        source[unresolved[ok]] = SOURCE_PROBE

    radiance = np.zeros((atlas.height * atlas.width, 3), dtype=np.float32)
    radiance[texel_index] = values
    source_image = np.zeros(atlas.height * atlas.width, dtype=np.uint8)
    source_image[texel_index] = source
    known = source > 0
    triangle_radiance = _mean_per_triangle(triangle[known], values[known], scene.triangle_count)
    triangle_source = _majority_source(triangle, source, scene.triangle_count)
    radiance = radiance.reshape(atlas.height, atlas.width, 3)
    # (consumers read a never-seen triangle's fill from the atlas, filled.R/G/B/A; the proxies'
    # relight:radiance primvar holds measured means only)
    # continuing the nearest known texels only where the lighting's own view filled what it sees:
    # an unknown texel is then one no camera of this lighting saw (see _grow_within_triangles)
    filled, filled_valid, _ = fill_unknown(scene, atlas.texel_triangle, atlas.texel_barycentric, radiance,
                                           source_image.reshape(atlas.height, atlas.width) != SOURCE_UNKNOWN,
                                           triangle_radiance, grow=view is not None)
    return Backprojection(atlas, radiance, source_image.reshape(atlas.height, atlas.width), triangle_radiance,
                          triangle_source, float(known.mean()) if known.size else 0.0, filled, filled_valid)


def _texel_points(scene: SceneMesh, probe: ProbeView, texel_scale: float
                  ) -> tuple[atlas_layout.AtlasLayout, np.ndarray, np.ndarray, np.ndarray]:
    """The probe's atlas and its texels: flat texel ids (n,), their triangles (n,) and world points (n, 3)."""
    corners = scene.triangle_vertices
    edges = np.linalg.norm(corners[:, [1, 2, 0]] - corners, axis=2)
    sizes = atlas_layout.cell_sizes(edges, texel_world_sizes(scene, probe.sphere_center, probe.outline_radius, texel_scale))
    atlas = atlas_layout.pack(sizes)
    texel_index = np.flatnonzero(atlas.texel_triangle.ravel() >= 0)
    triangle = atlas.texel_triangle.ravel()[texel_index]
    uv = atlas.texel_barycentric.reshape(-1, 2)[texel_index]
    points = (corners[triangle, 0] * (1.0 - uv[:, :1] - uv[:, 1:]) + corners[triangle, 1] * uv[:, :1]
              + corners[triangle, 2] * uv[:, 1:])
    return atlas, texel_index, triangle, points


@dataclass
class PairedSamples:
    """The scene points that both a probe and its input view see, each read from both photos.

    points : (n, 3) float64 world, the atlas texels' points (all of them)
    probe_radiance : (n, 3) float32, the probe photo as given (``ProbeView.radiance``), bilinear
    view_radiance : (n, 3) float32, the view's radiance, bilinear
    reflection_points : (n, 3) float64 world, the point on the sphere that reflects each point
        into the probe camera (Alhazen; NaN where none)
    valid : (n,) bool, both photos see the point unblocked and read it from four taps that are all
        valid (not saturated, finite) and none mixed (:func:`mixed_pixels`)
    """

    points: np.ndarray
    probe_radiance: np.ndarray
    view_radiance: np.ndarray
    reflection_points: np.ndarray
    valid: np.ndarray


def paired_samples(scene: SceneMesh, caster: RayCaster, probe: ProbeView, view: ViewImage, *,
                   texel_scale: float = 1.0) -> PairedSamples:
    """Each atlas texel (the layout :func:`backproject` uses) as the probe and the view see it.

    The same look-ups as :func:`backproject` (Alhazen and the reflected segment's occlusion for the
    probe, the straight segment for the view, the mixed pixels of both), but stricter: a sample
    counts only where both see it and all four bilinear taps of each are clean, so that it is one
    surface's radiance in both photos (the probe reflectance's measurement, radiance/probe_reflectance.py).
    """
    _, _, _, points = _texel_points(scene, probe, texel_scale)
    reflection, probe_pixels, probe_seen = _probe_lookup(caster, probe, points)
    view_pixels, view_seen = _view_lookup(caster, view, points)
    probe_values, probe_clean = bilinear_sample(probe.radiance, np.where(probe_seen[:, None], probe_pixels, np.nan),
                                                probe.valid & ~_probe_mixed(caster, probe))
    view_values, view_clean = bilinear_sample(view.radiance, np.where(view_seen[:, None], view_pixels, np.nan),
                                              view.valid & ~_view_mixed(caster, view))
    return PairedSamples(points, probe_values, view_values, reflection,
                         probe_seen & probe_clean & view_seen & view_clean)


def atlas_values(channels, *, filled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """An atlas EXR's radiance (h, w, 3) float32 and where it has a value (h, w) bool.

    channels : name -> (h, w) array (``ExrImage.channels``)
    filled : the :data:`FILLED_CHANNELS` estimate where the file has it (what lights the scene), else
        the measured RGB where A says known (0 elsewhere)
    """
    names = FILLED_CHANNELS if filled and all(name in channels for name in FILLED_CHANNELS) else ("R", "G", "B", "A")
    rgb = np.stack([np.asarray(channels[name], dtype=np.float32) for name in names[:3]], axis=2)
    valid = np.asarray(channels[names[3]]) > 0.5 if names[3] in channels else np.ones(rgb.shape[:2], dtype=bool)
    return np.ascontiguousarray(np.where(valid[..., None], rgb, 0.0), dtype=np.float32), valid


#: Neighbours across an edge count as coplanar (first fill pass) when their normals agree this well.
FILL_COPLANAR_COSINE = float(np.cos(np.radians(10.0)))


def fill_unknown(scene: SceneMesh, texel_triangle: np.ndarray, texel_barycentric: np.ndarray, radiance: np.ndarray,
                 known: np.ndarray, triangle_radiance: np.ndarray, *, grow: bool = True
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An estimate for every unknown texel (see the module docstring).

    texel_triangle : (h, w) int64 atlas texel -> triangle (-1 outside cells); texel_barycentric :
    (h, w, 2) the (u, v) each texel samples; radiance (h, w, 3); known (h, w) bool;
    triangle_radiance (T, 3) mean over known texels (NaN where none).
    A texel of a partly seen triangle continues the nearest known texels of its triangle
    (:func:`_grow_within_triangles`; with ``grow`` False it takes the triangle's known mean). A
    triangle nothing saw first gets a value, the area-weighted mean of its valued edge neighbours
    in the same mesh, spread until every connected triangle has one -- coplanar neighbours first
    (a wall's unseen strip continues the wall, not the corner's other wall), then any; its texels
    then interpolate (barycentrically) the values at its corners, each the area-weighted mean of
    the valued triangles of its plane around that vertex (scene_mesh.planes), so that an unseen
    patch has no steps at its triangles' edges.
    Meshes with no known texel stay unfilled (0, NaN per triangle).
    returns : filled radiance (h, w, 3) float32 (equal to ``radiance`` where known), where it has a
    value (h, w) bool (known or filled), per-triangle fill values (T, 3) float32 (the known mean
    where there is one)
    """
    values = np.asarray(triangle_radiance, dtype=np.float64).copy()
    first, second = edge_neighbours(scene)
    coplanar = np.abs(np.einsum("ij,ij->i", scene.face_normals[first], scene.face_normals[second])) >= FILL_COPLANAR_COSINE
    for keep in (coplanar, np.ones_like(coplanar)):
        _spread(values, np.concatenate([first[keep], second[keep]]), np.concatenate([second[keep], first[keep]]),
                scene.areas)
    filled = np.asarray(radiance, dtype=np.float32).copy()
    fill = ~known & (texel_triangle >= 0)
    fill_values = values[texel_triangle[fill]]
    unseen = ~np.all(np.isfinite(np.asarray(triangle_radiance, dtype=np.float64)), axis=1)[texel_triangle[fill]]
    if unseen.any():  # texels of triangles nothing saw: between their corners' values
        corner = _corner_values(scene, values)[texel_triangle[fill][unseen]]  # (n, 3 corners, 3)
        uv = texel_barycentric[fill][unseen]
        weights = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
        fill_values[unseen] = np.einsum("nk,nkc->nc", weights, corner)
    if grow:
        grown, reached_by_growth = _grow_within_triangles(texel_triangle, radiance, known)
        from_neighbours = reached_by_growth[fill]
        fill_values[from_neighbours] = grown[fill][from_neighbours]
    reached = np.all(np.isfinite(fill_values), axis=1)
    filled[fill] = np.where(reached[:, None], fill_values, 0.0)
    valid = known.copy()
    valid[fill] = reached
    return filled, valid, values.astype(np.float32)


def _grow_within_triangles(texel_triangle: np.ndarray, radiance: np.ndarray, known: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Unknown texels of partly known triangles from their nearest known texels of the same
    triangle: grown ring by ring (4-neighbours in the atlas, whose texel grid is affine on each
    triangle), each new texel the mean of its already valued neighbours, until every texel that a
    known one of its triangle reaches is valued.

    Why not the triangle's known mean: what the sphere cannot see is usually next to what changes
    the radiance -- the occluder that hides it, a bright emitter's edge (the ceiling beside a lamp:
    hidden by it, the occlusion margin, the mixed pixels along every surface edge,
    :func:`mixed_pixels`) -- and the mean mixes in texels a triangle's length away.

    Only for a lighting whose input view filled the texels it sees (a capture probe): there every
    texel left unknown is one that no camera of the lighting saw, and a render of that view never
    shows what the growth put there. A relighting probe's view must not fill anything (its photo is
    the comparison), so its unknown texels include what that view sees: grown, it would show in the
    comparison renders; they keep
    the triangle's mean (``fill_unknown(grow=False)``).
    returns : radiance (h, w, 3) float64 (the known values where known), valued (h, w) bool
    """
    height, width = texel_triangle.shape
    owner = texel_triangle.ravel()
    values = np.asarray(radiance, dtype=np.float64).reshape(-1, 3).copy()
    valued = np.asarray(known, dtype=bool).ravel() & (owner >= 0)
    # only triangles with a known texel grow (the others interpolate their corners, fill_unknown);
    # after the first ring, only the unknown neighbours of the last ring can be reached
    seen_triangles = np.zeros(max(int(owner.max(initial=-1)) + 1, 1), dtype=bool)
    seen_triangles[owner[valued]] = True
    frontier = np.flatnonzero(~valued & (owner >= 0) & seen_triangles[np.maximum(owner, 0)])
    while frontier.size:
        neighbours = _same_triangle_neighbours(frontier, owner, height, width)  # (4, n), -1: none
        usable = (neighbours >= 0) & valued[np.maximum(neighbours, 0)]
        count = usable.sum(axis=0)
        total = np.where(usable[..., None], values[np.maximum(neighbours, 0)], 0.0).sum(axis=0)
        grow = count > 0
        if not grow.any():
            break
        values[frontier[grow]] = total[grow] / count[grow, None]
        valued[frontier[grow]] = True
        reached = neighbours[:, grow].ravel()
        reached = reached[reached >= 0]
        frontier = np.unique(reached[~valued[reached]])
    return values.reshape(height, width, 3), valued.reshape(height, width)


def _same_triangle_neighbours(texels: np.ndarray, owner: np.ndarray, height: int, width: int) -> np.ndarray:
    """(4, n) flat ids of the up / down / left / right atlas neighbours of ``texels`` (flat ids)
    that belong to the same triangle (``owner``: flat texel -> triangle), -1 where there is none."""
    rows, columns = np.divmod(texels, width)
    neighbours = np.full((4, texels.size), -1, dtype=np.int64)
    for k, (row_step, column_step) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        row, column = rows + row_step, columns + column_step
        inside = (row >= 0) & (row < height) & (column >= 0) & (column < width)
        neighbour = np.where(inside, row * width + column, 0)
        neighbours[k] = np.where(inside & (owner[neighbour] == owner[texels]), neighbour, -1)
    return neighbours


def _corner_values(scene: SceneMesh, values: np.ndarray) -> np.ndarray:
    """(T, 3, k): at each triangle corner, the area-weighted mean of ``values`` (T, k) over the
    triangles of the same plane (scene_mesh.planes) around that vertex whose values are finite (the
    triangle's own value where none is)."""
    corners = welded_corners(scene)
    plane = planes(scene)
    _, group = np.unique(np.column_stack([corners.ravel(), np.repeat(plane, 3)]), axis=0, return_inverse=True)
    group = group.ravel()
    owner = np.repeat(np.arange(scene.triangle_count), 3)
    valued = np.all(np.isfinite(values), axis=1)
    weight = np.where(valued, scene.areas, 0.0)[owner]
    total_weight = np.bincount(group, weight)
    result = np.empty((scene.triangle_count * 3, values.shape[1]))
    for c in range(values.shape[1]):
        total = np.bincount(group, weight * np.where(valued, values[:, c], 0.0)[owner])
        with np.errstate(invalid="ignore", divide="ignore"):
            result[:, c] = np.where(total_weight[group] > 0, total[group] / total_weight[group], values[owner, c])
    return result.reshape(scene.triangle_count, 3, values.shape[1])


def _spread(values: np.ndarray, source: np.ndarray, target: np.ndarray, areas: np.ndarray) -> None:
    """In place: every non-finite row of ``values`` (T, k) with valued neighbours (directed pairs
    ``source`` -> ``target``) becomes their area-weighted mean, repeated until nothing changes."""
    count = len(values)
    while True:
        valued = np.all(np.isfinite(values), axis=1)
        use = valued[source] & ~valued[target]
        if not use.any():
            return
        weight = np.bincount(target[use], areas[source[use]], count)
        total = np.stack([np.bincount(target[use], areas[source[use]] * values[source[use], c], count)
                          for c in range(values.shape[1])], axis=1)
        reached = weight > 0
        if not reached.any():  # only zero-area neighbours left: no further progress
            return
        values[reached] = total[reached] / weight[reached, None]


#: Pixels this close (in pixels, Chebyshev) to a pixel that sees another surface (or the distant
#: sky) are mixed: not used for surfaces. 1 covers a box-filtered pixel's footprint and the bilinear
#: taps around a sample; a lens with a wider spread needs more.
MIXED_PIXEL_RADIUS = 1
#: Two pixels of one mesh see different surfaces when their normals differ by more than this (a
#: crease: a box's edge). Smooth meshes (tessellated curves) stay one surface.
CREASE_DEGREES = 30.0
#: :func:`pixel_surfaces` labels: the pixel's ray leaves the scene / misses the sphere.
LABEL_SKY, LABEL_OFF = -1, -2


def _shifted_windows(shape: tuple[int, int], radius: int):
    """(target, source) slice pairs: ``a[target]`` and ``a[source]`` are pixels (dy, dx) apart, for
    every offset of the (2r+1)² square but (0, 0)."""
    height, width = shape
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            if dy or dx:
                yield ((slice(max(dy, 0), height + min(dy, 0)), slice(max(dx, 0), width + min(dx, 0))),
                       (slice(max(-dy, 0), height + min(-dy, 0)), slice(max(-dx, 0), width + min(-dx, 0))))


def pixel_surfaces(caster: RayCaster, shape: tuple[int, int], intrinsics: Intrinsics, camera_rotation: np.ndarray,
                   camera_center: np.ndarray, sphere: tuple[np.ndarray, float] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """What each pixel's centre ray sees first -- straight from the camera, or, with ``sphere =
    (centre, radius)``, after its mirror reflection on the sphere.

    returns mesh (H, W) int64: the mesh index, :data:`LABEL_SKY` where the ray leaves the scene,
    :data:`LABEL_OFF` where it misses the sphere; normal (H, W, 3) float64: the hit face's normal
    (zero elsewhere)."""
    height, width = shape
    ys, xs = np.mgrid[0:height, 0:width]
    pixels = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1).astype(np.float64)
    if sphere is None:
        origins, directions = pixel_rays_world(pixels, intrinsics, camera_rotation, camera_center)
        on, t_min = np.ones(len(pixels), dtype=bool), 0.0
    else:
        origins, directions, on = reflect_pixels(pixels, intrinsics, camera_rotation, camera_center, *sphere)
        t_min = sphere[1] * OCCLUSION_MARGIN
    mesh = np.full(len(pixels), LABEL_OFF, dtype=np.int64)
    normal = np.zeros((len(pixels), 3))
    index = np.flatnonzero(on)
    hits = caster.intersect(origins[index], directions[index], t_min=t_min, refine=False)
    triangle = hits.triangle
    mesh[index] = np.where(hits.hit, caster.scene_mesh.mesh_of_triangle[np.maximum(triangle, 0)], LABEL_SKY)
    normal[index[hits.hit]] = caster.scene_mesh.face_normals[triangle[hits.hit]]
    return mesh.reshape(height, width), normal.reshape(height, width, 3)


def mixed_pixels(mesh: np.ndarray, normal: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) bool: pixels within ``radius`` of a pixel that sees another surface -- another mesh,
    the sky, or a face of the same mesh beyond a crease (:data:`CREASE_DEGREES`). Pixels off the
    sphere (:data:`LABEL_OFF`) are no surface: the photo's validity mask handles them.

    Why every surface edge and not only the sky's: a ceiling lamp's edge blurs just the same,
    which lowers the lamp's emitted power and raises the albedos it lights."""
    crease_cos = np.cos(np.radians(CREASE_DEGREES))
    surface = mesh != LABEL_OFF
    mixed = np.zeros(mesh.shape, dtype=bool)
    for target, source in _shifted_windows(mesh.shape, radius):
        other = mesh[source] != mesh[target]
        other |= (mesh[target] >= 0) & (np.einsum("ijk,ijk->ij", normal[source], normal[target]) < crease_cos)
        mixed[target] |= other & surface[source] & surface[target]
    return mixed


def _probe_lookup(caster: RayCaster, probe: ProbeView, points: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the probe photo shows each point: reflection points (n, 3), pixels (n, 2), seen (n,)
    bool (a reflection point in front of the camera whose segment to the point is unblocked)."""
    reflection, valid = solve_reflection_points(points, probe.camera_center, probe.sphere_center, probe.sphere_radius)
    pixels, in_front = project_points(np.where(valid[:, None], reflection, probe.sphere_center), probe.intrinsics,
                                      probe.camera_rotation, probe.camera_center)
    valid &= in_front
    segment = points - reflection
    length = np.linalg.norm(segment, axis=1)
    check = np.flatnonzero(valid)
    blocked = caster.occluded(reflection[check], segment[check] / length[check, None],
                              length[check] * (1.0 - OCCLUSION_MARGIN), t_min=probe.sphere_radius * OCCLUSION_MARGIN)
    valid[check[blocked]] = False
    return reflection, pixels, valid


def _probe_mixed(caster: RayCaster, probe: ProbeView) -> np.ndarray:
    return mixed_pixels(*pixel_surfaces(caster, probe.valid.shape, probe.intrinsics, probe.camera_rotation,
                                        probe.camera_center, (probe.sphere_center, probe.sphere_radius)),
                        MIXED_PIXEL_RADIUS)


def _view_lookup(caster: RayCaster, view: ViewImage, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the view shows each point: pixels (n, 2), visible (n,) bool (in front, unblocked)."""
    pixels, in_front = project_points(points, view.intrinsics, view.camera_rotation, view.camera_center)
    segment = points - view.camera_center
    length = np.linalg.norm(segment, axis=1)
    check = np.flatnonzero(in_front)
    blocked = caster.occluded(np.broadcast_to(view.camera_center, (check.size, 3)), segment[check] / length[check, None],
                              length[check] * (1.0 - OCCLUSION_MARGIN))
    visible = in_front.copy()
    visible[check[blocked]] = False
    return pixels, visible


def _view_mixed(caster: RayCaster, view: ViewImage) -> np.ndarray:
    return mixed_pixels(*pixel_surfaces(caster, view.valid.shape, view.intrinsics, view.camera_rotation,
                                        view.camera_center), MIXED_PIXEL_RADIUS)


#: Sub-pixel rays per side that measure a mixed pixel's coverage by each surface (16 per pixel:
#: coverage to 1/16, finer than the photo's own noise on a pixel that mixes a lamp and a ceiling).
COVERAGE_SUBPIXELS = 4
#: Below this coverage of its surface a mixed pixel is not unmixed (the division by the coverage
#: would amplify the surround's error more than 5-fold).
MIN_COVERAGE = 0.2
#: Half-size (pixels) of the window whose clean pixels of other surfaces give a mixed pixel's surround.
SURROUND_RADIUS = 2


def unmixed_probe_values(caster: RayCaster, probe: ProbeView, points: np.ndarray, mesh: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The radiance of surface points that the probe shows only in mixed pixels, unmixed.

    A pixel that sees a surface s over a share a of its footprint and other surfaces over the rest
    reads L_p = a L_s + (1 − a) L_surround, so L_s = (L_p − (1 − a) L_surround) / a. The coverage a
    is ray traced (:data:`COVERAGE_SUBPIXELS`² reflected sub-pixel rays of the pixel that shows the
    point, nearest pixel); L_surround is the mean of the clean pixels of other surfaces within
    :data:`SURROUND_RADIUS` pixels (none: 0, e.g. a lamp against the dark). Without it a lamp that
    the sphere shows only a few pixels wide -- all of them beside the ceiling, so all mixed
    (:func:`mixed_pixels`) -- would be unknown, and whatever it lights would seem lit by nothing.
    Limits: the surround is taken as uniform; where it is not (a lamp between a bright and a dark
    surface) the estimate is off by the surround's spread times (1 − a) / a.

    points : (n, 3) world points; mesh : (n,) int the mesh index of each point's surface
    returns values (n, 3) float32 (≥ 0), ok (n,) bool (seen, in a valid pixel, coverage ≥ MIN_COVERAGE)
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    mesh = np.asarray(mesh, dtype=np.int64).reshape(-1)
    height, width = probe.valid.shape
    _, pixels, seen = _probe_lookup(caster, probe, points)
    column = np.floor(np.where(seen, pixels[:, 0], -1.0)).astype(np.int64)
    row = np.floor(np.where(seen, pixels[:, 1], -1.0)).astype(np.int64)
    inside = seen & (column >= 0) & (column < width) & (row >= 0) & (row < height)
    flat = np.where(inside, row * width + column, 0)
    inside &= probe.valid.ravel()[flat]
    values = np.zeros((len(points), 3), dtype=np.float32)
    if not inside.any():
        return values, inside
    pairs, inverse = np.unique(np.stack([flat[inside], mesh[inside]], axis=1), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    # coverage of each (pixel, mesh) pair by sub-pixel rays
    count = COVERAGE_SUBPIXELS
    offsets = (np.arange(count) + 0.5) / count
    sub_x, sub_y = np.meshgrid(offsets, offsets)
    pair_row, pair_column = np.divmod(pairs[:, 0], width)
    sub_pixels = np.stack([(pair_column[:, None] + sub_x.ravel()[None]).ravel(),
                           (pair_row[:, None] + sub_y.ravel()[None]).ravel()], axis=1)
    origins, directions, on = reflect_pixels(sub_pixels, probe.intrinsics, probe.camera_rotation, probe.camera_center,
                                             probe.sphere_center, probe.sphere_radius)
    sub_mesh = np.full(len(sub_pixels), LABEL_OFF, dtype=np.int64)
    index = np.flatnonzero(on)
    hits = caster.intersect(origins[index], directions[index], t_min=probe.sphere_radius * OCCLUSION_MARGIN,
                            refine=False)
    sub_mesh[index] = np.where(hits.hit, caster.scene_mesh.mesh_of_triangle[np.maximum(hits.triangle, 0)], LABEL_SKY)
    coverage = (sub_mesh.reshape(len(pairs), count * count) == pairs[:, 1:2]).mean(axis=1)
    # the surround: clean pixels of other surfaces (or of the sky) around the pixel
    labels, normals = pixel_surfaces(caster, probe.valid.shape, probe.intrinsics, probe.camera_rotation,
                                     probe.camera_center, (probe.sphere_center, probe.sphere_radius))
    clean = ~mixed_pixels(labels, normals, MIXED_PIXEL_RADIUS) & probe.valid & (labels != LABEL_OFF)
    radius = SURROUND_RADIUS
    dy, dx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    window_row = np.clip(pair_row[:, None] + dy.ravel()[None], 0, height - 1)
    window_column = np.clip(pair_column[:, None] + dx.ravel()[None], 0, width - 1)
    window = window_row * width + window_column
    usable = clean.ravel()[window] & (labels.ravel()[window] != pairs[:, 1:2])
    around = probe.radiance.reshape(-1, 3)[window].astype(np.float64)  # (pairs, window, 3)
    surround = (around * usable[..., None]).sum(axis=1) / np.maximum(usable.sum(axis=1), 1)[:, None]
    reading = probe.radiance.reshape(-1, 3)[pairs[:, 0]].astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        unmixed = (reading - (1.0 - coverage[:, None]) * surround) / coverage[:, None]
    pair_ok = coverage >= MIN_COVERAGE
    ok = inside.copy()
    ok[inside] = pair_ok[inverse]
    values[inside] = np.where(pair_ok[inverse, None], np.maximum(np.nan_to_num(unmixed[inverse]), 0.0),
                              0.0).astype(np.float32)
    return values, ok


def _from_probe(caster: RayCaster, probe: ProbeView, points: np.ndarray, mesh: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    _, pixels, valid = _probe_lookup(caster, probe, points)
    labels, normals = pixel_surfaces(caster, probe.valid.shape, probe.intrinsics, probe.camera_rotation,
                                     probe.camera_center, (probe.sphere_center, probe.sphere_radius))
    values, sampled = _sample_without(probe.radiance, np.where(valid[:, None], pixels, np.nan), probe.valid,
                                      mixed_pixels(labels, normals, MIXED_PIXEL_RADIUS), labels, mesh)
    return valid & sampled, values


def _from_view(caster: RayCaster, view: ViewImage, points: np.ndarray, mesh: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    pixels, visible = _view_lookup(caster, view, points)
    labels, normals = pixel_surfaces(caster, view.valid.shape, view.intrinsics, view.camera_rotation,
                                     view.camera_center)
    values, sampled = _sample_without(view.radiance, np.where(visible[:, None], pixels, np.nan), view.valid,
                                      mixed_pixels(labels, normals, MIXED_PIXEL_RADIUS), labels, mesh)
    return visible & sampled, values


def _sample_without(image: np.ndarray, pixels: np.ndarray, valid: np.ndarray, mixed: np.ndarray,
                    labels: np.ndarray | None = None, mesh: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (n, 3) of ``image`` over its taps that are clean, renormalised:
    Σ w_k c_k L_k / Σ w_k c_k with c_k = 1 for a tap that is not ``mixed`` and (given ``labels``
    (H, W), what each pixel sees, and ``mesh`` (n,), each sample's surface) sees the sample's own
    surface; the four taps must be ``valid``, as in bilinear_sample. A sample beside a window reads
    the clean pixels of its own surface; one with no clean tap of its own surface (a lamp the photo
    shows a pixel or two wide, whose neighbour taps are clean ceiling) is not sampled.
    returns values (n, 3) float32, sampled (n,) bool"""
    height, width = valid.shape
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    x, y = pixels[:, 0] - 0.5, pixels[:, 1] - 0.5
    inside = np.isfinite(x) & np.isfinite(y) & (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)
    x, y = np.clip(np.where(inside, x, 0.0), 0.0, width - 1.0), np.clip(np.where(inside, y, 0.0), 0.0, height - 1.0)
    x0, y0 = np.minimum(np.floor(x).astype(np.int64), max(width - 2, 0)), np.minimum(np.floor(y).astype(np.int64),
                                                                                     max(height - 2, 0))
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    flat_image, flat_valid = image.reshape(-1, image.shape[-1]), valid.ravel()
    clean = ~mixed.ravel()
    total = np.zeros((len(pixels), 3))
    weight = np.zeros(len(pixels))
    all_valid = inside.copy()
    for tap_x, tap_y, w in ((x0, y0, (1 - fx) * (1 - fy)), (x1, y0, fx * (1 - fy)), (x0, y1, (1 - fx) * fy),
                            (x1, y1, fx * fy)):
        tap = tap_y * width + tap_x
        all_valid &= flat_valid[tap]
        own = clean[tap] if labels is None or mesh is None else clean[tap] & (labels.ravel()[tap] == mesh)
        w = w * own
        weight += w
        total += w[:, None] * flat_image[tap]
    sampled = all_valid & (weight > 1e-6)
    values = np.where(sampled[:, None], total / np.maximum(weight, 1e-6)[:, None], 0.0)
    return values.astype(np.float32), sampled


def _mean_per_triangle(triangle: np.ndarray, values: np.ndarray, count: int) -> np.ndarray:
    sums = np.zeros((count, 3), dtype=np.float64)
    np.add.at(sums, triangle, values)
    hits = np.bincount(triangle, minlength=count).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = sums / hits[:, None]
    mean[hits == 0] = np.nan
    return mean.astype(np.float32)


def _majority_source(triangle: np.ndarray, source: np.ndarray, count: int) -> np.ndarray:
    votes = np.zeros((count, 3), dtype=np.int64)
    np.add.at(votes, (triangle, source.astype(np.int64)), 1)
    return np.argmax(votes, axis=1).astype(np.uint8)
