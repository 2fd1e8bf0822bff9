"""What one input view and its probe measure of the estimated surfaces (paper section 5.1-5.2).

Per estimation patch: the usable pixels of the view (saturated, invalid and black ones left out,
section 7), their mean radiance and its variation, the pixels at which eq. 2's irradiance is
gathered, and the radiance field of the condition (view, then the radiance stage's atlas, then its
distant radiance); and eq. 2's initial estimate from them (:func:`initial_estimate`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Usd

from usdrelight.io.color import REC709_LUMINANCE
from usdrelight.errors import StageOrderError
from usdrelight.radiance.backprojection import ViewImage
from usdrelight.reflectance.patches import Patches
from usdrelight.reflectance.radiance_field import DistantRadiance, RadianceField, irradiance_importance
from usdrelight.scene.raycast import RayCaster
from usdrelight.reflectance.refinement import pixel_noise_variance, radiance_variation
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.io.image_reader import read_image
from usdrelight.optics.camera import pixel_rays_world
from usdrelight.stages.context import StageContext
from usdrelight.usd import radiance_outputs
from usdrelight.usd.capture import InputView, ProbeData, read_calibration


#: A view pixel darker than this fraction of the view's 99th-percentile luminance is "black": at the
#: noise floor of any camera (a 14-bit raw file spans ~1e4 over its noise), no radiance measurement.
BLACK_RELATIVE = 1e-4  # a sensor noise floor, not tuned


@dataclass
class Observation:
    """What one input view and its probe measure of the estimated patches (:func:`observe`).

    Arrays of length P are per estimation patch (reflectance/patches.py); (H, W) are the view's pixels.
    """

    probe: ProbeData  # the condition's probe
    view: InputView  # its input view
    count: np.ndarray  # (P,) usable pixels showing each patch
    mean: np.ndarray  # (P, 3) their mean radiance
    variation: np.ndarray  # (P,) relative std of their luminance
    pattern_variation: np.ndarray  # (P,) the same with the photo's pixel noise removed
    pixel_unit: np.ndarray  # (H, W) int the patch each usable pixel shows (-1: none)
    field: RadianceField  # the condition's radiance: view, then atlas, then distant
    sphere_center: np.ndarray  # (3,) the probe's calibrated sphere centre (world)
    power: np.ndarray  # (T,) mean radiance x area of each triangle (importance sampling)
    usable: np.ndarray  # (H, W) bool pixels that measure radiance
    seen: np.ndarray  # (P,) pixels showing each patch, usable or not
    saturated: np.ndarray  # (P,) of them saturated
    black: np.ndarray  # (P,) of them on a patch that is black on average
    sample_points: np.ndarray  # (P, q, 3) world points of sampled pixels per patch (NaN: none)
    sample_triangles: np.ndarray  # (P, q) their triangles (-1: none)
    extrapolated: np.ndarray | None = None  # (P,) share of eq. 2's irradiance from extrapolated sky
    unexplained: np.ndarray | None = None  # patches whose eq. 2 estimate its light cannot explain


def observe(context: StageContext, scene: SceneMesh, caster: RayCaster, probe: ProbeData, view, photo,
             patches: Patches) -> Observation:
    """Per-patch statistics of one input view (``patches``: the estimation units; arrays of length P,
    ``pixel_unit`` the patch each pixel shows), and the radiance field of its lighting."""
    calibration = read_calibration(context.stage, probe)
    if calibration is None:
        raise StageOrderError("probe is not calibrated", where=probe.path, fix="run the calibrate stage first")
    image, radiance = photo
    width, height = view.image_size
    intrinsics = view.camera.intrinsics(width, height)
    hits = pixel_hits(caster, view)
    # pixels that measure radiance (section 7): the reader masks saturated (8-bit clipped),
    # non-finite and transparent ones; a triangle whose remaining pixels are black on average
    # (below BLACK_RELATIVE of the view's bright end: a lens cap, a wrong exposure setting, a
    # blacked-out region) is masked here -- per triangle, not per pixel: single zero pixels are
    # noise, and dropping them would bias the mean up. Masked pixels are used neither for the
    # estimate, nor for the comparison with the renders, nor as light in eq. 2.
    hit_valid = hits.hit & image.valid.ravel()
    units = patches.count
    unit = np.where(hits.hit, patches.of_triangle[np.where(hits.hit, hits.triangle, 0)], -1)  # patch per pixel
    seen = np.bincount(unit[hits.hit], minlength=units)
    saturated = seen - np.bincount(unit[hit_valid], minlength=units)
    black_unit = black_triangles(radiance.reshape(-1, 3)[hit_valid], unit[hit_valid], units, radiance[image.valid])
    dark = np.where(black_unit, seen - saturated, 0)
    valid = hit_valid & ~black_unit[np.maximum(unit, 0)]
    usable = valid.reshape(image.valid.shape) | (image.valid & ~hits.hit.reshape(image.valid.shape))
    triangle = unit[valid]
    values = radiance.reshape(-1, 3)[valid].astype(np.float64)
    total = np.stack([np.bincount(triangle, values[:, c], units) for c in range(3)], axis=1)
    count, variation = radiance_variation(triangle, values @ REC709_LUMINANCE, units)
    # the same statistic with the photo's pixel noise removed (as the refinement measures it): what
    # labels a patch patterned
    label = np.where(valid, unit, -1).reshape(image.valid.shape)
    luminance = radiance.reshape(-1, 3).astype(np.float64) @ REC709_LUMINANCE
    noise = pixel_noise_variance(luminance.reshape(label.shape), label).ravel()
    _, pattern_variation = radiance_variation(triangle, luminance[valid], units, noise[valid])
    mean = total / np.maximum(count, 1)[:, None]
    sample_pixels = _sample_pixels(triangle, np.flatnonzero(valid), units, int(context.parameters["seed"]))
    measured, distant = radiance_outputs_of(context, probe)
    atlas = measured.atlas
    field = RadianceField(scene, caster, ViewImage(radiance, usable, intrinsics, view.camera.camera_rotation,
                                                   view.camera.camera_center),
                          atlas, distant)
    # power of each triangle (mean radiance x area) for importance sampling: the view's mean where
    # it sees the triangle, else the probe's back-projected mean (the proxies' per-face primvar; a
    # refined triangle takes its parent's), else the atlas's fill for a triangle nothing saw
    radiance_mean = np.where((count >= 1)[patches.of_triangle, None], patches.expand(mean),
                             measured.triangle_filled)
    power = np.nan_to_num(radiance_mean @ REC709_LUMINANCE) * scene.areas
    return Observation(
        probe=probe, view=view, count=count, mean=mean, variation=variation, pattern_variation=pattern_variation,
        pixel_unit=label, field=field, sphere_center=calibration.sphere_center, power=np.maximum(power, 0.0),
        usable=usable, seen=seen, saturated=saturated, black=dark,
        sample_points=np.where(sample_pixels[..., None] >= 0, hits.points[np.maximum(sample_pixels, 0)], np.nan),
        sample_triangles=np.where(sample_pixels >= 0, hits.triangle[np.maximum(sample_pixels, 0)], -1))


def read_photo(view):
    """(image, radiance (h, w, 3) float32: the photograph with its exposure undone)."""
    image = read_image(view.image, view.color_space)
    return image, image.rgb * np.float32(2.0 ** -view.exposure)


def pixel_hits(caster: RayCaster, view):
    """The scene point seen through each pixel centre of the view's photograph (RayHits, row-major)."""
    width, height = view.image_size
    intrinsics = view.camera.intrinsics(width, height)
    ys, xs = np.mgrid[0:height, 0:width]
    pixels = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1)
    origins, directions = pixel_rays_world(pixels, intrinsics, view.camera.camera_rotation, view.camera.camera_center)
    return caster.intersect(origins, directions)


