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
    images/          <condition>_view.exr, <condition>_probe.exr (half RGB, ZIP); with ``ldr_views``
                     <condition>_view.png (or .jpg) instead of the view's EXR
    truth/           truth.json, <condition>_probe_reflections.exr, <condition>_view_albedo.exr,
                     <condition>_view_triangle.exr; with ``ldr_views`` <condition>_view_hdr.exr
                     (the view's HDR render, float RGB)
    preview.png      contact sheet: one row per condition, input view | probe (auto-exposed)

Every variant of the family (:mod:`family`) is this room under another :class:`room_scene.Layout`:
other dimensions, no window, several lamps, conductor probes, one locked-off camera, an estimated
wall no view sees. Their truth.json adds fields (the room's keeps exactly its own): ``variant``,
``layout``, ``room.lamps``, ``unobserved_clusters``, ``sun_patch_conditions``,
``uncaptured_sun_conditions``; per probe ``reflectance_model`` (mirror or conductor: eta, k and a
reflectance table against the incidence angle), ``reflectance_authored``, ``outline_radius_px``;
per condition ``sun`` (the HDRI's brightest texel's direction, the triangles it lights directly,
whether the probe sees it) and ``distant_radiance``; per material ``view_pixel_count`` (in the
input views; the relighting view is not estimated from), ``probe_pixel_count``, ``seen_by_views``
and, for estimated clusters, ``expected_status`` (``unobserved`` below the materials stage's
``min_pixels``).

The capture options (``units``, ``up_axis``, ``ldr_views`` of :func:`generate_room`) change how the
same room is authored: in centimetres, Z-up (:mod:`stage_frame`), or with 8-bit input views
(:mod:`ldr_views`). truth.json stays in metres, Y up, and adds ``stage_frame`` (the stage's
``units`` = metersPerUnit, its up axis, and the scale and rotation that map truth into the
stage) and, per 8-bit view, ``hdr_image`` and ``ldr`` (format, exposure, colour space, clipped share).

Modules: :mod:`room_scene` (the scene model and its Mitsuba view), :mod:`room_truth` (ray-traced
truth and truth.json), :mod:`room_usd` (the layers), :mod:`family` (the variants' layouts); this
module orchestrates.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from usdrelight.errors import InputError
from usdrelight.io.exr import write_exr
from usdrelight.samplegen import raytrace
from usdrelight.samplegen.ldr_views import (
    LDR_COLOR_SPACE, LDR_FORMATS, clipping_exposure, encode_view, ldr_format_name, write_ldr_view,
)
from usdrelight.samplegen.room_scene import (
    HDRI_DIR_ENV, ROOM_LAYOUT, Layout, Quality, build_room_surfaces, hdri_directory, mitsuba_scene_dict, place_all,
    render,
)
from usdrelight.samplegen.room_truth import (
    pick_correspondences, probe_reflections, sun_truth, truth_document, view_triangles,
)
from usdrelight.samplegen.stage_frame import StageFrame
from usdrelight.samplegen.tessellation import tessellate_geometry_layer
from usdrelight.samplegen.room_usd import (
    VIRTUAL_OBJECTS_LAYER, write_capture_layer, write_geometry_layer, write_lighting_layer, write_root_layer,
    write_virtual_objects_layer,
)


def write_contact_sheet(path: Path, photos: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """One row per condition: input view | probe photo, each auto-exposed, at half size (8-bit PNG)."""
    from usdrelight.io import ldr, preview

    def half_size(image: np.ndarray) -> np.ndarray:
        h, w = image.shape[0] // 2 * 2, image.shape[1] // 2 * 2
        return image[:h, :w].reshape(h // 2, 2, w // 2, 2, -1).mean(axis=(1, 3))

    rows = []
    for view, probe in ((half_size(v), half_size(p)) for v, p in photos):
        height = max(view.shape[0], probe.shape[0])
        tiles = []
        for image in (view, probe):
            display = preview.display_encode(image, exposure=preview.auto_exposure(image))
            tile = np.zeros((height, image.shape[1], 3), dtype=np.float32)
            tile[: image.shape[0]] = display
            tiles.append(tile)
        rows.append(np.concatenate(tiles, axis=1))
    width = max(row.shape[1] for row in rows)
    sheet = np.concatenate([np.pad(row, ((0, 0), (0, width - row.shape[1]), (0, 0))) for row in rows], axis=0)
    ldr.write_png(path, np.rint(np.clip(sheet, 0.0, 1.0) * 255).astype(np.uint8))


# =============================================================================================
# The generator
# =============================================================================================

#: Placement draws tried before giving up on input views that see every estimated cluster.
PLACEMENT_ATTEMPTS = 50
#: Size (pixels, 4:3) of the coarse visibility render that checks a draw of the input views.
VISIBILITY_CHECK_SIZE = (64, 48)


def _placements_seeing_every_cluster(quality, seed, layout: Layout, hdri_dir, surfaces, placements):
    """Placements whose input views together see every estimated cluster (but the one the layout
    hides from them, ``view_faces_away_from``), by coarse ray casting; redrawn from the seed
    sequence [seed, attempt] until they do. Raises RuntimeError after :data:`PLACEMENT_ATTEMPTS`."""
    from usdrelight.optics.camera import Intrinsics
    from usdrelight.samplegen.room_truth import cluster_pixel_counts

    mi = raytrace.mitsuba()
    scene = mi.load_dict(mitsuba_scene_dict(surfaces, None, None, None))
    wanted = {s.cluster for s in surfaces if s.role == "estimate"} - {layout.view_faces_away_from}
    for attempt in range(PLACEMENT_ATTEMPTS):
        if attempt:
            placements = place_all(quality, [seed, attempt], layout, hdri_dir)
        images = []
        for placement in placements.values():
            intr = placement.view_intrinsics
            coarse = Intrinsics(intr.focal_length, intr.horizontal_aperture, intr.vertical_aperture, *VISIBILITY_CHECK_SIZE)
            images.append(view_triangles(scene, surfaces, coarse, placement.view_pose))
        counts = cluster_pixel_counts(surfaces, images)
        if all(counts[cluster] > 0 for cluster in wanted):
            return placements
    raise RuntimeError(f"{layout.name}: no input views seeing every estimated cluster in {PLACEMENT_ATTEMPTS} draws")


def _write_ldr_view(out_dir: Path, name: str, radiance: np.ndarray, ldr_format: str) -> dict:
    """Write one input view as an 8-bit photograph (and its HDR render into ``truth/``); returns
    what the capture layer and truth.json say of it (image, colour space, exposure, clipped share).

    radiance : (H, W, 3) float32 linear render
    """
    exposure = clipping_exposure(radiance)
    codes = encode_view(radiance, exposure)
    image = f"images/{name}_view{LDR_FORMATS[ldr_format]}"
    write_ldr_view(out_dir / image, codes, ldr_format)
    hdr = f"truth/{name}_view_hdr.exr"
    write_exr(out_dir / hdr, {"RGB": np.ascontiguousarray(radiance, dtype=np.float32)})
    clipped = np.any(np.asarray(radiance, dtype=np.float64) * 2.0 ** exposure >= 1.0, axis=-1)
    return {"image": image, "color_space": LDR_COLOR_SPACE, "exposure": exposure, "format": ldr_format,
            "hdr_image": hdr, "clipped_fraction": float(clipped.mean())}


def generate_room(
    out_dir,
    *,
    seed: int = 0,
    scale: float = 1.0,
    spp: int | None = None,
    quick: bool = False,
    progress: Callable[[str], None] | None = None,
    hdri_dir=None,
    patterned: bool = False,
    layout: Layout | None = None,
    units: str = "m",
    up_axis: str = "Y",
    yaw_degrees: float = 0.0,
    offset=(0.0, 0.0, 0.0),
    ldr_views: bool | str = False,
    tessellate: int = 0,
) -> Path:
    """Render the synthetic room capture into ``out_dir`` and return the path of ``stage.usda``.

    seed : placements of spheres and cameras (numpy ``default_rng(seed)``) and Mitsuba's seed
    scale : multiplies the image sizes; spp : samples per pixel of views and probes
    quick : small images and few samples (tests: a few seconds)
    progress : called with one line per step
    hdri_dir : folder of the HDRIs (default: :func:`hdri_directory`)
    patterned : the *patterned* variant: the red wall in stripes of two albedos
        (room_scene.RED_WALL_STRIPES; truth.json describes them, ``truth/<view>_view_albedo.exr``
        is the per-pixel truth); False gives the committed sample, unchanged
    layout : the room, its lights and its probes (default :data:`room_scene.ROOM_LAYOUT`, the
        committed sample); :mod:`usdrelight.samplegen.family` builds the other variants' layouts
    units : "m" (default) or "cm": the stage's ``metersPerUnit`` (1 or 0.01); every length authored
        in the layers is in that unit, the photographs are the same (stage_frame.StageFrame)
    up_axis : "Y" (default) or "Z": the stage's ``upAxis``; a Z-up stage is the same room turned by
        (x, y, z) -> (x, -z, y) (points, poses, correspondences, the rig's lights)
    yaw_degrees, offset : the room turned about its up axis by this angle and moved by ``offset``
        (stage units) -- a set in a site's coordinates (stage_frame.StageFrame); the photographs
        are the same
    ldr_views : False (default: half-float EXR views), True or "png" (8-bit sRGB PNG), "jpeg":
        input views as a camera's 8-bit photographs whose brightest pixels clip, with the exposure
        authored as ``relight:exposure`` (ldr_views.py); the HDR renders go to
        ``truth/<condition>_view_hdr.exr``. Probes stay HDR EXR.
    tessellate : 0 (default) or k: every mesh re-tessellated like a scan, each modelled triangle
        split into 4^k irregular ones (tessellation.py); the photographs and probes are those of the
        modelled room, truth.json's triangle ids and ``truth/*_triangle.exr`` stay the modelled
        ones and it records ``tessellation`` = {"levels": k} (``tessellation.modelled_triangle``)

    truth.json stays in metres and the generator's Y-up frame whatever ``units`` and ``up_axis``
    are; it records the stage's frame as ``stage_frame`` (with ``units`` = metersPerUnit) when it
    is not the default, and on every variant but the committed room.
    """
    layout = layout or ROOM_LAYOUT
    frame = StageFrame(units=units, up_axis=up_axis, yaw_degrees=yaw_degrees, offset=offset)
    ldr_format = ldr_format_name(ldr_views)
    started = time.perf_counter()

    def say(line: str) -> None:
        if progress is not None:
            progress(f"[{time.perf_counter() - started:6.1f} s] {line}")

    out_dir = Path(out_dir)
    hdri_dir = Path(hdri_dir) if hdri_dir is not None else hdri_directory()
    for name in {c.hdri for c in layout.conditions} - {None}:
        if not (hdri_dir / name).is_file():
            raise InputError("HDRI missing", where=os.fspath(hdri_dir / name), fix=f"set {HDRI_DIR_ENV}")
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    (out_dir / "truth").mkdir(parents=True, exist_ok=True)
    mi = raytrace.mitsuba()

    quality = Quality.make(quick=quick, scale=scale, spp=spp)
    surfaces = build_room_surfaces(patterned=patterned, layout=layout)
    placements = place_all(quality, seed, layout, hdri_dir)
    if not layout.is_room:
        placements = _placements_seeing_every_cluster(quality, seed, layout, hdri_dir, surfaces, placements)
    rng = np.random.default_rng([seed, 1])  # correspondence picking: independent of placement draws
    correspondences, photos, view_images = {}, {}, {}
    extras: dict = {"view_triangles": {}, "probe_triangles": {}, "sun": {}}
    label = layout.name
    for index, condition in enumerate(layout.conditions):
        placement = placements[condition.name]
        render_seed = seed * 1000 + 10 * index
        say(f"{label}: {condition.name}: input view {quality.view_size[0]}x{quality.view_size[1]} @ {quality.view_spp} spp")
        view_sensor = raytrace.sensor_dict(placement.view_intrinsics, placement.view_pose.rotation, placement.view_pose.center)
        view = render(mitsuba_scene_dict(surfaces, condition, hdri_dir, view_sensor, layout=layout), quality.view_spp,
                      render_seed)
        if ldr_format is None:
            write_exr(out_dir / "images" / f"{condition.name}_view.exr", {"RGB": view[..., :3]}, half=True)
        else:
            view_images[condition.name] = _write_ldr_view(out_dir, condition.name, view[..., :3], ldr_format)

        say(f"{label}: {condition.name}: probe {quality.probe_size}x{quality.probe_size} @ {quality.probe_spp} spp")
        probe_sensor = raytrace.sensor_dict(placement.probe_intrinsics, placement.probe_pose.rotation, placement.probe_pose.center)
        probe_dict = mitsuba_scene_dict(surfaces, condition, hdri_dir, probe_sensor, sphere_center=placement.sphere_center,
                                        layout=layout)
        probe = render(probe_dict, quality.probe_spp, render_seed + 1)
        write_exr(out_dir / "images" / f"{condition.name}_probe.exr", {"RGB": probe[..., :3]}, half=True)
        # As stored (half): the preview is then reproducible from the EXRs alone.
        photos[condition.name] = tuple(a[..., :3].astype(np.float16).astype(np.float32) for a in (view, probe))

        say(f"{label}: {condition.name}: truth (reflections, correspondences, albedo, triangle ids)")
        probe_scene = mi.load_dict(probe_dict)
        reflections = probe_reflections(probe_scene, surfaces, placement, layout.sphere_radius)
        correspondences[condition.name] = pick_correspondences(probe_scene, surfaces, placement, reflections, rng,
                                                               layout.sphere_radius)
        write_exr(out_dir / "truth" / f"{condition.name}_probe_reflections.exr",
                   {k: reflections[k] for k in ("X", "Y", "Z", "hit", "distant", "triangle", "sphere")})
        albedo_dict = mitsuba_scene_dict(surfaces, None, None, view_sensor, integrator={"type": "aov", "aovs": "albedo:albedo"})
        albedo = render(albedo_dict, quality.albedo_spp, render_seed + 2)
        write_exr(out_dir / "truth" / f"{condition.name}_view_albedo.exr", {"RGB": albedo[..., :3]})
        geometry_scene = mi.load_dict(mitsuba_scene_dict(surfaces, None, None, None))
        triangles = view_triangles(geometry_scene, surfaces, placement.view_intrinsics, placement.view_pose)
        write_exr(out_dir / "truth" / f"{condition.name}_view_triangle.exr", {"triangle": triangles})
        if not layout.is_room:
            extras["view_triangles"][condition.name] = triangles
            extras["probe_triangles"][condition.name] = reflections["triangle"]
            extras["sun"][condition.name] = sun_truth(geometry_scene, surfaces, condition, placement, layout, hdri_dir)

    say(f"{label}: writing the USD layers, truth.json and preview.png")
    write_contact_sheet(out_dir / "preview.png", [(photos[c.name]) for c in layout.conditions])
    write_geometry_layer(out_dir / "geometry.usda", surfaces, frame)
    if tessellate:
        written = tessellate_geometry_layer(out_dir / "geometry.usda", int(tessellate), seed=seed)
        say(f"{label}: geometry re-tessellated: {written} triangles (4^{int(tessellate)} per modelled triangle)")
    write_capture_layer(out_dir / "capture.usda", placements, correspondences, seed, layout, frame, view_images)
    write_lighting_layer(out_dir / "lighting.usda", hdri_dir, layout, frame)
    write_root_layer(out_dir / "stage.usda", frame)
    relight = next(c.name for c in layout.conditions if c.usage == "relight")
    write_virtual_objects_layer(out_dir / VIRTUAL_OBJECTS_LAYER, placements[relight].view_pose, layout, frame)
    truth = truth_document(surfaces, placements, hdri_dir, quality, seed,
                           {name: len(pairs[0]) for name, pairs in correspondences.items()}, layout, extras,
                           frame=frame, view_images=view_images)
    if tessellate:
        truth["tessellation"] = {"levels": int(tessellate)}
    (out_dir / "truth" / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    say(f"{label}: done: {out_dir / 'stage.usda'}")
    return out_dir / "stage.usda"
