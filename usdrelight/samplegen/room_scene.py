"""The synthetic room's scene model: constants, layout, meshes, lighting conditions, placements.

Renderer-free numpy arrays (metres, Y up) that USD (:mod:`room_usd`) and Mitsuba (the last section
here, :func:`mitsuba_scene_dict`) both consume unchanged. A :class:`Layout` holds everything a room
is made of (dimensions, window, box, lamps, conditions, probe framing, camera rules); the module
constants are the committed sample's, gathered in :data:`ROOM_LAYOUT`, the default of every
function here. :mod:`usdrelight.samplegen.family` draws the other variants' layouts. Placements are
the only part that depends on the seed within a layout.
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

#: The sample room's inner box (metres): 4 m wide (x), 3 m high (y), 3.5 m deep (z), paper section 5.3.1's size.
ROOM_MIN = np.array([-2.0, 0.0, -1.75])
ROOM_MAX = np.array([2.0, 3.0, 1.75])
#: Window in the front wall (z = ROOM_MAX.z): x range, y range (the sky it shows is the distant light).
WINDOW_X = (-0.75, 0.75)
WINDOW_Y = (1.0, 2.0)
#: The white box on the floor (metres): an estimated object that shadows and is seen from several sides.
BOX_MIN = np.array([-1.2, 0.0, -1.0])
BOX_MAX = np.array([-0.6, 0.6, -0.4])
#: The ceiling lamp: x and z ranges and height (metres), 1 cm under the ceiling so it does not coincide with it.
CEILING_LIGHT_X = (-0.4, 0.4)
CEILING_LIGHT_Z = (-0.25, 0.25)
CEILING_LIGHT_Y = 2.99
#: Target edge length of the triangulation of walls, floor and ceiling.
CELL_SIZE = 0.5

#: Probe sphere radius (metres): a 10 cm ball, as the paper's.
SPHERE_RADIUS = 0.05
#: The sample's ideal mirror reflectance (all channels, every angle), authored on its probes.
SPHERE_REFLECTANCE = 0.9
#: Path length of the renders: enough bounces for a closed diffuse room to converge.
MAX_DEPTH = 8
#: Correspondences are picked inside this fraction of the sphere's radius (grazing reflections
#: near the rim are ill-conditioned).
CORRESPONDENCE_MAX_IMPACT = 0.9
#: Clicked correspondences per probe before the rim cut (>= 20 survive: calibration needs >= 6).
CORRESPONDENCE_COUNT = 32
#: Distances from the sphere centre to the nearest room surface (metres).
SPHERE_SURFACE_DISTANCE = (0.3, 0.6)
#: Probe camera to sphere centre distance range (metres): a telephoto shot from across a small room.
PROBE_CAMERA_DISTANCE = (0.6, 1.4)
#: Sphere outline height as a fraction of the probe image height.
PROBE_FILL = (0.62, 0.72)
#: Largest extent of the sphere outline from the image centre (fraction of the half-height): fill
#: plus aim offset stay below it, so the outline never touches the border.
PROBE_OUTLINE_EXTENT = 0.9
#: Film size of the input views (mm, 4:3) and of the square probe camera.
VIEW_FOCAL_LENGTH = 20.0
VIEW_APERTURE = (36.0, 27.0)
PROBE_APERTURE = 24.0
#: Near and far clipping of the authored cameras (metres), around any room of the family.
CLIPPING_RANGE = (0.01, 100.0)

#: Environment variable naming the folder of the HDRIs (default: samples/hdri).
HDRI_DIR_ENV = "USDRELIGHT_HDRI_DIR"
#: Version of truth.json's format: fields are only ever added (readers ignore what they do not know).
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
    lamp_index: int = 0  # which of the layout's lamps this light mesh is (Condition.lamp_radiances order)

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


def build_room_surfaces(*, patterned: bool = False, layout: "Layout | None" = None) -> list[Surface]:
    """The room's meshes in stage order (which defines the global triangle ids); ``patterned``: the
    red wall in :data:`RED_WALL_STRIPES` (the geometry is the same).

    layout : the room's dimensions, window, box, lamps and roles (default :data:`ROOM_LAYOUT`, the
        committed sample); a layout without a window gives a closed front wall; its ``roles``
        override the role of the named clusters. Lamps after the first are named ``CeilingLight1``, ...
    """
    layout = layout or ROOM_LAYOUT
    size = layout.room_max - layout.room_min
    lo, hi = layout.room_min, layout.room_max

    def room_quad(corner, u_axis, v_axis, u_len, v_len, hole=None, u_extra=(), v_extra=()):
        return grid_quad(corner, u_axis, v_axis, _breaks(u_len, u_extra), _breaks(v_len, v_extra), hole)

    if layout.window_x is not None:
        window_u = (layout.window_y[0] - lo[1], layout.window_y[1] - lo[1])
        window_v = (layout.window_x[0] - lo[0], layout.window_x[1] - lo[0])
        front = room_quad([lo[0], lo[1], hi[2]], Y, X, size[1], size[0], hole=(window_u, window_v),
                          u_extra=window_u, v_extra=window_v)
    else:
        front = room_quad([lo[0], lo[1], hi[2]], Y, X, size[1], size[0])
    role = lambda cluster, default: layout.roles.get(cluster, default)  # noqa: E731
    surfaces = [
        Surface("Floor", "floor", role("floor", "neutral"), (0.45, 0.40, 0.35), *room_quad(lo, Z, X, size[2], size[0])),
        Surface("Ceiling", "ceiling", role("ceiling", "neutral"), (0.75, 0.75, 0.75),
                *room_quad([lo[0], hi[1], lo[2]], X, Z, size[0], size[2])),
        Surface("WallLeft", "red_wall", role("red_wall", "estimate"), (0.60, 0.10, 0.08),
                *room_quad(lo, Y, Z, size[1], size[2])),
        Surface("WallRight", "green_wall", role("green_wall", "neutral"), (0.12, 0.50, 0.15),
                *room_quad([hi[0], lo[1], lo[2]], Z, Y, size[2], size[1])),
        Surface("WallBack", "blue_wall", role("blue_wall", "estimate"), (0.05, 0.10, 0.60),
                *room_quad(lo, X, Y, size[0], size[1])),
        Surface("WallFront", "orange_wall", role("orange_wall", "neutral"), (0.80, 0.40, 0.10), *front),
        Surface("Box", "white_box", role("white_box", "estimate"), (0.80, 0.80, 0.80),
                *(_cylinder_mesh if layout.object_shape == "cylinder" else _box_mesh)(layout.box_min, layout.box_max)),
    ]
    for index, lamp in enumerate(layout.lamps):
        surfaces.append(Surface(
            "CeilingLight" if index == 0 else f"CeilingLight{index}", "ceiling_light", "neutral", (0.0, 0.0, 0.0),
            *grid_quad([lamp.x[0], lamp.y, lamp.z[0]], X, Z, _lamp_breaks(lamp.x[1] - lamp.x[0]),
                       np.array([0.0, lamp.z[1] - lamp.z[0]])), is_light=True, lamp_index=index))
    if patterned:
        next(s for s in surfaces if s.name == "WallLeft").pattern = RED_WALL_STRIPES
    return surfaces


def _lamp_breaks(length: float) -> np.ndarray:
    """Two cells along a lamp's x (the room's 0.8 m lamp: [0, 0.4, 0.8])."""
    return np.array([0.0, 0.5 * length, length])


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


#: Sides of the cylinder variant's column: 10 degrees apart, a curved surface at the views' scale
#: (each side a few pixels to tens of pixels wide), far finer than the radiance stage's crease angle.
#: A generator choice (test geometry), not a pipeline constant: nothing was tuned on it.
CYLINDER_SEGMENTS = 36


def _cylinder_mesh(box_min: np.ndarray, box_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A vertical column standing in the box's footprint: an elliptic cylinder of CYLINDER_SEGMENTS
    flat sides (each split into 3 rows) and a top fan, outward normals, no bottom."""
    (x0, y0, z0), (x1, y1, z1) = box_min, box_max
    centre = np.array([(x0 + x1) / 2, (z0 + z1) / 2])
    radius = np.array([(x1 - x0) / 2, (z1 - z0) / 2])
    angle = np.linspace(0.0, 2.0 * np.pi, CYLINDER_SEGMENTS, endpoint=False)
    ring = centre + radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)  # (s, 2) x, z
    rows = np.linspace(y0, y1, 4)
    side = np.array([[x, y, z] for y in rows for x, z in ring])  # (4 s, 3)
    s = CYLINDER_SEGMENTS
    triangles = []
    for r in range(len(rows) - 1):
        for k in range(s):
            a, b = r * s + k, r * s + (k + 1) % s
            c, d = a + s, b + s
            # counter-clockwise seen from outside (normal away from the axis)
            triangles += [(a, c, b), (b, c, d)]
    top_centre = len(side)
    vertices = np.vstack([side, [centre[0], y1, centre[1]]])
    top = (len(rows) - 1) * s
    triangles += [(top + k, top_centre, top + (k + 1) % s) for k in range(s)]
    vertices, triangles = np.asarray(vertices, dtype=np.float64), np.asarray(triangles, dtype=np.int64)
    # orient every triangle outwards (away from the axis on the sides, up on the top)
    v = vertices[triangles]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    middle = v.mean(axis=1)
    on_top = np.abs(middle[:, 1] - y1) < 1e-9
    outward = np.where(on_top[:, None], np.array([0.0, 1.0, 0.0]),
                       np.column_stack([middle[:, 0] - centre[0], np.zeros(len(v)), middle[:, 2] - centre[1]]))
    flip = np.einsum("ij,ij->i", normal, outward) < 0
    triangles[flip] = triangles[flip][:, ::-1]
    return vertices, triangles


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
    """One lighting condition: an HDRI seen through the window, and the ceiling lamps.

    hdri : file name in the HDRI folder, or None: no environment at all (no distant radiance);
    hdri_rotation_y : degrees about +Y (Mitsuba ``envmap`` to_world = rotate(+Y, angle));
    ceiling_radiance : (3,) emitted radiance of every lamp, W / (m^2 sr) per channel (0 = off);
    lamp_radiance : per lamp of the layout, (3,) radiance each (0 = switched off), replacing
        ``ceiling_radiance``; None: every lamp emits ``ceiling_radiance``;
    probe_material : the probe sphere as a Mitsuba ``conductor`` of this named material (e.g. "Cr"),
        a Fresnel conductor whose reflectance rises with the incidence angle; None: the layout's
        ideal mirror of constant reflectance;
    probe_in_shadow : the sphere is placed where the HDRI's sun (its brightest pixel) cannot reach
        it through the window.
    """

    name: str
    usage: str
    hdri: str | None
    hdri_scale: float
    hdri_rotation_y: float
    ceiling_radiance: tuple[float, float, float]
    anchor: tuple[float, float, float]  # where its sphere goes (jittered by the seed)
    lamp_radiance: tuple[tuple[float, float, float], ...] | None = None
    probe_material: str | None = None
    probe_in_shadow: bool = False

    def lamp_radiances(self, count: int) -> list[tuple[float, float, float]]:
        """(count,) per-lamp (3,) radiances, W / (m^2 sr)."""
        if self.lamp_radiance is None:
            return [tuple(self.ceiling_radiance)] * count
        if len(self.lamp_radiance) != count:
            raise ValueError(f"condition {self.name!r}: {len(self.lamp_radiance)} lamp radiances for {count} lamps")
        return [tuple(r) for r in self.lamp_radiance]


