"""The synthetic room's scene model: constants, meshes, lighting conditions, placements.

Renderer-free numpy arrays (metres, Y up) that USD (:mod:`room_usd`) and Mitsuba (the last section
here, :func:`mitsuba_scene_dict`) both consume unchanged. Placements are the only part that depends
on the seed.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from usdrelight.errors import InputError
from usdrelight.optics.camera import Intrinsics, look_at_rotation
from usdrelight.samplegen import raytrace

# =============================================================================================
# Constants of the scene (metres, Y up)
# =============================================================================================

ROOM_MIN = np.array([-2.0, 0.0, -1.75])
ROOM_MAX = np.array([2.0, 3.0, 1.75])
#: Window in the front wall (z = ROOM_MAX.z): x range, y range.
WINDOW_X = (-0.75, 0.75)
WINDOW_Y = (1.0, 2.0)
BOX_MIN = np.array([-1.2, 0.0, -1.0])
BOX_MAX = np.array([-0.6, 0.6, -0.4])
CEILING_LIGHT_X = (-0.4, 0.4)
CEILING_LIGHT_Z = (-0.25, 0.25)
CEILING_LIGHT_Y = 2.99
#: Target edge length of the triangulation of walls, floor and ceiling.
CELL_SIZE = 0.5

SPHERE_RADIUS = 0.05
SPHERE_REFLECTANCE = 0.9
MAX_DEPTH = 8
#: Correspondences are picked inside this fraction of the sphere's radius (grazing reflections
#: near the rim are ill-conditioned).
CORRESPONDENCE_MAX_IMPACT = 0.9
CORRESPONDENCE_COUNT = 32
#: Distances from the sphere centre to the nearest room surface (metres).
SPHERE_SURFACE_DISTANCE = (0.3, 0.6)
PROBE_CAMERA_DISTANCE = (0.6, 1.4)
#: Sphere outline height as a fraction of the probe image height.
PROBE_FILL = (0.62, 0.72)
#: Film size of the input views (mm, 4:3) and of the square probe camera.
VIEW_FOCAL_LENGTH = 20.0
VIEW_APERTURE = (36.0, 27.0)
PROBE_APERTURE = 24.0
CLIPPING_RANGE = (0.01, 100.0)

HDRI_DIR_ENV = "USDRELIGHT_HDRI_DIR"
TRUTH_FORMAT_VERSION = 1


@dataclass(frozen=True)
class Quality:
    """Image sizes (pixels) and samples per pixel of one generation."""

    view_size: tuple[int, int]
    probe_size: int
    view_spp: int
    probe_spp: int
    albedo_spp: int

    @classmethod
    def make(cls, *, quick: bool, scale: float, spp: int | None) -> "Quality":
        view_w, view_h, probe, view_spp, probe_spp, albedo_spp = (
            (80, 60, 96, 16, 16, 4) if quick else (320, 240, 384, 256, 256, 16)
        )
        if spp is not None:
            view_spp = probe_spp = int(spp)
        size = lambda n: max(8, int(round(n * scale / 4)) * 4)  # noqa: E731 - multiples of 4 keep 4:3
        return cls((size(view_w), size(view_h)), size(probe), view_spp, probe_spp, albedo_spp)


# =============================================================================================
# Scene model: meshes
# =============================================================================================


@dataclass(frozen=True)
class StripePattern:
    """An albedo of parallel stripes (truth of the *patterned* variant, paper section 5.1).

    The albedo at a point p alternates between ``albedos[0]`` and ``albedos[1]`` every ``width``
    metres along the unit ``axis``: stripe index ⌊(p · axis − phase) / width⌋, even -> 0, odd -> 1.
    Mitsuba sees it as a 2 x 2-texel ``bitmap`` (nearest filter, repeated) under the texture coordinate
    u = (p · axis − phase) / (2 width), exact because u is affine in p over every triangle.
    """

    albedos: tuple[tuple[float, float, float], tuple[float, float, float]]
    width: float
    axis: tuple[float, float, float]
    phase: float

    def coordinate(self, points: np.ndarray) -> np.ndarray:
        """(n,) float64 u = (p · axis − phase) / (2 width) of (n, 3) points (one period per unit)."""
        return (np.asarray(points, dtype=np.float64) @ np.asarray(self.axis) - self.phase) / (2.0 * self.width)

    def albedo_at(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) float64 true albedo at (n, 3) points."""
        odd = np.floor(2.0 * self.coordinate(points)).astype(np.int64) % 2
        return np.asarray(self.albedos, dtype=np.float64)[odd]

    def to_json(self) -> dict:
        return {"type": "stripes", "albedos": [list(a) for a in self.albedos], "width": self.width,
                "axis": list(self.axis), "phase": self.phase,
                "rule": "albedos[floor((p . axis - phase) / width) mod 2]"}


