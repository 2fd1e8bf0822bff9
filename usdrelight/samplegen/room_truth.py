"""Ground truth of the synthetic room, by ray tracing with Mitsuba (never by a mirror-sphere model).

Per probe pixel: the room point its ray reaches after the sphere; the probe's correspondences;
per input-view pixel: the triangle seen; and ``truth.json`` (everything the pipeline estimates).
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from usdrelight.optics.camera import Intrinsics, pixel_rays_world
from usdrelight.samplegen import raytrace
from usdrelight.samplegen.ellipse import sphere_outline_ellipse
from usdrelight.samplegen.stage_frame import DEFAULT_FRAME, StageFrame
from usdrelight.samplegen.room_scene import (
    CORRESPONDENCE_COUNT, CORRESPONDENCE_MAX_IMPACT, ENVMAP_CONVENTION, MAX_DEPTH, ROOM_LAYOUT, TRUTH_FORMAT_VERSION,
    Condition, Layout, Placement, Pose, Quality, Surface, _envmap_to_world, condition_sun_direction, hdri_sun_pixel,
    nearest_surface_distance, triangle_lookup, triangle_offsets,
)

# =============================================================================================
# Truth passes: probe reflections, correspondences, per-pixel view truth
# =============================================================================================



def probe_reflections(scene, surfaces: list[Surface], placement: Placement, sphere_radius: float = ROOM_LAYOUT.sphere_radius
                      ) -> dict[str, np.ndarray]:
    """For every probe pixel centre: the room point its ray reaches after the mirror sphere.

    Traced by Mitsuba: camera ray -> sphere hit -> mirror reflection about the shape normal ->
    room. returns (H, W) float32 arrays ``sphere`` (camera ray hits the sphere), ``hit`` (the
    reflected ray hits room geometry), ``distant`` (it leaves through the window), ``triangle``
    (global id, -1 where none), ``impact`` (distance of the camera ray from the sphere centre / R)
    and ``X``, ``Y``, ``Z`` (world metres, 0 where no hit).
    """
    intr = placement.probe_intrinsics
    pixels = raytrace.pixel_centres(intr.width, intr.height)
    reflection = trace_through_sphere(scene, surfaces, placement, pixels, sphere_radius)
    shape = (intr.height, intr.width)
    out = {key: reflection[key].reshape(shape).astype(np.float32) for key in ("sphere", "hit", "distant", "triangle", "impact")}
    point = np.where(reflection["hit"][:, None] > 0, reflection["point"], 0.0)
    for k, axis in enumerate("XYZ"):
        out[axis] = point[:, k].reshape(shape).astype(np.float32)
    return out


def trace_through_sphere(scene, surfaces: list[Surface], placement: Placement, pixels: np.ndarray,
                         sphere_radius: float = ROOM_LAYOUT.sphere_radius) -> dict[str, np.ndarray]:
    """Trace probe pixels (n, 2) via the sphere (radius in metres) into the room; see :func:`probe_reflections`."""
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
    impact = np.linalg.norm(to_center - along[:, None] * directions, axis=1) / sphere_radius
    return {
        "sphere": on_sphere.astype(np.float64),
        "hit": on_room.astype(np.float64),
        "distant": (on_sphere & ~second["valid"]).astype(np.float64),
        "triangle": triangle.astype(np.float64),
        "impact": impact,
        "point": second["point"],
    }


def pick_correspondences(
    scene, surfaces: list[Surface], placement: Placement, reflections: dict[str, np.ndarray], rng: np.random.Generator,
    sphere_radius: float = ROOM_LAYOUT.sphere_radius,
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
    traced = trace_through_sphere(scene, surfaces, placement, pixels, sphere_radius)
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


# =============================================================================================
# Truth of the family's variants: conductor probes, the sun, what the views see
# =============================================================================================

#: Incidence angles (degrees, on the sphere: camera ray to surface normal) of the reflectance table.
REFLECTANCE_TABLE_DEGREES = tuple(range(0, 90, 5)) + (87.5, 89.0)
#: Barycentric sample points per triangle for its sunlit fraction (a 4-level subdivision: 16 points).
SUN_SAMPLE_LEVELS = 4
#: Ray origins are lifted off the surface by this much (metres) against self-intersection.
RAY_OFFSET = 1e-4


def conductor_ior(material: str) -> tuple[np.ndarray, np.ndarray]:
    """(eta, k): (3,) float64 per RGB channel, the complex index of refraction eta + i k of a named
    Mitsuba conductor as Mitsuba's RGB variant uses it (its ``conductor`` BSDF's ``eta``/``k``)."""
    mi = raytrace.mitsuba()
    params = mi.traverse(mi.load_dict({"type": "conductor", "material": material}))
    return (np.asarray(params["eta.value"], dtype=np.float64).reshape(3),
            np.asarray(params["k.value"], dtype=np.float64).reshape(3))


def conductor_fresnel(eta: np.ndarray, k: np.ndarray, cos_theta: np.ndarray) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a conductor, exact (complex Fresnel equations).

    eta, k : (3,) float per channel (IOR eta + i k relative to the outside, air = 1)
    cos_theta : (n,) cosine of the incidence angle
    returns (n, 3) float64: R = (|r_s|^2 + |r_p|^2) / 2 with
    r_s = (cos θ − w) / (cos θ + w), r_p = (n^2 cos θ − w) / (n^2 cos θ + w), w = sqrt(n^2 − sin^2 θ),
    n = eta + i k (the principal square root, Im w ≥ 0)
    """
    n = (np.asarray(eta, dtype=np.float64) + 1j * np.asarray(k, dtype=np.float64))[None, :]
    cos_i = np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0)[:, None]
    w = np.sqrt(n * n - (1.0 - cos_i * cos_i))
    r_s = (cos_i - w) / (cos_i + w)
    r_p = (n * n * cos_i - w) / (n * n * cos_i + w)
    return 0.5 * (np.abs(r_s) ** 2 + np.abs(r_p) ** 2)


