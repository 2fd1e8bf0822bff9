"""UsdLux lights -> Mitsuba emitters: L = intensity · 2^exposure · color (``normalize`` divides by
the world area).

RectLight / DiskLight -> ``rectangle`` / ``disk`` emitting towards local -Z; SphereLight ->
``sphere`` (``treatAsPoint``: ``point`` of the same power); DistantLight -> ``directional`` with
E = π sin²(angle / 2) L; DomeLight / DomeLight_1 -> ``envmap`` (``constant`` without a texture);
MeshLightAPI -> an ``area`` emitter on the mesh. See :mod:`usdrelight.render.bridge`.
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np
from pxr import Sdf, Usd, UsdLux

from usdrelight.usd.capture import world_pose
from usdrelight.render.conversion import SceneBuild, asset_file, convert, mitsuba, mitsuba_transform, rgb, world_matrix

logger = logging.getLogger(__name__)


def light_radiance(light) -> np.ndarray:
    """(3,) L = intensity · 2^exposure · color (before ``normalize``)."""
    intensity = float(light.GetIntensityAttr().Get())
    exposure = float(light.GetExposureAttr().Get())
    color = np.asarray(light.GetColorAttr().Get(), dtype=np.float64)
    if light.GetEnableColorTemperatureAttr().Get():
        logger.warning("%s: colour temperature is not converted (the light's color is used)", light.GetPath())
    return intensity * 2.0 ** exposure * color


def _normalized(light) -> bool:
    return bool(light.GetNormalizeAttr().Get())


def _skip_light(light, build: SceneBuild) -> bool:
    """Lights are skipped under a probe's lighting (its radiance replaces them) and, with
    ``light_roots``, outside the selected rigs."""
    if build.lights != "usdlux":
        return True
    if build.light_roots is not None and not any(
            light.GetPath().HasPrefix(Sdf.Path(root)) for root in build.light_roots):
        return True
    if light.GetPrim().HasAttribute("inputs:texture:file") and not light.GetPrim().IsA(UsdLux.DomeLight) \
            and light.GetPrim().GetAttribute("inputs:texture:file").Get():
        logger.warning("%s: light textures are not converted (uniform radiance used)", light.GetPath())
    return False


def _planar_light(light, build: SceneBuild, shape: str, half_x: float, half_y: float, area_local: float) -> None:
    matrix = world_matrix(light.GetPrim())
    L = light_radiance(light)
    if _normalized(light):
        scale_xy = np.linalg.norm(matrix[:3, 0]) * np.linalg.norm(matrix[:3, 1])
        L = L / max(area_local * scale_xy, 1e-30)
    # rectangle/disk: local XY, normal +Z; UsdLux emits towards -Z: turn 180° about Y
    local = np.diag([-half_x, half_y, -1.0, 1.0])
    build.add(str(light.GetPath()), {"type": shape, "to_world": mitsuba_transform(matrix @ local),
                                     "bsdf": {"type": "diffuse", "reflectance": rgb((0, 0, 0))},
                                     "emitter": {"type": "area", "radiance": rgb(L)}})


@convert.register
def _(light: UsdLux.RectLight, build: SceneBuild) -> None:
    if _skip_light(light, build):
        return
    w, h = float(light.GetWidthAttr().Get()), float(light.GetHeightAttr().Get())
    _planar_light(light, build, "rectangle", w / 2, h / 2, w * h)


@convert.register
def _(light: UsdLux.DiskLight, build: SceneBuild) -> None:
    if _skip_light(light, build):
        return
    r = float(light.GetRadiusAttr().Get())
    _planar_light(light, build, "disk", r, r, math.pi * r * r)


@convert.register
def _(light: UsdLux.SphereLight, build: SceneBuild) -> None:
    if _skip_light(light, build):
        return
    matrix = world_matrix(light.GetPrim())
    r = float(light.GetRadiusAttr().Get()) * float(np.max(np.linalg.norm(matrix[:3, :3], axis=0)))
    L = light_radiance(light)
    if _normalized(light):
        L = L / max(4 * math.pi * r * r, 1e-30)
    center = matrix[:3, 3].tolist()
    if light.GetTreatAsPointAttr().Get() or r <= 0:
        if r <= 0:
            logger.warning("%s: radius 0: a point light of zero power", light.GetPath())
        build.add(str(light.GetPath()), {"type": "point", "position": center, "intensity": rgb(math.pi * r * r * L)})
        return
    build.add(str(light.GetPath()), {"type": "sphere", "center": center, "radius": r,
                                     "bsdf": {"type": "diffuse", "reflectance": rgb((0, 0, 0))},
                                     "emitter": {"type": "area", "radiance": rgb(L)}})


def distant_light(light: UsdLux.DistantLight) -> dict:
    """A UsdLux DistantLight as Mitsuba's ``directional`` emitter: it shines along its world -Z
    with irradiance E = π sin²(angle / 2) L on a plane facing it (E = L with ``normalize``)."""
    matrix = world_matrix(light.GetPrim())
    direction = matrix[:3, :3] @ np.array([0.0, 0.0, -1.0])
    L = light_radiance(light)
    half_angle = math.radians(float(light.GetAngleAttr().Get())) / 2
    irradiance = L if _normalized(light) else math.pi * math.sin(half_angle) ** 2 * L
    return {"type": "directional", "direction": (direction / np.linalg.norm(direction)).tolist(),
            "irradiance": rgb(irradiance)}


@convert.register
def _(light: UsdLux.DistantLight, build: SceneBuild) -> None:
    if _skip_light(light, build):
        return
    build.add(str(light.GetPath()), distant_light(light))


#: Y-pole lat-long frame -> Z-up world (+90° about +X): (x, y, z) -> (x, -z, y).
Y_POLE_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])


def _dome(light, build: SceneBuild, pole: str) -> None:
    if _skip_light(light, build):
        return
    rotation, _ = world_pose(light.GetPrim())
    to_world = np.eye(4)
    to_world[:3, :3] = rotation
    if pole == "Z":
        to_world = to_world @ Y_POLE_TO_Z_UP
    L = light_radiance(light)
    file_attr = light.GetTextureFileAttr().Get()
    if file_attr is None or not file_attr.path:
        build.add(str(light.GetPath()), {"type": "constant", "radiance": rgb(L)})
        return
    texture_format = light.GetTextureFormatAttr().Get()
    if texture_format not in ("latlong", "automatic"):
        logger.warning("%s: texture format %s is not supported (latlong only): skipped", light.GetPath(), texture_format)
        return
    resolved = asset_file(file_attr)
    color = L / max(L.max(), 1e-30) if L.max() > 0 else np.ones(3)
    emitter = {"type": "envmap", "to_world": mitsuba_transform(to_world), "scale": float(L.max())}
    if np.allclose(color, 1.0):
        emitter["filename"] = os.fspath(resolved)
    else:  # a tinted dome: the texture times the colour
        from usdrelight.io.exr import read_exr

        emitter["bitmap"] = mitsuba().Bitmap(np.ascontiguousarray(read_exr(resolved).rgb() * color.astype(np.float32)))
    build.add(str(light.GetPath()), emitter)


@convert.register
def _(light: UsdLux.DomeLight, build: SceneBuild) -> None:
    _dome(light, build, "Y")


@convert.register
def _(light: UsdLux.DomeLight_1, build: SceneBuild) -> None:
    pole = light.GetPoleAxisAttr().Get()
    _dome(light, build, build.up_axis if pole == "scene" else str(pole))


def mesh_light_radiance(prim: Usd.Prim, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    light = UsdLux.LightAPI(prim)
    L = light_radiance(light)
    if _normalized(light):
        v = points[triangles]
        area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
        L = L / max(area, 1e-30)
    return L


def directional_light(direction_to_light, irradiance) -> dict:
    """A distant point source (the sun) as Mitsuba's ``directional`` emitter.

    direction_to_light : (3,) world (stage axes, as the scene's meshes), from the scene towards it
    irradiance : (3,) linear RGB irradiance on a plane facing it (radiance integrated over its solid angle)
    """
    direction = np.asarray(direction_to_light, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    return {"type": "directional", "direction": [float(c) for c in -direction],
            "irradiance": {"type": "rgb", "value": [float(c) for c in np.asarray(irradiance, dtype=np.float64)]}}
