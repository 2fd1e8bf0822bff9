"""The ``radiance`` stage: finite-distance radiance registration and back-projection (paper §4.3–4.5).

For every calibrated ``RelightLightProbe`` (radiance/latlong_registration.py and
radiance/backprojection.py do the work):

* a lat-long map LL_i of the radiance seen from the sphere centre, corrected for the finite
  distances (Alhazen per scene point), its position map, the naive map for comparison and the
  distortion image, as EXRs + PNG previews referenced from the probe (``relight:radiance:*``);
* the radiance back-projected onto the geometry as a per-triangle atlas, carried by proxy meshes
  under ``/<defaultPrim>/RelightRadiance`` in the default prim's VariantSet ``relightRadiance``
  (``none``, the default, and one variant per probe, which also hides the meshes its proxies
  replace), each bound to a preview material that shows the radiance as emission, so usdview shows
  what each probe saw on the set (and later stages use it as textured emitters).

The sphere's reflectance (radiance/probe_reflectance.py) is divided out of each probe photo first:
``relight:reflectance`` where authored (one constant per channel, at every angle, as the user said),
else a conductor Fresnel curve F(θ_i) fitted to the surfaces both the probe and its input view see,
each probe pixel divided by F at its own incidence angle θ_i. Which fit a probe takes
(``relight:radiance:reflectanceSource``):

* a capture probe with an input view and enough usable samples: its own (``estimated``; probes may
  be different balls, and each one's ratio also absorbs its photo's exposure relative to its view);
* a relighting probe (its input view is the comparison photograph I_r and must not be used), or a
  capture probe with too few usable samples: one fit to the samples of the capture probes pooled
  (``pooled``: the same physical ball is assumed). The pool holds those capture probes, of the
  ones whose reflectance is not authored, whose own curves agree
  (probe_reflectance.largest_agreeing_group: a capture with a chromium and a steel ball pools the
  majority's, and says so in a warning); where no capture probe has enough samples alone, all;
* nothing to fit: 1, an ideal mirror, with a warning naming the probe (``assumed``).

Each probe's own fit and the pooled one are reported (one report line each); the one applied is
authored on the probe (``relight:radiance:reflectance*``) with a plot of the measured ratios and
the curve.

Lat-long resolution ("auto"): a probe whose outline has radius r pixels resolves about 2 / r rad
(see backprojection.py); a lat-long map with that resolution at the equator has W = π r columns,
rounded up to a power of two and clamped to [64, 4096]: finer maps would only interpolate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pxr import Gf, Sdf, UsdGeom, UsdShade, Vt

from usdrelight.errors import StageOrderError
from usdrelight.radiance.backprojection import (FILLED_CHANNELS, SOURCE_UNKNOWN, Backprojection, ViewImage, backproject,
                                               paired_samples)
from usdrelight.radiance.latlong_registration import LatlongMaps, ProbeView, register_probe
from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.io import draw, ldr, preview
from usdrelight.io.exr import write_exr
from usdrelight.io.image_reader import read_image
from usdrelight.radiance import probe_reflectance
from usdrelight.radiance.probe_reflectance import FresnelFit
from usdrelight.stages.context import StageContext, StageReport
from usdrelight.stages.parameters import Parameter, defaults
from usdrelight.usd import lighting_prims, radiance_variants, tokens
from usdrelight.usd.capture import CalibratedProbe, ProbeData, instance_root, read_calibration

NAME = "radiance"
LAYER = "radiance.usdc"  # proxy meshes hold large arrays: crate, not text
REQUIRES = ("calibrate",)
PARAMETERS = {
    "latlong_width": Parameter(0, "lat-long width in pixels; 0: from the probe's resolution (see the module docstring)"),
    "texel_scale": Parameter(1.0, "atlas texel size relative to the probe's footprint"),
    "raycast_backend": Parameter("auto", "auto | embree | numpy"),
    "preview": Parameter(True, "write PNG previews of the stage's results"),
}
DEFAULTS = defaults(PARAMETERS)
MIN_LATLONG_WIDTH, MAX_LATLONG_WIDTH = 64, 4096
#: Above this fraction of back-facing hits the sphere centre is inside geometry or outside the scene.
MAX_BACK_FACING_FRACTION = 0.5
UINT32_NONE = np.uint32(0xFFFFFFFF)  # "no triangle" in the position map's triangle channel


def run(context: StageContext) -> StageReport:
    report = StageReport()
    capture = context.capture
    scene = SceneMesh.from_capture(capture)
    caster = RayCaster(scene, backend=context.parameters["raycast_backend"])
    views = {view.path: view for view in capture.views}
    context.progress(f"{scene.triangle_count} triangles, ray casting with {caster.backend}")
    results = []
    calibrations = {}
    for probe in capture.probes:
        calibrations[probe.path] = read_calibration(context.stage, probe)
        if calibrations[probe.path] is None:
            raise StageOrderError("probe is not calibrated", where=probe.path,
                                  fix="run 'usdrelight process --stages calibrate,radiance'")
    reflectances, pooled, members = _probe_reflectances(context, capture.probes, scene, caster, calibrations, views)
    if pooled is not None:
        report.lines.append(f"probe reflectance pooled over {', '.join(members)}: {_describe_fit(pooled)}")
        report.figures["pooled_reflectance"] = {**_fit_figures(pooled), "probes": members}
    for index, probe in enumerate(context.track(capture.probes, "probes", label=lambda p: p.path)):
        calibration = calibrations[probe.path]
        reflectance = reflectances[probe.path]
        probe_view, masked_fraction = _probe_view(probe, calibration, reflectance)
        width = _latlong_width(context.parameters["latlong_width"], probe_view.outline_radius)
        started = time.perf_counter()
        maps = register_probe(caster, scene.face_normals, probe_view, width, width // 2, up_axis=capture.up_axis)
        registration_seconds = time.perf_counter() - started
        inside = _check_sphere_center(context, probe, scene, maps)
        # Section 5.2.1 fills what the sphere did not see from the paired input view I_i. A relighting
        # probe's input view is the comparison photograph I_r (section 5.4): using it here would
        # leak the truth into the relit render that is scored against it, so relighting probes
        # back-project their own radiance only.
        fill_from_view = probe.input_view and probe.usage != tokens.USAGE_RELIGHT
        view = _view_image(views.get(probe.input_view)) if fill_from_view else None
        started = time.perf_counter()
        projected = backproject(scene, caster, probe_view, view, texel_scale=float(context.parameters["texel_scale"]))
        backprojection_seconds = time.perf_counter() - started
        report.previews += _author_reflectance(context, probe, reflectance)
        report.previews += _author_maps(context, probe, maps, masked_fraction, inside)
        report.previews += _author_atlas(context, probe, projected)
        results.append((probe, projected))
        report.lines.append(
            f"{probe.path}: {width}x{width // 2} lat-long, valid {maps.valid.mean():.1%} "
            f"(distant {maps.distant.mean():.1%}, occluded {maps.occluded.mean():.1%}), "
            f"median distortion {_finite_median(maps.distortion):.3g}, "
            f"atlas {projected.atlas.width}x{projected.atlas.height} known {projected.known_fraction:.1%}; "
            f"registration {registration_seconds:.2f} s, back-projection {backprojection_seconds:.2f} s; "
            f"{reflectance.describe()}")
        report.figures[probe.path] = {
            "latlong_size": [width, width // 2], "valid_fraction": float(maps.valid.mean()),
            "distant_fraction": float(maps.distant.mean()), "masked_photo_fraction": masked_fraction,
            "known_texel_fraction": projected.known_fraction,
            "registration_seconds": registration_seconds, "backprojection_seconds": backprojection_seconds,
            "reflectance": reflectance.figures(),
        }
    _author_proxies(context, scene, results)
    report.headline = f"{len(results)} probe(s) registered and back-projected onto {scene.triangle_count} triangles"
    return report


def _finite_median(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(np.median(finite)) if finite.size else float("nan")


# ------------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------------

def _latlong_width(requested: int, outline_radius: float) -> int:
    if requested:
        return int(requested) // 2 * 2
    width = 2 ** int(np.ceil(np.log2(max(np.pi * outline_radius, 1.0))))
    return int(np.clip(width, MIN_LATLONG_WIDTH, MAX_LATLONG_WIDTH))


def _probe_view(probe: ProbeData, calibration: CalibratedProbe, reflectance: ProbeReflectance | None = None, *,
                raw: bool = False) -> tuple[ProbeView, float]:
    """The probe photo as a ProbeView, divided by ``reflectance`` (None: the probe's
    relight:reflectance value, authored or the schema's fallback; ``raw``: by nothing)."""
    image = read_image(probe.image, probe.color_space)
    intrinsics = probe.intrinsics
    if raw:
        radiance = image.rgb
    elif reflectance is None:
        radiance = image.rgb / probe.reflectance.astype(np.float32)
    elif reflectance.fit is None:  # authored or assumed: one constant per channel
        radiance = image.rgb / reflectance.constant.astype(np.float32)
    else:
        cosine = probe_reflectance.incidence_cosine_image(intrinsics, calibration.camera_rotation,
                                                          calibration.camera_center, calibration.sphere_center,
                                                          probe.sphere_radius)
        radiance = probe_reflectance.divide_reflectance(image.rgb, cosine, reflectance.fit)
    center, radius = calibration.sphere_center_pixel, calibration.sphere_radius_pixels
    if center is None or radius is None:  # calibrate always authors them; keep a sane fallback
        from usdrelight.optics.camera import project_points

        center = project_points(calibration.sphere_center[None], intrinsics, calibration.camera_rotation,
                                calibration.camera_center)[0][0]
        radius = intrinsics.pixel_focal[0] * probe.sphere_radius / np.sqrt(
            calibration.camera_distance ** 2 - probe.sphere_radius ** 2)
    ys, xs = np.mgrid[0:image.height, 0:image.width]
    disc = (xs + 0.5 - center[0]) ** 2 + (ys + 0.5 - center[1]) ** 2 <= radius ** 2
    masked = float((~image.valid & disc).sum() / max(disc.sum(), 1))
    return ProbeView(radiance=radiance, valid=image.valid, intrinsics=intrinsics,
                     camera_rotation=calibration.camera_rotation, camera_center=calibration.camera_center,
                     sphere_center=calibration.sphere_center, sphere_radius=probe.sphere_radius,
                     outline_center=np.asarray(center, dtype=np.float64), outline_radius=float(radius)), masked


def _view_image(view) -> ViewImage | None:
    if view is None:
        return None
    image = read_image(view.image, view.color_space)
    radiance = image.rgb * np.float32(2.0 ** -view.exposure)
    return ViewImage(radiance, image.valid, view.camera.intrinsics(*view.image_size), view.camera.camera_rotation,
                     view.camera.camera_center)


def _check_sphere_center(context: StageContext, probe: ProbeData, scene: SceneMesh, maps: LatlongMaps) -> bool:
    """Warn (and invalidate the map) when S is inside geometry or outside the scene's bounds."""
    low, high = scene.bounds
    center = read_calibration(context.stage, probe).sphere_center
    outside = bool(np.any(center < low) or np.any(center > high))
    inside_geometry = maps.back_facing_fraction > MAX_BACK_FACING_FRACTION
    if outside or inside_geometry:
        why = "outside the scene's bounds" if outside else (
            f"inside geometry ({maps.back_facing_fraction:.0%} of the rays from it hit back faces)")
        context.logger.warning("%s: the calibrated sphere centre %s is %s: its radiance map is marked invalid; "
                               "check the calibration (correspondences, sphere radius, units)", probe.path,
                               np.round(center, 4).tolist(), why)
        maps.valid[:] = False
        maps.radiance[:] = 0.0
        return False
    return True


# ------------------------------------------------------------------------------------------------
# the sphere's reflectance (radiance/probe_reflectance.py; the module docstring says which probe takes which)
# ------------------------------------------------------------------------------------------------

@dataclass
class ProbeReflectance:
    """What is divided out of one probe photo, and where it comes from.

    source : tokens.REFLECTANCE_SOURCE_* (authored | estimated | pooled | assumed)
    constant : (3,) float64, the per-channel constant (authored or assumed); None where fitted
    fit : the conductor Fresnel curve applied (estimated or pooled); None where constant
    """

    source: str
    constant: np.ndarray | None = None
    fit: FresnelFit | None = None

    @property
    def normal_reflectance(self) -> np.ndarray:
        """(3,) float64: F(0°) per channel (the constant where constant)."""
        return self.constant if self.fit is None else self.fit.reflectivity

    def describe(self) -> str:
        if self.fit is None:
            return f"reflectance {self.source} {_rgb(self.constant)}"
        return f"reflectance {self.source}: {_describe_fit(self.fit)}"

    def figures(self) -> dict:
        figures = {"source": self.source, "normal_reflectance": self.normal_reflectance.tolist()}
        if self.fit is not None:
            figures.update(_fit_figures(self.fit))
        return figures


def _rgb(values) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in np.asarray(values, dtype=np.float64)) + ")"