def back_facing_pixels(scene: SceneMesh, caster: RayCaster, view) -> tuple[np.ndarray, np.ndarray]:
    """Per mesh of ``scene``: the view's pixels that show it (M,) and those of them whose centre ray
    (:func:`pixel_hits`) meets a triangle from behind its winding's normal (M,) -- a camera cannot
    see a surface's back, so a mesh mostly seen that way has its winding (or its ``orientation``)
    reversed."""
    hits = pixel_hits(caster, view)
    triangle = hits.triangle[hits.hit]
    towards_camera = view.camera.camera_center - hits.points[hits.hit]
    back = np.einsum("ij,ij->i", towards_camera, scene.face_normals[triangle]) < 0.0
    mesh = scene.mesh_of_triangle[triangle]
    count = len(scene.mesh_paths)
    return np.bincount(mesh, minlength=count), np.bincount(mesh[back], minlength=count)


#: Pixels per unit (triangle or patch) at whose surface points eq. 2's irradiance is gathered
#: (:func:`initial_estimate`), the hemisphere samples shared among them.
IRRADIANCE_POINTS = 4  # not tuned (same sample budget, spread); checked on 1 capture only, not across the family


def _sample_pixels(unit: np.ndarray, pixel: np.ndarray, units: int, seed: int) -> np.ndarray:
    """(units, IRRADIANCE_POINTS) pixel indices: per unit, that many of its usable pixels drawn at
    random without repetition (seeded), repeated cyclically where it has fewer; -1 without any.

    unit : (n,) the unit each usable pixel shows; pixel : (n,) those pixels' flat indices"""
    rng = np.random.default_rng([seed, 23])
    order = rng.permutation(len(unit))
    order = order[np.argsort(unit[order], kind="stable")]  # per unit, its pixels in random order
    counts = np.bincount(unit, minlength=units)
    chosen = np.full((units, IRRADIANCE_POINTS), -1, dtype=np.int64)
    seen = counts > 0
    starts = (np.cumsum(counts) - counts)[seen]
    slot = np.arange(IRRADIANCE_POINTS)[None, :] % counts[seen][:, None]  # cyclic where fewer pixels
    chosen[seen] = pixel[order][starts[:, None] + slot]
    return chosen