def probe_reflectance_model(condition: Condition, layout: Layout) -> dict:
    """The true reflectance of a condition's probe sphere: a named conductor or the ideal mirror,
    with a table of the per-channel reflectance against the incidence angle."""
    angles = np.asarray(REFLECTANCE_TABLE_DEGREES, dtype=np.float64)
    if condition.probe_material is None:
        return {"type": "mirror", "reflectance": [layout.sphere_reflectance] * 3,
                "table": {"incidence_degrees": angles.tolist(),
                          "reflectance": [[layout.sphere_reflectance] * 3 for _ in angles]}}
    eta, k = conductor_ior(condition.probe_material)
    table = conductor_fresnel(eta, k, np.cos(np.radians(angles)))
    return {
        "type": "conductor", "material": condition.probe_material, "eta": eta.tolist(), "k": k.tolist(),
        "formula": "unpolarised Fresnel of a conductor, n = eta + i k per RGB channel: R = (|r_s|^2 + |r_p|^2) / 2, "
                   "r_s = (cos t - w) / (cos t + w), r_p = (n^2 cos t - w) / (n^2 cos t + w), w = sqrt(n^2 - sin^2 t); "
                   "t = incidence angle on the sphere (camera ray to normal)",
        "table": {"incidence_degrees": angles.tolist(), "reflectance": table.tolist()},
    }


def _subdivision_barycentrics(levels: int) -> np.ndarray:
    """(levels^2, 3) barycentrics of the centroids of a triangle split into levels^2 equal triangles."""
    points = []
    for i in range(levels):
        for j in range(levels - i):
            points.append(((i + 1 / 3) / levels, (j + 1 / 3) / levels))
            if i + j < levels - 1:
                points.append(((i + 2 / 3) / levels, (j + 2 / 3) / levels))
    ab = np.asarray(points)
    return np.column_stack([1.0 - ab.sum(axis=1), ab])