#: Incidence angles (degrees) at which a fit's curve is reported: normal incidence, two typical
#: mid-sphere angles and the edge of what most captures measure.
REPORTED_ANGLES = (0.0, 45.0, 70.0)


def _describe_fit(fit: FresnelFit) -> str:
    values = fit.reflectance(np.cos(np.radians(REPORTED_ANGLES)))
    curve = ", ".join(f"F({a:.0f}°) {_rgb(v)}" for a, v in zip(REPORTED_ANGLES, values))
    return (f"conductor η {_rgb(fit.eta)} κ {_rgb(fit.kappa)}, {curve}, from {fit.sample_count} samples over "
            f"{fit.angle_range_degrees[0]:.0f}-{fit.angle_range_degrees[1]:.0f}°, RMS {_rgb(fit.rms)} σ")


def _fit_figures(fit: FresnelFit) -> dict:
    return {"eta": fit.eta.tolist(), "kappa": fit.kappa.tolist(), "normal_reflectance": fit.reflectivity.tolist(),
            "edge_tint": fit.edge_tint.tolist(), "rms": fit.rms.tolist(), "samples": fit.sample_count,
            "angle_range_degrees": fit.angle_range_degrees.tolist()}


@dataclass
class _Samples:
    """One capture probe's usable probe/view samples: cos θ_i (n,), probe and view radiance (n, 3)."""

    cosine: np.ndarray
    probe: np.ndarray
    view: np.ndarray


