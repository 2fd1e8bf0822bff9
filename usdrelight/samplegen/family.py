"""The family of synthetic captures: named variants of the room, each with exact ground truth.

Every variant is a :class:`~usdrelight.samplegen.room_scene.Layout` handed to
:func:`~usdrelight.samplegen.room.generate_room`; ``room`` is the committed sample's layout and never
changes with the seed. The other variants draw their layout from the seed: room size and aspect
(:data:`ROOM_WIDTH`, :data:`ROOM_DEPTH`, :data:`ROOM_HEIGHT`), the box's size and place, the
window, the sphere anchors, the probes' framing (outline radius :data:`PROBE_RADIUS_PX` at full
quality, aimed off-centre by up to :data:`PROBE_AIM_OFFSET`) and the HDRIs' rotations.

Variants (:data:`VARIANTS`):

* ``chrome`` -- the probes are Mitsuba Fresnel conductors (chromium; tungsten as the steel-like
  ball), with ``relight:reflectance`` unauthored; truth.json's ``probes.<name>.reflectance_model``
  gives eta, k and a table of the per-channel reflectance against the incidence angle;
* ``closed`` -- no window, no environment: 1-3 ceiling lamps switched and coloured per condition;
* ``locked-off`` -- one input-view pose shared by every condition;
* ``daylight`` -- a window onto a low, strong sun that draws a patch on the back wall (an
  estimated surface) in one estimate condition only, whose probe hangs out of the sun's beam;
  locked-off by default; ``conditions.<name>.sun`` in truth.json lists the sunlit triangles;
* ``hidden-surface`` -- the front wall is an estimated cluster that no input view sees (only the
  probes do); truth.json lists it in ``unobserved_clusters``;
* ``curved`` -- the box is a faceted column (room_scene.CYLINDER_SEGMENTS sides and a top): a
  curved estimated surface, where no two faces share a plane.

``locked_off`` is an option of every generator: ``SAMPLES["chrome"](out, locked_off=True)``; so are
the capture options of :func:`~usdrelight.samplegen.room.generate_room`, which change how the room
is authored, not the room: ``units="cm"`` (metersPerUnit 0.01), ``up_axis="Z"`` (the room turned
(x, y, z) -> (x, -z, y)) and ``ldr_views=True`` / ``"jpeg"`` (8-bit input views with clipped
highlights), the room sample's included.
In every variant but ``room`` the sun of each HDRI (its brightest texel) is turned away from the
window unless the variant wants it through (``daylight``'s sun condition): no condition has light
on an estimated surface that its probe did not see, apart from that one.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from usdrelight.samplegen.room_scene import (
    SPHERE_SURFACE_DISTANCE, Condition, Lamp, Layout, hdri_directory, hdri_sun_pixel, nearest_surface_distance,
    sun_reaches,
)

#: Room width (x), depth (z) and height (y) ranges, metres: small rooms to halls twice the sample's.
ROOM_WIDTH = (3.0, 6.0)
ROOM_DEPTH = (3.0, 6.0)
ROOM_HEIGHT = (2.5, 3.5)
#: Box footprint side and height ranges (metres): from a stool to a sideboard.
BOX_SIDE = (0.4, 0.9)
BOX_HEIGHT = (0.4, 0.8)
#: Clearance (metres) of the box from the side and back walls (the spheres and cameras need room).
BOX_WALL_CLEARANCE = 0.4
#: Window width as a fraction of the room width; its sill and lintel heights (metres).
WINDOW_WIDTH_FRACTION = (0.3, 0.45)
WINDOW_SILL, WINDOW_LINTEL = 1.0, 2.0
#: Sphere outline radius range (pixels at full quality, 384 px probe photos): a small to a large ball.
PROBE_RADIUS_PX = (70.0, 150.0)
#: Full-quality probe photo size (pixels); the quality's probe size scales the fill, not the radius range.
PROBE_FULL_SIZE = 384
#: Probe camera aim offset range, as a fraction of the image half-height: clearly off-centre framing.
PROBE_AIM_OFFSET = (0.05, 0.2)
#: Anchors are drawn this far (metres) inside the sphere-to-surface range, leaving room for the jitter.
ANCHOR_MARGIN = 0.08
#: Height of the relighting probe above the box top (metres), as the sample's relight probe hangs.
RELIGHT_ABOVE_BOX = 0.45
#: Lamp side ranges (metres) in x and z of the closed room's lamps.
LAMP_SIZE_X, LAMP_SIZE_Z = (0.4, 0.8), (0.3, 0.6)
#: Azimuth range (degrees from +z, towards +x) of a sun turned away from the window: behind the back wall.
BLOCKED_SUN_AZIMUTH = (140.0, 220.0)
#: Largest azimuth (degrees) of daylight's sun through the window (a low sun crossing the room).
SUN_AZIMUTH_MAX = 35.0
#: Clearance (metres) of the daylight sun condition's sphere anchor from the sun's beam.
SUN_BEAM_CLEARANCE = 0.2
#: The HDRI of daylight's sun condition: sunrise.exr's sun is low (8 degrees) and carries most of its light.
SUN_HDRI = "sunrise.exr"
#: Lamp colours of the closed room (linear RGB radiance, W / (m^2 sr)): warm, neutral, cool, daylight-ish.
LAMP_COLOURS = ((9.0, 7.0, 4.5), (7.0, 7.0, 7.0), (4.5, 6.0, 9.0), (8.0, 7.5, 6.5))


@dataclass(frozen=True)
class Variant:
    """A named variant: its one-line description, its layout builder and whether it is locked-off by default.

    build : (rng, locked_off, hdri_dir) -> Layout
    """

    name: str
    description: str
    build: Callable[[np.random.Generator, bool, Path], Layout] | None
    locked_off: bool = False


# =============================================================================================
# Drawing a room
# =============================================================================================


def _draw_geometry(rng: np.random.Generator, *, window: bool) -> dict:
    """Room box, window and box of one layout (metres, the room centred on x = z = 0, floor at y = 0)."""
    width, depth, height = rng.uniform(*ROOM_WIDTH), rng.uniform(*ROOM_DEPTH), rng.uniform(*ROOM_HEIGHT)
    room_min = np.array([-width / 2, 0.0, -depth / 2])
    room_max = np.array([width / 2, height, depth / 2])
    side_x, side_z, box_height = rng.uniform(*BOX_SIDE), rng.uniform(*BOX_SIDE), rng.uniform(*BOX_HEIGHT)
    x0 = rng.uniform(room_min[0] + BOX_WALL_CLEARANCE, room_max[0] - BOX_WALL_CLEARANCE - side_x)
    z0 = rng.uniform(room_min[2] + BOX_WALL_CLEARANCE, -side_z)  # the back half
    geometry = {"room_min": room_min, "room_max": room_max,
                "box_min": np.array([x0, 0.0, z0]), "box_max": np.array([x0 + side_x, box_height, z0 + side_z]),
                "window_x": None, "window_y": None}
    if window:
        window_width = rng.uniform(*WINDOW_WIDTH_FRACTION) * width
        centre = rng.uniform(-0.5, 0.5) * (width - window_width - 1.0)
        geometry["window_x"] = (float(centre - window_width / 2), float(centre + window_width / 2))
        geometry["window_y"] = (WINDOW_SILL, float(min(WINDOW_LINTEL, height - 0.4)))
    return geometry


def _centre_lamp(geometry: dict) -> tuple[Lamp, ...]:
    """One 0.8 x 0.5 m lamp in the middle of the ceiling, as the sample has."""
    y = float(geometry["room_max"][1] - 0.01)
    return (Lamp((-0.4, 0.4), (-0.25, 0.25), y),)


def _draw_lamps(rng: np.random.Generator, geometry: dict, count: int) -> tuple[Lamp, ...]:
    """``count`` lamps in a row along the room's longer horizontal axis, evenly spaced, each jittered."""
    lo, hi = geometry["room_min"], geometry["room_max"]
    along_x = (hi[0] - lo[0]) >= (hi[2] - lo[2])
    lamps = []
    for index in range(count):
        size_x, size_z = rng.uniform(*LAMP_SIZE_X), rng.uniform(*LAMP_SIZE_Z)
        t = (index + 0.5) / count
        cx = lo[0] + t * (hi[0] - lo[0]) if along_x else rng.uniform(-0.3, 0.3)
        cz = rng.uniform(-0.3, 0.3) if along_x else lo[2] + t * (hi[2] - lo[2])
        lamps.append(Lamp((float(cx - size_x / 2), float(cx + size_x / 2)),
                          (float(cz - size_z / 2), float(cz + size_z / 2)), float(hi[1] - 0.01)))
    return tuple(lamps)


