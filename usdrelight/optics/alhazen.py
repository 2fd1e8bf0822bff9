r"""Alhazen's billiard on a mirror sphere: where does a scene point appear in a lightprobe photo?

The inverse of the forward model in :mod:`usdrelight.optics.mirror_sphere` (paper, section 4.3):
given the camera centre C, the sphere (centre S, radius R) and a scene point p, find the point q
on the sphere where the ray from C reflects towards p; its projection is p's pixel in the probe
photograph. Vectorized over millions of points; numpy only.

Derivation (the complex form of /work/shared/NOTES.md, checked numerically here)
-------------------------------------------------------------------------------
C, S and p span a plane that contains the reflection point and the normal (the law of reflection
keeps the incoming ray, the outgoing ray and the normal coplanar). In that plane take S as the
origin, R as the unit and C on the positive real axis:

    c = D / R            (real, > 1; D = |C - S|)
    P = ρ e^{iδ}         (ρ = |p - S| / R > 1; δ = angle between S->C and S->p, 0 <= δ <= π)
    z = e^{iθ}           (the reflection point, which is also the unit outward normal there)

Seen from z, with the normal rotated onto the real axis, the directions to C and to P are
A = (c - z)·conj(z) and B = (P - z)·conj(z). The reflection law says that the normal bisects them:
arg A = -arg B, i.e. A·B = (c - z)(P - z)/z² is real:

    g(θ) = Im[(c - z)(P - z) z^{-2}] = 0.                                             (reflection law)

On the unit circle conj(z) = 1/z, so the conjugate of (c - z)(P - z) z^{-2} is (cz - 1)(conj(P) z - 1);
equating the two and multiplying by z² gives the quartic

    c·conj(P)·z⁴ − (c + conj(P))·z³ + (c + P)·z − c·P = 0                            (Q)

with no z² term. It is self-inversive (a0 = −conj(a4), a1 = −conj(a3)): its roots lie on the unit
circle or in pairs z, 1/conj(z). Every stationary path C -> z -> P is a unit-circle root; the
physical reflection is the one with

    0 <= θ <= δ,   Re A > 0  (c·cos θ > 1),   Re B > 0  (ρ·cos(δ − θ) > 1),

i.e. both C and P on the outer side of the tangent at z. Those two conditions bound θ to the
interval [θ_lo, θ_hi] = [max(0, δ − acos(1/ρ)), min(δ, acos(1/c))], which is non-empty iff
δ <= acos(1/c) + acos(1/ρ): the visibility condition of the paper (the blind cone is its
complement). At θ_lo, g > 0 and at θ_hi, g < 0, so a root always exists in the interval.

The paper's equation (1) writes the same problem as a palindromic quartic
α z⁴ + β z³ + γ z² + β z + α = 0 in another unknown: its roots give the grazing angle ε = π/2 − ψ
(ψ the angle of reflection) through ε = ½ acos(Re z), with coefficients in k1 = R/D, k2 = R/|p − S|
and e^{iδ}; it has a z² term where (Q) has none. The two are related through the triangle S, C, q:
θ = ψ − α_i with sin α_i = k1 cos ε (the paper's sine rule), i.e. θ = acos(k1 cos ε) − ε, and the
paper's selection rule δ + 2ε = acos(k1 cos ε) + acos(k2 cos ε) is the reflection law g(θ) = 0
written in ε. The printed coefficients are garbled by the text extraction (γ is printed as "δ",
exponents and subscripts run together); read literally (α = e^{iδ}(e^{iδ} − k1 k2),
β = k1² + k2² − 2 k1 k2 e^{iδ}, γ = 2(k1² + k2² − k1 k2 cos δ − 1)) none of their roots reproduced
the reflection point in 300 random visible cases (checked when this module was written). This
module therefore uses (Q), derived above from the reflection law directly; the tests check it
against brute-force ray tracing and a brute-force minimisation of the path length.

Algorithm
---------
1. Build the plane frame per point (e1 along S->C, e2 ⟂ e1 towards p) and c, P.
2. Solve (Q) for all points at once: the default is a vectorized Aberth–Ehrlich iteration
   (``method="aberth"``); ``method="eigvals"`` uses companion-matrix eigenvalues of an (n, 4, 4)
   stack (slower; tests/bench/bench_alhazen.py measures both).
3. Select the root as above (|z| ≈ 1, θ in [θ_lo, θ_hi] within tolerance; the one closest to the
   unit circle if several qualify).
4. Polish θ with ``newton_steps`` Newton steps on g(θ), clamped to [θ_lo, θ_hi].
5. Verify: the reflected ray must pass within ``MISS_TOLERANCE``·|p − S| of p. Points that fail
   (only ever seen near the grazing limit, where two roots merge) are solved again by bisection
   on g over [θ_lo, θ_hi] and verified again; whatever still fails is flagged invalid.

Behaviour in special cases (each is tested)
-------------------------------------------
* p inside or on the sphere (|p − S| <= R·(1 + ``SURFACE_TOLERANCE``)): invalid.
* Camera inside or on the sphere (D <= R·(1 + ``SURFACE_TOLERANCE``)): invalid.
* p in the blind cone behind the sphere (δ > acos(R/D) + acos(R/|p − S|)): invalid.
* p on the C–S axis in front of the sphere (δ = 0): the reflection point is the point of the
  sphere facing the camera, S + R·(C − S)/D, handled without dividing by the zero perpendicular.
* p on the axis behind the sphere (δ = π): always in the blind cone, invalid.
* Grazing (δ at the visibility limit): the reflection point is the tangent point, where the
  rays C -> q and q -> p are both tangent; accepted while it verifies (g has a double root there,
  so the accuracy in θ degrades like sqrt(machine epsilon), but the ray still passes through p).
* Non-finite input: invalid.
Invalid points get NaN reflection points, never a guess.
"""

