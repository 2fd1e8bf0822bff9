"""The capture family as a test world: generate a variant, process it, score every stage against its truth.

One row per (variant, seed) of issue 18's matrix (tests/test_family_matrix.py at :data:`CI_QUALITY`,
tests/bench/bench_matrix.py at full quality):

* **calibration**: per probe, |S − S_true| in metres (exact clicks; the generator's correspondences);
* **registration**: per probe, the median distance between a lat-long pixel's scene point and the
  point its chosen probe pixel reflects in truth (:func:`usdrelight.samplegen.scoring.score_registration`);
* **albedo**: per estimated cluster, the Material's ``relight:estimate:status``, the status the truth
  expects (``expected_status``; absent: ``estimated``), and the largest |ρ − ρ_true| over R, G, B;
  also the largest value of any authored albedo (``diffuseColor`` and ``primvars:relight:albedo``),
  and whether any is NaN -- an albedo above 1 or a NaN is a bug, never an output;
* **unexplained triangles**: on a capture whose truth lists the triangles lit by a sun its probe did
  not see, the share of the stage's unexplained triangles (refined ids mapped to their modelled
  parents) that are in that list -- ``unexplained`` must be used only where the light was never
  captured;
* **relit comparison view**: the relight stage's render of the relighting probe's paired view
  (a photograph no stage reads) against that photograph, on the surfaces of the ``estimated``
  clusters: the median per-triangle relative error and the mean over 8 x 8-pixel blocks
  (:func:`usdrelight.io.compare.block_relative_error`).

All lengths are in metres (the truth's frame), whatever the stage's units.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

#: The CI matrix's capture quality: the quick image sizes doubled (views 160 x 120, probes 192 px,
#: so that a 0.8 m ceiling lamp spans several probe pixels) at 64 samples per pixel.
CI_QUALITY = {"quick": True, "scale": 2.0, "spp": 64}
#: The CI matrix's processing parameters: the relight stage's scored renders at 64 spp and its
#: unscored ones at 1 (only looked at), previews off.
CI_PARAMETERS = {"relight.score_spp": 64, "relight.spp": 1, "relight.preview": False,
                 "materials.preview": False, "radiance.preview": False, "calibrate.preview": False}
#: The relit comparison view is scored in blocks of this many pixels a side (issue 18).
BLOCK_PIXELS = 8


@dataclass
class CaptureScore:
    """The matrix row of one processed capture (see the module docstring)."""

    variant: str
    seed: int
    calibration_m: dict = field(default_factory=dict)  # probe name -> |S - S_true|
    registration_m: dict = field(default_factory=dict)  # probe name -> median truth distance
    clusters: dict = field(default_factory=dict)  # name -> {status, expected, error, albedo, truth}
    max_albedo: float = float("nan")  # largest authored albedo value (diffuseColor, face primvar)
    nan_albedo: bool = False  # some authored albedo is NaN
    unexplained_triangles: int = 0  # modelled triangles with a view's estimate left out as unexplained
    unexplained_confirmed: float = float("nan")  # share of them the truth says a sun lit unseen
    relit_triangle_median: float = float("nan")
    relit_block_mean: float = float("nan")
    seconds: dict = field(default_factory=dict)  # stage -> seconds

    def as_dict(self) -> dict:
        return asdict(self)


def generate(variant: str, out_dir, *, seed: int, quality: dict | None = None) -> Path:
    """Generate ``variant`` (a name of :data:`usdrelight.samplegen.SAMPLES`) into ``out_dir``;
    returns its stage.usda. quality : generator keywords (default :data:`CI_QUALITY`)."""
    from usdrelight.samplegen import SAMPLES

    return Path(SAMPLES[variant](Path(out_dir), seed=seed, **(CI_QUALITY if quality is None else quality)))


def process_and_score(stage_path, *, variant: str, seed: int, parameters: dict | None = None,
                      stages: list[str] | None = None) -> CaptureScore:
    """Run the stages (default: every one) on ``stage_path`` (:func:`usdrelight.pipeline.process`,
    ``parameters`` default :data:`CI_PARAMETERS`) and score the result (:func:`score`; without the
    relight stage the relit figures are NaN)."""
    from usdrelight.pipeline import process

    result = process(stage_path, stages=stages, parameters=dict(CI_PARAMETERS if parameters is None else parameters))
    row = score(Path(stage_path).parent, result.result_path, variant=variant, seed=seed)
    row.seconds = {o.name: float(o.seconds) for o in result.outcomes}
    materials = next((o.report for o in result.outcomes if o.name == "materials"), None)
    if materials is not None:
        row.unexplained_triangles, row.unexplained_confirmed = _unexplained(Path(stage_path).parent, result.result_path,
                                                                            materials)
    return row


def score(sample_dir: Path, result_path: Path, *, variant: str, seed: int) -> CaptureScore:
    """The matrix row of a processed capture (module docstring); reads only the result and the truth."""
    from pxr import Usd

    import usdrelight  # noqa: F401  (registers the schemas)
    from usdrelight.samplegen import scoring
    from usdrelight.usd.capture import read_calibration, read_capture

    sample_dir = Path(sample_dir)
    truth = scoring.load_truth(sample_dir)
    stage = Usd.Stage.Open(os.fspath(result_path))
    capture = read_capture(stage)
    row = CaptureScore(variant, seed)
    for probe in capture.probes:
        name, entry = scoring.probe_truth(truth, probe.path)
        calibration = read_calibration(stage, probe)
        if calibration is not None:
            center = scoring.stage_points_to_truth(truth, calibration.sphere_center[None])[0]
            row.calibration_m[name] = float(np.linalg.norm(center - np.asarray(entry["sphere_center"])))
        registration = _registration(sample_dir, stage, probe, entry)
        if registration is not None:
            row.registration_m[name] = registration
    row.clusters, row.max_albedo, row.nan_albedo = _albedos(stage, truth)
    row.relit_triangle_median, row.relit_block_mean = _relit(stage, capture, row.clusters)
    return row


def _registration(sample_dir: Path, stage, probe, entry: dict) -> float | None:
    from usdrelight.io.exr import read_exr
    from usdrelight.samplegen import scoring
    from usdrelight.usd import tokens

    attribute = stage.GetPrimAtPath(probe.path).GetAttribute(tokens.RADIANCE_POSITION_MAP)
    if not attribute or attribute.Get() is None:
        return None
    image = read_exr(attribute.Get().resolvedPath)
    position = np.dstack([image.channels[c] for c in "RGB"]).astype(np.float64)
    pixels = np.dstack([image.channels["probe_x"], image.channels["probe_y"]]).astype(np.float64)
    valid = (image.channels["A"] > 0.5) & np.isfinite(pixels[..., 0])
    return scoring.score_registration(sample_dir, entry, position, pixels, valid).median_m


def _albedos(stage, truth: dict) -> tuple[dict, float, bool]:
    from pxr import Usd, UsdGeom, UsdShade

    from usdrelight.usd import tokens

    clusters, values = {}, []
    for prim in Usd.PrimRange(stage.GetPseudoRoot()):
        if prim.HasAPI(tokens.MATERIAL_ESTIMATE_API):
            name = prim.GetAttribute(tokens.MATERIAL_CLUSTER).Get()
            status_attribute = prim.GetAttribute(tokens.ESTIMATE_STATUS)
            status = status_attribute.Get() if status_attribute else None
            true = truth["materials"].get(name, {})
            entry = {"status": status, "expected": true.get("expected_status", tokens.ESTIMATE_STATUS_ESTIMATED),
                     "truth": true.get("albedo"), "albedo": None, "error": float("nan")}
            shader = stage.GetPrimAtPath(prim.GetPath().AppendChild("PreviewSurface"))
            if shader:
                value = np.asarray(UsdShade.Shader(shader).GetInput("diffuseColor").Get(), dtype=np.float64)
                values.append(value)
                entry["albedo"] = value.tolist()
                if true.get("albedo") is not None:
                    entry["error"] = float(np.abs(value - np.asarray(true["albedo"])).max())
            clusters[name] = entry
        elif prim.IsA(UsdGeom.Mesh):
            primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("relight:albedo")
            if primvar and primvar.Get() is not None:
                values.append(np.asarray(primvar.Get(), dtype=np.float64).reshape(-1))
    flat = np.concatenate([np.ravel(v) for v in values]) if values else np.zeros(0)
    return clusters, float(np.nanmax(flat)) if flat.size and np.isfinite(flat).any() else float("nan"), \
        bool(np.isnan(flat).any())


def _relit(stage, capture, clusters: dict) -> tuple[float, float]:
    """(median per-triangle, mean 8 x 8 block) relative error of the relighting probe's scored render."""
    from usdrelight.io import compare
    from usdrelight.io.exr import read_exr
    from usdrelight.io.image_reader import read_image
    from usdrelight.usd import lighting as lighting_usd
    from usdrelight.usd import tokens

    if not lighting_usd.authored_lightings(stage):
        return float("nan"), float("nan")
    lighting = next((entry for entry in lighting_usd.find_lightings(stage)
                     if entry.usage == tokens.USAGE_RELIGHT and entry.input_view), None)
    view = next((v for v in capture.views if lighting is not None and v.path == lighting.input_view), None)
    if view is None:
        return float("nan"), float("nan")
    with lighting_usd.lighting_selected(stage, lighting.name):
        render = stage.GetPrimAtPath(lighting_usd.renders_scope(stage).AppendChild(view.path.rsplit("/", 1)[-1]))
        image = read_exr(render.GetAttribute(tokens.RENDER_IMAGE).Get().resolvedPath).rgb()
        ids = read_exr(render.GetAttribute(tokens.SCORE_ERROR_IMAGE).Get().resolvedPath).channels["triangle"]
    photo = read_image(view.image, view.color_space)
    radiance = photo.rgb * np.float32(2.0 ** -view.exposure)
    if radiance.shape != image.shape:
        return float("nan"), float("nan")
    ids = ids.astype(np.int64)
    estimated = _estimated_cluster_triangles(stage, capture, clusters)
    on = (ids >= 0) & (ids < estimated.size) & estimated[np.clip(ids, 0, estimated.size - 1)] & photo.valid
    triangle = compare.triangle_relative_error(image, radiance, on, ids)
    return float(triangle), compare.block_relative_error(image, radiance, on, BLOCK_PIXELS)


