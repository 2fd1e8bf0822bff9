"""UsdGeomCamera -> Mitsuba ``perspective`` sensor: ``to_world = T(C) · [R · diag(-1, 1, -1)]``,
``fov_axis = "x"`` from ``horizontalAperture`` and ``focalLength`` (square pixels, pinhole).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from pxr import Usd, UsdGeom

from usdrelight.errors import InputError
from usdrelight.usd.capture import world_pose
from usdrelight.render.conversion import SceneBuild, convert, mitsuba_transform

logger = logging.getLogger(__name__)


@convert.register
def _(camera: UsdGeom.Camera, build: SceneBuild) -> None:
    return  # the sensor is made by build_scene for the chosen camera only


#: USD camera frame (looks -Z, +X right) -> Mitsuba's (looks +Z, +X left).
USD_TO_MITSUBA_CAMERA = np.diag([-1.0, 1.0, -1.0])


def camera_prim(stage: Usd.Stage, camera) -> Usd.Prim:
    """The UsdGeomCamera prim (or path) ``camera``; InputError when it is none or has no intrinsics."""
    if isinstance(camera, Usd.Prim):
        prim = camera
    else:
        prim = stage.GetPrimAtPath(str(camera)) if str(camera).startswith("/") else Usd.Prim()
    where = str(prim.GetPath()) if prim else str(camera)
    if not prim:
        raise InputError(f"no prim at {camera}", where=where, fix="pass the path of a UsdGeomCamera prim")
    if not prim.IsA(UsdGeom.Camera):
        raise InputError(f"{where} is a {prim.GetTypeName() or 'typeless prim'}, not a UsdGeomCamera", where=where,
                         fix="pass the path of a UsdGeomCamera prim")
    schema = UsdGeom.Camera(prim)
    if not schema.GetFocalLengthAttr().Get() or not schema.GetHorizontalApertureAttr().Get():
        raise InputError("the camera has no focal length or horizontal aperture", where=where,
                         fix="author focalLength and horizontalAperture")
    return prim


def sensor_to_world(camera_rotation: np.ndarray, camera_center: np.ndarray) -> np.ndarray:
    """(4, 4) Mitsuba ``to_world`` = T(C) · [R · diag(-1, 1, -1)]."""
    to_world = np.eye(4)
    to_world[:3, :3] = np.asarray(camera_rotation, dtype=np.float64) @ USD_TO_MITSUBA_CAMERA
    to_world[:3, 3] = camera_center
    return to_world


def sensor_dict(prim: Usd.Prim, width: int, height: int, *, spp: int = 16, rfilter: str = "box",
                sampler: dict | None = None) -> dict:
    """Mitsuba ``perspective`` sensor of a UsdGeomCamera (pinhole; square pixels)."""
    camera = UsdGeom.Camera(prim)
    focal = float(camera.GetFocalLengthAttr().Get())
    horizontal = float(camera.GetHorizontalApertureAttr().Get())
    vertical = float(camera.GetVerticalApertureAttr().Get())
    if abs(vertical - horizontal * height / width) > 0.01 * vertical:
        logger.warning("%s: aperture aspect %.4f differs from the image's %dx%d: the horizontal field of view is kept",
                       prim.GetPath(), horizontal / vertical, width, height)
    if camera.GetHorizontalApertureOffsetAttr().Get() or camera.GetVerticalApertureOffsetAttr().Get():
        logger.warning("%s: aperture offsets are ignored", prim.GetPath())
    near, far = camera.GetClippingRangeAttr().Get()
    rotation, center = world_pose(prim)
    return {
        "type": "perspective",
        "fov": math.degrees(2.0 * math.atan(horizontal / (2.0 * focal))),
        "fov_axis": "x",
        "near_clip": float(near),
        "far_clip": float(far),
        "to_world": mitsuba_transform(sensor_to_world(rotation, center)),
        "sampler": sampler or {"type": "independent", "sample_count": int(spp)},
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": rfilter},
                 "pixel_format": "rgb"},
    }
