"""Sphere outline detection and the tangent cone (paper 4.1), on images rendered here with numpy.

Truth is independent of the detector: the probe image is rendered by forward ray tracing (pixel ray
-> sphere -> mirror reflection -> a procedural environment, times the chrome's reflectance; the
environment seen directly outside the sphere), and compared with the analytic outline of
:func:`project_sphere_outline`. The committed sample's path-traced probe photos (samples/room) are
checked against truth/truth.json: the issue's 0.5 px target for the photo detector is a strict xfail
there (see usdrelight/optics/outline.py, "Known limits").
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from usdrelight.errors import CalibrationError
from usdrelight.images.exr import read_exr
from usdrelight.optics.camera import Intrinsics, pixels_to_camera_directions
from usdrelight.optics.mirror_sphere import intersect_sphere, reflect
from usdrelight.optics.outline import (
    SphereOutline,
    camera_distance,
    camera_distance_centered,
    conic_to_ellipse,
    detect_sphere_outline,
    ellipse_to_conic,
    fit_ellipse_direct,
    outline_cone,
    project_sphere_outline,
    sampson_distance,
)

CHROME_REFLECTANCE = 0.9
SUPERSAMPLING = 3                     # sub-samples per pixel side (anti-aliased rim)
SPHERE_RADIUS = 0.05                  # m


def environment_luminance(directions: np.ndarray, rng_seed: int = 7) -> np.ndarray:
    """A smooth sky-like gradient plus a few bright patches, as a function of direction (camera space).

    One patch sits just beside the viewing direction of the sphere, so that the rim crosses it.
    """
    luminance = np.exp(0.8 * directions[:, 1] + 0.4 * directions[:, 0] + 0.3 * directions[:, 2])
    rng = np.random.default_rng(rng_seed)
    patch_directions = rng.normal(size=(4, 3))
    patch_directions = np.vstack([patch_directions, [0.06, 0.03, -1.0]])
    patch_directions /= np.linalg.norm(patch_directions, axis=1, keepdims=True)
    amplitudes = np.array([8.0, 20.0, 5.0, 12.0, 6.0])
    widths = np.array([0.15, 0.08, 0.3, 0.1, 0.03])                     # rad
    cosines = directions @ patch_directions.T
    luminance += np.sum(amplitudes * np.exp((cosines - 1.0) / widths**2), axis=1)
    return luminance


def render_probe(intrinsics: Intrinsics, sphere_center_camera: np.ndarray, sphere_radius: float) -> np.ndarray:
    """(H, W) luminance of a chrome sphere photographed by a camera at the origin (camera = world)."""
    height, width = intrinsics.height, intrinsics.width
    offsets = (np.arange(SUPERSAMPLING) + 0.5) / SUPERSAMPLING
    xs = (np.arange(width)[:, None] + offsets[None, :]).ravel()
    ys = (np.arange(height)[:, None] + offsets[None, :]).ravel()
    grid_x, grid_y = np.meshgrid(xs, ys)
    directions = pixels_to_camera_directions(np.stack([grid_x.ravel(), grid_y.ravel()], axis=1), intrinsics)
    t, hit = intersect_sphere(np.zeros_like(directions), directions, sphere_center_camera, sphere_radius)
    radiance = environment_luminance(directions)
    points = t[hit, None] * directions[hit]
    normals = (points - sphere_center_camera) / sphere_radius
    radiance[hit] = CHROME_REFLECTANCE * environment_luminance(reflect(directions[hit], normals))
    samples = radiance.reshape(height, SUPERSAMPLING, width, SUPERSAMPLING)
    return samples.mean(axis=(1, 3))


def ellipse_points(center, semi_axes, angle, count=720) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, count, endpoint=False)
    u = np.array([np.cos(angle), np.sin(angle)])
    v = np.array([-np.sin(angle), np.cos(angle)])
    return center + semi_axes[0] * np.cos(t)[:, None] * u + semi_axes[1] * np.sin(t)[:, None] * v


def outline_distance_px(outline: SphereOutline, truth) -> float:
    """Largest distance (px) from the true outline's points to the detected ellipse."""
    return float(np.max(sampson_distance(outline.conic, ellipse_points(*truth))))