def black_triangles(values: np.ndarray, triangle: np.ndarray, triangle_count: int,
                    view_values: np.ndarray) -> np.ndarray:
    """(T,) bool: triangles whose mean luminance over their (valid) pixels ``values`` (n, 3) is at
    most BLACK_RELATIVE of the 99th percentile of the view's valid pixels ``view_values`` (m, 3) --
    in an all-black view, every triangle it sees."""
    view_luminance = view_values @ REC709_LUMINANCE.astype(view_values.dtype)
    bright = max(float(np.percentile(view_luminance, 99)), 0.0) if view_luminance.size else 0.0
    count = np.bincount(triangle, minlength=triangle_count)
    mean = np.bincount(triangle, values @ REC709_LUMINANCE, triangle_count) / np.maximum(count, 1)
    return (count > 0) & (mean <= BLACK_RELATIVE * bright)


def unusable_observations(observations: list[Observation], clusters: dict, assignment: np.ndarray,
                          min_pixels: int, covered: np.ndarray | None = None) -> list[dict]:
    """Per (view, cluster): the estimated triangles the view shows with at least ``min_pixels``
    pixels, but with fewer than ``min_pixels`` usable ones, mostly because the others are
    saturated, invalid or black: the view cannot estimate them. ``elsewhere``: how many of them
    have an estimate all the same (``covered`` (T,) bool; default: another view estimates them,
    ``assignment >= 0``), ``from_source_triangle``: how many of those only through the rest of
    their source triangle (refined triangles)."""
    covered = assignment >= 0 if covered is None else covered
    found = []
    for observation in observations:
        seen, usable = observation.seen, observation.count
        unusable = observation.saturated + observation.black
        for name, triangles in clusters.items():
            lost = triangles[(seen[triangles] >= min_pixels) & (usable[triangles] < min_pixels)
                             & (unusable[triangles] >= 0.5 * seen[triangles])]
            if not lost.size:
                continue
            found.append({"view": observation.view.path, "image": str(observation.view.image), "cluster": name,
                          "triangles": int(lost.size), "elsewhere": int(np.sum(covered[lost])),
                          "from_source_triangle": int(np.sum(covered[lost] & (assignment[lost] < 0))),
                          "saturated_pixels": int(observation.saturated[lost].sum()),
                          "black_pixels": int(observation.black[lost].sum())})
    return found


