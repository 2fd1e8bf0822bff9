"""The synthetic room (paper section 5.3.1) as a usdrelight capture, with exact ground truth.

A closed room of four coloured diffuse walls, a floor, a ceiling with a rectangular area light, a
white box and a window through which a real HDRI is seen. For each lighting condition Mitsuba path
traces an input view and a photograph of a real, finite mirror sphere (radius 5 cm) taken from a
finite distance; everything the pipeline later estimates (sphere centres, probe-camera poses,
albedos, the sphere outline, the scene point behind every probe pixel) is written to ``truth/``.

The scene model (numpy meshes, placements, conditions) is built first and is renderer-free; USD and
Mitsuba are two views of the *same* arrays. No usdrelight USD -> Mitsuba bridge is used: the truth
must stay independent of the code it scores.

Layout of ``out_dir``::

    stage.usda       root: defaultPrim /Room, subLayers = [capture.usda, geometry.usda]
    geometry.usda    /Room/Geometry/<Mesh> with RelightMaterialAPI (no true albedo)
    capture.usda     /Room/Capture/{Views,ProbeCameras,Probes}/<condition>
    images/          <condition>_view.exr, <condition>_probe.exr (half RGB, ZIP)
    truth/           truth.json, <condition>_probe_reflections.exr, <condition>_view_albedo.exr,
                     <condition>_view_triangle.exr
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from usdrelight.errors import InputError
from usdrelight.images.exr import write_exr
from usdrelight.optics.camera import Intrinsics, look_at_rotation, pixel_rays_world
from usdrelight.samplegen import raytrace
from usdrelight.samplegen.ellipse import sphere_outline_ellipse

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


@dataclass
class Surface:
    """One mesh of the room: the same arrays go to USD and to Mitsuba.

    vertices : (n, 3) float64 metres; triangles : (m, 3) int64, counter-clockwise seen from the
    room (normals face into the room); albedo : (3,) linear RGB (truth only, never in the stage).
    """

    name: str
    cluster: str
    role: str
    albedo: tuple[float, float, float]
    vertices: np.ndarray
    triangles: np.ndarray
    is_light: bool = False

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


def build_room_surfaces() -> list[Surface]:
    """The room's meshes in stage order (which defines the global triangle ids)."""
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
    Condition("relight", "relight", "forest.exr", 1.0, 35.0, (4.0, 5.0, 7.0), (0.4, 0.5, 0.2)),
)