def _estimated_cluster_triangles(stage, capture, clusters: dict) -> np.ndarray:
    """(T,) bool: the triangles of the meshes of ``estimated`` clusters (the composed stage's ids)."""
    from pxr import Sdf

    from usdrelight.scene.scene_mesh import SceneMesh
    from usdrelight.usd import tokens

    scene = SceneMesh.from_capture(capture)
    wanted = {name for name, entry in clusters.items() if entry["status"] == tokens.ESTIMATE_STATUS_ESTIMATED}
    mask = np.zeros(scene.triangle_count, dtype=bool)
    for index, mesh in enumerate(capture.meshes):
        if mesh.role == tokens.ROLE_ESTIMATE and (mesh.material_cluster or Sdf.Path(mesh.path).name) in wanted:
            mask[scene.mesh_offsets[index]:scene.mesh_offsets[index + 1]] = True
    return mask


def _unexplained(sample_dir: Path, result_path: Path, report) -> tuple[int, float]:
    """(modelled triangles some view's estimate was left out of as unexplained, share of them the truth
    lists as lit by a sun that condition's probe did not see); (0, nan) without any."""
    from pxr import Usd

    from usdrelight.samplegen import scoring
    from usdrelight.samplegen.tessellation import modelled_triangle

    truth = scoring.load_truth(sample_dir)
    lost = report.figures.get("unexplained_triangles") or {}
    if not any(lost.values()):
        return 0, float("nan")
    stage = Usd.Stage.Open(os.fspath(result_path))
    parents = _modelled_parents(stage)
    levels = (truth.get("tessellation") or {}).get("levels", 0)  # a scan-like capture: truth's ids are modelled
    total, confirmed = 0, 0
    for view_path, refined_ids in lost.items():
        condition = view_path.rsplit("/", 1)[-1]
        sunlit = (truth["conditions"].get(condition, {}).get("sun") or {}).get("sunlit_triangles", [])
        modelled = np.unique(modelled_triangle(parents[np.asarray(refined_ids, dtype=np.int64)], levels))
        total += modelled.size
        confirmed += int(np.isin(modelled, np.asarray(sunlit, dtype=np.int64)).sum())
    return total, confirmed / max(total, 1)