def _probe_reflectances(context: StageContext, probes: list[ProbeData], scene: SceneMesh, caster: RayCaster,
                        calibrations: dict[str, CalibratedProbe], views: dict
                        ) -> tuple[dict[str, ProbeReflectance], FresnelFit | None, list[str]]:
    """Each probe's :class:`ProbeReflectance` (module docstring), the pooled fit (None: none) and
    the probes pooled in it. With every reflectance authored nothing is measured (nor read)."""
    result = {probe.path: ProbeReflectance(tokens.REFLECTANCE_SOURCE_AUTHORED, constant=probe.reflectance)
              for probe in probes if probe.reflectance_authored}
    if len(result) == len(probes):
        return result, None, []  # every reflectance authored: nothing to measure
    samples: dict[str, _Samples] = {}
    for probe in probes:
        if probe.reflectance_authored or probe.usage == tokens.USAGE_RELIGHT or views.get(probe.input_view) is None:
            continue  # a relighting probe's view is the comparison photograph I_r: never used
        context.progress(f"{probe.path}: measuring the sphere's reflectance against {probe.input_view}")
        samples[probe.path] = _reflectance_samples(context, scene, caster, probe, calibrations[probe.path],
                                                   views[probe.input_view])
    own = {path: probe_reflectance.fit_conductor_fresnel(
        probe_reflectance.ratio_bins(s.cosine, s.probe, s.view)) for path, s in samples.items()}
    # the pool: the capture probes whose own curves agree (one ball; a probe of another ball stays
    # out), or, where no probe could be fitted alone, all of them together
    fitted = [path for path in samples if own[path] is not None]
    members = [fitted[i] for i in probe_reflectance.largest_agreeing_group(
        [own[path] for path in fitted], np.array([samples[path].cosine.size for path in fitted]))] if fitted \
        else list(samples)
    pooled = None
    if members:
        pooled = probe_reflectance.fit_conductor_fresnel(probe_reflectance.ratio_bins(
            *(np.concatenate([getattr(samples[path], name) for path in members]) for name in ("cosine", "probe", "view"))))
    others = [path for path in fitted if path not in members]
    if others:
        context.logger.warning(
            "the capture probes' spheres differ: %s reflect(s) unlike %s (another ball?) and keep(s) its own fit; "
            "the pooled reflectance, used by relighting probes and probes with too few samples, is fitted to %s "
            "only: author %s on a relighting probe whose ball is another", ", ".join(others), ", ".join(members),
            ", ".join(members), tokens.REFLECTANCE)
    for probe in probes:
        if probe.reflectance_authored:
            continue
        fit = own.get(probe.path)
        if fit is not None:
            result[probe.path] = ProbeReflectance(tokens.REFLECTANCE_SOURCE_ESTIMATED, fit=fit)
            continue
        why = ("a relighting probe's input view is its comparison photograph" if probe.usage == tokens.USAGE_RELIGHT
               else "it has no input view" if probe.path not in samples
               else f"too few usable samples ({samples[probe.path].cosine.size}) against its input view")
        if pooled is not None:
            result[probe.path] = ProbeReflectance(tokens.REFLECTANCE_SOURCE_POOLED, fit=pooled)
            context.logger.info("%s: %s not authored and %s: the reflectance pooled over %s is used (the same "
                                "sphere assumed)", probe.path, tokens.REFLECTANCE, why, ", ".join(members))
        else:
            result[probe.path] = ProbeReflectance(tokens.REFLECTANCE_SOURCE_ASSUMED, constant=np.ones(3))
            context.logger.warning(
                "%s: relight:reflectance is not authored and cannot be estimated (%s; no capture probe has enough "
                "surfaces seen by both it and its input view): the sphere is taken as an ideal mirror (1, 1, 1), "
                "which makes radiance and albedos too dark for a chrome ball (reflectance ~0.55-0.65); author "
                "%s on the probe (measured, or from the ball's maker)", probe.path, why, tokens.REFLECTANCE)
    return result, pooled, members