#: The patterned variant (``generate_room(patterned=True)``): the red wall in vertical stripes of
#: its red and a cream, 0.3 m wide (4x in luminance), their edges off the 0.5 m triangulation grid
#: so that no triangle is one stripe only by construction.
RED_WALL_STRIPES = StripePattern(albedos=((0.60, 0.10, 0.08), (0.85, 0.80, 0.70)), width=0.3, axis=(0.0, 0.0, 1.0),
                                 phase=-1.65)


@dataclass
class Surface:
    """One mesh of the room: the same arrays go to USD and to Mitsuba.

    vertices : (n, 3) float64 metres; triangles : (m, 3) int64, counter-clockwise seen from the
    room (normals face into the room); albedo : (3,) linear RGB (truth only, never in the stage);
    pattern : an albedo pattern replacing ``albedo`` in the renders (truth only), or None.
    """

    name: str
    cluster: str
    role: str
    albedo: tuple[float, float, float]
    vertices: np.ndarray
    triangles: np.ndarray
    is_light: bool = False
    pattern: StripePattern | None = None

    def mean_albedo(self) -> tuple[float, float, float]:
        """The area-weighted mean albedo (``albedo`` without a pattern; else by 64 samples per triangle)."""
        if self.pattern is None:
            return self.albedo
        v = self.vertices[self.triangles]
        areas = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
        rng = np.random.default_rng(0)
        a, b = rng.random((2, 64))
        a, b = np.where(a + b > 1, 1 - a, a), np.where(a + b > 1, 1 - b, b)  # uniform on the triangle
        points = v[:, :1] + a[None, :, None] * (v[:, 1:2] - v[:, :1]) + b[None, :, None] * (v[:, 2:3] - v[:, :1])
        per_triangle = self.pattern.albedo_at(points.reshape(-1, 3)).reshape(len(v), 64, 3).mean(axis=1)
        return tuple(float(c) for c in (areas[:, None] * per_triangle).sum(axis=0) / areas.sum())

    @property
    def normals(self) -> np.ndarray:
        """(m, 3) unit face normals."""
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def _breaks(length: float, extra: tuple[float, ...] = ()) -> np.ndarray:
    cells = max(1, math.ceil(length / CELL_SIZE - 1e-9))
    return np.unique(np.round(np.concatenate([np.linspace(0.0, length, cells + 1), extra]), 9))


def grid_quad(
    corner, u_axis, v_axis, u_breaks: np.ndarray, v_breaks: np.ndarray, hole=None
) -> tuple[np.ndarray, np.ndarray]:
    """A rectangle split on a grid; ``u_axis x v_axis`` is the front (normal) side.

    corner : (3,) world point at (u, v) = (0, 0); u_axis, v_axis : (3,) unit vectors
    hole : ((u0, u1), (v0, v1)) or None -- cells inside are left out (grid lines must hit its edges)
    returns vertices (n, 3) float64, triangles (m, 3) int64 (unused vertices removed)
    """
    corner, u_axis, v_axis = (np.asarray(a, dtype=np.float64) for a in (corner, u_axis, v_axis))
    uu, vv = np.meshgrid(u_breaks, v_breaks, indexing="ij")
    vertices = corner + uu.reshape(-1, 1) * u_axis + vv.reshape(-1, 1) * v_axis
    index = lambda i, j: i * len(v_breaks) + j  # noqa: E731
    triangles = []
    for i in range(len(u_breaks) - 1):
        for j in range(len(v_breaks) - 1):
            if hole is not None:
                cu, cv = 0.5 * (u_breaks[i] + u_breaks[i + 1]), 0.5 * (v_breaks[j] + v_breaks[j + 1])
                if hole[0][0] < cu < hole[0][1] and hole[1][0] < cv < hole[1][1]:
                    continue
            a, b, c, d = index(i, j), index(i + 1, j), index(i + 1, j + 1), index(i, j + 1)
            triangles += [(a, b, c), (a, c, d)]
    triangles = np.asarray(triangles, dtype=np.int64)
    used = np.unique(triangles)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[triangles]


