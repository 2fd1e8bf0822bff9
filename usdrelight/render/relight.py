"""Relit renders (paper section 5.4): a composed stage under one lighting, seen from any camera.

Shared by the relight stage (which renders every input view under every lighting) and the
``usdrelight render`` command (any camera, any lighting variant of a result stage).

A lighting variant holds its lighting as plain USD (usd/lighting_prims.py), and a render is the
bridge's generic one (``bridge.build_scene(lights="usdlux")``) with the variant selected: the
UsdLux lights and emissive materials the variant shows, and nothing read from ``relight:*``
attributes. Under a probe lighting that is the DomeLight of its distant radiance (the unseen sky
filled as the relight stage estimated it), the DistantLight of a sun the sphere did not see, and
the neutral surfaces as one black mesh emitting the probe's back-projected radiance (section
5.2.1); estimated surfaces render with the Material the materials stage bound (the coherent albedo
of their cluster, section 5.2.2); virtual objects and material edits in stronger layers render with
their own materials. Under a rig: the rig's UsdLux lights, every other light hidden by the variant.

Renders accumulate ``passes`` independent Mitsuba renders (seed = seed · passes + pass): the
average of independent box-filtered renders is a render with their summed spp, and each pass
reports progress. The result is deterministic for a fixed (seed, spp).
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np
from pxr import Usd, UsdGeom

from usdrelight.errors import InputError, StageOrderError
from usdrelight.render import bridge
from usdrelight.usd import tokens
from usdrelight.render.conversion import assets_resolved_by
from usdrelight.usd.lighting import Lighting

logger = logging.getLogger(__name__)

#: Samples per pixel of one progressive pass.
PASS_SPP = 16


def check_lighting(stage: Usd.Stage, lighting: Lighting) -> None:
    """A probe lighting needs a calibrated, registered probe; a rig needs lights."""
    prim = stage.GetPrimAtPath(lighting.source)
    if lighting.kind == tokens.LIGHTING_KIND_PROBE:
        calibrated = prim.GetAttribute(tokens.CAMERA_DISTANCE)
        if not calibrated or calibrated.Get() is None:
            raise StageOrderError(f"lighting '{lighting.name}': the probe is not calibrated", where=lighting.source,
                                  fix="run 'usdrelight process' (calibrate and radiance) and render its result.usda")
        atlas = prim.GetAttribute(tokens.RADIANCE_ATLAS)
        if not atlas or atlas.Get() is None or not atlas.Get().path:
            raise StageOrderError(f"lighting '{lighting.name}': the probe has no back-projected radiance",
                                  where=lighting.source, fix="run 'usdrelight process' (radiance stage)")
    else:
        from pxr import UsdLux

        from usdrelight.usd.capture import scene_prims

        lights = [p for p in scene_prims(prim) if p.HasAPI(UsdLux.LightAPI)]
        if not lights:
            raise InputError(f"lighting rig '{lighting.name}' has no UsdLux light under it", where=lighting.source,
                             fix="add lights under the rig prim, or remove RelightLightingRigAPI")
        for light in lights:
            texture = light.GetAttribute("inputs:texture:file")
            asset = texture.Get() if texture else None
            if asset is not None and asset.path and not asset.resolvedPath:
                raise InputError(f"the light's texture file {asset.path} was not found", where=str(light.GetPath()),
                                 fix="fix inputs:texture:file (relative paths are relative to the layer authoring it)")


def check_lighting_prims(stage: Usd.Stage, lighting: Lighting) -> None:
    """The selected variant of a probe ``lighting`` holds its lighting as plain USD (a stage relit by
    an older usdrelight holds none: StageOrderError)."""
    from usdrelight.usd.lighting import lighting_scope
    from usdrelight.usd.lighting_prims import lighting_emitters

    if lighting.kind != tokens.LIGHTING_KIND_PROBE:
        return
    if not lighting_emitters(stage, lighting_scope(stage)):
        raise StageOrderError(f"lighting '{lighting.name}' holds no UsdLux light and no emissive surface: the stage "
                              "was relit by an older usdrelight", where=str(lighting_scope(stage)),
                              fix="run 'usdrelight process --force --stages relight' on the capture")


def lighting_scene(stage: Usd.Stage, lighting: Lighting, camera: str, width: int, height: int, spp: int, *,
                   asset_resolver=None) -> dict:
    """The Mitsuba scene dict of ``stage``, with ``lighting``'s variant selected, seen from ``camera``:
    the bridge's generic conversion of what the variant shows (module docstring).

    asset_resolver : Sdf.AssetPath -> file or None (render/conversion.assets_resolved_by), for a
        stage rendering its own layer before publication
    """
    bridge.camera_prim(stage, camera)
    check_lighting(stage, lighting)
    check_lighting_prims(stage, lighting)
    with assets_resolved_by(asset_resolver):
        return bridge.build_scene(stage, camera=camera, width=width, height=height, spp=spp, lights="usdlux")


def render_progressive(scene_dict: dict, spp: int, seed: int = 0,
                       progress: Callable[[str], None] | None = None) -> tuple[np.ndarray, float]:
    """(H, W, 3) float32 radiance averaged over passes of :data:`PASS_SPP`; and samples per second."""
    spp = max(1, int(spp))
    passes = max(1, -(-spp // PASS_SPP))
    per_pass = [spp // passes + (1 if i < spp % passes else 0) for i in range(passes)]
    scene = bridge.load_scene(scene_dict)  # selects the Mitsuba variant
    import mitsuba as mi
    total, started = None, time.perf_counter()
    for index, pass_spp in enumerate(per_pass):
        image = np.array(mi.render(scene, spp=pass_spp, seed=int(seed) * passes + index), dtype=np.float64)[..., :3]
        total = image * pass_spp if total is None else total + image * pass_spp
        if progress is not None and passes > 1:
            progress(f"pass {index + 1}/{passes} ({sum(per_pass[: index + 1])}/{spp} spp)")
    seconds = time.perf_counter() - started
    height, width = total.shape[:2]
    return (total / spp).astype(np.float32), width * height * spp / max(seconds, 1e-9)


def render_lighting(stage: Usd.Stage, lighting: Lighting, camera: str, width: int, height: int, spp: int,
                    seed: int = 0, progress: Callable[[str], None] | None = None, *, asset_resolver=None):
    """(image (H, W, 3) float32, triangle ids (H, W) int64, samples per second) of ``stage`` with
    ``lighting``'s variant selected (:func:`lighting_scene`).

    Triangle ids: global capture ids (the NeutralRadiance mesh reports its source triangles), -1
    background, :data:`bridge.VIRTUAL_ID` virtual objects.
    """
    scene_dict = lighting_scene(stage, lighting, camera, width, height, spp, asset_resolver=asset_resolver)
    image, samples_per_second = render_progressive(scene_dict, spp, seed, progress)
    ids = bridge.render_triangle_ids(scene_dict)
    return image, ids, samples_per_second


def camera_resolution(stage: Usd.Stage, camera: str, width: int | None = None) -> tuple[int, int]:
    """Default resolution of a camera: its capture image's size if it is an input view, else 640
    wide with the aperture's aspect."""
    from usdrelight.io.image_reader import image_size

    prim = bridge.camera_prim(stage, camera)
    image = prim.GetAttribute(tokens.IMAGE)
    if width is None and prim.HasAPI(tokens.CAPTURE_API) and image and image.Get() is not None:
        asset = image.Get()
        try:
            return image_size(asset.resolvedPath or asset.path)
        except InputError:  # an unreadable photo: fall back to the aperture
            pass
    schema = UsdGeom.Camera(prim)
    aspect = float(schema.GetHorizontalApertureAttr().Get()) / float(schema.GetVerticalApertureAttr().Get() or 1.0)
    width = int(width or 640)
    return width, max(1, int(round(width / aspect)))