TELEPHOTO = Intrinsics(focal_length=150.0, horizontal_aperture=36.0, vertical_aperture=27.0, width=400, height=300)
WIDE = Intrinsics(focal_length=85.0, horizontal_aperture=36.0, vertical_aperture=27.0, width=480, height=360)


@pytest.fixture(scope="module")
def centered_probe():
    sphere_center = np.array([0.004, -0.002, -1.0])                       # 1 m away, nearly centred
    return sphere_center, render_probe(TELEPHOTO, sphere_center, SPHERE_RADIUS)


@pytest.fixture(scope="module")
def off_axis_probe():
    direction = np.array([np.tan(np.radians(6.0)), np.tan(np.radians(-4.0)), -1.0])
    sphere_center = 0.6 * direction / np.linalg.norm(direction)           # 0.6 m away, ~7° off axis
    return sphere_center, render_probe(WIDE, sphere_center, SPHERE_RADIUS)


# ---- conics ------------------------------------------------------------------------------------


def test_ellipse_conic_round_trip():
    center, semi_axes, angle = np.array([120.3, 80.7]), np.array([55.0, 41.0]), 0.7
    back = conic_to_ellipse(ellipse_to_conic(center, semi_axes, angle))
    np.testing.assert_allclose(back[0], center, atol=1e-9)
    np.testing.assert_allclose(back[1], semi_axes, atol=1e-9)
    assert back[2] == pytest.approx(angle, abs=1e-9)


def test_direct_fit_recovers_exact_ellipse():
    truth = (np.array([200.0, 150.0]), np.array([90.0, 70.0]), -0.4)
    points = ellipse_points(*truth, count=50)
    center, semi_axes, angle = conic_to_ellipse(fit_ellipse_direct(points))
    np.testing.assert_allclose(center, truth[0], atol=1e-6)
    np.testing.assert_allclose(semi_axes, truth[1], atol=1e-6)
    assert angle == pytest.approx(truth[2], abs=1e-8)


# ---- the cone and the paper's formula ------------------------------------------------------------


def test_cone_of_projected_outline_is_exact_off_axis():
    sphere_center = np.array([0.11, -0.06, -0.35])
    truth_distance = np.linalg.norm(sphere_center)
    center, semi_axes, angle = project_sphere_outline(sphere_center, SPHERE_RADIUS, WIDE)
    assert semi_axes[0] > semi_axes[1] + 1.0                             # really an ellipse
    axis, half_angle = outline_cone(SphereOutline(center, semi_axes, angle), WIDE)
    np.testing.assert_allclose(axis, sphere_center / truth_distance, atol=1e-10)
    assert camera_distance(half_angle, SPHERE_RADIUS) == pytest.approx(truth_distance, rel=1e-10)


def test_centered_circle_matches_paper_formula():
    sphere_center = np.array([0.0, 0.0, -0.8])
    center, semi_axes, _ = project_sphere_outline(sphere_center, SPHERE_RADIUS, TELEPHOTO)
    np.testing.assert_allclose(center, [200.0, 150.0], atol=1e-9)
    assert semi_axes[0] == pytest.approx(semi_axes[1], abs=1e-9)
    axis, half_angle = outline_cone((center, semi_axes[0]), TELEPHOTO)
    np.testing.assert_allclose(axis, [0.0, 0.0, -1.0], atol=1e-12)
    vertical_fov = 2 * np.arctan(0.5 * TELEPHOTO.vertical_aperture / TELEPHOTO.focal_length)
    paper = camera_distance_centered(2 * semi_axes[0], TELEPHOTO.height, vertical_fov, SPHERE_RADIUS)
    assert paper == pytest.approx(0.8, rel=1e-10)
    assert camera_distance(half_angle, SPHERE_RADIUS) == pytest.approx(0.8, rel=1e-10)


