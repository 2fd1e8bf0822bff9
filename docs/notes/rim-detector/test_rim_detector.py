"""Tests of the rim detector kept in this folder (rim_detector.py), as they ran in the package.

Truth is independent of the detector: the probe image is rendered by forward ray tracing (pixel ray
-> sphere -> mirror reflection -> a procedural environment, times the chrome's reflectance; the
environment seen directly outside the sphere), and compared with the analytic outline of
usdrelight.calibration.sphere_outline.project_sphere_outline. On the committed sample's path-traced probe
photos the 0.5 px target is a strict xfail (README.md here).

    PYTHONPATH=.:docs/notes/rim-detector python3 -m pytest docs/notes/rim-detector/test_rim_detector.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rim_detector import detect_sphere_outline, fit_ellipse_direct

from usdrelight.errors import CalibrationError
from usdrelight.io.color import REC709_LUMINANCE as LUMINANCE_WEIGHTS
from usdrelight.io.exr import read_exr
from usdrelight.optics.camera import Intrinsics, pixels_to_camera_directions
from usdrelight.optics.mirror_sphere import intersect_sphere, reflect
from usdrelight.calibration.sphere_outline import (SphereOutline, camera_distance, conic_to_ellipse, outline_cone,
                                       project_sphere_outline, sampson_distance)

CHROME_REFLECTANCE = 0.9
SUPERSAMPLING = 3                     # sub-samples per pixel side (anti-aliased rim)
SPHERE_RADIUS = 0.05                  # m
TELEPHOTO = Intrinsics(focal_length=150.0, horizontal_aperture=36.0, vertical_aperture=27.0, width=400, height=300)
WIDE = Intrinsics(focal_length=85.0, horizontal_aperture=36.0, vertical_aperture=27.0, width=480, height=360)
SAMPLE_DIR = Path(__file__).resolve().parents[3] / "samples" / "room"
SAMPLE_OUTLINE_TARGET_PX = 0.5


def ellipse_points(center, semi_axes, angle, count=720) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, count, endpoint=False)
    u = np.array([np.cos(angle), np.sin(angle)])
    v = np.array([-np.sin(angle), np.cos(angle)])
    return center + semi_axes[0] * np.cos(t)[:, None] * u + semi_axes[1] * np.sin(t)[:, None] * v


def outline_distance_px(outline: SphereOutline, truth) -> float:
    return float(np.max(sampson_distance(outline.conic, ellipse_points(*truth))))


@pytest.fixture(scope="module")
def sample_truth():
    return json.loads((SAMPLE_DIR / "truth" / "truth.json").read_text())


def _true_outline(entry):
    ellipse = entry["outline_ellipse"]
    return np.asarray(ellipse["center"]), np.asarray(ellipse["axes"]), float(ellipse["angle"])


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



def test_direct_fit_recovers_exact_ellipse():
    truth = (np.array([200.0, 150.0]), np.array([90.0, 70.0]), -0.4)
    points = ellipse_points(*truth, count=50)
    center, semi_axes, angle = conic_to_ellipse(fit_ellipse_direct(points))
    np.testing.assert_allclose(center, truth[0], atol=1e-6)
    np.testing.assert_allclose(semi_axes, truth[1], atol=1e-6)
    assert angle == pytest.approx(truth[2], abs=1e-8)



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



@pytest.mark.xfail(raises=(CalibrationError, AssertionError), strict=True,
                   reason="issue 3 section 2 not met: on the sample's path-traced probes the image detector "
                          "finds no consistent rim (17-48 % of the rays fit one ellipse; see the module "
                          "docstring of usdrelight.calibration.sphere_outline)")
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



@pytest.fixture(scope="module")
def centered_probe():
    sphere_center = np.array([0.004, -0.002, -1.0])                       # 1 m away, nearly centred
    return sphere_center, render_probe(TELEPHOTO, sphere_center, SPHERE_RADIUS)


@pytest.fixture(scope="module")
def off_axis_probe():
    direction = np.array([np.tan(np.radians(6.0)), np.tan(np.radians(-4.0)), -1.0])
    sphere_center = 0.6 * direction / np.linalg.norm(direction)           # 0.6 m away, ~7° off axis
    return sphere_center, render_probe(WIDE, sphere_center, SPHERE_RADIUS)