from __future__ import annotations

import numpy as np

from usdrelight.optics.camera import Intrinsics, project_points

#: A point within this relative distance of the sphere surface (or the camera) counts as inside.
SURFACE_TOLERANCE = 1e-9
#: Perpendicular distance to the C–S axis, relative to |p − S|, below which p is on the axis.
AXIS_TOLERANCE = 1e-12
#: Slack (radians, or relative for the tangent-side tests) when selecting roots in [θ_lo, θ_hi].
#: The visibility limit itself is applied exactly, as in mirror_sphere.blind_cone_visible.
ANGLE_TOLERANCE = 1e-6
#: Roots with ||z| − 1| above this are off the unit circle (near-double roots at grazing split by
#: about sqrt(machine epsilon); genuine off-circle pairs are far outside it except near grazing).
UNIT_CIRCLE_TOLERANCE = 1e-4
#: Accepted miss distance of the reflected ray from p, relative to |p − S|.
MISS_TOLERANCE = 1e-9
#: Aberth iteration: relative step size at which a root counts as converged, and the cap.
ABERTH_STEP_TOLERANCE = 1e-14
ABERTH_MAX_ITERATIONS = 60
#: Small turns of the Aberth starting points (radians), breaking the symmetry of the start.
START_ANGLE_OFFSETS = np.array([0.0, 0.02, -0.02, 0.01])
#: Bisection steps of the fallback (halves the bracket to below 1e-16 rad).
BISECTION_STEPS = 60
#: Points processed per block (bounds the temporaries; about 10 MB per block).
CHUNK_SIZE = 1 << 16


# --------------------------------------------------------------------------------------------
# Quartic (Q) solvers, vectorized over rows
# --------------------------------------------------------------------------------------------


def _monic_coefficients(c: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Q) divided by its leading coefficient c·conj(P): z⁴ + b3 z³ + b1 z + b0."""
    leading = c * np.conj(P)
    b3 = -(c + np.conj(P)) / leading
    b1 = (c + P) / leading
    b0 = -(c * P) / leading                                               # |b0| = 1
    return b3, b1, b0


def quartic_roots_eigvals(c: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Roots of (Q) as companion-matrix eigenvalues.

    c : (m,) float64, D/R; P : (m,) complex128, the scene point in the plane frame
    returns : (m, 4) complex128
    """
    b3, b1, b0 = _monic_coefficients(c, P)
    companion = np.zeros((c.shape[0], 4, 4), dtype=np.complex128)
    companion[:, 0, 0] = -b3
    companion[:, 0, 2] = -b1
    companion[:, 0, 3] = -b0
    companion[:, 1, 0] = 1.0
    companion[:, 2, 1] = 1.0
    companion[:, 3, 2] = 1.0
    return np.linalg.eigvals(companion)