def _reflectance_samples(context: StageContext, scene: SceneMesh, caster: RayCaster, probe: ProbeData,
                         calibration: CalibratedProbe, view) -> _Samples:
    """The raw probe photo and its input view at the surfaces both see (backprojection.paired_samples)."""
    probe_view, _ = _probe_view(probe, calibration, raw=True)
    paired = paired_samples(scene, caster, probe_view, _view_image(view),
                            texel_scale=float(context.parameters["texel_scale"]))
    cosine = probe_reflectance.incidence_cosines(paired.reflection_points, calibration.camera_center,
                                                 calibration.sphere_center)
    use = probe_reflectance.usable_samples(paired.probe_radiance, paired.view_radiance,
                                           paired.valid & np.isfinite(cosine))
    return _Samples(cosine[use], paired.probe_radiance[use].astype(np.float64),
                    paired.view_radiance[use].astype(np.float64))


def _author_reflectance(context: StageContext, probe: ProbeData, reflectance: ProbeReflectance) -> list:
    prim = context.stage.GetPrimAtPath(probe.path)
    names = Sdf.ValueTypeNames
    prim.CreateAttribute(tokens.RADIANCE_REFLECTANCE, names.Color3f, custom=False).Set(
        Gf.Vec3f(*map(float, reflectance.normal_reflectance)))
    prim.CreateAttribute(tokens.RADIANCE_REFLECTANCE_SOURCE, names.Token, custom=False).Set(reflectance.source)
    fit = reflectance.fit
    if fit is None:
        return []
    prim.CreateAttribute(tokens.RADIANCE_REFLECTANCE_ETA, names.Float3, custom=False).Set(Gf.Vec3f(*map(float, fit.eta)))
    prim.CreateAttribute(tokens.RADIANCE_REFLECTANCE_KAPPA, names.Float3, custom=False).Set(
        Gf.Vec3f(*map(float, fit.kappa)))
    prim.CreateAttribute(tokens.RADIANCE_REFLECTANCE_SAMPLES, names.Int, custom=False).Set(int(fit.sample_count))
    prim.CreateAttribute(tokens.RADIANCE_REFLECTANCE_ANGLE_RANGE, names.Float2, custom=False).Set(
        Gf.Vec2f(*map(float, fit.angle_range_degrees)))
    if not context.parameters["preview"]:
        return []
    path, asset = context.asset(f"{_asset_stem(probe)}_reflectance.png")
    write_reflectance_plot(path, fit)
    prim.CreateAttribute(tokens.RADIANCE_REFLECTANCE_PLOT, names.Asset, custom=False).Set(Sdf.AssetPath(asset))
    return [context.asset_dir / path.name]


