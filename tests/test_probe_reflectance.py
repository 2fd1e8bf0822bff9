"""The probe's reflectance: the conductor Fresnel model, its fit, per-pixel incidence angles, and the
radiance stage's estimate on rendered captures, all against independent truth (no mocks)."""

from __future__ import annotations

import json
import logging
import os
import re
import shutil

import numpy as np
import pytest
from pxr import Usd

from usdrelight.optics import probe_reflectance as pr
from usdrelight.optics.camera import Intrinsics
from usdrelight.usd import tokens

#: Conductors the tests fit, per channel (R, G, B): chromium- and iron-like complex indices.
CHROMIUM = (np.array([3.20, 3.10, 2.40]), np.array([3.30, 3.33, 3.20]))
STEEL = (np.array([2.87, 2.92, 2.65]), np.array([3.08, 2.96, 2.82]))


# ------------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------------

def test_conductor_fresnel_matches_the_closed_forms_it_must_reduce_to():
    """Normal incidence ((η−1)² + κ²) / ((η+1)² + κ²); grazing 1; a dielectric (κ = 0) against
    Snell's law and the real Fresnel equations, including Brewster's angle (r_p = 0)."""
    eta, kappa = CHROMIUM
    normal = ((eta - 1) ** 2 + kappa ** 2) / ((eta + 1) ** 2 + kappa ** 2)
    np.testing.assert_allclose(pr.conductor_fresnel(1.0, eta, kappa), normal, rtol=1e-12)
    np.testing.assert_allclose(pr.conductor_fresnel(0.0, eta, kappa), 1.0, rtol=1e-12)

    n = 1.5
    theta = np.radians(np.linspace(0.0, 89.0, 90))
    theta_t = np.arcsin(np.sin(theta) / n)  # Snell
    r_s = (np.cos(theta) - n * np.cos(theta_t)) / (np.cos(theta) + n * np.cos(theta_t))
    r_p = (n * np.cos(theta) - np.cos(theta_t)) / (n * np.cos(theta) + np.cos(theta_t))
    np.testing.assert_allclose(pr.conductor_fresnel(np.cos(theta), n, 0.0)[:, 0], 0.5 * (r_s ** 2 + r_p ** 2),
                               atol=1e-12)
    brewster = np.arctan(n)
    r_s = (np.cos(brewster) - n * np.cos(np.arcsin(np.sin(brewster) / n))) / (
        np.cos(brewster) + n * np.cos(np.arcsin(np.sin(brewster) / n)))
    np.testing.assert_allclose(pr.conductor_fresnel(np.cos(brewster), n, 0.0)[0], 0.5 * r_s ** 2, atol=1e-12)


def test_gulbrandsen_map_is_exact_at_normal_incidence_and_inverts():
    r = np.array([0.2, 0.55, 0.6, 0.9])
    g = np.array([0.0, 0.3, 0.7, 1.0])
    eta, kappa = pr.gulbrandsen_ior(r, g)
    np.testing.assert_allclose(pr.conductor_fresnel(1.0, eta, kappa), r, rtol=1e-12)
    r_back, g_back = pr.gulbrandsen_parameters(eta, kappa)
    np.testing.assert_allclose(r_back, r, rtol=1e-12)
    np.testing.assert_allclose(g_back, g, atol=1e-9)


# ------------------------------------------------------------------------------------------------
# the fit
# ------------------------------------------------------------------------------------------------

def _synthetic_samples(conductor, count, noise, outliers, seed):
    """Samples over a sphere's disc (pixel density ∝ cos θ sin θ: cos θ = sqrt(u)), radiance of
    diffuse surfaces 0.05-2, relative Gaussian noise on both photos, and a share of outliers (the
    probe reads 0.2-5x: highlights, misregistered edges)."""
    rng = np.random.default_rng(seed)
    cosine = np.sqrt(rng.uniform(0.0, 1.0, count))
    radiance = rng.uniform(0.05, 2.0, (count, 3))
    view = radiance * (1.0 + noise * rng.standard_normal((count, 3)))
    probe = pr.conductor_fresnel(cosine, *conductor) * radiance * (1.0 + noise * rng.standard_normal((count, 3)))
    wrong = rng.random(count) < outliers
    probe[wrong] *= rng.uniform(0.2, 5.0, (wrong.sum(), 1))
    return cosine, probe, view


