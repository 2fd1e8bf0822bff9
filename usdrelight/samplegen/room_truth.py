"""Ground truth of the synthetic room, by ray tracing with Mitsuba (never by a mirror-sphere model).

Per probe pixel: the room point its ray reaches after the sphere; the probe's correspondences;
per input-view pixel: the triangle seen; and ``truth.json`` (everything the pipeline estimates).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from usdrelight.optics.camera import Intrinsics, pixel_rays_world
from usdrelight.samplegen import raytrace
from usdrelight.samplegen.ellipse import sphere_outline_ellipse
from usdrelight.samplegen.room_scene import (
    BOX_MAX, BOX_MIN, CONDITIONS, CORRESPONDENCE_COUNT, CORRESPONDENCE_MAX_IMPACT, ENVMAP_CONVENTION, MAX_DEPTH,
    ROOM_MAX, ROOM_MIN, SPHERE_RADIUS, SPHERE_REFLECTANCE, TRUTH_FORMAT_VERSION, WINDOW_X, WINDOW_Y, Placement, Pose,
    Quality, Surface, _envmap_to_world, nearest_surface_distance, triangle_lookup, triangle_offsets,
)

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
# truth.json
# =============================================================================================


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


def _material_json(surface: Surface) -> dict:
    """A cluster's truth: its albedo (a patterned one's area-weighted mean) and its pattern, if any."""
    entry = {"albedo": list(surface.mean_albedo()), "role": surface.role, "meshes": [surface.name]}
    if surface.pattern is not None:
        entry["pattern"] = surface.pattern.to_json()
    return entry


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
        "files": {
            "probe_reflections": "per probe pixel centre, float32: X, Y, Z = world point reached by the "
                                 "reflected ray (0 where hit = 0); hit = 1 on room geometry; distant = 1 where it "
                                 "leaves through the window; triangle = global id (-1 none); sphere = 1 where the "
                                 "camera ray hits the sphere",
            "view_albedo": "RGB float32: true albedo (Mitsuba aov 'albedo', box filter, averaged over the pixel)",
            "view_triangle": "triangle float32: global id seen through the pixel centre (-1: window)",
        },
        "materials": {s.cluster: _material_json(s) for s in surfaces},
        "conditions": conditions,
        "probes": probes,
        "views": views,
    }
