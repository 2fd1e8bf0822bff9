"""The ``calibrate`` stage: pose of every mirror sphere and of the camera that photographed it.

Paper section 4.1 (camera distance from the sphere's outline) and 4.2 (registration from >= 6
scene-point <-> probe-pixel correspondences), then past it: the outline optional (without one, the
cone of tangent rays is fitted to the correspondences; off-axis spheres are ellipses), RANSAC
against mis-clicked points, and a robust nonlinear refinement through the exact finite-distance
mirror model (usdrelight/calibration/probe_pose.py).

Authors, in ``calibration.usda`` only:
 * on each ``RelightLightProbe``: its transform (origin = sphere centre S, axes = the probe
   camera's axes), the fitted outline (``relight:sphereCenterPixel``, ``relight:sphereRadiusPixels``
   and the ellipse) when it was not authored, ``relight:calibration:*`` (camera distance, per-point
   residuals, RMS, inlier mask, 1-sigma uncertainty of S, method);
 * on the prim that ``relight:camera`` targets: its world transform.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, UsdGeom, Vt

from usdrelight.errors import CalibrationError
from usdrelight.io import color, draw, ldr, preview
from usdrelight.io.image_reader import read_image
from usdrelight.calibration import sphere_outline as outline_math
from usdrelight.calibration import probe_pose
from usdrelight.stages.context import StageContext, StageReport
from usdrelight.stages.parameters import Parameter, defaults
from usdrelight.usd import tokens
from usdrelight.usd.capture import ProbeData

NAME = "calibrate"
LAYER = "calibration.usda"
REQUIRES = ()
PARAMETERS = {
    "seed": Parameter(0, "RANSAC seed (runs are deterministic)"),
    "ransac_threshold_px": Parameter(5.0, "inlier threshold on the exact reprojection error (px)"),
    "refine_distance": Parameter(True, "refine the camera distance D together with the pose"),
    "refine_axis": Parameter(True, "refine the direction of the sphere (its pixel centre) too"),
    "preview": Parameter(False, "write a PNG per probe (outline, clicked points, reprojections)"),
}
DEFAULTS = defaults(PARAMETERS)


def run(context: StageContext) -> StageReport:
    report = StageReport()
    for index, probe in enumerate(context.track(context.capture.probes, "probes", label=lambda p: p.path)):
        image = read_image(probe.image, probe.color_space)
        try:
            result, outline, found = _calibrate(probe, image, context.parameters)
        except CalibrationError as error:
            if error.where:
                raise
            raise CalibrationError(str(error), where=probe.path) from error
        _check_all_visible(probe, result)
        _author_probe(context, probe, result, outline if found else None)
        _author_camera(context, probe, result)
        report.lines.append(_summary(probe, result))
        report.figures[probe.path] = {
            "sphere_center": result.sphere_center.tolist(), "camera_center": result.camera_center.tolist(),
            "camera_distance": float(result.camera_distance), "rms_px": float(result.rms_px),
            "inliers": result.inliers.tolist(), "sphere_center_std": result.sphere_center_std.tolist(),
            "linear_sphere_center": np.asarray(result.linear_sphere_center).tolist(), "method": result.method,
            "outline": {"center": np.asarray(outline.center).tolist(), "semi_axes": np.asarray(outline.semi_axes).tolist(),
                        "angle": float(outline.angle)},
        }
        if context.parameters["preview"]:
            report.previews.append(_write_preview(context, probe, image.rgb, outline, result))
    report.headline = (f"{len(context.capture.probes)} probe(s) calibrated, reprojection rms <= "
                       f"{max((report.figures[p.path]['rms_px'] for p in context.capture.probes), default=0.0):.3f} px")
    return report


def _summary(probe: ProbeData, result) -> str:
    outliers = np.flatnonzero(~result.inliers)
    return (f"{probe.path}: S = {_fmt(result.sphere_center)}, D = {result.camera_distance:.4g}, "
            f"rms {result.rms_px:.3f} px, inliers {int(result.inliers.sum())}/{result.inliers.size}"
            + (f" (outliers: {', '.join(map(str, outliers))})" if outliers.size else "")
            + f", sigma(S) = {_fmt(result.sphere_center_std)} [{result.method}]")


# ------------------------------------------------------------------------------------------------
# the outline (section 4.1) and the pose (section 4.2)
# ------------------------------------------------------------------------------------------------

def _calibrate(probe: ProbeData, image, parameters):
    """(ProbeCalibration, the outline used, True when the outline was found here, not authored).

    Authored outline (``relight:sphereCenterPixel`` + ``relight:sphereRadiusPixels``): it fixes the
    cone of tangent rays (D and the sphere's direction, section 4.1), refined with a prior.

    Not authored: the cone is fitted to the correspondences directly
    (probe_pose.estimate_cone_from_correspondences, then a free LM), and the outline is the
    projection of the fitted sphere. Why not from the photo's rim: a mirror sphere's rim is only a
    small brightness step (its reflectance) against what it reflects at grazing angles, and no
    image-based detector was sub-pixel on path-traced probes (docs/notes/rim-detector/
    says why). The photo is still checked for a sphere at the fitted place (_check_sphere_in_photo).
    """
    common = dict(seed=int(parameters["seed"]), ransac_threshold_px=float(parameters["ransac_threshold_px"]),
                  refine_distance=bool(parameters["refine_distance"]), refine_axis=bool(parameters["refine_axis"]))
    arguments = (probe.scene_points, probe.image_points, probe.intrinsics, probe.sphere_radius)
    if probe.sphere_center_pixel is not None and probe.sphere_radius_pixels is not None:
        center, radius = probe.sphere_center_pixel, probe.sphere_radius_pixels
        result = probe_pose.calibrate_probe(*arguments, outline=(center, radius), **common)
        return result, outline_math.SphereOutline.circle(center, radius), False
    result = probe_pose.calibrate_probe(*arguments, outline=None, **common)
    outline = _predicted_outline(probe, result)
    _check_sphere_in_photo(probe, image, outline)
    return result, outline, True


#: A photo whose luminance varies by less than this (coefficient of variation) inside the fitted
#: outline shows no mirror sphere there (a blank, black or saturated frame).
MIN_SPHERE_CONTRAST = 1e-3


def _check_sphere_in_photo(probe: ProbeData, image, outline) -> None:
    width, height = probe.image_size
    center, radius = np.asarray(outline.center), float(np.sqrt(np.prod(outline.semi_axes)))
    ys, xs = np.mgrid[0:height, 0:width]
    disc = ((xs + 0.5 - center[0]) ** 2 + (ys + 0.5 - center[1]) ** 2 <= radius**2) & image.valid
    where = f"(fitted outline centre {_fmt(center)} px, radius {radius:.1f} px)"
    fix = (f"check the photo and the correspondences, or author {tokens.SPHERE_CENTER_PIXEL} and "
           f"{tokens.SPHERE_RADIUS_PIXELS} (pixels)")
    if not (0 <= center[0] <= width and 0 <= center[1] <= height) or disc.sum() < 0.25 * np.pi * radius**2:
        raise CalibrationError(f"the mirror sphere the correspondences describe is not inside {probe.image.name} {where}",
                               where=probe.path, fix=fix)
    luminance = image.rgb[disc] @ color.REC709_LUMINANCE.astype(np.float32)
    variation = float(np.std(luminance) / max(float(np.mean(np.abs(luminance))), 1e-12))
    if variation < MIN_SPHERE_CONTRAST:
        raise CalibrationError(f"no mirror sphere in {probe.image.name} where the correspondences place it {where}: "
                               f"the photo is uniform there", where=probe.path, fix=fix)


def _predicted_outline(probe: ProbeData, result) -> "outline_math.SphereOutline":
    sphere_camera = (result.sphere_center - result.camera_center) @ result.camera_rotation
    center, semi_axes, angle = outline_math.project_sphere_outline(sphere_camera, probe.sphere_radius, probe.intrinsics)
    return outline_math.SphereOutline(np.asarray(center), np.asarray(semi_axes), float(angle), np.zeros((0, 2)), 0.0, 1.0)


def _check_all_visible(probe: ProbeData, result) -> None:
    """Every scene point must be visible in the sphere from the calibrated camera.

    A point in the blind cone behind the sphere (or inside it) cannot have been clicked in the
    photo: it is a data error (wrong point or wrong units), not a mis-click for RANSAC to absorb.
    """
    from usdrelight.optics.alhazen import scene_points_to_pixels

    _, visible = scene_points_to_pixels(probe.scene_points, probe.intrinsics, result.camera_rotation,
                                        result.camera_center, result.sphere_center, probe.sphere_radius)
    if not visible.all():
        hidden = np.flatnonzero(~visible).tolist()
        raise CalibrationError(
            f"scene points {hidden} of {tokens.SCENE_POINTS} cannot be seen in the sphere from any camera position "
            "consistent with the other correspondences (they lie behind the sphere or inside it)",
            where=probe.path, fix="check those points' coordinates (and the scene's units), or remove them")


def _fmt(vector) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in np.asarray(vector).ravel()) + ")"


# ------------------------------------------------------------------------------------------------
# authoring
# ------------------------------------------------------------------------------------------------

def _world_matrix(rotation: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """USD row-vector 4x4 from a world-from-local rotation (column convention) and an origin."""
    matrix = np.eye(4)
    matrix[:3, :3] = np.asarray(rotation).T
    matrix[3, :3] = origin
    return matrix


def _set_world_transform(prim, world: np.ndarray) -> None:
    """Author ``xformOp:transform`` so that the prim's world transform is ``world`` (parents honoured)."""
    xformable = UsdGeom.Xformable(prim)
    parent_world = np.array(UsdGeom.Xformable(prim.GetParent()).ComputeLocalToWorldTransform(0.0)
                            if prim.GetParent().IsA(UsdGeom.Xformable) else Gf.Matrix4d(1.0))
    local = world @ np.linalg.inv(parent_world)
    xformable.ClearXformOpOrder()
    xformable.AddTransformOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Matrix4d(local.tolist()))