@pytest.mark.parametrize("conductor", [CHROMIUM, STEEL], ids=["chromium", "steel"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_fit_recovers_the_curve_from_noisy_ratios_with_outliers(conductor, seed):
    """10 % noise on both photos and 10 % outliers: the curve within 0.01 over 0-70° and 0.02 up
    to 85°, F(0) within 0.005."""
    cosine, probe, view = _synthetic_samples(conductor, 3000, 0.10, 0.10, seed)
    use = pr.usable_samples(probe, view, np.ones(len(cosine), bool))
    fit = pr.fit_conductor_fresnel(pr.ratio_bins(cosine[use], probe[use], view[use]))
    assert fit is not None
    for top, tolerance in ((70.0, 0.01), (85.0, 0.02)):
        angles = np.cos(np.radians(np.linspace(0.0, top, 100)))
        error = np.abs(fit.reflectance(angles) - pr.conductor_fresnel(angles, *conductor))
        assert error.max() < tolerance, (top, error.max(axis=0))
    np.testing.assert_allclose(fit.reflectivity, pr.conductor_fresnel(1.0, *conductor), atol=0.005)
    assert np.all(fit.rms < 2.0)  # the model explains the bins within their noise


def test_without_noise_the_fit_recovers_eta_and_kappa():
    cosine, probe, view = _synthetic_samples(CHROMIUM, 20000, 0.0, 0.0, 3)
    fit = pr.fit_conductor_fresnel(pr.ratio_bins(cosine, probe, view))
    np.testing.assert_allclose(fit.eta, CHROMIUM[0], rtol=0.02)
    np.testing.assert_allclose(fit.kappa, CHROMIUM[1], rtol=0.02)


def test_too_few_usable_samples_give_no_fit():
    cosine, probe, view = _synthetic_samples(CHROMIUM, 40, 0.05, 0.0, 4)  # < MIN_FIT_SAMPLES
    assert pr.fit_conductor_fresnel(pr.ratio_bins(cosine, probe, view)) is None
    cosine, probe, view = _synthetic_samples(CHROMIUM, 2000, 0.05, 0.0, 4)
    narrow = cosine > np.cos(np.radians(2.5 * (pr.MIN_FIT_BINS - 1)))  # fewer bins than MIN_FIT_BINS
    assert pr.fit_conductor_fresnel(pr.ratio_bins(cosine[narrow], probe[narrow], view[narrow])) is None


def test_black_and_invalid_samples_are_not_usable():
    probe = np.array([[0.5, 0.5, 0.5], [0.5, 0.0, 0.5], [0.5, 0.5, 0.5], [np.nan, 0.5, 0.5], [0.5, 0.5, 0.5]])
    view = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1e-4, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    valid = np.array([True, True, True, True, False])
    np.testing.assert_array_equal(pr.usable_samples(probe, view, valid), [True, False, False, False, False])


# ------------------------------------------------------------------------------------------------
# incidence angles
# ------------------------------------------------------------------------------------------------

def test_per_pixel_incidence_angle_against_brute_force_ray_sphere_intersection():
    """The camera ray built by hand from the pinhole model (USD: −Z forward, +Y up, pixel centres
    at +0.5), marched in steps of R/2000 to the first point inside the sphere and bisected to the
    surface; the angle between −d and the normal there."""
    intrinsics = Intrinsics(focal_length=85.0, horizontal_aperture=24.0, vertical_aperture=24.0, width=64, height=64)
    rotation = np.linalg.qr(np.random.default_rng(5).standard_normal((3, 3)))[0]
    rotation *= np.sign(np.linalg.det(rotation))  # a proper rotation: world-from-camera
    camera_center = np.array([0.3, 1.2, -0.4])
    radius = 0.05
    # the sphere on the optical axis, a little off it, filling about 80 % of the frame
    distance = radius / np.sin(0.4 * np.arctan(12.0 / 85.0) * 2.0)
    sphere_center = camera_center + rotation @ np.array([0.004, -0.003, -distance])
    cosine = pr.incidence_cosine_image(intrinsics, rotation, camera_center, sphere_center, radius)

    fx = 85.0 * 64 / 24.0
    ys, xs = np.mgrid[0:64, 0:64]
    pick = np.random.default_rng(6).choice(64 * 64, 300, replace=False)
    px, py = xs.ravel()[pick] + 0.5, ys.ravel()[pick] + 0.5
    local = np.stack([(px - 32.0) / fx, -(py - 32.0) / fx, -np.ones_like(px)], axis=1)
    direction = local @ rotation.T
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    t = np.arange(0.0, distance + 2 * radius, radius / 2000.0)
    inside = np.linalg.norm(camera_center + t[None, :, None] * direction[:, None, :] - sphere_center, axis=2) <= radius
    hit = inside.any(axis=1)
    first = np.argmax(inside, axis=1)
    low, high = t[np.maximum(first - 1, 0)], t[first]
    for _ in range(60):
        middle = 0.5 * (low + high)
        is_in = np.linalg.norm(camera_center + middle[:, None] * direction - sphere_center, axis=1) <= radius
        high, low = np.where(is_in, middle, high), np.where(is_in, low, middle)
    point = camera_center + high[:, None] * direction
    normal = (point - sphere_center) / radius
    brute = -np.einsum("ij,ij->i", direction, normal)

    measured = cosine.ravel()[pick]
    assert hit.sum() > 100 and (~hit).sum() > 20  # both on and off the sphere
    np.testing.assert_array_equal(np.isfinite(measured), hit)
    angle_error = np.degrees(np.abs(np.arccos(np.clip(measured[hit], 0, 1)) - np.arccos(np.clip(brute[hit], 0, 1))))
    # the brute force's march resolves the grazing pixels least well: within 0.05° everywhere
    assert angle_error.max() < 0.05


def test_reflection_point_cosines_are_the_angle_to_the_camera():
    sphere_center = np.array([0.0, 1.0, 0.0])
    camera_center = np.array([0.0, 1.0, 2.0])
    theta = np.radians([0.0, 30.0, 60.0])
    points = sphere_center + 0.05 * np.stack([np.sin(theta), np.zeros(3), np.cos(theta)], axis=1)
    to_camera = camera_center - points
    expected = np.einsum("ij,ij->i", (points - sphere_center) / 0.05,
                         to_camera / np.linalg.norm(to_camera, axis=1, keepdims=True))
    np.testing.assert_allclose(pr.incidence_cosines(points, camera_center, sphere_center), expected, rtol=1e-12)