CONDITIONS = (
    # The sun of sunrise.exr is low (8 deg): rotated to enter the window towards the blue wall.
    Condition("morning", "estimate", "sunrise.exr", 0.5, 52.0, (0.0, 0.0, 0.0), (-0.2, 0.42, -0.7)),
    Condition("evening", "estimate", "sunset.exr", 1.0, 40.0, (3.0, 2.5, 1.8), (0.6, 1.1, -1.3)),
    Condition("night", "estimate", "night.exr", 1.0, -78.0, (9.0, 8.0, 6.5), (-1.55, 1.0, 0.3)),
    # The relighting probe hangs above the box, at about the height of the window's lower edge: from
    # there it sees the sky through the window at the elevations the estimated walls and box see it
    # (-8 to +34 degrees): a single probe cannot know sky it never saw.
    Condition("relight", "relight", "forest.exr", 1.0, 35.0, (4.0, 5.0, 7.0), (-0.8, 1.05, -0.6)),
)


@dataclass(frozen=True)
class Lamp:
    """A rectangular ceiling lamp: x and z ranges (metres) at height y, emitting downwards."""

    x: tuple[float, float]
    z: tuple[float, float]
    y: float


@dataclass(frozen=True, eq=False)
class Layout:
    """Everything one generated room is made of, apart from the seed's placements.

    The module constants are the committed sample's values (:data:`ROOM_LAYOUT`);
    :mod:`usdrelight.samplegen.family` draws other layouts from a seed.

    room_min, room_max : (3,) float64 metres, the room's axis-aligned inner box (Y up)
    window_x, window_y : the window's x and y ranges in the front wall (z = room_max.z), or None:
        a closed front wall
    box_min, box_max : (3,) float64 metres, the white box standing on the floor
    lamps : ceiling lamps, in the order of :meth:`Condition.lamp_radiances`
    conditions : the lighting conditions, in stage order
    roles : cluster -> role overrides of :func:`build_room_surfaces`' defaults
    sphere_radius : metres; sphere_reflectance : the ideal mirror's constant reflectance (probes
        whose condition names no ``probe_material``)
    probe_fill : range of the sphere outline's height as a fraction of the probe image height
    probe_aim_offset : range of the probe camera's aim offset beside the sphere, as a fraction of
        the image half-height (off-centre framing)
    probe_camera_target : (3,) the point the probe cameras stand towards from their sphere
    view_region : ((3,), (3,)) box the input-view cameras are drawn in (metres)
    locked_off : one input-view pose shared by every condition (a locked-off camera)
    view_faces_away_from : a cluster no input view may see: views are drawn until no pixel ray
        points towards the front wall (z = room_max.z), where that cluster is; None: no constraint
    object_shape : ``"box"`` (five faces) or ``"cylinder"`` (a faceted column inscribed in the box's
        footprint, :data:`CYLINDER_SEGMENTS` sides and a top: a curved estimated surface)
    name : the variant's name (``room``: the committed sample, whose truth.json is kept as it was)
    """

    room_min: np.ndarray
    room_max: np.ndarray
    window_x: tuple[float, float] | None
    window_y: tuple[float, float] | None
    box_min: np.ndarray
    box_max: np.ndarray
    lamps: tuple[Lamp, ...]
    conditions: tuple[Condition, ...]
    roles: dict = field(default_factory=dict)
    sphere_radius: float = 0.05
    sphere_reflectance: float = 0.9
    probe_fill: tuple[float, float] = (0.62, 0.72)
    probe_aim_offset: tuple[float, float] = (0.0, 0.08)
    probe_camera_target: tuple[float, float, float] = (0.2, 1.35, 0.9)
    view_region: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-0.8, 1.2, 0.7), (1.4, 1.8, 1.4))
    locked_off: bool = False
    view_faces_away_from: str | None = None
    name: str = "room"
    object_shape: str = "box"

    @property
    def is_room(self) -> bool:
        """The committed sample's layout (its outputs must stay byte for byte as they are)."""
        return self.name == "room"

    def condition(self, name: str) -> Condition:
        return next(c for c in self.conditions if c.name == name)