def sun_truth(geometry_scene, surfaces: list[Surface], condition: Condition, placement: Placement, layout: Layout,
              hdri_dir: Path) -> dict | None:
    """Which triangles the condition's sun (its HDRI's brightest texel) lights directly, and whether
    the probe sphere sees it, by ray casting in the geometry-only Mitsuba scene.

    A triangle's ``sunlit_fraction`` is the share of its :data:`SUN_SAMPLE_LEVELS`^2 sample points
    that face the sun and whose ray towards it leaves the room unblocked. The probe sees the sun
    if the ray from its centre, or from a point one radius beside it across the sun direction,
    leaves unblocked. None for a condition without an HDRI.
    """
    sun = condition_sun_direction(condition, hdri_dir)
    if sun is None:
        return None
    offsets = triangle_offsets(surfaces)
    barycentric = _subdivision_barycentrics(SUN_SAMPLE_LEVELS)
    ids, fractions = [], []
    for surface in surfaces:
        corners = surface.vertices[surface.triangles]  # (m, 3, 3)
        points = np.einsum("sk,mkd->msd", barycentric, corners).reshape(-1, 3)
        normals = np.repeat(surface.normals, len(barycentric), axis=0)
        facing = normals @ sun > 0.0
        hits = raytrace.cast_rays(geometry_scene, points + RAY_OFFSET * normals, np.broadcast_to(sun, points.shape))
        lit = (facing & ~hits["valid"]).reshape(len(surface.triangles), len(barycentric)).mean(axis=1)
        for index in np.flatnonzero(lit > 0):
            ids.append(offsets[surface.name] + int(index))
            fractions.append(float(lit[index]))
    role_of = {}
    for surface in surfaces:
        role_of.update({offsets[surface.name] + i: surface.role for i in range(len(surface.triangles))})
    across = np.linalg.svd(sun[None])[2][1:]  # (2, 3) unit vectors perpendicular to the sun
    origins = placement.sphere_center + layout.sphere_radius * np.concatenate([[[0.0, 0.0, 0.0]], across, -across])
    probe_hits = raytrace.cast_rays(geometry_scene, origins, np.broadcast_to(sun, origins.shape))
    from usdrelight.io.exr import exr_size

    return {
        "hdri_pixel": list(hdri_sun_pixel(Path(hdri_dir) / condition.hdri)),
        "hdri_size": list(exr_size(Path(hdri_dir) / condition.hdri)),
        "direction": sun.tolist(),
        "elevation_degrees": float(np.degrees(np.arcsin(np.clip(sun[1], -1.0, 1.0)))),
        "sunlit_triangles": ids,
        "sunlit_fraction": fractions,
        "sunlit_estimated_triangles": [i for i in ids if role_of[i] == "estimate"],
        "probe_center_sees_sun": bool(not probe_hits["valid"][0]),
        "probe_sees_sun": bool(not probe_hits["valid"].all()),
        "rule": "sun = world direction towards the HDRI's brightest texel (Rec. 709 luminance) under the envmap's "
                "rotation; a triangle is sunlit where its sample points face the sun and their ray towards it "
                "leaves the room unblocked (fraction of 16 points); the probe sees the sun if the ray from its "
                "centre or from a point one radius beside it across the sun leaves unblocked",
    }


def cluster_pixel_counts(surfaces: list[Surface], triangle_images: list[np.ndarray]) -> dict[str, int]:
    """{cluster: number of pixels whose triangle id (in any of the (H, W) images) belongs to it}."""
    offsets = triangle_offsets(surfaces)
    total = sum(len(s.triangles) for s in surfaces)
    counts = np.zeros(total + 1, dtype=np.int64)
    for image in triangle_images:
        ids = image.astype(np.int64).ravel()
        counts += np.bincount(np.where(ids >= 0, ids, total), minlength=total + 1)
    result: dict[str, int] = {}
    for surface in surfaces:
        start = offsets[surface.name]
        result[surface.cluster] = result.get(surface.cluster, 0) + int(counts[start:start + len(surface.triangles)].sum())
    return result


def _materials_json(surfaces: list[Surface]) -> dict:
    """Per cluster its truth; a cluster of several meshes (the lamps) lists them all."""
    materials: dict[str, dict] = {}
    for surface in surfaces:
        if surface.cluster in materials:
            materials[surface.cluster]["meshes"].append(surface.name)
        else:
            materials[surface.cluster] = _material_json(surface)
    return materials