def _create(prim, name: str, type_name, value) -> None:
    prim.CreateAttribute(name, type_name, custom=False).Set(value)


def _author_probe(context: StageContext, probe: ProbeData, result, detected_outline) -> None:
    prim = context.stage.GetPrimAtPath(probe.path)
    _set_world_transform(prim, _world_matrix(result.camera_rotation, result.sphere_center))
    names = Sdf.ValueTypeNames
    _create(prim, tokens.CAMERA_DISTANCE, names.Double, float(result.camera_distance))
    _create(prim, tokens.SPHERE_CENTER_STDDEV, names.Double3, Gf.Vec3d(*map(float, result.sphere_center_std)))
    _create(prim, tokens.RMS_ERROR, names.Float, float(result.rms_px))
    _create(prim, tokens.RESIDUALS, names.FloatArray, Vt.FloatArray.FromNumpy(np.asarray(result.residuals_px, np.float32)))
    _create(prim, tokens.INLIERS, names.BoolArray, Vt.BoolArray(list(map(bool, result.inliers))))
    _create(prim, tokens.CALIBRATION_METHOD, names.Token, result.method)
    if detected_outline is not None:
        center = np.asarray(detected_outline.center, dtype=np.float64)
        semi_axes = np.asarray(detected_outline.semi_axes, dtype=np.float64)
        _create(prim, tokens.SPHERE_CENTER_PIXEL, names.Float2, Gf.Vec2f(*map(float, center)))
        _create(prim, tokens.SPHERE_RADIUS_PIXELS, names.Float, float(np.sqrt(semi_axes[0] * semi_axes[1])))
        _create(prim, tokens.ELLIPSE_CENTER, names.Float2, Gf.Vec2f(*map(float, center)))
        _create(prim, tokens.ELLIPSE_AXES, names.Float2, Gf.Vec2f(*map(float, semi_axes)))
        _create(prim, tokens.ELLIPSE_ANGLE, names.Float, float(detected_outline.angle))