#: The committed sample: the module constants above.
ROOM_LAYOUT = Layout(
    room_min=ROOM_MIN, room_max=ROOM_MAX, window_x=WINDOW_X, window_y=WINDOW_Y, box_min=BOX_MIN, box_max=BOX_MAX,
    lamps=(Lamp(CEILING_LIGHT_X, CEILING_LIGHT_Z, CEILING_LIGHT_Y),), conditions=CONDITIONS,
    sphere_radius=SPHERE_RADIUS, sphere_reflectance=SPHERE_REFLECTANCE, probe_fill=PROBE_FILL,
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


def _distance_to_box(points: np.ndarray, layout: Layout | None = None) -> np.ndarray:
    layout = layout or ROOM_LAYOUT
    outside = np.maximum(np.maximum(layout.box_min - points, points - layout.box_max), 0.0)
    return np.linalg.norm(outside, axis=-1)


def nearest_surface_distance(point: np.ndarray, layout: Layout | None = None) -> float:
    """Distance (m) from a point inside the room to the nearest wall, floor, ceiling or box."""
    layout = layout or ROOM_LAYOUT
    point = np.asarray(point, dtype=np.float64)
    walls = min(np.min(point - layout.room_min), np.min(layout.room_max - point))
    return float(min(walls, _distance_to_box(point[None], layout)[0]))


def _segment_hits_box(a: np.ndarray, b: np.ndarray, margin: float = 0.05, layout: Layout | None = None) -> bool:
    samples = a + np.linspace(0.0, 1.0, 200)[:, None] * (b - a)
    return bool(np.any(_distance_to_box(samples, layout) < margin))


def _inside_room(point: np.ndarray, margin: float, layout: Layout | None = None) -> bool:
    layout = layout or ROOM_LAYOUT
    return bool(np.all(point > layout.room_min + margin) and np.all(point < layout.room_max - margin))


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def hdri_sun_pixel(hdri_path: Path) -> tuple[int, int]:
    """(x, y) integer pixel of an HDRI's brightest texel by Rec. 709 luminance (its sun, if it has one)."""
    from usdrelight.io.color import REC709_LUMINANCE
    from usdrelight.io.exr import read_exr

    rgb = read_exr(hdri_path).rgb().astype(np.float64)
    luminance = rgb @ REC709_LUMINANCE
    y, x = np.unravel_index(int(np.argmax(luminance)), luminance.shape)
    return int(x), int(y)


def envmap_direction(pixel: tuple[float, float], size: tuple[int, int], rotation_y_degrees: float) -> np.ndarray:
    """(3,) unit world direction towards the HDRI texel centre ``pixel`` = (x, y) of an image of
    ``size`` = (width, height), under the envmap's rotation (the inverse of :data:`ENVMAP_CONVENTION`)."""
    width, height = size
    phi = 2.0 * math.pi * (pixel[0] + 0.5) / width
    theta = math.pi * (pixel[1] + 0.5) / height
    local = np.array([math.sin(theta) * math.sin(phi), math.cos(theta), -math.sin(theta) * math.cos(phi)])
    return _envmap_to_world(rotation_y_degrees)[:3, :3] @ local


def sun_reaches(points: np.ndarray, sun_direction: np.ndarray, layout: Layout, margin: float = 0.0) -> np.ndarray:
    """(n,) bool: the ray from each of the (n, 3) points inside the room towards ``sun_direction``
    leaves the room through the window (enlarged by ``margin`` metres on every side).

    The room is convex, so the ray leaves through the front wall iff it meets the plane
    z = room_max.z inside the wall's rectangle; the box is ignored (a point the box shadows counts
    as reached: the answer errs towards "reached").
    """
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if layout.window_x is None or sun_direction[2] <= 0.0:
        return np.zeros(len(points), dtype=bool)
    t = (layout.room_max[2] - points[:, 2]) / sun_direction[2]
    exit_point = points + t[:, None] * sun_direction
    (x0, x1), (y0, y1) = layout.window_x, layout.window_y
    return ((exit_point[:, 0] > x0 - margin) & (exit_point[:, 0] < x1 + margin)
            & (exit_point[:, 1] > y0 - margin) & (exit_point[:, 1] < y1 + margin))


def place_sphere(anchor, rng: np.random.Generator, layout: Layout | None = None, accept=None) -> np.ndarray:
    """A sphere centre near ``anchor`` whose nearest room surface is 0.3-0.6 m away.

    accept : optional predicate on a candidate centre (3,) -> bool (e.g. out of the sun's beam)
    """
    layout = layout or ROOM_LAYOUT
    for _ in range(1000):
        center = np.asarray(anchor, dtype=np.float64) + rng.uniform(-0.08, 0.08, size=3)
        distance = nearest_surface_distance(center, layout)
        if SPHERE_SURFACE_DISTANCE[0] <= distance <= SPHERE_SURFACE_DISTANCE[1] and (accept is None or accept(center)):
            return center
    raise RuntimeError(f"no sphere position found near {anchor}")  # pragma: no cover - constants


def place_probe_camera(
    sphere_center: np.ndarray, size: int, rng: np.random.Generator, layout: Layout | None = None
) -> tuple[Pose, Intrinsics, dict]:
    """A telephoto pinhole 0.6-1.4 m from the sphere, off-axis by the layout's aim offset, the
    sphere outline filling the layout's ``probe_fill`` of the image height."""
    layout = layout or ROOM_LAYOUT
    towards_room = np.array(layout.probe_camera_target) - sphere_center
    towards_room /= np.linalg.norm(towards_room)
    for _ in range(1000):
        direction = towards_room + 0.35 * _random_unit(rng)
        direction /= np.linalg.norm(direction)
        distance = rng.uniform(*PROBE_CAMERA_DISTANCE)
        center = sphere_center + distance * direction
        if _inside_room(center, 0.15, layout) and _distance_to_box(center[None], layout)[0] > 0.15 and not _segment_hits_box(
            center, sphere_center, layout=layout
        ):
            break
    else:  # pragma: no cover - constants
        raise RuntimeError(f"no probe camera position found for the sphere at {sphere_center}")
    fill = rng.uniform(*layout.probe_fill)
    tan_alpha = layout.sphere_radius / math.sqrt(distance**2 - layout.sphere_radius**2)
    tan_half_fov = tan_alpha / fill
    focal_length = 0.5 * PROBE_APERTURE / tan_half_fov
    # Off-axis: aim beside the sphere by a fraction of the half-height, the outline kept inside the image.
    shift = min(rng.uniform(*layout.probe_aim_offset), PROBE_OUTLINE_EXTENT - fill) * tan_half_fov * distance
    side = np.cross(direction, _random_unit(rng))
    target = sphere_center + shift * side / np.linalg.norm(side)
    pose = Pose(look_at_rotation(center, target), center)
    intrinsics = Intrinsics(float(focal_length), PROBE_APERTURE, PROBE_APERTURE, size, size)
    return pose, intrinsics, {"fill": float(fill), "aim_offset_m": float(shift)}


def _frustum_corner_directions(pose: Pose, intrinsics: Intrinsics) -> np.ndarray:
    """(4, 3) world directions of the rays through the image corners (pinhole, USD camera frame)."""
    half_w = 0.5 * intrinsics.horizontal_aperture / intrinsics.focal_length
    half_h = 0.5 * intrinsics.vertical_aperture / intrinsics.focal_length
    local = np.array([[sx * half_w, sy * half_h, -1.0] for sx in (-1, 1) for sy in (-1, 1)])
    return local @ pose.rotation.T


def place_input_view(
    sphere_center: np.ndarray, size: tuple[int, int], rng: np.random.Generator, layout: Layout | None = None
) -> tuple[Pose, Intrinsics]:
    """A camera in the layout's view region looking past the sphere's position at its surfaces
    (for a layout with ``view_faces_away_from``: every pixel ray points away from the front wall)."""
    layout = layout or ROOM_LAYOUT
    (x0, y0, z0), (x1, y1, z1) = layout.view_region
    intrinsics = Intrinsics(VIEW_FOCAL_LENGTH, VIEW_APERTURE[0], VIEW_APERTURE[1], size[0], size[1])
    for _ in range(1000):
        center = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(z0, z1)])
        target = sphere_center + rng.uniform(-0.15, 0.15, size=3)
        if np.linalg.norm(target - center) > 1.2 and not _segment_hits_box(center, target, margin=0.0, layout=layout):
            if layout.view_faces_away_from is None or np.all(
                    _frustum_corner_directions(Pose(look_at_rotation(center, target), center), intrinsics)[:, 2] < -0.05):
                break
    else:  # pragma: no cover - constants
        raise RuntimeError(f"no input view position found for the sphere at {sphere_center}")
    return Pose(look_at_rotation(center, target), center), intrinsics