def _draw_anchor(rng: np.random.Generator, layout: Layout, accept=None) -> tuple[float, float, float]:
    """A sphere anchor whose nearest surface is well inside the sphere-to-surface range."""
    lo, hi = layout.room_min, layout.room_max
    near, far = SPHERE_SURFACE_DISTANCE[0] + ANCHOR_MARGIN, SPHERE_SURFACE_DISTANCE[1] - ANCHOR_MARGIN
    for _ in range(10000):
        point = rng.uniform(lo + near, hi - near)
        point[1] = rng.uniform(near, min(hi[1] - near, 2.0))
        if near <= nearest_surface_distance(point, layout) <= far and (accept is None or accept(point)):
            return tuple(float(c) for c in point)
    raise RuntimeError("no sphere anchor found in the drawn room")  # pragma: no cover - constants


def _relight_anchor(layout: Layout) -> tuple[float, float, float]:
    centre = 0.5 * (layout.box_min + layout.box_max)
    return (float(centre[0]), float(layout.box_max[1] + RELIGHT_ABOVE_BOX), float(centre[2]))


def _sun_azimuth_degrees(hdri_path: Path) -> tuple[float, float]:
    """(azimuth, elevation) in degrees of an HDRI's brightest texel before rotation (azimuth from
    +z towards +x of the envmap's local direction, see room_scene.envmap_direction)."""
    from usdrelight.io.exr import exr_size
    from usdrelight.samplegen.room_scene import envmap_direction

    d = envmap_direction(hdri_sun_pixel(hdri_path), exr_size(hdri_path), 0.0)
    return math.degrees(math.atan2(d[0], d[2])), math.degrees(math.asin(d[1]))


