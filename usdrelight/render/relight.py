"""Relit renders (paper section 5.4): a composed stage under one lighting, seen from any camera.

Shared by the relight stage (which renders every input view under every lighting) and the
``usdrelight render`` command (any camera, any lighting variant of a result stage).

* Probe lighting: ``bridge.build_scene(lights=<probe>)`` with the *neutral* triangles (every
  triangle not marked ``estimate``) as black emitters textured with the probe's back-projected
  radiance, and the probe's distant radiance as the environment: as the sphere saw it, and in the
  directions it did not see fitted to the estimated surfaces it saw lit (:func:`unseen_sky`; a sun
  among them as a ``directional`` light). Estimated surfaces render with the Material the materials
  stage bound (the coherent albedo of their cluster, section 5.2.2); virtual objects and material
  edits in stronger layers render with their own materials.
* Rig lighting: ``bridge.build_scene(lights="usdlux", light_roots=[<rig>])``: the rig's UsdLux
  lights only; neutral surfaces reflect with their authored material or the bridge's default.

Renders accumulate ``passes`` independent Mitsuba renders (seed = seed · passes + pass): the
average of independent box-filtered renders is a render with their summed spp, and each pass
reports progress. The result is deterministic for a fixed (seed, spp).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
from pxr import Usd, UsdGeom

from usdrelight.errors import InputError, StageOrderError
from usdrelight.render import bridge
from usdrelight.usd import tokens
from usdrelight.usd.lighting import Lighting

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


#: Refits of the unseen sky with the estimated surfaces' unmeasured texels lit by the previous fit
#: (:func:`unseen_sky`).
UNMEASURED_PASSES = 1


def unseen_sky(stage: Usd.Stage, probe_path: str, *, seed: int = 0):
    """``radiance_field.SkyFit``: the probe's distant radiance, the directions it did not see fitted to
    the estimated surfaces it saw lit (radiance_field.fit_unseen_sky; paper sections 4.4, 5.2.1).

    Observations: the patches of estimated triangles (quarters, radiance_field.OBSERVATION_PATCHES;
    on a scan the materials stage's estimation patches, whatever their triangles: per surface area)
    whose radiance the lighting's atlas measured, their albedo as rendered (the materials stage's
    coherent estimate). For a capture probe (``relight:usage = estimate``) that is its input view's
    texels and, where the view did not see the surface, the sphere's (geometry/backprojection.py):
    section 5.2.1 takes a point's radiance "from either I_i (when visible in I_i) or LL_i", and both
    are measurements of the same lighting. A relighting probe's atlas never holds view
    texels (the radiance stage does not fill from the comparison photograph I_r), and they are
    excluded here all the same: I_r must not enter any fit, or the score would measure the photo
    against itself. Surface irradiance: every surface's atlas radiance; a neutral surface's unknown
    texels as filled (they are rendered so), an estimated surface's as the renderer will light them
    -- ρ Ē / π under a first fit, on the side they are seen from -- and the sky fitted again
    (:data:`UNMEASURED_PASSES` refits).
    """
    from usdrelight.geometry.backprojection import SOURCE_PROBE, SOURCE_UNKNOWN, SOURCE_VIEW
    from usdrelight.geometry.radiance_field import (LUMINANCE, OBSERVATION_PATCHES, OBSERVATION_SUBDIVISION,
                                                    SKY_SOURCE_SUBDIVISION, Atlas,
                                                    DistantRadiance, RadianceField, SidedAtlas, fit_unseen_sky,
                                                    subdivision_centroids, surface_observations, unmeasured_radiance)
    from usdrelight.geometry.raycast import RayCaster
    from usdrelight.geometry.scene_mesh import SceneMesh, planes
    from usdrelight.usd.capture import read_capture, world_pose

    capture = read_capture(stage)
    scene = SceneMesh.from_capture(capture)
    measured = bridge.radiance_atlas(stage, probe_path)
    atlas = measured.atlas
    probe = next((p for p in capture.probes if p.path == str(probe_path)), None)
    capture_probe = probe is not None and probe.usage == tokens.USAGE_ESTIMATE and probe.input_view is not None
    observed_sources = (SOURCE_PROBE, SOURCE_VIEW) if capture_probe else (SOURCE_PROBE,)
    measured_only = Atlas(atlas.radiance, np.isin(measured.source, observed_sources), atlas.corner_st)
    estimated = np.flatnonzero(bridge.estimated_triangles(stage))
    quadrature = subdivision_centroids(OBSERVATION_PATCHES * OBSERVATION_SUBDIVISION)  # the fit's points
    # a scan's small triangles are observed patch by patch (the materials stage's estimation patches)
    units = bridge.estimation_patches(stage)
    _, unit_index, unit_size = np.unique(units[estimated], return_inverse=True, return_counts=True)
    in_patch = unit_size[unit_index.reshape(-1)] > 1

    def estimated_share(texels: np.ndarray) -> np.ndarray:
        """(len(estimated),) the share of each estimated triangle's quadrature on ``texels`` (h, w)
        bool; a triangle of a patch (far below a texel) by its centroid."""
        indicator = Atlas(texels.astype(np.float32)[..., None], np.ones(texels.shape, dtype=bool), atlas.corner_st)
        share = np.empty(estimated.size)
        whole = np.flatnonzero(~in_patch)
        values, _ = indicator.lookup(np.repeat(estimated[whole], len(quadrature)), np.tile(quadrature, (whole.size, 1)))
        share[whole] = values[:, 0].reshape(whole.size, len(quadrature)).mean(axis=1)
        small = np.flatnonzero(in_patch)
        values, _ = indicator.lookup(estimated[small], np.full((small.size, 2), 1.0 / 3.0))
        share[small] = values[:, 0]
        return share

    viewpoint = np.tile(world_pose(stage.GetPrimAtPath(probe_path))[1], (estimated.size, 1))
    if capture_probe:
        # a triangle measured mostly by the view was seen from the camera: its normal faces the camera
        # (the sphere may lie behind its plane, e.g. the box's front face with the probe behind it)
        view = next(v for v in capture.views if v.path == probe.input_view)
        mostly_view = estimated_share(measured.source == SOURCE_PROBE) < 0.5
        viewpoint[mostly_view] = view.camera.camera_center
    observations = surface_observations(scene, measured_only, estimated, viewpoint, seed=seed, units=units)
    # the same patches (same seed, same look-ups) on a denser quadrature, for the compact source's
    # sharp window patch (radiance_field.SKY_SOURCE_SUBDIVISION)
    dense = surface_observations(scene, measured_only, estimated, viewpoint, seed=seed,
                                 subdivision=SKY_SOURCE_SUBDIVISION, units=units)
    if not np.array_equal(dense.triangle, observations.triangle):  # the groups must be the same patches
        raise RuntimeError("unseen_sky: the dense quadrature observed other triangles than the fit's")
    power = np.maximum(np.nan_to_num(measured.triangle_filled @ LUMINANCE) * scene.areas, 0.0)
    caster = RayCaster(scene)
    seen_distant = bridge.seen_distant_radiance(stage, probe_path)
    fold = planes(scene)[observations.triangle]
    albedo = bridge.diffuse_albedo(stage)

    def fit(surfaces):
        field = RadianceField(scene, caster, None, surfaces, seen_distant)
        return fit_unseen_sky(field, observations.points, observations.normals, observations.group,
                              observations.radiance, albedo[observations.triangle], power, fold=fold, seed=seed,
                              source_quadrature=(dense.points, dense.normals, dense.group))

    sky = fit(atlas)
    # The estimated surfaces' texels nothing measured hold the radiance stage's fill, which copies
    # measured neighbours, wrong on a face turned away from every camera. They are given the
    # radiance the renderer will give them instead -- ρ Ē / π under this fit, on the side they are
    # seen from -- and the sky is fitted again (radiance_field.unmeasured_radiance, SidedAtlas).
    measured_texels = measured.source != SOURCE_UNKNOWN
    unmeasured = estimated[estimated_share(measured_texels) < 1.0]
    surfaces = atlas
    for _ in range(UNMEASURED_PASSES):
        if unmeasured.size == 0:
            break
        lit = DistantRadiance(sky.radiance, np.ones(sky.seen.shape, dtype=bool), seen_distant.up_axis)
        # one triangle per patch carries its patch (a scan's small triangles share their light)
        _, first, share_of = np.unique(units[unmeasured], return_index=True, return_inverse=True)
        carrier = unmeasured[first]
        front, back = unmeasured_radiance(RadianceField(scene, caster, None, surfaces, lit), carrier,
                                          albedo[carrier], power, source_direction=sky.source_direction,
                                          source_irradiance=sky.source_irradiance, seed=seed)
        front_all = np.full((scene.triangle_count, 3), np.nan)
        back_all = np.full((scene.triangle_count, 3), np.nan)
        share_of = share_of.reshape(-1)
        same_side = np.einsum("ij,ij->i", scene.face_normals[unmeasured], scene.face_normals[carrier][share_of]) >= 0
        front_all[unmeasured] = np.where(same_side[:, None], front[share_of], back[share_of])
        back_all[unmeasured] = np.where(same_side[:, None], back[share_of], front[share_of])
        surfaces = SidedAtlas(atlas, measured_texels, front_all, back_all)
        sky = fit(surfaces)
    return sky


@dataclass(frozen=True)
class DistantLighting:
    """A probe lighting's distant radiance in every direction: what the relight stage estimates
    once (:func:`lighting_environment`), authors in ``relight.usda`` (:func:`author_environment`)
    and every render under the lighting reads (:func:`authored_environment`).

    radiance : (H, 2H, 3) float32 lat-long radiance (stage axes, the probe's convention,
        bridge.distant_environment): the directions the sphere saw as distant as it saw them, the
        others filled by ``method``
    method : "fit" (:func:`unseen_sky`) or "nearest" (radiance_field.filled_distant_map)
    source : the compact source the sphere did not see (a sun), a Mitsuba ``directional`` dict
        (bridge.directional_light); None where the fit kept none
    """

    radiance: np.ndarray
    method: str
    source: dict | None = None


def lighting_scene(stage: Usd.Stage, lighting: Lighting, camera: str, width: int, height: int, spp: int, *,
                   environment: DistantLighting | None = None) -> dict:
    """The Mitsuba scene dict of ``stage`` under ``lighting`` seen from ``camera``.

    environment : a probe lighting's distant radiance (its map, and its compact source as a
        directional light); None: the nearest-seen extrapolation (radiance_field.filled_distant_map)
    """
    bridge.camera_prim(stage, camera)
    check_lighting(stage, lighting)
    if lighting.kind == tokens.LIGHTING_KIND_PROBE:
        neutral = np.flatnonzero(~bridge.estimated_triangles(stage))
        scene = bridge.build_scene(stage, camera=camera, width=width, height=height, spp=spp, lights=lighting.source,
                                   emitter_triangles=neutral, fill_unseen_sky=True,
                                   environment=None if environment is None else environment.radiance)
        if environment is not None and environment.source is not None:
            scene["unseen_sky_source"] = environment.source
        return scene
    return bridge.build_scene(stage, camera=camera, width=width, height=height, spp=spp, lights="usdlux",
                              light_roots=[lighting.source])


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


#: How a probe lighting's unseen distant radiance is modelled: ``fit`` (:func:`unseen_sky`) or
#: ``nearest`` (the nearest seen radiance, radiance_field.filled_distant_map).
UNSEEN_SKY_METHODS = ("fit", "nearest")


def lighting_environment(stage: Usd.Stage, lighting: Lighting, *, method: str = "fit", seed: int = 0):
    """Estimate a probe lighting's distant radiance (the relight stage's estimate; renders read
    what it authored, :func:`authored_environment`).

    returns (DistantLighting, SkyFit or None): the environment of :func:`lighting_scene`, and with
        ``method = "fit"`` the fit itself (its residuals, for the stage's report); (None, None) for a rig
    """
    if method not in UNSEEN_SKY_METHODS:
        raise InputError(f"unknown unseen-sky method {method!r}", where="relight.unseen_sky",
                         fix="use one of " + ", ".join(repr(m) for m in UNSEEN_SKY_METHODS))
    if lighting.kind != tokens.LIGHTING_KIND_PROBE:
        return None, None
    check_lighting(stage, lighting)
    if method == "nearest":
        return DistantLighting(bridge.distant_radiance_map(stage, lighting.source, fill_unseen=True), method), None
    sky = unseen_sky(stage, lighting.source, seed=seed)
    source = None
    if sky.source_direction is not None and np.any(sky.source_irradiance > 0):
        source = bridge.directional_light(sky.source_direction, sky.source_irradiance)
    return DistantLighting(np.asarray(sky.radiance, dtype=np.float32), method, source), sky


def author_environment(stage: Usd.Stage, scope: Usd.Prim, environment: DistantLighting, asset: str) -> None:
    """Author ``environment`` on a lighting variant's RelightLighting ``scope`` (inside the variant's
    edit context): the map's EXR ``asset`` path (written by the caller), the fill method, and the
    compact source as the UsdLux DistantLight ``<scope>/UnseenSource`` (``normalize``: intensity ×
    color is its irradiance on a plane facing it; angle 0, a point-like source; its -Z shines along
    the source's direction, in the scope's parent frame)."""
    from pxr import Gf, Sdf, UsdLux

    scope.CreateAttribute(tokens.LIGHTING_DISTANT_RADIANCE, Sdf.ValueTypeNames.Asset, custom=False).Set(
        Sdf.AssetPath(asset))
    scope.CreateAttribute(tokens.LIGHTING_UNSEEN_SKY, Sdf.ValueTypeNames.Token, custom=False,
                          variability=Sdf.VariabilityUniform).Set(environment.method)
    if environment.source is None:
        return
    light = UsdLux.DistantLight.Define(stage, scope.GetPath().AppendChild(tokens.LIGHTING_UNSEEN_SOURCE))
    irradiance = np.asarray(environment.source["irradiance"]["value"], dtype=np.float64)
    peak = float(irradiance.max())
    light.CreateIntensityAttr().Set(peak)
    light.CreateColorAttr().Set(Gf.Vec3f(*(irradiance / peak).tolist()))
    light.CreateNormalizeAttr().Set(True)
    light.CreateAngleAttr().Set(0.0)
    # local +Z towards the source, in the parent's (world rotation only) frame
    towards = -np.asarray(environment.source["direction"], dtype=np.float64)
    parent = np.array(UsdGeom.Xformable(scope).ComputeLocalToWorldTransform(Usd.TimeCode.Default()),
                      dtype=np.float64).T[:3, :3]
    local_z = np.linalg.solve(parent, towards)
    local_z /= np.linalg.norm(local_z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(local_z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    local_x = np.cross(helper, local_z)
    local_x /= np.linalg.norm(local_x)
    local_y = np.cross(local_z, local_x)
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2] = local_x, local_y, local_z
    light.MakeMatrixXform().Set(Gf.Matrix4d(matrix.T.tolist()))


def authored_environment(stage: Usd.Stage, lighting: Lighting) -> DistantLighting | None:
    """The distant radiance the relight stage authored for the selected probe ``lighting`` (its
    RelightLighting scope); None for a rig. A probe lighting without one is a StageOrderError."""
    from usdrelight.images.exr import read_exr
    from pxr import UsdLux

    from usdrelight.usd.lighting import lighting_scope

    if lighting.kind != tokens.LIGHTING_KIND_PROBE:
        return None
    scope = stage.GetPrimAtPath(lighting_scope(stage))
    attribute = scope.GetAttribute(tokens.LIGHTING_DISTANT_RADIANCE) if scope else None
    asset = attribute.Get() if attribute else None
    if asset is None or not asset.path:
        raise StageOrderError(f"lighting '{lighting.name}' has no {tokens.LIGHTING_DISTANT_RADIANCE}: the stage was "
                              "relit by an older usdrelight", where=str(lighting_scope(stage)),
                              fix="run 'usdrelight process --force' on the capture (the relight stage estimates it)")
    if not asset.resolvedPath:
        raise InputError(f"the distant radiance {asset.path} was not found", where=str(lighting_scope(stage)),
                         fix="keep the relight stage's output folder next to its layer, or run 'usdrelight process'")
    radiance = read_exr(asset.resolvedPath).rgb().astype(np.float32)
    method = scope.GetAttribute(tokens.LIGHTING_UNSEEN_SKY).Get() or "fit"
    light = stage.GetPrimAtPath(scope.GetPath().AppendChild(tokens.LIGHTING_UNSEEN_SOURCE))
    source = bridge.distant_light(UsdLux.DistantLight(light)) if light and light.IsA(UsdLux.DistantLight) else None
    return DistantLighting(radiance, str(method), source)


def render_lighting(stage: Usd.Stage, lighting: Lighting, camera: str, width: int, height: int, spp: int,
                    seed: int = 0, progress: Callable[[str], None] | None = None, *,
                    environment=None):
    """(image (H, W, 3) float32, triangle ids (H, W) int64, samples per second).

    Triangle ids: global capture ids, -1 background, :data:`bridge.VIRTUAL_ID` virtual objects.
    environment : see :func:`lighting_scene` (:func:`lighting_environment` makes it)
    """
    scene_dict = lighting_scene(stage, lighting, camera, width, height, spp, environment=environment)
    image, samples_per_second = render_progressive(scene_dict, spp, seed, progress)
    ids = bridge.render_triangle_ids(scene_dict)
    return image, ids, samples_per_second


def camera_resolution(stage: Usd.Stage, camera: str, width: int | None = None) -> tuple[int, int]:
    """Default resolution of a camera: its capture image's size if it is an input view, else 640
    wide with the aperture's aspect."""
    from usdrelight.images.io import image_size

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