#: The reflectance plot: size in pixels, margin around the axes, and its vertical range (F up to
#: 1.2 leaves room for ratios a little above 1 near the rim).
PLOT_SIZE, PLOT_MARGIN, PLOT_MAX = (540, 360), 24, 1.2
#: Per channel colours (8-bit sRGB) of the plot's dots and curves.
PLOT_COLORS = ((230, 60, 60), (60, 200, 60), (70, 110, 255))


def write_reflectance_plot(path, fit: FresnelFit) -> None:
    """A PNG of the fit: each bin's measured ratio (dots, per channel) and the fitted curve (lines)
    against the incidence angle, 0-90° left to right, 0-:data:`PLOT_MAX` bottom to top, grid lines
    every 10° and 0.2."""
    width, height = PLOT_SIZE
    image = np.full((height, width, 3), 24, dtype=np.uint8)

    def to_pixels(angle, value):
        x = PLOT_MARGIN + np.asarray(angle) / 90.0 * (width - 2 * PLOT_MARGIN)
        y = height - PLOT_MARGIN - np.asarray(value) / PLOT_MAX * (height - 2 * PLOT_MARGIN)
        return np.stack([x, y], axis=-1)

    for angle in range(0, 91, 10):
        draw.draw_polyline(image, to_pixels([angle, angle], [0.0, PLOT_MAX]), (70, 70, 70))
    for value in np.arange(0.0, PLOT_MAX + 1e-9, 0.2):
        draw.draw_polyline(image, to_pixels([0.0, 90.0], [value, value]), (110, 110, 110) if value in (0.0, 1.0)
                           else (70, 70, 70))
    angles = np.linspace(0.0, 90.0, 181)
    curve = fit.reflectance(np.cos(np.radians(angles)))
    usable = fit.bins.usable()
    for c, color in enumerate(PLOT_COLORS):
        draw.draw_polyline(image, to_pixels(angles, curve[:, c]), color)
        dots = to_pixels(fit.bins.angle_degrees[usable[:, c]], np.minimum(fit.bins.ratio[usable[:, c], c], PLOT_MAX))
        draw.draw_markers(image, dots, color, size=2, shape="square")
    ldr.write_png(path, image)