#: What :func:`render_view` reports as the lighting of a stage rendered under its own lights.
STAGE_LIGHTS = "(the stage's own lights)"


def render_view(stage_path, camera: str, lighting_name: str | None, out_path, *, spp: int = 64,
                resolution: tuple[int, int] | None = None, preview_path=None, seed: int = 0,
                progress: Callable[[str], None] | None = None) -> dict:
    """``usdrelight render``: render ``camera`` of a processed stage under a ``lighting`` variant.

    stage_path : ``OUTDIR/result.usda``, or any layer over it (virtual objects, material edits); or
        any stage without a ``lighting`` VariantSet, rendered under its own UsdLux lights and
        emissive materials (``lighting_name`` None)
    lighting_name : a ``lighting`` variant; None only on a stage that has none (InputError naming
        the variants otherwise)
    out_path : the EXR to write (atomically); preview_path : optional PNG (OCIO display view)
    returns {"width", "height", "spp", "seconds", "samples_per_second", "lighting", "virtual_pixels"}
    """
    import os
    from pathlib import Path

    from usdrelight.io import preview
    from usdrelight.io.exr import write_exr
    from usdrelight.usd import layers
    from usdrelight.usd.lighting import lighting_selected

    out_path = Path(out_path)
    if out_path.suffix.lower() != ".exr":
        raise InputError(f"the output must be an .exr file, got '{out_path.name}'", where=os.fspath(out_path),
                         fix="pass -o NAME.exr (and --preview NAME.png for an 8-bit preview)")
    if spp < 1:
        raise InputError(f"--spp must be >= 1, got {spp}", where="usdrelight render")
    if resolution is not None and (resolution[0] < 1 or resolution[1] < 1):
        raise InputError(f"--resolution must be positive, got {resolution[0]} {resolution[1]}", where="usdrelight render")
    stage = layers.open_stage(stage_path, what="result stage")
    bridge.camera_prim(stage, camera)
    width, height = resolution if resolution is not None else camera_resolution(stage, camera)
    started = time.perf_counter()
    if lighting_name is None:
        image, ids, samples_per_second = _render_stage_lights(stage, camera, int(width), int(height), int(spp),
                                                              int(seed), progress)
        name = STAGE_LIGHTS
    else:
        with lighting_selected(stage, lighting_name) as lighting:
            if progress is not None:
                progress(f"render: {camera} under '{lighting.name}' ({lighting.kind} {lighting.source}), "
                         f"{width}x{height} @ {spp} spp")
            image, ids, samples_per_second = render_lighting(stage, lighting, camera, int(width), int(height),
                                                             int(spp), int(seed), progress)
        name = lighting.name
    out_path.parent.mkdir(parents=True, exist_ok=True)
    write_exr(out_path, image)
    if preview_path is not None:
        finite = np.all(np.isfinite(image), axis=-1)
        preview.write_preview_png(preview_path, image, exposure=preview.auto_exposure(image, finite))
    return {"width": int(width), "height": int(height), "spp": int(spp), "seconds": time.perf_counter() - started,
            "samples_per_second": samples_per_second, "lighting": name,
            "virtual_pixels": int(np.sum(ids == bridge.VIRTUAL_ID))}