def _modelled_parents(stage) -> np.ndarray:
    """(T,) the modelled (unrefined) global triangle id of every triangle of the composed stage."""
    from pxr import UsdGeom

    from usdrelight.scene.scene_mesh import SceneMesh
    from usdrelight.usd import tokens
    from usdrelight.usd.capture import read_capture

    capture = read_capture(stage)
    scene = SceneMesh.from_capture(capture)
    parents = np.arange(scene.triangle_count)
    modelled_offset = 0
    for index, mesh in enumerate(capture.meshes):
        prim = stage.GetPrimAtPath(mesh.path)
        count = scene.mesh_offsets[index + 1] - scene.mesh_offsets[index]
        primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar(tokens.PARENT_TRIANGLE_PRIMVAR)
        local = np.arange(count)
        modelled_count = count
        if prim.HasAPI(tokens.REFINED_MESH_API) and primvar and primvar.Get() is not None:
            local = np.asarray(primvar.Get(), dtype=np.int64)[mesh.triangle_faces]
            modelled_count = int(local.max()) + 1 if local.size else 0
        parents[scene.mesh_offsets[index]:scene.mesh_offsets[index + 1]] = modelled_offset + local
        modelled_offset += modelled_count
    return parents


#: The noisy-click case of issue 18: 1 px of Gaussian noise per axis on every click, and two clicks
#: moved this far (pixels, along both axes) as mis-clicks.
CLICK_NOISE_PX = 1.0
MISCLICK_PX = 40.0