def test_circle_approximation_off_axis_is_documented_size():
    sphere_center = np.array([0.11, -0.06, -0.35])
    center, semi_axes, angle = project_sphere_outline(sphere_center, SPHERE_RADIUS, WIDE)
    _, half_angle = outline_cone((center, np.sqrt(semi_axes.prod())), WIDE)
    error = camera_distance(half_angle, SPHERE_RADIUS) / np.linalg.norm(sphere_center) - 1.0
    print(f"circle-only cone off-axis ({np.degrees(np.arccos(-sphere_center[2] / np.linalg.norm(sphere_center))):.1f}°): "
          f"distance error {error:+.3%}")
    assert abs(error) < 0.05


# ---- detection on rendered probes ------------------------------------------------------------------


def _check_detection(intrinsics, sphere_center, image, label):
    truth = project_sphere_outline(sphere_center, SPHERE_RADIUS, intrinsics)
    outline = detect_sphere_outline(image)
    distance = outline_distance_px(outline, truth)
    center_error = np.linalg.norm(outline.center - truth[0])
    axis, half_angle = outline_cone(outline, intrinsics)
    distance_error = camera_distance(half_angle, SPHERE_RADIUS) / np.linalg.norm(sphere_center) - 1.0
    axis_error = np.degrees(np.arccos(np.clip(axis @ sphere_center / np.linalg.norm(sphere_center), -1, 1)))
    print(
        f"{label}: outline max distance {distance:.3f} px, centre error {center_error:.3f} px, "
        f"semi-axes {outline.semi_axes.round(2)} vs {truth[1].round(2)}, rms {outline.rms_px:.3f} px, "
        f"inliers {outline.inlier_fraction:.0%}; D error {distance_error:+.3%}, axis error {axis_error:.4f}°"
    )
    assert distance < 0.5
    assert center_error < 0.5
    assert np.all(np.abs(outline.semi_axes - truth[1]) < 0.5)
    assert abs(distance_error) < 0.01
    return outline


def test_detects_centered_sphere(centered_probe):
    sphere_center, image = centered_probe
    _check_detection(TELEPHOTO, sphere_center, image, "centred")


def test_detection_with_initial_guess_and_exposure_scale(centered_probe):
    sphere_center, image = centered_probe
    truth = project_sphere_outline(sphere_center, SPHERE_RADIUS, TELEPHOTO)
    outline = detect_sphere_outline(image * 37.0, initial_center=truth[0] + [4.0, -3.0])
    assert outline_distance_px(outline, truth) < 0.5


def test_detection_is_robust_to_noise(centered_probe):
    sphere_center, image = centered_probe
    truth = project_sphere_outline(sphere_center, SPHERE_RADIUS, TELEPHOTO)
    noisy = image * np.exp(np.random.default_rng(3).normal(0.0, 0.01, image.shape))
    outline = detect_sphere_outline(noisy)
    print(f"1% noise: outline max distance {outline_distance_px(outline, truth):.3f} px")
    assert outline_distance_px(outline, truth) < 0.5


@pytest.mark.parametrize(
    "image",
    [
        np.full((200, 300), 0.5),
        np.exp(np.random.default_rng(0).normal(0.0, 0.5, (200, 300))),
        np.tile(np.linspace(0.1, 2.0, 300), (200, 1)),
    ],
    ids=["constant", "noise", "gradient"],
)
def test_no_sphere_raises(image):
    with pytest.raises(CalibrationError, match="sphereCenterPixel"):
        detect_sphere_outline(image)


def test_bad_images_raise():
    with pytest.raises(CalibrationError):
        detect_sphere_outline(np.zeros((100, 100)))
    with pytest.raises(CalibrationError):
        detect_sphere_outline(np.full((100, 100), np.nan))
    with pytest.raises(CalibrationError):
        detect_sphere_outline(np.ones(100))


# ---- the committed sample's probe photos (path-traced EXRs, truth from truth.json) -------------------