def truth_document(
    surfaces: list[Surface], placements: dict[str, Placement], hdri_dir: Path, quality: Quality, seed: int,
    correspondence_counts: dict[str, int], layout: Layout | None = None, extras: dict | None = None,
    *, frame: StageFrame = DEFAULT_FRAME, view_images: dict[str, dict] | None = None,
) -> dict:
    """Everything the pipeline estimates, as JSON-ready data (see the module docstring).

    layout : default :data:`ROOM_LAYOUT` (the committed sample: its document is left exactly as it
        was); other layouts add the fields of the family (``variant``, ``layout``, per probe
        ``reflectance_model``, per condition ``sun``, per material ``view_pixel_count``, ...)
    extras : for other layouts: ``view_triangles`` {condition: (H, W)}, ``probe_triangles``
        {condition: (H, W)}, ``sun`` {condition: :func:`sun_truth` or None}
    frame : the stage's units and up axis. Every position, direction and pose here stays in
        metres in the generator's Y-up frame; ``stage_frame`` (:meth:`StageFrame.to_json`: its
        ``units`` = the stage's metersPerUnit, ``scale``, ``rotation``) maps them into the stage.
        It is written unless the layout is the committed room in the default frame.
    view_images : {condition: what room._write_ldr_view returned} for 8-bit input views: the
        view's ``image`` is that photograph, ``hdr_image`` its HDR render, ``ldr`` the encoding
        (format, exposure in stops, colour space, clipped share)
    """
    view_images = view_images or {}
    layout = layout or ROOM_LAYOUT
    offsets = triangle_offsets(surfaces)
    lights = [s for s in surfaces if s.is_light]
    probes, views, conditions = {}, {}, {}
    for condition in layout.conditions:
        placement = placements[condition.name]
        ellipse = sphere_outline_ellipse(
            placement.probe_intrinsics, placement.probe_pose.rotation, placement.probe_pose.center,
            placement.sphere_center, layout.sphere_radius,
        )
        model = probe_reflectance_model(condition, layout)
        probes[condition.name] = {
            "prim": f"/Room/Capture/Probes/{condition.name}",
            "usage": condition.usage,
            "image": f"images/{condition.name}_probe.exr",
            "reflections": f"truth/{condition.name}_probe_reflections.exr",
            "sphere_center": placement.sphere_center.tolist(),
            "sphere_radius": layout.sphere_radius,
            "reflectance": list(model["table"]["reflectance"][0]),
            "nearest_surface_distance": nearest_surface_distance(placement.sphere_center, layout),
            "camera": _pose_json(placement.probe_pose),
            "intrinsics": _intrinsics_json(placement.probe_intrinsics),
            "camera_distance": float(np.linalg.norm(placement.probe_pose.center - placement.sphere_center)),
            "outline_ellipse": {"center": list(ellipse.center), "axes": list(ellipse.axes), "angle": ellipse.angle,
                                "convention": "axes = (semi-major, semi-minor) px; angle of the major axis from +x towards +y (image down), radians"},
            "correspondence_count": correspondence_counts[condition.name],
            **placement.notes,
        }
        if not layout.is_room:
            probes[condition.name]["reflectance_model"] = model
            probes[condition.name]["reflectance_authored"] = condition.probe_material is None
            probes[condition.name]["outline_radius_px"] = float(math.sqrt(ellipse.axes[0] * ellipse.axes[1]))
        views[condition.name] = {
            "prim": f"/Room/Capture/Views/{condition.name}",
            "image": view_images.get(condition.name, {}).get("image", f"images/{condition.name}_view.exr"),
            "albedo": f"truth/{condition.name}_view_albedo.exr",
            "triangle": f"truth/{condition.name}_view_triangle.exr",
            "camera": _pose_json(placement.view_pose),
            "intrinsics": _intrinsics_json(placement.view_intrinsics),
        }
        if condition.name in view_images:
            ldr = view_images[condition.name]
            views[condition.name]["hdr_image"] = ldr["hdr_image"]
            views[condition.name]["ldr"] = {
                "format": ldr["format"], "color_space": ldr["color_space"], "exposure": ldr["exposure"],
                "clipped_fraction": ldr["clipped_fraction"],
                "encoding": "code = round(255 * srgb_oetf(min(1, hdr * 2^exposure))) (IEC 61966-2-1); "
                            "radiance = decoded linear * 2^-exposure where no channel clipped",
            }
        condition_lights = []
        if condition.hdri is not None:
            condition_lights.append(
                {"type": "envmap", "seen_through": "window", "hdri": condition.hdri,
                 "hdri_sha256": _sha256(hdri_dir / condition.hdri), "scale": condition.hdri_scale,
                 "rotation_y_degrees": condition.hdri_rotation_y,
                 "to_world": _envmap_to_world(condition.hdri_rotation_y).tolist(),
                 "convention": ENVMAP_CONVENTION})
        radiances = condition.lamp_radiances(len(lights))
        for light in lights:
            radiance = radiances[light.lamp_index]
            condition_lights.append(
                {"type": "area", "mesh": light.name, "radiance": list(radiance),
                 "on": bool(any(radiance)),
                 "vertices": light.vertices.tolist(), "triangles": light.triangles.tolist(),
                 "normal": [0.0, -1.0, 0.0], "one_sided": True})
        conditions[condition.name] = {"usage": condition.usage, "lights": condition_lights}
        if not layout.is_room:
            conditions[condition.name]["sun"] = extras["sun"][condition.name]
            conditions[condition.name]["distant_radiance"] = condition.hdri is not None and layout.window_x is not None
    window = None
    if layout.window_x is not None:
        window = {"wall": "WallFront", "x": list(layout.window_x), "y": list(layout.window_y),
                  "z": float(layout.room_max[2])}
    document = {
        "format_version": TRUTH_FORMAT_VERSION,
        "generator": "usdrelight.samplegen.room",
        "seed": int(seed),
        "units": "metres, Y up; pixels: origin top-left, y down, centres at +0.5; cameras: USD (look -Z, +Y up)",
        "quality": {"view_size": list(quality.view_size), "probe_size": quality.probe_size,
                    "view_spp": quality.view_spp, "probe_spp": quality.probe_spp, "max_depth": MAX_DEPTH},
        "room": {"min": layout.room_min.tolist(), "max": layout.room_max.tolist(),
                 "window": window,
                 "box": {"min": layout.box_min.tolist(), "max": layout.box_max.tolist()}},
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
        "materials": _materials_json(surfaces),
        "conditions": conditions,
        "probes": probes,
        "views": views,
    }
    if not layout.is_room:
        _add_family_fields(document, surfaces, layout, extras)
    if not (layout.is_room and frame.is_default):
        document["stage_frame"] = frame.to_json()
    if not frame.is_default:
        document["units"] = (f"metres, Y up (truth; the stage has metersPerUnit = {frame.meters_per_unit:g}, "
                             f"upAxis = {frame.up_axis}: see stage_frame); " + document["units"].split("; ", 1)[1])
    return document