def perturb_clicks(capture_layer, rng: np.random.Generator, *, noise_px: float = CLICK_NOISE_PX,
                   misclicks: tuple[int, ...] = (3, 11), misclick_px: float = MISCLICK_PX) -> None:
    """Add Gaussian noise (``noise_px`` per axis) to every probe's clicks
    (``relight:correspondences:imagePoints``) in the capture layer file ``capture_layer``, and move
    the clicks ``misclicks`` by ``misclick_px`` along both axes (random signs); saves the layer."""
    from pxr import Sdf, Usd, Vt

    from usdrelight.usd import tokens

    layer = Sdf.Layer.FindOrOpen(os.fspath(capture_layer))
    stage = Usd.Stage.Open(layer)
    for prim in stage.TraverseAll():  # the capture layer alone holds the probes under an over
        if prim.GetTypeName() == tokens.LIGHT_PROBE:
            attribute = prim.GetAttribute(tokens.IMAGE_POINTS)
            points = np.asarray(attribute.Get(), dtype=np.float64)
            points += rng.normal(0.0, noise_px, points.shape)
            for index in misclicks:
                points[index] += rng.choice([-1, 1], 2) * misclick_px
            attribute.Set(Vt.Vec2fArray.FromNumpy(points.astype(np.float32)))
    layer.Save()