def _render_stage_lights(stage: Usd.Stage, camera: str, width: int, height: int, spp: int, seed: int,
                         progress: Callable[[str], None] | None):
    """(image, triangle ids, samples per second) of ``stage`` under every UsdLux light and emissive
    material it holds (the bridge's ``usdlux`` mode, no rig selected). A stage with ``lighting``
    variants must name one: InputError listing them."""
    from pxr import UsdLux

    from usdrelight.usd.capture import scene_prims
    from usdrelight.usd.lighting import authored_lightings

    names = authored_lightings(stage)
    if names:
        raise InputError("the stage has 'lighting' variants: say which one to render under",
                         where=stage.GetRootLayer().identifier, fix=f"pass --lighting NAME, one of: {', '.join(names)}")
    if not any(prim.HasAPI(UsdLux.LightAPI) for prim in scene_prims(stage.GetPseudoRoot())):
        logger.warning("%s holds no UsdLux light: only emissive materials light the render",
                       stage.GetRootLayer().identifier)
    if progress is not None:
        progress(f"render: {camera} under the stage's own lights, {width}x{height} @ {spp} spp")
    scene_dict = bridge.build_scene(stage, camera=camera, width=width, height=height, spp=spp, lights="usdlux")
    image, samples_per_second = render_progressive(scene_dict, spp, seed, progress)
    return image, bridge.render_triangle_ids(scene_dict), samples_per_second