def render_view(stage_path, camera: str, lighting_name: str, out_path, *, spp: int = 64,
                resolution: tuple[int, int] | None = None, preview_path=None, seed: int = 0,
                progress: Callable[[str], None] | None = None) -> dict:
    """``usdrelight render``: render ``camera`` of a processed stage under a ``lighting`` variant.

    stage_path : ``OUTDIR/result.usda``, or any layer over it (virtual objects, material edits)
    out_path : the EXR to write (atomically); preview_path : optional PNG (OCIO display view)
    returns {"width", "height", "spp", "seconds", "samples_per_second", "lighting", "virtual_pixels"}
    """
    import os
    from pathlib import Path

    from usdrelight.images import preview
    from usdrelight.images.exr import write_exr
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
    with lighting_selected(stage, lighting_name) as lighting:
        if progress is not None:
            progress(f"render: {camera} under '{lighting.name}' ({lighting.kind} {lighting.source}), "
                     f"{width}x{height} @ {spp} spp")
        environment = authored_environment(stage, lighting)
        image, ids, samples_per_second = render_lighting(stage, lighting, camera, int(width), int(height), int(spp),
                                                         int(seed), progress, environment=environment)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    write_exr(out_path, image)
    if preview_path is not None:
        finite = np.all(np.isfinite(image), axis=-1)
        preview.write_preview_png(preview_path, image, exposure=preview.auto_exposure(image, finite))
    return {"width": int(width), "height": int(height), "spp": int(spp), "seconds": time.perf_counter() - started,
            "samples_per_second": samples_per_second, "lighting": lighting.name,
            "virtual_pixels": int(np.sum(ids == bridge.VIRTUAL_ID))}