def _merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    vertices, triangles, offset = [], [], 0
    for v, t in parts:
        vertices.append(v)
        triangles.append(t + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(triangles)


X, Y, Z = np.eye(3)


def build_room_surfaces(*, patterned: bool = False) -> list[Surface]:
    """The room's meshes in stage order (which defines the global triangle ids); ``patterned``: the
    red wall in :data:`RED_WALL_STRIPES` (the geometry is the same)."""
    size = ROOM_MAX - ROOM_MIN
    lo, hi = ROOM_MIN, ROOM_MAX
    window_u = (WINDOW_Y[0] - lo[1], WINDOW_Y[1] - lo[1])
    window_v = (WINDOW_X[0] - lo[0], WINDOW_X[1] - lo[0])

    def room_quad(corner, u_axis, v_axis, u_len, v_len, hole=None, u_extra=(), v_extra=()):
        return grid_quad(corner, u_axis, v_axis, _breaks(u_len, u_extra), _breaks(v_len, v_extra), hole)

    surfaces = [
        Surface("Floor", "floor", "neutral", (0.45, 0.40, 0.35), *room_quad(lo, Z, X, size[2], size[0])),
        Surface("Ceiling", "ceiling", "neutral", (0.75, 0.75, 0.75),
                *room_quad([lo[0], hi[1], lo[2]], X, Z, size[0], size[2])),
        Surface("WallLeft", "red_wall", "estimate", (0.60, 0.10, 0.08), *room_quad(lo, Y, Z, size[1], size[2])),
        Surface("WallRight", "green_wall", "neutral", (0.12, 0.50, 0.15),
                *room_quad([hi[0], lo[1], lo[2]], Z, Y, size[2], size[1])),
        Surface("WallBack", "blue_wall", "estimate", (0.05, 0.10, 0.60), *room_quad(lo, X, Y, size[0], size[1])),
        Surface("WallFront", "orange_wall", "neutral", (0.80, 0.40, 0.10),
                *room_quad([lo[0], lo[1], hi[2]], Y, X, size[1], size[0], hole=(window_u, window_v),
                           u_extra=window_u, v_extra=window_v)),
        Surface("Box", "white_box", "estimate", (0.80, 0.80, 0.80), *_box_mesh(BOX_MIN, BOX_MAX)),
        Surface("CeilingLight", "ceiling_light", "neutral", (0.0, 0.0, 0.0),
                *grid_quad([CEILING_LIGHT_X[0], CEILING_LIGHT_Y, CEILING_LIGHT_Z[0]], X, Z,
                           np.array([0.0, 0.4, 0.8]), np.array([0.0, 0.5])), is_light=True),
    ]
    if patterned:
        next(s for s in surfaces if s.name == "WallLeft").pattern = RED_WALL_STRIPES
    return surfaces


def _box_mesh(box_min: np.ndarray, box_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Five faces (no bottom), outward normals, each split 2 x 2."""
    (x0, y0, z0), (x1, y1, z1) = box_min, box_max
    w, h, d = box_max - box_min
    two = lambda n: np.linspace(0.0, n, 3)  # noqa: E731
    return _merge([
        grid_quad([x0, y1, z0], Z, X, two(d), two(w)),  # top, +Y
        grid_quad([x1, y0, z0], Y, Z, two(h), two(d)),  # +X
        grid_quad([x0, y0, z0], Z, Y, two(d), two(h)),  # -X
        grid_quad([x0, y0, z1], X, Y, two(w), two(h)),  # +Z
        grid_quad([x0, y0, z0], Y, X, two(h), two(w)),  # -Z
    ])


def triangle_offsets(surfaces: list[Surface]) -> dict[str, int]:
    """Global triangle id of each mesh's first triangle (meshes in stage order, faces in order)."""
    offsets, total = {}, 0
    for surface in surfaces:
        offsets[surface.name] = total
        total += len(surface.triangles)
    return offsets


# =============================================================================================
# Scene model: lighting conditions
# =============================================================================================


@dataclass(frozen=True)
class Condition:
    """One lighting condition: an HDRI seen through the window, and the ceiling light.

    hdri_rotation_y : degrees about +Y (Mitsuba ``envmap`` to_world = rotate(+Y, angle));
    ceiling_radiance : (3,) emitted radiance, W / (m^2 sr) per channel (0 = off).
    """

    name: str
    usage: str
    hdri: str
    hdri_scale: float
    hdri_rotation_y: float
    ceiling_radiance: tuple[float, float, float]
    anchor: tuple[float, float, float]  # where its sphere goes (jittered by the seed)


CONDITIONS = (
    # The sun of sunrise.exr is low (8 deg): rotated to enter the window towards the blue wall.
    Condition("morning", "estimate", "sunrise.exr", 0.5, 52.0, (0.0, 0.0, 0.0), (-0.2, 0.42, -0.7)),
    Condition("evening", "estimate", "sunset.exr", 1.0, 40.0, (3.0, 2.5, 1.8), (0.6, 1.1, -1.3)),
    Condition("night", "estimate", "night.exr", 1.0, -78.0, (9.0, 8.0, 6.5), (-1.55, 1.0, 0.3)),
    # The relighting probe hangs above the box, at about the height of the window's lower edge: from
    # there it sees the sky through the window at the elevations the estimated walls and box see it
    # (-8 to +34 degrees). A sphere near the floor saw only 20-45 degrees, and the extrapolated sky
    # made the relit walls ~100 % too bright (measured): a single probe cannot know sky it never saw.
    Condition("relight", "relight", "forest.exr", 1.0, 35.0, (4.0, 5.0, 7.0), (-0.8, 1.05, -0.6)),
)


def hdri_directory() -> Path:
    """Where the HDRIs are: $USDRELIGHT_HDRI_DIR, else the copy committed in samples/hdri (CC0)."""
    candidates = []
    if os.environ.get(HDRI_DIR_ENV):
        candidates.append(Path(os.environ[HDRI_DIR_ENV]))
    repo = Path(__file__).resolve().parents[2]
    candidates += [repo / "samples" / "hdri", repo.parent / "shared" / "data" / "hdri"]
    for candidate in candidates:
        if (candidate / "sunrise.exr").is_file():
            return candidate
    raise InputError(
        "the HDR environments for the sample room were not found",
        where=", ".join(str(c) for c in candidates),
        fix=f"set {HDRI_DIR_ENV} to the folder holding sunrise.exr, sunset.exr, night.exr and forest.exr",
    )


#: How a world direction d (towards the sky) reads the HDRI, measured against Mitsuba's envmap.eval.
ENVMAP_CONVENTION = (
    "Mitsuba 3 envmap: v = inverse(to_world[:3, :3]) d; u = atan2(v.x, -v.z) / (2 pi) mod 1 "
    "(image x / width), t = acos(v.y) / pi (image y / height, 0 = top); radiance = scale * HDRI(u, t)"
)


def _envmap_to_world(rotation_y_degrees: float) -> np.ndarray:
    """(4, 4) rotation about +Y (right-handed; Mitsuba's ScalarTransform4f.rotate convention)."""
    a = math.radians(rotation_y_degrees)
    m = np.eye(4)
    m[0, 0], m[0, 2], m[2, 0], m[2, 2] = math.cos(a), math.sin(a), -math.sin(a), math.cos(a)
    return m


# =============================================================================================
# Placements (spheres, probe cameras, input views): the only seed-dependent part
# =============================================================================================


@dataclass
class Pose:
    """A camera pose in our (USD) convention; rotation (3, 3) world-from-camera, center (3,)."""

    rotation: np.ndarray
    center: np.ndarray

    def usd_matrix(self) -> np.ndarray:
        """(4, 4) USD row-vector matrix: M[:3, :3] = R^T, M[3, :3] = C."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.T
        m[3, :3] = self.center
        return m


@dataclass
class Placement:
    """Where one condition's sphere, probe camera and input view are."""

    sphere_center: np.ndarray
    probe_pose: Pose
    probe_intrinsics: Intrinsics
    view_pose: Pose
    view_intrinsics: Intrinsics
    notes: dict = field(default_factory=dict)


def _distance_to_box(points: np.ndarray) -> np.ndarray:
    outside = np.maximum(np.maximum(BOX_MIN - points, points - BOX_MAX), 0.0)
    return np.linalg.norm(outside, axis=-1)


def nearest_surface_distance(point: np.ndarray) -> float:
    """Distance (m) from a point inside the room to the nearest wall, floor, ceiling or box."""
    point = np.asarray(point, dtype=np.float64)
    walls = min(np.min(point - ROOM_MIN), np.min(ROOM_MAX - point))
    return float(min(walls, _distance_to_box(point[None])[0]))


def _segment_hits_box(a: np.ndarray, b: np.ndarray, margin: float = 0.05) -> bool:
    samples = a + np.linspace(0.0, 1.0, 200)[:, None] * (b - a)
    return bool(np.any(_distance_to_box(samples) < margin))


def _inside_room(point: np.ndarray, margin: float) -> bool:
    return bool(np.all(point > ROOM_MIN + margin) and np.all(point < ROOM_MAX - margin))


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def place_sphere(anchor, rng: np.random.Generator) -> np.ndarray:
    """A sphere centre near ``anchor`` whose nearest room surface is 0.3-0.6 m away."""
    for _ in range(1000):
        center = np.asarray(anchor, dtype=np.float64) + rng.uniform(-0.08, 0.08, size=3)
        if SPHERE_SURFACE_DISTANCE[0] <= nearest_surface_distance(center) <= SPHERE_SURFACE_DISTANCE[1]:
            return center
    raise RuntimeError(f"no sphere position found near {anchor}")  # pragma: no cover - constants


def place_probe_camera(sphere_center: np.ndarray, size: int, rng: np.random.Generator) -> tuple[Pose, Intrinsics, dict]:
    """A telephoto pinhole 0.6-1.4 m from the sphere, slightly off-axis, sphere filling ~2/3 of the height."""
    towards_room = np.array([0.2, 1.35, 0.9]) - sphere_center
    towards_room /= np.linalg.norm(towards_room)
    for _ in range(1000):
        direction = towards_room + 0.35 * _random_unit(rng)
        direction /= np.linalg.norm(direction)
        distance = rng.uniform(*PROBE_CAMERA_DISTANCE)
        center = sphere_center + distance * direction
        if _inside_room(center, 0.15) and _distance_to_box(center[None])[0] > 0.15 and not _segment_hits_box(
            center, sphere_center
        ):
            break
    else:  # pragma: no cover - constants
        raise RuntimeError(f"no probe camera position found for the sphere at {sphere_center}")
    fill = rng.uniform(*PROBE_FILL)
    tan_alpha = SPHERE_RADIUS / math.sqrt(distance**2 - SPHERE_RADIUS**2)
    tan_half_fov = tan_alpha / fill
    focal_length = 0.5 * PROBE_APERTURE / tan_half_fov
    # Off-axis: aim a little beside the sphere, up to 8% of the half-height.
    shift = rng.uniform(0.0, 0.08) * tan_half_fov * distance
    side = np.cross(direction, _random_unit(rng))
    target = sphere_center + shift * side / np.linalg.norm(side)
    pose = Pose(look_at_rotation(center, target), center)
    intrinsics = Intrinsics(float(focal_length), PROBE_APERTURE, PROBE_APERTURE, size, size)
    return pose, intrinsics, {"fill": float(fill), "aim_offset_m": float(shift)}


def place_input_view(sphere_center: np.ndarray, size: tuple[int, int], rng: np.random.Generator) -> tuple[Pose, Intrinsics]:
    """A camera in the front half of the room looking past the sphere's position at its surfaces."""
    for _ in range(1000):
        center = np.array([rng.uniform(-0.8, 1.4), rng.uniform(1.2, 1.8), rng.uniform(0.7, 1.4)])
        target = sphere_center + rng.uniform(-0.15, 0.15, size=3)
        if np.linalg.norm(target - center) > 1.2 and not _segment_hits_box(center, target, margin=0.0):
            break
    else:  # pragma: no cover - constants
        raise RuntimeError(f"no input view position found for the sphere at {sphere_center}")
    intrinsics = Intrinsics(VIEW_FOCAL_LENGTH, VIEW_APERTURE[0], VIEW_APERTURE[1], size[0], size[1])
    return Pose(look_at_rotation(center, target), center), intrinsics


def place_all(quality: Quality, seed: int) -> dict[str, Placement]:
    """Placements for every condition, drawn from ``numpy.random.default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    placements = {}
    for condition in CONDITIONS:
        sphere_center = place_sphere(condition.anchor, rng)
        probe_pose, probe_intrinsics, notes = place_probe_camera(sphere_center, quality.probe_size, rng)
        view_pose, view_intrinsics = place_input_view(sphere_center, quality.view_size, rng)
        placements[condition.name] = Placement(sphere_center, probe_pose, probe_intrinsics, view_pose, view_intrinsics, notes)
    return placements


# =============================================================================================
# Mitsuba view of the scene model
# =============================================================================================


def _mitsuba_mesh(surface: Surface, emitted_radiance=None):
    mi = raytrace.mitsuba()
    props = mi.Properties()
    reflectance = {"type": "rgb", "value": list(surface.albedo)}
    if surface.pattern is not None:
        # (2, 2, 3): one texel column per stripe (Mitsuba wants at least 2 x 2 texels)
        stripes = np.repeat(np.asarray(surface.pattern.albedos, dtype=np.float32)[None], 2, axis=0)
        reflectance = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(stripes)), "raw": True,
                       "filter_type": "nearest", "wrap_mode": "repeat"}
    props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": reflectance})
    if emitted_radiance is not None:
        props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb", "value": list(emitted_radiance)}})
    mesh = mi.Mesh(surface.name, len(surface.vertices), len(surface.triangles), props,
                   has_vertex_texcoords=surface.pattern is not None)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(surface.vertices.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(surface.triangles.astype(np.uint32).ravel())
    if surface.pattern is not None:
        u = surface.pattern.coordinate(surface.vertices)
        params["vertex_texcoords"] = mi.Float(np.stack([u, np.full_like(u, 0.5)], axis=1).astype(np.float32).ravel())
    params.update()
    return mesh


def mitsuba_scene_dict(
    surfaces: list[Surface],
    condition: Condition | None,
    hdri_dir: Path | None,
    sensor: dict | None,
    *,
    sphere_center: np.ndarray | None = None,
    integrator: dict | None = None,
) -> dict:
    """The Mitsuba scene of one condition (``condition=None``: geometry only, no light)."""
    scene: dict = {"type": "scene", "integrator": integrator or {"type": "path", "max_depth": MAX_DEPTH}}
    for surface in surfaces:
        radiance = None
        if surface.is_light and condition is not None and any(condition.ceiling_radiance):
            radiance = condition.ceiling_radiance
        scene[surface.name] = _mitsuba_mesh(surface, radiance)
    if condition is not None:
        mi = raytrace.mitsuba()
        scene["environment"] = {
            "type": "envmap",
            "filename": os.fspath(hdri_dir / condition.hdri),
            "scale": condition.hdri_scale,
            "to_world": mi.ScalarTransform4f(_envmap_to_world(condition.hdri_rotation_y).tolist()),
        }
    if sphere_center is not None:
        scene["mirror_sphere"] = {
            "type": "sphere",
            "center": [float(c) for c in sphere_center],
            "radius": SPHERE_RADIUS,
            "bsdf": {"type": "conductor", "material": "none",
                     "specular_reflectance": {"type": "rgb", "value": [SPHERE_REFLECTANCE] * 3}},
        }
    if sensor is not None:
        scene["sensor"] = sensor
    return scene


def render(scene_dict: dict, spp: int, seed: int) -> np.ndarray:
    """(H, W, C) float32 render of a scene dict."""
    mi = raytrace.mitsuba()
    scene = mi.load_dict(scene_dict)
    return np.array(mi.render(scene, spp=spp, seed=seed), dtype=np.float32)


def triangle_lookup(scene, surfaces: list[Surface]) -> np.ndarray:
    """Table registry id -> global triangle offset (-1 for shapes that are not room meshes)."""
    offsets = triangle_offsets(surfaces)
    return raytrace.registry_lookup(scene, offsets, -1)