# ------------------------------------------------------------------------------------------------
# lat-long maps
# ------------------------------------------------------------------------------------------------

def _asset_stem(probe: ProbeData) -> str:
    return probe.path.strip("/").replace("/", "_")


def _author_maps(context: StageContext, probe: ProbeData, maps: LatlongMaps, masked_fraction: float, inside: bool):
    stem = _asset_stem(probe)
    prim = context.stage.GetPrimAtPath(probe.path)
    valid = maps.valid.astype(np.float32)

    def asset(name: str) -> tuple:
        return context.asset(f"{stem}_{name}")

    path, latlong_asset = asset("latlong.exr")
    write_exr(path, np.dstack([maps.radiance, valid]))
    path, naive_asset = asset("naive_latlong.exr")
    write_exr(path, np.dstack([maps.naive_radiance, maps.naive_valid.astype(np.float32)]))
    position = np.where(maps.hit[..., None], maps.position, 0.0).astype(np.float32)
    triangle = np.where(maps.hit, maps.triangle, 0).astype(np.uint32)
    triangle[~maps.hit] = UINT32_NONE
    path, position_asset = asset("position_map.exr")
    write_exr(path, {"R": position[..., 0], "G": position[..., 1], "B": position[..., 2],
                     "A": maps.hit.astype(np.float32), "triangle": triangle,
                     "probe_x": maps.probe_pixel[..., 0].astype(np.float32),
                     "probe_y": maps.probe_pixel[..., 1].astype(np.float32),
                     "distant": maps.distant.astype(np.float32)})
    path, distortion_asset = asset("distortion.exr")
    write_exr(path, {"Y": maps.distortion.astype(np.float32)})

    names = Sdf.ValueTypeNames
    for token, value in ((tokens.RADIANCE_LATLONG, latlong_asset), (tokens.RADIANCE_NAIVE_LATLONG, naive_asset),
                         (tokens.RADIANCE_POSITION_MAP, position_asset), (tokens.RADIANCE_DISTORTION, distortion_asset)):
        prim.CreateAttribute(token, names.Asset, custom=False).Set(Sdf.AssetPath(value))
    prim.CreateAttribute(tokens.RADIANCE_VALID_FRACTION, names.Float, custom=False).Set(float(maps.valid.mean()))
    prim.CreateAttribute(tokens.RADIANCE_DISTANT_FRACTION, names.Float, custom=False).Set(float(maps.distant.mean()))
    prim.CreateAttribute(tokens.RADIANCE_MASKED_PHOTO_FRACTION, names.Float, custom=False).Set(masked_fraction)

    if not context.parameters["preview"]:
        return []
    exposure = preview.auto_exposure(maps.radiance, maps.valid) if maps.valid.any() else 0.0
    preview.write_preview_png(asset("latlong.png")[0], maps.radiance, exposure=exposure, mask=maps.valid)
    preview.write_preview_png(asset("naive_latlong.png")[0], maps.naive_radiance, exposure=exposure,
                              mask=maps.naive_valid)
    finite = np.isfinite(maps.distortion)
    preview.write_false_color_png(asset("distortion.png")[0], np.where(finite, maps.distortion, 0.0), mask=finite)
    preview.write_false_color_png(asset("distance.png")[0], np.where(maps.hit, maps.distance, 0.0), mask=maps.hit)
    return [context.asset_dir / f"{stem}_{name}.png" for name in ("latlong", "naive_latlong", "distortion", "distance")]


