"""The sphere's outline and the tangent cone (paper 4.1): conics, the cone of an outline against
the projected sphere (exact), the paper's centred formula, and on the committed sample (path-traced
probes, truth/truth.json) the outline calibrate authors from the correspondences.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from usdrelight.io.exr import read_exr
from usdrelight.optics.camera import Intrinsics
from usdrelight.calibration.sphere_outline import (
    SphereOutline,
    camera_distance,
    camera_distance_centered,
    conic_to_ellipse,
    ellipse_to_conic,
    outline_cone,
    project_sphere_outline,
    sampson_distance,
)

SPHERE_RADIUS = 0.05                  # m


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


# ---- conics ------------------------------------------------------------------------------------


def test_ellipse_conic_round_trip():
    center, semi_axes, angle = np.array([120.3, 80.7]), np.array([55.0, 41.0]), 0.7
    back = conic_to_ellipse(ellipse_to_conic(center, semi_axes, angle))
    np.testing.assert_allclose(back[0], center, atol=1e-9)
    np.testing.assert_allclose(back[1], semi_axes, atol=1e-9)
    assert back[2] == pytest.approx(angle, abs=1e-9)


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


# ---- the committed sample's probe photos (path-traced EXRs, truth from truth.json) -------------------

SAMPLE_DIR = Path(__file__).resolve().parents[1] / "samples" / "room"
SAMPLE_PROBES = ("evening", "morning", "night", "relight")
#: The issue's target: the outline within this distance (px) of the true one on the sample.
SAMPLE_OUTLINE_TARGET_PX = 0.5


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

    from usdrelight.calibration import probe_pose
    from usdrelight.usd.capture import read_capture

    probes = read_capture(Usd.Stage.Open(str(SAMPLE_DIR / "stage.usda"))).probes
    assert len(probes) == len(SAMPLE_PROBES)
    for probe in probes:
        entry = next(e for e in sample_truth["probes"].values() if e["prim"] == probe.path)
        result = probe_pose.calibrate_probe(probe.scene_points, probe.image_points, probe.intrinsics,
                                              probe.sphere_radius, outline=None)
        sphere_camera = (result.sphere_center - result.camera_center) @ result.camera_rotation
        outline = SphereOutline(*project_sphere_outline(sphere_camera, probe.sphere_radius, probe.intrinsics))
        distance = outline_distance_px(outline, _true_outline(entry))
        print(f"{probe.path}: correspondence outline within {distance:.4f} px of the truth")
        assert distance < SAMPLE_OUTLINE_TARGET_PX