def noisy_click_calibration(sample_dir, out_dir, *, seed: int) -> dict:
    """Calibrate a copy of a capture whose clicks have :data:`CLICK_NOISE_PX` of noise and two
    mis-clicks (the 4th and the 12th of each probe) and score it: per probe name, the sphere-centre
    error (metres), the Cramér–Rao bound's √trace Cov(S) for that noise at the true pose without an
    outline (:func:`usdrelight.calibration.probe_pose.sphere_center_lower_bound`; metres), and whether
    both mis-clicks were flagged in ``relight:calibration:inliers``. Copies ``sample_dir`` (without
    its outputs) into ``out_dir``."""
    import shutil

    from pxr import Usd

    import usdrelight  # noqa: F401  (registers the schemas)
    from usdrelight.optics.camera import Intrinsics
    from usdrelight.calibration.probe_pose import sphere_center_lower_bound
    from usdrelight.pipeline import process
    from usdrelight.samplegen import scoring
    from usdrelight.usd import tokens
    from usdrelight.usd.capture import read_calibration, read_capture

    out_dir = Path(out_dir)
    shutil.copytree(sample_dir, out_dir, ignore=shutil.ignore_patterns("*.usdrelight"))
    misclicks = (3, 11)
    perturb_clicks(out_dir / "capture.usda", np.random.default_rng(seed), misclicks=misclicks)
    result = process(out_dir / "stage.usda", stages=["calibrate"], parameters={"calibrate.preview": False})
    stage = Usd.Stage.Open(os.fspath(result.result_path))
    truth = scoring.load_truth(out_dir)
    rows = {}
    for probe in read_capture(stage).probes:
        name, entry = scoring.probe_truth(truth, probe.path)
        calibration = read_calibration(stage, probe)
        center = scoring.stage_points_to_truth(truth, calibration.sphere_center[None])[0]
        camera, lens = entry["camera"], entry["intrinsics"]
        rotation = np.asarray(camera["rotation"], dtype=np.float64)
        intrinsics = Intrinsics(float(lens["focal_length"]), float(lens["horizontal_aperture"]),
                                float(lens["vertical_aperture"]), int(lens["width"]), int(lens["height"]))
        scene_points = scoring.stage_points_to_truth(truth, probe.scene_points)
        bound = sphere_center_lower_bound(scene_points, intrinsics, rotation, np.asarray(camera["center"]),
                                          np.asarray(entry["sphere_center"]), float(entry["sphere_radius"]),
                                          noise_px=CLICK_NOISE_PX)
        inliers = np.asarray(stage.GetPrimAtPath(probe.path).GetAttribute(tokens.INLIERS).Get(), dtype=bool)
        rows[name] = {"error_m": float(np.linalg.norm(center - np.asarray(entry["sphere_center"]))),
                      "bound_m": float(np.sqrt(np.trace(bound))),
                      "misclicks_flagged": bool(not inliers[list(misclicks)].any())}
    return rows


def write_rows(path, rows: list[CaptureScore]) -> None:
    """The rows as JSON (one object per capture)."""
    Path(path).write_text(json.dumps([row.as_dict() for row in rows], indent=1) + "\n")


def table(rows: list[CaptureScore]) -> str:
    """One markdown table: variant × (calibration, registration, worst estimated albedo error,
    statuses, max albedo, relit per-triangle and block errors, seconds)."""
    lines = ["| variant | seed | S error max (mm) | registration median (mm) | worst albedo error | "
             "statuses (got / expected) | max albedo | relit per triangle | relit 8x8 blocks | seconds |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        errors = [c["error"] for c in row.clusters.values() if c["status"] == "estimated" and np.isfinite(c["error"])]
        statuses = ", ".join(f"{n}: {c['status']}" + ("" if c["status"] == c["expected"] else f" (want {c['expected']})")
                             for n, c in sorted(row.clusters.items()) if c["status"] != "estimated"
                             or c["expected"] != "estimated") or "all estimated"
        lines.append(
            f"| {row.variant} | {row.seed} | {1e3 * max(row.calibration_m.values(), default=float('nan')):.2f} | "
            f"{1e3 * float(np.median(list(row.registration_m.values()))) if row.registration_m else float('nan'):.2f} | "
            f"{max(errors, default=float('nan')):.3f} | {statuses} | {row.max_albedo:.3f} | "
            f"{100 * row.relit_triangle_median:.1f} % | {100 * row.relit_block_mean:.1f} % | "
            + (f"{sum(row.seconds.values()):.0f} |" if row.seconds else "– |"))
    return "\n".join(lines)


def timed(function, *args, **kwargs):
    """(result, seconds) of ``function(*args, **kwargs)``."""
    started = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - started