def _author_atlas(context: StageContext, probe: ProbeData, projected: Backprojection) -> None:
    stem = _asset_stem(probe)
    known = (projected.source != SOURCE_UNKNOWN)
    path, atlas_asset = context.asset(f"{stem}_atlas.exr")
    channels = {"R": projected.radiance[..., 0], "G": projected.radiance[..., 1], "B": projected.radiance[..., 2],
                "A": known.astype(np.float32), "source": projected.source.astype(np.uint32)}
    if projected.filled_radiance is not None:  # an estimate for the unknown texels (backprojection.fill_unknown)
        filled = np.concatenate([projected.filled_radiance, projected.filled_valid[..., None]], axis=2)
        channels.update({name: filled[..., c].astype(np.float32) for c, name in enumerate(FILLED_CHANNELS)})
    write_exr(path, channels)
    prim = context.stage.GetPrimAtPath(probe.path)
    prim.CreateAttribute(tokens.RADIANCE_ATLAS, Sdf.ValueTypeNames.Asset, custom=False).Set(Sdf.AssetPath(atlas_asset))
    prim.CreateAttribute(tokens.RADIANCE_KNOWN_TEXEL_FRACTION, Sdf.ValueTypeNames.Float, custom=False).Set(
        projected.known_fraction)
    if not context.parameters["preview"]:
        return []
    exposure = preview.auto_exposure(projected.radiance, known) if known.any() else 0.0
    preview.write_preview_png(context.asset(f"{stem}_atlas.png")[0], projected.radiance, exposure=exposure, mask=known)
    return [context.asset_dir / f"{stem}_atlas.png"]