def radiance_outputs_of(context: StageContext, probe: ProbeData) -> tuple[radiance_outputs.RadianceAtlas, DistantRadiance]:
    """The probe's atlas on the (refined) triangles of the composed stage and its seen distant
    radiance (usd/radiance_outputs.py), read on a separate stage over the same layers: the
    variant selection the reader makes in its session layer is not seen by ``context.stage``."""
    reader = Usd.Stage.Open(context.stage.GetRootLayer())
    return (radiance_outputs.radiance_atlas(reader, probe.path),
            radiance_outputs.seen_distant_radiance(reader, probe.path))


def initial_estimate(context: StageContext, scene: SceneMesh, observation: Observation, triangles: np.ndarray,
                      patches: Patches) -> np.ndarray:
    """(n, 3) albedo π L_r / E per patch (eq. 2) from one view, NaN where less than half the
    hemisphere's light is known. ``triangles``: the patches (of ``patches``); L_r is the mean over
    a patch's usable pixels and E the mean irradiance at the surface points of
    :data:`IRRADIANCE_POINTS` of those very pixels (the hemisphere samples shared among them): with
    L = ρ E / π at every point, ρ = π ΣL / ΣE over what the view shows -- not E at the centroid,
    which a large triangle seen in part, or lit unevenly by a near lamp, does not represent.

    Computed whatever ``initial_albedo`` says: the estimate decides which views explain a triangle
    (:func:`usdrelight.reflectance.coherence.explained_estimates`), and its extrapolated-sky share (stored in
    ``observation.extrapolated``) sets the coherence weights (coherence.distance_weights); a constant start
    replaces the values only afterwards.
    """
    surface = observation.sample_triangles[triangles].ravel()  # (n · q,) the sampled pixels' triangles
    normals = scene.face_normals[surface].copy()
    towards_view = observation.view.camera.camera_center - observation.sample_points[triangles].reshape(-1, 3)
    normals[np.einsum("ij,ij->i", normals, towards_view) < 0] *= -1.0  # the side the camera sees
    offset = 1e-4 * max(scene.scale, 1.0)
    points = observation.sample_points[triangles].reshape(-1, 3) + offset * normals
    per_point = max(1, int(context.parameters["hemisphere_samples"]) // IRRADIANCE_POINTS)
    incoming, known, extrapolated = irradiance_importance(observation.field, points, normals, observation.power,
                                                          samples=per_point, seed=int(context.parameters["seed"]))
    point_luminance = (incoming @ REC709_LUMINANCE).reshape(len(triangles), IRRADIANCE_POINTS)
    incoming = incoming.reshape(len(triangles), IRRADIANCE_POINTS, 3).mean(axis=1)
    known = known.reshape(len(triangles), IRRADIANCE_POINTS).mean(axis=1)
    # the guessed share of the summed irradiance: Σ x_i E_i / Σ E_i over the points
    guessed = extrapolated.reshape(len(triangles), IRRADIANCE_POINTS) * point_luminance
    with np.errstate(invalid="ignore", divide="ignore"):
        extrapolated = np.nan_to_num(guessed.sum(axis=1) / point_luminance.sum(axis=1))
    if observation.extrapolated is None:
        observation.extrapolated = np.zeros(patches.count)
    observation.extrapolated[triangles] = extrapolated
    # Lambertian: L_r = (ρ / π) E. The paper's eq. 2 gives the BRDF value ρ_d = L_r / E; the
    # albedo (UsdPreviewSurface diffuseColor, Mitsuba's diffuse reflectance) is π times that.
    with np.errstate(invalid="ignore", divide="ignore"):
        estimate = np.pi * observation.mean[triangles] / incoming
    estimate[known < 0.5] = np.nan  # less than half the hemisphere known: no estimate
    return estimate