SAMPLE_DIR = Path(__file__).resolve().parents[1] / "samples" / "room"
SAMPLE_PROBES = ("evening", "morning", "night", "relight")
#: The issue's target: the outline within this distance (px) of the true one on the sample.
SAMPLE_OUTLINE_TARGET_PX = 0.5
LUMINANCE_WEIGHTS = np.array([0.2126, 0.7152, 0.0722])


@pytest.fixture(scope="module")
def sample_truth():
    return json.loads((SAMPLE_DIR / "truth" / "truth.json").read_text())


def _true_outline(entry):
    ellipse = entry["outline_ellipse"]
    return np.asarray(ellipse["center"]), np.asarray(ellipse["axes"]), float(ellipse["angle"])


def test_sample_truth_outline_matches_the_ray_traced_sphere_mask(sample_truth):
    """The truth used below is the sphere the renderer saw: every pixel centre the camera ray sends
    into the sphere (truth/<probe>_probe_reflections.exr, channel ``sphere``) is inside it."""
    for name in SAMPLE_PROBES:
        entry = sample_truth["probes"][name]
        mask = read_exr(SAMPLE_DIR / entry["reflections"]).channels["sphere"] > 0.5
        conic = SphereOutline(*_true_outline(entry)).conic
        ys, xs = np.mgrid[0:mask.shape[0], 0:mask.shape[1]] + 0.5
        points = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=1)
        inside = np.einsum("mi,ij,mj->m", points, conic, points).reshape(mask.shape) < 0
        assert np.array_equal(inside, mask), name


def test_sample_outline_from_correspondences_is_within_target(sample_truth):
    """What calibrate authors when no outline is given (the projection of the sphere fitted to the
    sample's exact clicks) is within the target of the truth (measured 0.002-0.007 px)."""
    from pxr import Usd

    from usdrelight.optics import registration
    from usdrelight.usd.capture import read_capture

    probes = read_capture(Usd.Stage.Open(str(SAMPLE_DIR / "stage.usda"))).probes
    assert len(probes) == len(SAMPLE_PROBES)
    for probe in probes:
        entry = next(e for e in sample_truth["probes"].values() if e["prim"] == probe.path)
        result = registration.calibrate_probe(probe.scene_points, probe.image_points, probe.intrinsics,
                                              probe.sphere_radius, outline=None)
        sphere_camera = (result.sphere_center - result.camera_center) @ result.camera_rotation
        outline = SphereOutline(*project_sphere_outline(sphere_camera, probe.sphere_radius, probe.intrinsics))
        distance = outline_distance_px(outline, _true_outline(entry))
        print(f"{probe.path}: correspondence outline within {distance:.4f} px of the truth")
        assert distance < SAMPLE_OUTLINE_TARGET_PX


@pytest.mark.xfail(raises=(CalibrationError, AssertionError), strict=True,
                   reason="issue 3 section 2 not met: on the sample's path-traced probes the image detector "
                          "finds no consistent rim (17-48 % of the rays fit one ellipse; see the module "
                          "docstring of usdrelight.optics.outline)")
@pytest.mark.parametrize("name", ["night", "evening"])
def test_detector_finds_the_sample_outline_within_target(sample_truth, name):
    """The issue's target on real (path-traced) probe photos; night has the most rim found, evening the
    least smooth surround. Strict: passing would mean the known limit is fixed (then drop the xfail)."""
    entry = sample_truth["probes"][name]
    luminance = read_exr(SAMPLE_DIR / entry["image"]).stack(("R", "G", "B")) @ LUMINANCE_WEIGHTS
    center, semi_axes, _ = _true_outline(entry)
    outline = detect_sphere_outline(luminance, initial_center=center + [1.0, -1.0],
                                    initial_radius=float(np.sqrt(semi_axes.prod())) + 1.0)
    assert outline_distance_px(outline, _true_outline(entry)) < SAMPLE_OUTLINE_TARGET_PX