def _rotation_for_sun(hdri_path: Path, azimuth_degrees: float) -> float:
    """The envmap rotation about +Y (degrees) that turns the HDRI's sun to the world azimuth
    (rotating by a adds a to the azimuth atan2(x, z))."""
    return float(azimuth_degrees - _sun_azimuth_degrees(hdri_path)[0])


def _blocked_rotation(rng: np.random.Generator, hdri_dir: Path, hdri: str) -> float:
    return _rotation_for_sun(Path(hdri_dir) / hdri, rng.uniform(*BLOCKED_SUN_AZIMUTH))


def _base_layout(rng: np.random.Generator, name: str, geometry: dict, lamps: tuple[Lamp, ...], **options) -> Layout:
    """A family layout without conditions yet (anchors need the layout's geometry)."""
    lo, hi = geometry["room_min"], geometry["room_max"]
    fill = (2.0 * PROBE_RADIUS_PX[0] / PROBE_FULL_SIZE, 2.0 * PROBE_RADIUS_PX[1] / PROBE_FULL_SIZE)
    depth = hi[2] - lo[2]
    return Layout(
        room_min=lo, room_max=hi, window_x=geometry["window_x"], window_y=geometry["window_y"],
        box_min=geometry["box_min"], box_max=geometry["box_max"], lamps=lamps, conditions=(),
        probe_fill=fill, probe_aim_offset=PROBE_AIM_OFFSET,
        probe_camera_target=(0.0, float(0.45 * hi[1]), float(0.25 * depth)),
        view_region=((float(lo[0] + 0.5), 1.2, float(0.05 * depth)),
                     (float(hi[0] - 0.5), float(min(1.8, hi[1] - 0.5)), float(hi[2] - 0.4))),
        name=name, **options)


def _window_conditions(rng: np.random.Generator, layout: Layout, hdri_dir: Path, materials=(None,) * 4,
                       anchor_accept=None) -> tuple[Condition, ...]:
    """The sample's four conditions (morning, evening, night, relight) with every sun turned away."""
    specs = (("morning", "estimate", "sunrise.exr", 0.5, (1.5, 1.3, 1.1)),
             ("evening", "estimate", "sunset.exr", 1.0, (3.0, 2.5, 1.8)),
             ("night", "estimate", "night.exr", 1.0, (9.0, 8.0, 6.5)),
             ("relight", "relight", "forest.exr", 1.0, (4.0, 5.0, 7.0)))
    conditions = []
    for (name, usage, hdri, scale, lamp), material in zip(specs, materials):
        anchor = _relight_anchor(layout) if usage == "relight" else _draw_anchor(rng, layout, anchor_accept)
        conditions.append(Condition(name, usage, hdri, scale, _blocked_rotation(rng, hdri_dir, hdri), lamp, anchor,
                                    probe_material=material))
    return tuple(conditions)


# =============================================================================================
# The variants
# =============================================================================================


def build_chrome(rng: np.random.Generator, locked_off: bool, hdri_dir: Path) -> Layout:
    """Chromium probes (``Cr``) and one tungsten (``W``, steel-like) ball, reflectance not authored."""
    geometry = _draw_geometry(rng, window=True)
    layout = _base_layout(rng, "chrome", geometry, _centre_lamp(geometry), locked_off=locked_off)
    return replace(layout, conditions=_window_conditions(rng, layout, hdri_dir, materials=("Cr", "W", "Cr", "Cr")))