def place_locked_off_view(size: tuple[int, int], rng: np.random.Generator, layout: Layout) -> tuple[Pose, Intrinsics]:
    """The one input-view camera of a locked-off layout: in the front right corner, looking across
    the room at its back left (the red and blue walls, the box, the floor), jittered by the seed."""
    lo, hi = layout.room_min, layout.room_max
    size_m = hi - lo
    center = np.array([hi[0] - 0.5, min(1.6, hi[1] - 0.5), hi[2] - 0.4]) + rng.uniform(-0.1, 0.1, size=3)
    target = np.array([lo[0] + 0.35 * size_m[0], 0.8, lo[2] + 0.35 * size_m[2]]) + rng.uniform(-0.2, 0.2, size=3)
    intrinsics = Intrinsics(VIEW_FOCAL_LENGTH, VIEW_APERTURE[0], VIEW_APERTURE[1], size[0], size[1])
    return Pose(look_at_rotation(center, target), center), intrinsics


def place_all(quality: Quality, seed, layout: Layout | None = None, hdri_dir: Path | None = None) -> dict[str, Placement]:
    """Placements for every condition, drawn from ``numpy.random.default_rng(seed)`` (seed: an int
    or a sequence of ints).

    hdri_dir : where the HDRIs are; needed only by conditions with ``probe_in_shadow`` (their
        sun's direction is read from the HDRI)
    """
    layout = layout or ROOM_LAYOUT
    rng = np.random.default_rng(seed)
    placements = {}
    locked = place_locked_off_view(quality.view_size, rng, layout) if layout.locked_off else None
    for condition in layout.conditions:
        accept = None
        if condition.probe_in_shadow:
            sun = condition_sun_direction(condition, hdri_dir or hdri_directory())
            # Clear of the beam by 3 radii: no point of the sphere's surface sees the sun either.
            accept = lambda c, sun=sun: not sun_reaches(c[None], sun, layout, margin=3 * layout.sphere_radius)[0]  # noqa: E731
        sphere_center = place_sphere(condition.anchor, rng, layout, accept)
        probe_pose, probe_intrinsics, notes = place_probe_camera(sphere_center, quality.probe_size, rng, layout)
        view_pose, view_intrinsics = locked or place_input_view(sphere_center, quality.view_size, rng, layout)
        placements[condition.name] = Placement(sphere_center, probe_pose, probe_intrinsics, view_pose, view_intrinsics, notes)
    return placements