def _author_camera(context: StageContext, probe: ProbeData, result) -> None:
    prim = context.stage.GetPrimAtPath(probe.camera.path)
    _set_world_transform(prim, _world_matrix(result.camera_rotation, result.camera_center))


# ------------------------------------------------------------------------------------------------
# preview
# ------------------------------------------------------------------------------------------------

def _write_preview(context: StageContext, probe: ProbeData, rgb: np.ndarray, outline, result):
    """The photo with the fitted outline, the clicked points and their reprojections."""
    from usdrelight.optics.alhazen import scene_points_to_pixels

    encoded = preview.display_encode(rgb, exposure=preview.auto_exposure(rgb))
    canvas = np.ascontiguousarray((np.clip(encoded, 0, 1) * 255 + 0.5).astype(np.uint8))
    ring = draw.ellipse_points(outline.center, outline.semi_axes, outline.angle)
    draw.draw_polyline(canvas, ring, draw.COLORS["outline"], closed=True)
    projected, valid = scene_points_to_pixels(probe.scene_points, probe.intrinsics, result.camera_rotation,
                                              result.camera_center, result.sphere_center, probe.sphere_radius)
    for k in range(len(probe.image_points)):  # at most a few dozen points: a loop over markers, not pixels
        color = draw.COLORS["inlier" if result.inliers[k] else "outlier"]
        if valid[k]:
            draw.draw_polyline(canvas, np.stack([probe.image_points[k], projected[k]]), draw.COLORS["link"])
            draw.draw_markers(canvas, projected[k:k + 1], color, shape="x", size=3)
        draw.draw_markers(canvas, probe.image_points[k:k + 1], color, shape="square", size=4)
    write_path, asset_path = context.asset(f"{probe.path.strip('/').replace('/', '_')}_calibration.png")
    ldr.write_png(write_path, canvas)
    _create(context.stage.GetPrimAtPath(probe.path), tokens.CALIBRATION_PREVIEW, Sdf.ValueTypeNames.Asset, asset_path)
    return context.asset_dir / write_path.name