def build_closed(rng: np.random.Generator, locked_off: bool, hdri_dir: Path) -> Layout:
    """No window and no environment: 1-3 ceiling lamps, each switched and coloured per condition."""
    geometry = _draw_geometry(rng, window=False)
    count = int(rng.integers(1, 4))
    layout = _base_layout(rng, "closed", geometry, _draw_lamps(rng, geometry, count), locked_off=locked_off)
    conditions = []
    for index, (name, usage) in enumerate((("lamps_a", "estimate"), ("lamps_b", "estimate"), ("lamps_c", "estimate"),
                                           ("relight", "relight"))):
        on = rng.random(count) < 0.6
        on[(index + int(rng.integers(count))) % count] = True  # at least one lamp lights every condition
        colours = [LAMP_COLOURS[int(rng.integers(len(LAMP_COLOURS)))] for _ in range(count)]
        radiance = tuple(tuple(float(c) for c in colour) if lit else (0.0, 0.0, 0.0) for colour, lit in zip(colours, on))
        anchor = _relight_anchor(layout) if usage == "relight" else _draw_anchor(rng, layout)
        conditions.append(Condition(name, usage, None, 0.0, 0.0, radiance[0], anchor, lamp_radiance=radiance))
    return replace(layout, conditions=tuple(conditions))


def build_locked_off(rng: np.random.Generator, locked_off: bool, hdri_dir: Path) -> Layout:
    """The drawn room with the sample's four conditions, all shot from one camera pose."""
    geometry = _draw_geometry(rng, window=True)
    layout = _base_layout(rng, "locked-off", geometry, _centre_lamp(geometry), locked_off=locked_off)
    return replace(layout, conditions=_window_conditions(rng, layout, hdri_dir))


def build_daylight(rng: np.random.Generator, locked_off: bool, hdri_dir: Path) -> Layout:
    """A low sun through the window onto the back wall in the first condition, its probe in the shade."""
    geometry = _draw_geometry(rng, window=True)
    layout = _base_layout(rng, "daylight", geometry, _centre_lamp(geometry), locked_off=locked_off,
                          roles={"floor": "estimate"})
    lo, hi = layout.room_min, layout.room_max
    depth = hi[2] - lo[2]
    window_centre = 0.5 * (layout.window_x[0] + layout.window_x[1])
    half_window = 0.5 * (layout.window_x[1] - layout.window_x[0])
    # The patch's centre x on the back wall is window_centre - depth tan(azimuth): keep it on the wall.
    room_half = 0.5 * (hi[0] - lo[0]) - half_window - 0.2
    limits = [math.degrees(math.atan((window_centre - edge) / depth)) for edge in (room_half, -room_half)]
    azimuth = rng.uniform(max(-SUN_AZIMUTH_MAX, min(limits)), min(SUN_AZIMUTH_MAX, max(limits)))
    sun_rotation = _rotation_for_sun(Path(hdri_dir) / SUN_HDRI, azimuth)
    from usdrelight.samplegen.room_scene import condition_sun_direction

    sun_condition = Condition("morning_sun", "estimate", SUN_HDRI, 0.5, sun_rotation, (1.5, 1.3, 1.1),
                              (0.0, 0.0, 0.0), probe_in_shadow=True)
    sun = condition_sun_direction(sun_condition, hdri_dir)
    shaded = lambda point: not sun_reaches(point[None], sun, layout, margin=SUN_BEAM_CLEARANCE)[0]  # noqa: E731
    conditions = [replace(sun_condition, anchor=_draw_anchor(rng, layout, shaded))]
    for name, usage, hdri, lamp in (("evening", "estimate", "sunset.exr", (3.0, 2.5, 1.8)),
                                    ("night", "estimate", "night.exr", (9.0, 8.0, 6.5)),
                                    ("relight", "relight", "forest.exr", (4.0, 5.0, 7.0))):
        anchor = _relight_anchor(layout) if usage == "relight" else _draw_anchor(rng, layout)
        conditions.append(Condition(name, usage, hdri, 1.0, _blocked_rotation(rng, hdri_dir, hdri), lamp, anchor))
    return replace(layout, conditions=tuple(conditions))