def condition_sun_direction(condition: Condition, hdri_dir: Path) -> np.ndarray | None:
    """(3,) unit world direction towards the condition's HDRI's brightest texel, or None without an HDRI."""
    if condition.hdri is None:
        return None
    from usdrelight.io.exr import exr_size

    path = Path(hdri_dir) / condition.hdri
    return envmap_direction(hdri_sun_pixel(path), exr_size(path), condition.hdri_rotation_y)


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
    layout: Layout | None = None,
) -> dict:
    """The Mitsuba scene of one condition (``condition=None``: geometry only, no light).

    layout : the sphere's radius and mirror reflectance (default :data:`ROOM_LAYOUT`); a condition
    with ``probe_material`` makes the sphere that Mitsuba ``conductor``, with no ``hdri`` no
    environment emitter is added.
    """
    layout = layout or ROOM_LAYOUT
    scene: dict = {"type": "scene", "integrator": integrator or {"type": "path", "max_depth": MAX_DEPTH}}
    lamp_count = sum(1 for s in surfaces if s.is_light)
    radiances = condition.lamp_radiances(lamp_count) if condition is not None else []
    for surface in surfaces:
        radiance = None
        if surface.is_light and condition is not None and any(radiances[surface.lamp_index]):
            radiance = radiances[surface.lamp_index]
        scene[surface.name] = _mitsuba_mesh(surface, radiance)
    if condition is not None and condition.hdri is not None:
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
            "radius": layout.sphere_radius,
            "bsdf": probe_bsdf_dict(condition, layout),
        }
    if sensor is not None:
        scene["sensor"] = sensor
    return scene


def probe_bsdf_dict(condition: Condition | None, layout: Layout | None = None) -> dict:
    """The probe sphere's Mitsuba BSDF: a named ``conductor`` (Fresnel) or the ideal mirror."""
    layout = layout or ROOM_LAYOUT
    if condition is not None and condition.probe_material is not None:
        return {"type": "conductor", "material": condition.probe_material}
    return {"type": "conductor", "material": "none",
            "specular_reflectance": {"type": "rgb", "value": [layout.sphere_reflectance] * 3}}


def render(scene_dict: dict, spp: int, seed: int) -> np.ndarray:
    """(H, W, C) float32 render of a scene dict."""
    mi = raytrace.mitsuba()
    scene = mi.load_dict(scene_dict)
    return np.array(mi.render(scene, spp=spp, seed=seed), dtype=np.float32)


def triangle_lookup(scene, surfaces: list[Surface]) -> np.ndarray:
    """Table registry id -> global triangle offset (-1 for shapes that are not room meshes)."""
    offsets = triangle_offsets(surfaces)
    return raytrace.registry_lookup(scene, offsets, -1)