def hdri_directory() -> Path:
    """Where the HDRIs are: $USDRELIGHT_HDRI_DIR, else the workspace's shared/data/hdri."""
    candidates = []
    if os.environ.get(HDRI_DIR_ENV):
        candidates.append(Path(os.environ[HDRI_DIR_ENV]))
    repo = Path(__file__).resolve().parents[2]
    candidates += [repo / "shared" / "data" / "hdri", repo.parent / "shared" / "data" / "hdri"]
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
    props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": list(surface.albedo)}})
    if emitted_radiance is not None:
        props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb", "value": list(emitted_radiance)}})
    mesh = mi.Mesh(surface.name, len(surface.vertices), len(surface.triangles), props)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(surface.vertices.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(surface.triangles.astype(np.uint32).ravel())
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


# =============================================================================================
# Truth passes: probe reflections, correspondences, per-pixel view truth
# =============================================================================================


def probe_reflections(scene, surfaces: list[Surface], placement: Placement) -> dict[str, np.ndarray]:
    """For every probe pixel centre: the room point its ray reaches after the mirror sphere.

    Traced by Mitsuba: camera ray -> sphere hit -> mirror reflection about the shape normal ->
    room. returns (H, W) float32 arrays ``sphere`` (camera ray hits the sphere), ``hit`` (the
    reflected ray hits room geometry), ``distant`` (it leaves through the window), ``triangle``
    (global id, -1 where none), ``impact`` (distance of the camera ray from the sphere centre / R)
    and ``X``, ``Y``, ``Z`` (world metres, 0 where no hit).
    """
    intr = placement.probe_intrinsics
    pixels = raytrace.pixel_centres(intr.width, intr.height)
    reflection = trace_through_sphere(scene, surfaces, placement, pixels)
    shape = (intr.height, intr.width)
    out = {key: reflection[key].reshape(shape).astype(np.float32) for key in ("sphere", "hit", "distant", "triangle", "impact")}
    point = np.where(reflection["hit"][:, None] > 0, reflection["point"], 0.0)
    for k, axis in enumerate("XYZ"):
        out[axis] = point[:, k].reshape(shape).astype(np.float32)
    return out


def trace_through_sphere(scene, surfaces: list[Surface], placement: Placement, pixels: np.ndarray) -> dict[str, np.ndarray]:
    """Trace probe pixels (n, 2) via the sphere into the room; see :func:`probe_reflections`."""
    pose, intr = placement.probe_pose, placement.probe_intrinsics
    origins, directions = pixel_rays_world(pixels, intr, pose.rotation, pose.center)
    lookup = triangle_lookup(scene, surfaces)
    sphere_id = raytrace.shape_registry_ids(scene)["mirror_sphere"]
    first = raytrace.cast_rays(scene, origins, directions)
    on_sphere = first["valid"] & (first["registry_id"] == sphere_id)
    second = raytrace.cast_rays(scene, first["reflected_origin"], first["reflected_direction"])
    on_room = on_sphere & second["valid"] & (lookup[second["registry_id"]] >= 0)
    triangle = np.where(on_room, lookup[second["registry_id"]] + second["prim_index"], -1)
    to_center = placement.sphere_center - origins
    along = np.sum(to_center * directions, axis=1)
    impact = np.linalg.norm(to_center - along[:, None] * directions, axis=1) / SPHERE_RADIUS
    return {
        "sphere": on_sphere.astype(np.float64),
        "hit": on_room.astype(np.float64),
        "distant": (on_sphere & ~second["valid"]).astype(np.float64),
        "triangle": triangle.astype(np.float64),
        "impact": impact,
        "point": second["point"],
    }


def pick_correspondences(
    scene, surfaces: list[Surface], placement: Placement, reflections: dict[str, np.ndarray], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """>= 20 (scene point, probe pixel) pairs spread over the sphere's disc, by ray tracing.

    Pixels are jittered sub-pixel positions around well-spread pixel centres whose reflection
    hits room geometry within ``CORRESPONDENCE_MAX_IMPACT`` of the radius; each is traced anew.
    returns scene_points (n, 3) float64 world metres, image_points (n, 2) float64 pixels
    """
    height, width = reflections["hit"].shape
    usable = (reflections["hit"] > 0) & (reflections["impact"] < CORRESPONDENCE_MAX_IMPACT - 0.02)
    rows, cols = np.nonzero(usable)
    candidates = np.stack([cols + 0.5, rows + 0.5], axis=1)
    chosen = _farthest_points(candidates, CORRESPONDENCE_COUNT, rng)
    pixels = candidates[chosen] + rng.uniform(-0.45, 0.45, size=(len(chosen), 2))
    traced = trace_through_sphere(scene, surfaces, placement, pixels)
    keep = (traced["hit"] > 0) & (traced["impact"] < CORRESPONDENCE_MAX_IMPACT)
    return traced["point"][keep], pixels[keep]


def _farthest_points(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``count`` points chosen by farthest-point sampling (first one at random)."""
    chosen = [int(rng.integers(len(points)))]
    distance = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(min(count, len(points)) - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.asarray(chosen)


def view_triangles(scene, surfaces: list[Surface], intrinsics: Intrinsics, pose: Pose) -> np.ndarray:
    """(H, W) float32 global triangle id seen through each pixel centre (-1: window / nothing)."""
    pixels = raytrace.pixel_centres(intrinsics.width, intrinsics.height)
    origins, directions = pixel_rays_world(pixels, intrinsics, pose.rotation, pose.center)
    hits = raytrace.cast_rays(scene, origins, directions)
    lookup = triangle_lookup(scene, surfaces)
    offset = lookup[hits["registry_id"]]
    triangle = np.where(hits["valid"] & (offset >= 0), offset + hits["prim_index"], -1)
    return triangle.reshape(intrinsics.height, intrinsics.width).astype(np.float32)


# =============================================================================================
# Output: EXR, USD, truth.json
# =============================================================================================


def _write_geometry_layer(path: Path, surfaces: list[Surface]) -> None:
    from pxr import Sdf, Usd, UsdGeom, Vt

    from usdrelight.usd import tokens

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage)
    UsdGeom.Xform.Define(stage, "/Room")
    UsdGeom.Xform.Define(stage, "/Room/Geometry")
    for surface in surfaces:
        mesh = UsdGeom.Mesh.Define(stage, f"/Room/Geometry/{surface.name}")
        points = surface.vertices.astype(np.float32)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(surface.triangles), 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(surface.triangles.astype(np.int32).ravel()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateDoubleSidedAttr(False)
        mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)])))
        mesh.CreateDisplayColorAttr(Vt.Vec3fArray.FromNumpy(np.full((1, 3), 0.5, dtype=np.float32)))
        prim = mesh.GetPrim()
        prim.ApplyAPI(tokens.MATERIAL_API)
        prim.CreateAttribute(tokens.MATERIAL_CLUSTER, Sdf.ValueTypeNames.Token).Set(surface.cluster)
        prim.CreateAttribute(tokens.ROLE, Sdf.ValueTypeNames.Token, variability=Sdf.VariabilityUniform).Set(surface.role)
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Room"))
    stage.GetRootLayer().Save()


def _stage_metadata(stage) -> None:
    from pxr import UsdGeom

    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)


def _define_camera(stage, path: str, intrinsics: Intrinsics, pose: Pose | None):
    from pxr import Gf, UsdGeom

    camera = UsdGeom.Camera.Define(stage, path)
    camera.CreateFocalLengthAttr(float(intrinsics.focal_length))
    camera.CreateHorizontalApertureAttr(float(intrinsics.horizontal_aperture))
    camera.CreateVerticalApertureAttr(float(intrinsics.vertical_aperture))
    camera.CreateClippingRangeAttr(Gf.Vec2f(*CLIPPING_RANGE))
    camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    if pose is not None:
        camera.AddTransformOp().Set(Gf.Matrix4d(pose.usd_matrix().tolist()))
    return camera


def _write_capture_layer(path: Path, placements: dict[str, Placement], correspondences: dict, seed: int) -> None:
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    from usdrelight.usd import tokens

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage)
    stage.OverridePrim("/Room")
    for scope in ("/Room/Capture", "/Room/Capture/Views", "/Room/Capture/ProbeCameras", "/Room/Capture/Probes"):
        UsdGeom.Scope.Define(stage, scope)
    for condition in CONDITIONS:
        placement = placements[condition.name]
        view = _define_camera(stage, f"/Room/Capture/Views/{condition.name}", placement.view_intrinsics, placement.view_pose)
        view_prim = view.GetPrim()
        view_prim.ApplyAPI(tokens.CAPTURE_API)
        view_prim.CreateAttribute(tokens.IMAGE, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"images/{condition.name}_view.exr"))
        view_prim.CreateAttribute(tokens.COLOR_SPACE, Sdf.ValueTypeNames.Token).Set(tokens.COLOR_SPACE_AUTO)
        view_prim.CreateAttribute(tokens.EXPOSURE, Sdf.ValueTypeNames.Float).Set(0.0)
        probe_camera = _define_camera(stage, f"/Room/Capture/ProbeCameras/{condition.name}", placement.probe_intrinsics, None)

        probe = stage.DefinePrim(f"/Room/Capture/Probes/{condition.name}", tokens.LIGHT_PROBE)
        probe.CreateAttribute(tokens.IMAGE, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"images/{condition.name}_probe.exr"))
        probe.CreateAttribute(tokens.COLOR_SPACE, Sdf.ValueTypeNames.Token).Set(tokens.COLOR_SPACE_AUTO)
        probe.CreateAttribute(tokens.SPHERE_RADIUS, Sdf.ValueTypeNames.Double).Set(SPHERE_RADIUS)
        probe.CreateRelationship(tokens.CAMERA_REL).SetTargets([probe_camera.GetPath()])
        probe.CreateRelationship(tokens.INPUT_VIEW_REL).SetTargets([view.GetPath()])
        probe.CreateAttribute(tokens.USAGE, Sdf.ValueTypeNames.Token, variability=Sdf.VariabilityUniform).Set(condition.usage)
        probe.CreateAttribute(tokens.REFLECTANCE, Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*[SPHERE_REFLECTANCE] * 3))
        scene_points, image_points = correspondences[condition.name]
        probe.CreateAttribute(tokens.SCENE_POINTS, Sdf.ValueTypeNames.Point3fArray).Set(
            Vt.Vec3fArray.FromNumpy(scene_points.astype(np.float32))
        )
        probe.CreateAttribute(tokens.IMAGE_POINTS, Sdf.ValueTypeNames.Float2Array).Set(
            Vt.Vec2fArray.FromNumpy(image_points.astype(np.float32))
        )
    layer = stage.GetRootLayer()
    layer.GetPrimAtPath("/Room").specifier = Sdf.SpecifierOver  # the geometry layer defines /Room
    layer.customLayerData = {tokens.PROVENANCE_KEY: {"generator": "usdrelight.samplegen.room", "seed": int(seed)}}
    stage.WriteFallbackPrimTypes()
    layer.Save()


def _write_root_layer(path: Path) -> None:
    from pxr import Usd

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage)
    stage.GetRootLayer().subLayerPaths = ["capture.usda", "geometry.usda"]
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Room"))
    stage.WriteFallbackPrimTypes()
    stage.GetRootLayer().Save()


def _pose_json(pose: Pose) -> dict:
    return {"rotation": pose.rotation.tolist(), "center": pose.center.tolist(), "usd_matrix": pose.usd_matrix().tolist()}


def _intrinsics_json(intrinsics: Intrinsics) -> dict:
    return {
        "focal_length": intrinsics.focal_length,
        "horizontal_aperture": intrinsics.horizontal_aperture,
        "vertical_aperture": intrinsics.vertical_aperture,
        "width": intrinsics.width,
        "height": intrinsics.height,
    }


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def truth_document(
    surfaces: list[Surface], placements: dict[str, Placement], hdri_dir: Path, quality: Quality, seed: int,
    correspondence_counts: dict[str, int],
) -> dict:
    """Everything the pipeline estimates, as JSON-ready data (see the module docstring)."""
    offsets = triangle_offsets(surfaces)
    light = next(s for s in surfaces if s.is_light)
    probes, views, conditions = {}, {}, {}
    for condition in CONDITIONS:
        placement = placements[condition.name]
        ellipse = sphere_outline_ellipse(
            placement.probe_intrinsics, placement.probe_pose.rotation, placement.probe_pose.center,
            placement.sphere_center, SPHERE_RADIUS,
        )
        probes[condition.name] = {
            "prim": f"/Room/Capture/Probes/{condition.name}",
            "usage": condition.usage,
            "image": f"images/{condition.name}_probe.exr",
            "reflections": f"truth/{condition.name}_probe_reflections.exr",
            "sphere_center": placement.sphere_center.tolist(),
            "sphere_radius": SPHERE_RADIUS,
            "reflectance": [SPHERE_REFLECTANCE] * 3,
            "nearest_surface_distance": nearest_surface_distance(placement.sphere_center),
            "camera": _pose_json(placement.probe_pose),
            "intrinsics": _intrinsics_json(placement.probe_intrinsics),
            "camera_distance": float(np.linalg.norm(placement.probe_pose.center - placement.sphere_center)),
            "outline_ellipse": {"center": list(ellipse.center), "axes": list(ellipse.axes), "angle": ellipse.angle,
                                "convention": "axes = (semi-major, semi-minor) px; angle of the major axis from +x towards +y (image down), radians"},
            "correspondence_count": correspondence_counts[condition.name],
            **placement.notes,
        }
        views[condition.name] = {
            "prim": f"/Room/Capture/Views/{condition.name}",
            "image": f"images/{condition.name}_view.exr",
            "albedo": f"truth/{condition.name}_view_albedo.exr",
            "triangle": f"truth/{condition.name}_view_triangle.exr",
            "camera": _pose_json(placement.view_pose),
            "intrinsics": _intrinsics_json(placement.view_intrinsics),
        }
        conditions[condition.name] = {
            "usage": condition.usage,
            "lights": [
                {"type": "envmap", "seen_through": "window", "hdri": condition.hdri,
                 "hdri_sha256": _sha256(hdri_dir / condition.hdri), "scale": condition.hdri_scale,
                 "rotation_y_degrees": condition.hdri_rotation_y,
                 "to_world": _envmap_to_world(condition.hdri_rotation_y).tolist(),
                 "convention": ENVMAP_CONVENTION},
                {"type": "area", "mesh": light.name, "radiance": list(condition.ceiling_radiance),
                 "on": bool(any(condition.ceiling_radiance)),
                 "vertices": light.vertices.tolist(), "triangles": light.triangles.tolist(),
                 "normal": [0.0, -1.0, 0.0], "one_sided": True},
            ],
        }
    return {
        "format_version": TRUTH_FORMAT_VERSION,
        "generator": "usdrelight.samplegen.room",
        "seed": int(seed),
        "units": "metres, Y up; pixels: origin top-left, y down, centres at +0.5; cameras: USD (look -Z, +Y up)",
        "quality": {"view_size": list(quality.view_size), "probe_size": quality.probe_size,
                    "view_spp": quality.view_spp, "probe_spp": quality.probe_spp, "max_depth": MAX_DEPTH},
        "room": {"min": ROOM_MIN.tolist(), "max": ROOM_MAX.tolist(),
                 "window": {"wall": "WallFront", "x": list(WINDOW_X), "y": list(WINDOW_Y), "z": float(ROOM_MAX[2])},
                 "box": {"min": BOX_MIN.tolist(), "max": BOX_MAX.tolist()}},
        "meshes": [{"name": s.name, "prim": f"/Room/Geometry/{s.name}", "cluster": s.cluster, "role": s.role,
                    "triangle_offset": offsets[s.name], "triangle_count": int(len(s.triangles))} for s in surfaces],
        "triangle_count": int(sum(len(s.triangles) for s in surfaces)),
        "materials": {s.cluster: {"albedo": list(s.albedo), "role": s.role, "meshes": [s.name]} for s in surfaces},
        "conditions": conditions,
        "probes": probes,
        "views": views,
    }


# =============================================================================================
# The generator
# =============================================================================================


def generate_room(
    out_dir,
    *,
    seed: int = 0,
    scale: float = 1.0,
    spp: int | None = None,
    quick: bool = False,
    progress: Callable[[str], None] | None = None,
    hdri_dir=None,
) -> Path:
    """Render the synthetic room capture into ``out_dir`` and return the path of ``stage.usda``.

    seed : placements of spheres and cameras (numpy ``default_rng(seed)``) and Mitsuba's seed
    scale : multiplies the image sizes; spp : samples per pixel of views and probes
    quick : small images and few samples (tests: a few seconds)
    progress : called with one line per step
    hdri_dir : folder of the HDRIs (default: :func:`hdri_directory`)
    """
    say = progress or (lambda line: None)
    started = time.perf_counter()
    out_dir = Path(out_dir)
    hdri_dir = Path(hdri_dir) if hdri_dir is not None else hdri_directory()
    for name in {c.hdri for c in CONDITIONS}:
        if not (hdri_dir / name).is_file():
            raise InputError("HDRI missing", where=os.fspath(hdri_dir / name), fix=f"set {HDRI_DIR_ENV}")
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    (out_dir / "truth").mkdir(parents=True, exist_ok=True)
    mi = raytrace.mitsuba()

    quality = Quality.make(quick=quick, scale=scale, spp=spp)
    surfaces = build_room_surfaces()
    placements = place_all(quality, seed)
    rng = np.random.default_rng([seed, 1])  # correspondence picking: independent of placement draws
    correspondences = {}
    for index, condition in enumerate(CONDITIONS):
        placement = placements[condition.name]
        render_seed = seed * 1000 + 10 * index
        say(f"room: {condition.name}: input view {quality.view_size[0]}x{quality.view_size[1]} @ {quality.view_spp} spp")
        view_sensor = raytrace.sensor_dict(placement.view_intrinsics, placement.view_pose.rotation, placement.view_pose.center)
        view = render(mitsuba_scene_dict(surfaces, condition, hdri_dir, view_sensor), quality.view_spp, render_seed)
        write_exr(out_dir / "images" / f"{condition.name}_view.exr", {"RGB": view[..., :3]}, half=True)

        say(f"room: {condition.name}: probe {quality.probe_size}x{quality.probe_size} @ {quality.probe_spp} spp")
        probe_sensor = raytrace.sensor_dict(placement.probe_intrinsics, placement.probe_pose.rotation, placement.probe_pose.center)
        probe_dict = mitsuba_scene_dict(surfaces, condition, hdri_dir, probe_sensor, sphere_center=placement.sphere_center)
        probe = render(probe_dict, quality.probe_spp, render_seed + 1)
        write_exr(out_dir / "images" / f"{condition.name}_probe.exr", {"RGB": probe[..., :3]}, half=True)

        say(f"room: {condition.name}: truth (reflections, correspondences, albedo, triangle ids)")
        probe_scene = mi.load_dict(probe_dict)
        reflections = probe_reflections(probe_scene, surfaces, placement)
        correspondences[condition.name] = pick_correspondences(probe_scene, surfaces, placement, reflections, rng)
        write_exr(out_dir / "truth" / f"{condition.name}_probe_reflections.exr",
                   {k: reflections[k] for k in ("X", "Y", "Z", "hit", "distant", "triangle", "sphere")})
        albedo_dict = mitsuba_scene_dict(surfaces, None, None, view_sensor, integrator={"type": "aov", "aovs": "albedo:albedo"})
        albedo = render(albedo_dict, quality.albedo_spp, render_seed + 2)
        write_exr(out_dir / "truth" / f"{condition.name}_view_albedo.exr", {"RGB": albedo[..., :3]})
        geometry_scene = mi.load_dict(mitsuba_scene_dict(surfaces, None, None, None))
        triangles = view_triangles(geometry_scene, surfaces, placement.view_intrinsics, placement.view_pose)
        write_exr(out_dir / "truth" / f"{condition.name}_view_triangle.exr", {"triangle": triangles})

    say("room: writing the USD layers and truth.json")
    _write_geometry_layer(out_dir / "geometry.usda", surfaces)
    _write_capture_layer(out_dir / "capture.usda", placements, correspondences, seed)
    _write_root_layer(out_dir / "stage.usda")
    truth = truth_document(surfaces, placements, hdri_dir, quality, seed,
                           {name: len(pairs[0]) for name, pairs in correspondences.items()})
    (out_dir / "truth" / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    say(f"room: done in {time.perf_counter() - started:.1f} s: {out_dir / 'stage.usda'}")
    return out_dir / "stage.usda"