def _add_family_fields(document: dict, surfaces: list[Surface], layout: Layout, extras: dict) -> None:
    """The fields only the family's variants carry (see :func:`truth_document`)."""
    document["variant"] = layout.name
    document["room"]["lamps"] = [{"x": list(l.x), "z": list(l.z), "y": l.y} for l in layout.lamps]  # noqa: E741
    document["layout"] = {
        "locked_off": layout.locked_off,
        "window": layout.window_x is not None,
        "environment": any(c.hdri is not None for c in layout.conditions) and layout.window_x is not None,
        "lamp_count": len(layout.lamps),
    }
    from usdrelight.stages.materials import PARAMETERS as MATERIALS_PARAMETERS

    # only the input views estimate (a relighting condition's view is the comparison photo I_r), and
    # a surface they show in fewer pixels than the materials stage's min_pixels cannot be estimated
    # (its documented rule for "unobserved"), however many the relighting view shows
    estimating = [name for name, condition in document["conditions"].items() if condition["usage"] == "estimate"]
    view_pixels = cluster_pixel_counts(surfaces, [image for name, image in extras["view_triangles"].items()
                                                  if name in estimating])
    probe_pixels = cluster_pixel_counts(surfaces, list(extras["probe_triangles"].values()))
    observable = int(MATERIALS_PARAMETERS["min_pixels"].default)
    unobserved = []
    for cluster, entry in document["materials"].items():
        entry["view_pixel_count"] = view_pixels[cluster]
        entry["probe_pixel_count"] = probe_pixels[cluster]
        entry["seen_by_views"] = view_pixels[cluster] > 0
        if entry["role"] == "estimate":
            entry["expected_status"] = "estimated" if view_pixels[cluster] >= observable else "unobserved"
            if view_pixels[cluster] < observable:
                unobserved.append(cluster)
    document["unobserved_clusters"] = unobserved
    sunlit_estimate = {name: c["sun"]["sunlit_estimated_triangles"] for name, c in document["conditions"].items()
                       if c.get("sun")}
    document["sun_patch_conditions"] = [name for name, ids in sunlit_estimate.items() if ids]
    document["uncaptured_sun_conditions"] = [
        name for name in document["sun_patch_conditions"] if not document["conditions"][name]["sun"]["probe_sees_sun"]]