# ------------------------------------------------------------------------------------------------
# proxy meshes: what usdview shows and what the renderer will use as textured emitters
# ------------------------------------------------------------------------------------------------

def _prim_name(path: str) -> str:
    return Sdf.Path(path).name


def _author_proxies(context: StageContext, scene: SceneMesh, results: list[tuple[ProbeData, Backprojection]]) -> None:
    """The VariantSet ``relightRadiance`` on the default prim (see usd/radiance_variants.py)."""
    stage = context.stage
    holder = radiance_variants.variant_prim(stage)
    root_path = radiance_variants.proxy_root(stage)
    root = UsdGeom.Xform.Define(stage, root_path)
    root.SetResetXformStack(True)  # proxies are in world space
    variant_set = holder.GetVariantSets().AddVariantSet(tokens.RADIANCE_VARIANT_SET)
    variant_set.AddVariant(tokens.RADIANCE_VARIANT_NONE)
    for probe, projected in results:
        name = _prim_name(probe.path)
        variant_set.AddVariant(name)
        variant_set.SetVariantSelection(name)
        with variant_set.GetVariantEditContext():
            _author_probe_proxies(context, scene, root_path.AppendChild(name), probe, projected)
            for mesh_path in scene.mesh_paths:  # the proxies coincide with them
                # an instance proxy cannot be edited: its instance is hidden (all of whose meshes have proxies)
                prim = stage.GetPrimAtPath(mesh_path)
                UsdGeom.Imageable(instance_root(prim) or prim).CreateVisibilityAttr().Set(UsdGeom.Tokens.invisible)
    # The set as modelled by default: select a probe in usdview to see what it saw on the set.
    variant_set.SetVariantSelection(tokens.RADIANCE_VARIANT_NONE)


def _author_probe_proxies(context: StageContext, scene: SceneMesh, group_path: Sdf.Path, probe: ProbeData,
                          projected: Backprojection) -> None:
    stage = context.stage
    UsdGeom.Scope.Define(stage, group_path)
    material = lighting_prims.emission_material(stage, group_path.AppendChild("RadianceMaterial"),
                                  stage.GetPrimAtPath(probe.path).GetAttribute(tokens.RADIANCE_ATLAS).Get().path)
    corner_uvs = projected.atlas.corner_uvs()
    for mesh_index, mesh_path in enumerate(scene.mesh_paths):
        ids = np.arange(scene.mesh_offsets[mesh_index], scene.mesh_offsets[mesh_index + 1])
        mesh = UsdGeom.Mesh.Define(stage, group_path.AppendChild(_prim_name(mesh_path)))
        points = scene.triangle_vertices[ids].reshape(-1, 3).astype(np.float32)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(ids.size, 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.arange(points.shape[0], dtype=np.int32)))
        mesh.CreateDoubleSidedAttr(True)
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*points.min(axis=0).tolist()), Gf.Vec3f(*points.max(axis=0).tolist())]))
        primvars = UsdGeom.PrimvarsAPI(mesh)
        primvars.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying).Set(
            Vt.Vec2fArray.FromNumpy(corner_uvs[ids].reshape(-1, 2)))
        primvars.CreatePrimvar("relight:radiance", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.uniform).Set(
            Vt.Vec3fArray.FromNumpy(projected.triangle_radiance[ids]))
        primvars.CreatePrimvar("relight:radianceSource", Sdf.ValueTypeNames.UCharArray, UsdGeom.Tokens.uniform).Set(
            Vt.UCharArray.FromNumpy(projected.triangle_source[ids]))
        prim = mesh.GetPrim()
        prim.ApplyAPI(tokens.RADIANCE_PROXY_API)
        prim.CreateRelationship(tokens.RADIANCE_SOURCE_MESH, custom=False).SetTargets([Sdf.Path(mesh_path)])
        prim.CreateRelationship(tokens.RADIANCE_PROBE_REL, custom=False).SetTargets([Sdf.Path(probe.path)])
        UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)
