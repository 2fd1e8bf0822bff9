"""A probe lighting's unseen sky, fitted to the estimated surfaces its sphere saw lit, gathered from
the composed stage (paper sections 4.4, 5.2.1): what the materials stage (``materials.unseen_sky``)
and the relight stage (stages/relight/sky_estimate.py) both fit, so one function for both.

:func:`unseen_sky` reads the observations (the radiance stage's atlas, the materials stage's
albedos, the estimation patches) and calls sky/sky_fit.fit_unseen_sky; :func:`sky_line` is the
reports' line about a fit.
"""

from __future__ import annotations

import numpy as np
from pxr import Usd

from usdrelight.render import bridge
from usdrelight.usd import radiance_outputs, tokens, triangle_ids


#: Refits of the unseen sky with the estimated surfaces' unmeasured texels lit by the previous fit
#: (:func:`unseen_sky`).
UNMEASURED_PASSES = 1  # chosen on the committed sample, not re-chosen across the family


def unseen_sky(stage: Usd.Stage, probe_path: str, *, seed: int = 0, compact_source: bool = True):
    """``sky_fit.SkyFit``: the probe's distant radiance, the directions it did not see fitted to
    the estimated surfaces it saw lit (sky_fit.fit_unseen_sky; paper sections 4.4, 5.2.1).

    Observations: the patches of estimated triangles (quarters, surface_observations.OBSERVATION_PATCHES;
    on a scan the materials stage's estimation patches, whatever their triangles: per surface area)
    whose radiance the lighting's atlas measured, their albedo as rendered (the materials stage's
    coherent estimate). For a capture probe (``relight:usage = estimate``) that is its input view's
    texels and, where the view did not see the surface, the sphere's (radiance/backprojection.py):
    section 5.2.1 takes a point's radiance "from either I_i (when visible in I_i) or LL_i", and both
    are measurements of the same lighting. A relighting probe's atlas never holds view
    texels (the radiance stage does not fill from the comparison photograph I_r), and they are
    excluded here all the same: I_r must not enter any fit, or the score would measure the photo
    against itself. Surface irradiance: every surface's atlas radiance; a neutral surface's unknown
    texels as filled (they are rendered so), an estimated surface's as the renderer will light them
    -- ρ Ē / π under a first fit, on the side they are seen from -- and the sky fitted again
    (:data:`UNMEASURED_PASSES` refits). ``compact_source``: also fit a sun (sky_fit.fit_unseen_sky).
    """
    from usdrelight.radiance.backprojection import SOURCE_PROBE, SOURCE_UNKNOWN, SOURCE_VIEW
    from usdrelight.reflectance.radiance_field import Atlas, DistantRadiance, RadianceField, SidedAtlas
    from usdrelight.scene.raycast import RayCaster
    from usdrelight.scene.scene_mesh import SceneMesh, planes
    from usdrelight.sky.sky_fit import SKY_SOURCE_SUBDIVISION, fit_unseen_sky
    from usdrelight.sky.surface_observations import (OBSERVATION_PATCHES, OBSERVATION_SUBDIVISION,
                                                          subdivision_centroids, surface_observations,
                                                          unmeasured_radiance)
    from usdrelight.io.color import REC709_LUMINANCE
    from usdrelight.usd.capture import read_capture, world_pose

    capture = read_capture(stage)
    scene = SceneMesh.from_capture(capture)
    measured = radiance_outputs.radiance_atlas(stage, probe_path)
    atlas = measured.atlas
    probe = next((p for p in capture.probes if p.path == str(probe_path)), None)
    capture_probe = probe is not None and probe.usage == tokens.USAGE_ESTIMATE and probe.input_view is not None
    observed_sources = (SOURCE_PROBE, SOURCE_VIEW) if capture_probe else (SOURCE_PROBE,)
    measured_only = Atlas(atlas.radiance, np.isin(measured.source, observed_sources), atlas.corner_st)
    estimated = np.flatnonzero(triangle_ids.estimated_triangles(stage))
    quadrature = subdivision_centroids(OBSERVATION_PATCHES * OBSERVATION_SUBDIVISION)  # the fit's points
    # a scan's small triangles are observed patch by patch (the materials stage's estimation patches)
    units = triangle_ids.estimation_patches(stage)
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
    # sharp window patch (sky_fit.SKY_SOURCE_SUBDIVISION)
    dense = surface_observations(scene, measured_only, estimated, viewpoint, seed=seed,
                                 subdivision=SKY_SOURCE_SUBDIVISION, units=units)
    if not np.array_equal(dense.triangle, observations.triangle):  # the groups must be the same patches
        raise RuntimeError("unseen_sky: the dense quadrature observed other triangles than the fit's")
    power = np.maximum(np.nan_to_num(measured.triangle_filled @ REC709_LUMINANCE) * scene.areas, 0.0)
    caster = RayCaster(scene)
    seen_distant = radiance_outputs.seen_distant_radiance(stage, probe_path)
    fold = planes(scene)[observations.triangle]
    albedo = bridge.diffuse_albedo(stage)

    def fit(surfaces):
        field = RadianceField(scene, caster, None, surfaces, seen_distant)
        return fit_unseen_sky(field, observations.points, observations.normals, observations.group,
                              observations.radiance, albedo[observations.triangle], power, fold=fold, seed=seed,
                              compact_source=compact_source,
                              source_quadrature=(dense.points, dense.normals, dense.group))

    sky = fit(atlas)
    # The estimated surfaces' texels nothing measured hold the radiance stage's fill, which copies
    # measured neighbours, wrong on a face turned away from every camera. They are given the
    # radiance the renderer will give them instead -- ρ Ē / π under this fit, on the side they are
    # seen from -- and the sky is fitted again (surface_observations.unmeasured_radiance, SidedAtlas).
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


def sky_line(lighting, sky, up_axis: str) -> str:
    if sky.observations == 0 or not np.isfinite(sky.weights[0]):
        return (f"lighting '{lighting.name}': no estimated surface the probe saw is lit by its unseen sky: the seen "
                "sky is continued smoothly")
    line = (f"lighting '{lighting.name}': unseen sky fitted to {sky.observations} patches of estimated triangles the "
            f"lighting measured (relative RMS irradiance residual {sky.residual:.1%}; nearest-seen extrapolation "
            f"{sky.residual_nearest:.1%}; smoothness {sky.weights[0]:g}, ridge {sky.weights[1]:g})")
    if sky.source_direction is not None:
        up = np.array([0.0, 0.0, 1.0]) if up_axis == "Z" else np.array([0.0, 1.0, 0.0])
        elevation = float(np.degrees(np.arcsin(np.clip(np.dot(sky.source_direction, up), -1.0, 1.0))))
        line += (f"; and a compact source the sphere did not see (a sun) towards {np.round(sky.source_direction, 3).tolist()} "
                 f"(world; {elevation:.1f}° above the horizon), irradiance "
                 f"{np.round(sky.source_irradiance, 3).tolist()} on a plane facing it, rendered as a directional light")
    return line