def quartic_roots_aberth(c: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Roots of (Q) by the Aberth–Ehrlich simultaneous iteration, vectorized over rows.

    c : (m,) float64, D/R; P : (m,) complex128
    returns : (m, 4) complex128 (rows that do not converge within ``ABERTH_MAX_ITERATIONS`` keep
    their last iterate; root selection and verification reject them if they are wrong)
    """
    b3, b1, b0 = _monic_coefficients(c, P)
    # Start from the roots of z⁴ = −b0 = P/conj(P) = e^{2iδ}, what (Q) tends to for large c and ρ
    # (the other terms are O(1/c + 1/ρ)): e^{i(δ/2 + kπ/2)}, slightly turned off the symmetry.
    start_angles = 0.5 * np.angle(-b0)[:, None] + 0.5 * np.pi * np.arange(4) + START_ANGLE_OFFSETS
    roots = np.exp(1j * start_angles)
    active = np.arange(c.shape[0])
    for _ in range(ABERTH_MAX_ITERATIONS):
        z = roots[active]
        k3, k1, k0 = b3[active, None], b1[active, None], b0[active, None]
        value = ((z + k3) * z * z + k1) * z + k0                          # z⁴ + b3 z³ + b1 z + b0
        slope = (4.0 * z + 3.0 * k3) * z * z + k1
        z0, z1, z2, z3 = z.T
        with np.errstate(divide="ignore", invalid="ignore"):
            # Σ_{j≠k} 1/(z_k − z_j) from the six pairwise differences
            i01, i02, i03 = 1.0 / (z0 - z1), 1.0 / (z0 - z2), 1.0 / (z0 - z3)
            i12, i13, i23 = 1.0 / (z1 - z2), 1.0 / (z1 - z3), 1.0 / (z2 - z3)
            repulsion = np.stack([i01 + i02 + i03, i12 + i13 - i01, i23 - i02 - i12, -i03 - i13 - i23], axis=1)
            newton = value / slope
            step = newton / (1.0 - newton * repulsion)
        step = np.where(np.isfinite(step), step, 0.0)
        roots[active] = z - step
        converged = np.all(np.abs(step) <= ABERTH_STEP_TOLERANCE * np.maximum(np.abs(z), 1.0), axis=1)
        active = active[~converged]
        if active.size == 0:
            break
    return roots


_QUARTIC_SOLVERS = {"aberth": quartic_roots_aberth, "eigvals": quartic_roots_eigvals}


# --------------------------------------------------------------------------------------------
# The reflection law in the plane
# --------------------------------------------------------------------------------------------


def _reflection_residual(theta: np.ndarray, c: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """g(θ) = Im[(c − z)(P − z) z^{-2}] and g'(θ) = Re[−2cP z^{-2} + (c + P) z^{-1}], z = e^{iθ}."""
    inverse = np.exp(-1j * theta)                                        # z^{-1}
    value = np.imag(c * P * inverse * inverse - (c + P) * inverse)       # the constant 1 is real
    slope = np.real(-2.0 * c * P * inverse * inverse + (c + P) * inverse)
    return value, slope


def _relative_miss(theta: np.ndarray, c: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Distance of p from the ray C -> z reflected at z = e^{iθ}, relative to |P|.

    With A = (c − z) conj(z), B = (P − z) conj(z) the reflected direction is conj(A)/|A| and the
    miss distance is |Im(B·A)| / |A| = |g(θ)| / |c − z|.
    """
    z = np.exp(1j * theta)
    value, _ = _reflection_residual(theta, c, P)
    return np.abs(value) / (np.abs(c - z) * np.abs(P))


def _outer_side(theta: np.ndarray, c: np.ndarray, rho: np.ndarray, delta: np.ndarray, slack: float) -> np.ndarray:
    """Both C and P on the outer side of the tangent at z (Re A > 0, Re B > 0), within ``slack``."""
    return (c * np.cos(theta) - 1.0 >= -slack) & (rho * np.cos(delta - theta) - 1.0 >= -slack)


def _select_root(roots: np.ndarray, theta_low: np.ndarray, theta_high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The root of (Q) on the unit circle with θ in [θ_lo, θ_hi] (NOTES.md's selection rule).

    roots : (m, 4) complex; theta_low, theta_high : (m,)
    returns : theta (m,) (NaN where none qualifies), found (m,) bool
    """
    modulus_error = np.abs(np.abs(roots) - 1.0)
    angles = np.angle(roots)
    qualifies = (
        (modulus_error <= UNIT_CIRCLE_TOLERANCE)
        & (angles >= theta_low[:, None] - ANGLE_TOLERANCE)
        & (angles <= theta_high[:, None] + ANGLE_TOLERANCE)
    )
    score = np.where(qualifies, modulus_error, np.inf)
    best = np.argmin(score, axis=1)
    rows = np.arange(roots.shape[0])
    found = np.isfinite(score[rows, best])
    return np.where(found, angles[rows, best], np.nan), found


def _newton_polish(theta, c, P, theta_low, theta_high, steps: int):
    """Newton steps on g(θ), each clamped to [θ_lo, θ_hi] (g' vanishes at grazing)."""
    for _ in range(steps):
        value, slope = _reflection_residual(theta, c, P)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(slope != 0.0, value / slope, 0.0)
        theta = np.clip(theta - step, theta_low, theta_high)
    return theta


def _bisection(c, P, theta_low, theta_high):
    """Root of g in [θ_lo, θ_hi], where g(θ_lo) >= 0 >= g(θ_hi) (fallback; vectorized)."""
    low, high = theta_low.copy(), theta_high.copy()
    for _ in range(BISECTION_STEPS):
        middle = 0.5 * (low + high)
        value, _ = _reflection_residual(middle, c, P)
        positive = value > 0
        low = np.where(positive, middle, low)
        high = np.where(positive, high, middle)
    return 0.5 * (low + high)


def solve_plane_angles(
    c: np.ndarray, rho: np.ndarray, delta: np.ndarray, *, newton_steps: int = 3, method: str = "aberth"
) -> tuple[np.ndarray, np.ndarray]:
    """Angle θ of the reflection point in the plane frame (S origin, R unit, C = c on the real axis).

    c : (m,) float64, D/R > 1; rho : (m,) float64, |p − S|/R > 1; delta : (m,) float64 in [0, π]
    returns : theta (m,) float64, radians from S->C towards p (NaN where invalid); valid (m,) bool
    """
    solver = _QUARTIC_SOLVERS[method]
    theta = np.full(c.shape, np.nan)
    valid = np.zeros(c.shape, dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        camera_cap = np.arccos(1.0 / c)                                  # acos(R/D)
        point_cap = np.arccos(1.0 / rho)                                 # acos(R/|p − S|)
    candidate = (
        np.isfinite(c) & np.isfinite(rho) & np.isfinite(delta)
        & (c > 1.0 + SURFACE_TOLERANCE) & (rho > 1.0 + SURFACE_TOLERANCE)
        & (delta >= 0.0) & (delta <= camera_cap + point_cap)              # paper 4.3 visibility
    )
    theta_low = np.maximum(0.0, delta - point_cap)
    theta_high = np.minimum(delta, camera_cap)

    # ---- p on the axis in front of the sphere: θ = 0 (the point facing the camera)
    on_axis = candidate & (delta <= AXIS_TOLERANCE)
    theta[on_axis] = 0.0
    valid[on_axis] = True

    # ---- the quartic, root selection, Newton polish
    rows = np.flatnonzero(candidate & ~on_axis)
    c_r, rho_r, delta_r = c[rows], rho[rows], delta[rows]
    P_r = rho_r * np.exp(1j * delta_r)
    low_r, high_r = theta_low[rows], theta_high[rows]
    roots = solver(c_r, P_r)
    theta_r, found = _select_root(roots, low_r, high_r)
    theta_r = np.where(found, np.clip(theta_r, low_r, high_r), 0.5 * (low_r + high_r))
    theta_r = _newton_polish(theta_r, c_r, P_r, low_r, high_r, newton_steps)
    verified = found & (_relative_miss(theta_r, c_r, P_r) <= MISS_TOLERANCE)

    # ---- fallback for the few that did not verify (near grazing): bisection on the bracket
    retry = np.flatnonzero(~verified)
    if retry.size:
        theta_retry = _bisection(c_r[retry], P_r[retry], low_r[retry], high_r[retry])
        ok = _relative_miss(theta_retry, c_r[retry], P_r[retry]) <= MISS_TOLERANCE
        theta_r[retry] = theta_retry
        verified[retry] = ok

    verified &= _outer_side(theta_r, c_r, rho_r, delta_r, slack=ANGLE_TOLERANCE)
    theta[rows] = np.where(verified, theta_r, np.nan)
    valid[rows] = verified
    return theta, valid


# --------------------------------------------------------------------------------------------
# World-space front ends
# --------------------------------------------------------------------------------------------


def _any_perpendicular(axes: np.ndarray) -> np.ndarray:
    """A unit vector ⟂ each unit row of ``axes`` (for points on the C–S axis, where e2 is free)."""
    helper = np.where(np.abs(axes[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    perpendicular = np.cross(axes, helper)
    return perpendicular / np.linalg.norm(perpendicular, axis=1, keepdims=True)


def _solve_block(scene_points, camera_center, sphere_center, sphere_radius, newton_steps, method):
    to_point = scene_points - sphere_center                              # q = p − S
    to_camera = camera_center - sphere_center                            # C − S
    camera_distance = np.linalg.norm(to_camera, axis=1)                  # D
    with np.errstate(invalid="ignore", divide="ignore"):
        e1 = to_camera / camera_distance[:, None]
        along = np.einsum("ij,ij->i", to_point, e1)                      # |q| cos δ
        perpendicular = to_point - along[:, None] * e1
        across = np.linalg.norm(perpendicular, axis=1)                   # |q| sin δ
        point_distance = np.hypot(along, across)
        on_axis = ~(across > AXIS_TOLERANCE * point_distance)
        e2 = perpendicular / np.where(on_axis, 1.0, across)[:, None]
    finite_axis = np.isfinite(e1).all(axis=1)
    if np.any(on_axis & finite_axis):
        pick = on_axis & finite_axis
        e2[pick] = _any_perpendicular(e1[pick])
    delta = np.arctan2(across, along)
    delta = np.where(on_axis & (along > 0), 0.0, delta)
    theta, valid = solve_plane_angles(
        camera_distance / sphere_radius, point_distance / sphere_radius, delta,
        newton_steps=newton_steps, method=method,
    )
    valid &= finite_axis & np.isfinite(e2).all(axis=1)
    reflection_points = sphere_center + sphere_radius[:, None] * (
        np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
    )
    reflection_points[~valid] = np.nan
    return reflection_points, valid


def solve_reflection_points(
    scene_points: np.ndarray,
    camera_center: np.ndarray,
    sphere_center: np.ndarray,
    sphere_radius: float,
    *,
    newton_steps: int = 3,
    method: str = "aberth",
) -> tuple[np.ndarray, np.ndarray]:
    """Reflection points on the sphere whose mirror image of the camera centre reaches each p.

    scene_points : (n, 3) float, world units
    camera_center : (3,) or (n, 3) float, world units (per-point cameras, e.g. for Jacobians)
    sphere_center : (3,) or (n, 3) float, world units
    sphere_radius : float or (n,) float, world units
    newton_steps : Newton polish steps of θ after the quartic (3 reach machine precision)
    method : "aberth" (default, faster) or "eigvals" (companion matrices) for the quartic
    returns : reflection_points (n, 3) float64, world units, on the sphere (NaN where invalid);
              valid (n,) bool (False: inside the sphere, in the blind cone, non-finite, or
              unverified; see the module docstring)
    """
    scene_points = np.asarray(scene_points, dtype=np.float64).reshape(-1, 3)
    n = scene_points.shape[0]
    camera_center = np.broadcast_to(np.asarray(camera_center, dtype=np.float64), (n, 3))
    sphere_center = np.broadcast_to(np.asarray(sphere_center, dtype=np.float64), (n, 3))
    sphere_radius = np.broadcast_to(np.asarray(sphere_radius, dtype=np.float64), (n,))
    reflection_points = np.full((n, 3), np.nan)
    valid = np.zeros(n, dtype=bool)
    for start in range(0, n, CHUNK_SIZE):
        block = slice(start, min(start + CHUNK_SIZE, n))
        reflection_points[block], valid[block] = _solve_block(
            scene_points[block], camera_center[block], sphere_center[block], sphere_radius[block],
            newton_steps, method,
        )
    return reflection_points, valid


def scene_points_to_pixels(
    scene_points: np.ndarray,
    intrinsics: Intrinsics,
    camera_rotation: np.ndarray,
    camera_center: np.ndarray,
    sphere_center: np.ndarray,
    sphere_radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel of each scene point in the lightprobe photograph (paper 4.3).

    scene_points : (n, 3) float, world units
    intrinsics : camera.Intrinsics of the probe photograph
    camera_rotation : (3, 3) world-from-camera; camera_center : (3,) world units
    sphere_center : (3,) world units; sphere_radius : float, world units
    returns : pixels (n, 2) float64 (top-left origin, centres at +0.5; NaN where invalid);
              valid (n,) bool: a verified reflection point exists, faces the camera
              ((q − S)·(C − q) > 0, within rounding at grazing) and projects in front of it. Pixels outside the image bounds
              are still valid: cropping is the caller's choice.
    """
    reflection_points, valid = solve_reflection_points(scene_points, camera_center, sphere_center, sphere_radius)
    normals = reflection_points - np.asarray(sphere_center, dtype=np.float64)
    to_camera = np.asarray(camera_center, dtype=np.float64) - reflection_points
    # Grazing reflection points (exactly on the silhouette) face the camera within rounding.
    slack = SURFACE_TOLERANCE * np.linalg.norm(normals, axis=-1) * np.linalg.norm(to_camera, axis=-1)
    with np.errstate(invalid="ignore"):
        facing = np.einsum("ij,ij->i", normals, to_camera) >= -slack
    pixels, in_front = project_points(reflection_points, intrinsics, camera_rotation, camera_center)
    valid = valid & facing & in_front & np.isfinite(pixels).all(axis=1)
    pixels[~valid] = np.nan
    return pixels, valid