def build_curved(rng: np.random.Generator, locked_off: bool, hdri_dir: Path) -> Layout:
    """The drawn room with the sample's four conditions, its box replaced by a faceted column (a
    curved estimated surface: no two sides coplanar, normals varying across the view)."""
    geometry = _draw_geometry(rng, window=True)
    layout = _base_layout(rng, "curved", geometry, _centre_lamp(geometry), locked_off=locked_off,
                          object_shape="cylinder")
    return replace(layout, conditions=_window_conditions(rng, layout, hdri_dir))


def build_hidden_surface(rng: np.random.Generator, locked_off: bool, hdri_dir: Path) -> Layout:
    """The front wall (``orange_wall``) estimated but behind every input view: only probes see it."""
    geometry = _draw_geometry(rng, window=True)
    layout = _base_layout(rng, "hidden-surface", geometry, _centre_lamp(geometry), locked_off=locked_off,
                          roles={"orange_wall": "estimate"}, view_faces_away_from="orange_wall")
    back_half = lambda point: point[2] < 0.0  # noqa: E731 - views looking at these face away from the front
    return replace(layout, conditions=_window_conditions(rng, layout, hdri_dir, anchor_accept=back_half))


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("room", "the committed sample: 4 m wide, 3.5 m deep, 3 m high, a window, ideal 0.9 mirror probes (fixed layout)", None),
    Variant("chrome", "Fresnel conductor probes (chromium, tungsten), relight:reflectance not authored", build_chrome),
    Variant("closed", "no window, no environment: 1-3 ceiling lamps switched and coloured per condition", build_closed),
    Variant("locked-off", "one input-view camera pose shared by every condition", build_locked_off, locked_off=True),
    Variant("daylight", "low sun through the window on an estimated wall in one condition, its probe in the shade; "
            "locked-off", build_daylight, locked_off=True),
    Variant("hidden-surface", "an estimated cluster (the front wall) that no input view sees", build_hidden_surface),
    Variant("curved", "the box replaced by a faceted column: a curved estimated surface", build_curved),
)}


def variant_layout(name: str, seed: int, *, locked_off: bool | None = None, hdri_dir=None) -> Layout:
    """The layout of variant ``name`` for ``seed`` (``room``: the fixed sample layout, locked-off if asked)."""
    from usdrelight.samplegen.room_scene import ROOM_LAYOUT

    variant = VARIANTS[name]
    locked = variant.locked_off if locked_off is None else bool(locked_off)
    if variant.build is None:
        return ROOM_LAYOUT if not locked else replace(ROOM_LAYOUT, locked_off=True, name="room-locked-off")
    rng = np.random.default_rng([seed, 18, list(VARIANTS).index(name)])
    return variant.build(rng, locked, Path(hdri_dir) if hdri_dir is not None else hdri_directory())


def generate_variant(name: str, out_dir, *, seed: int = 0, scale: float = 1.0, spp: int | None = None,
                     quick: bool = False, progress=None, hdri_dir=None, locked_off: bool | None = None,
                     units: str = "m", up_axis: str = "Y", ldr_views: bool | str = False,
                     tessellate: int = 0, yaw_degrees: float = 0.0, offset=(0.0, 0.0, 0.0)) -> Path:
    """Generate variant ``name`` into ``out_dir`` (see :func:`usdrelight.samplegen.room.generate_room`);
    returns the path of ``stage.usda``. locked_off : None keeps the variant's default; units
    ("m" | "cm"), up_axis ("Y" | "Z"), ldr_views (False | True | "png" | "jpeg"), tessellate (0 or
    k: 4^k scan-like triangles per modelled one), yaw_degrees and offset (a site's placement) are the
    capture options of generate_room, the same room and photographs authored otherwise."""
    from usdrelight.samplegen.room import generate_room

    layout = variant_layout(name, seed, locked_off=locked_off, hdri_dir=hdri_dir)
    return generate_room(out_dir, seed=seed, scale=scale, spp=spp, quick=quick, progress=progress, hdri_dir=hdri_dir,
                         layout=layout, units=units, up_axis=up_axis, ldr_views=ldr_views,
                         tessellate=tessellate, yaw_degrees=yaw_degrees, offset=offset)


def variant_generators() -> dict[str, Callable[..., Path]]:
    """{name: generate(out_dir, *, seed=0, scale=1.0, spp=None, quick=False, progress=None, ...)} of every
    variant but ``room`` (whose generator is :func:`usdrelight.samplegen.room.generate_room`)."""
    generators = {}
    for name in VARIANTS:
        if name != "room":
            generator = functools.partial(generate_variant, name)
            functools.update_wrapper(generator, generate_variant)
            generators[name] = generator
    return generators
