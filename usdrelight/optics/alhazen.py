r"""Alhazen's billiard on a mirror sphere: where does a scene point appear in a lightprobe photo?

The inverse of the forward model in :mod:`usdrelight.optics.mirror_sphere` (paper, section 4.3):
given the camera centre C, the sphere (centre S, radius R) and a scene point p, find the point q
on the sphere where the ray from C reflects towards p; its projection is p's pixel in the probe
photograph. Vectorized over millions of points; numpy only.

Derivation (the complex form, checked numerically here)
-------------------------------------------------------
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
1. Build the plane frame per point (e1 along S->C, e2 ⟂ e1 towards p) and c, P. Work on blocks of
   ``CHUNK_SIZE`` points in a preallocated workspace, coordinates as contiguous rows.
2. Visibility (the candidates): cos δ against cos(acos(1/c) + acos(1/ρ)); the points within
   ``VISIBILITY_MARGIN`` of the limit get the exact test on δ, so the decision is the same as
   comparing δ with the limit.
3. Default (``method="halley"``): with t = tan(θ/2), (1 + t²)² g(θ) is a real quartic G(t)
   (derived in the section "The default solver" below), the bracket [θ_lo, θ_hi] maps to
   [t_lo, t_hi] ⊂ [0, 1) algebraically, and ``HALLEY_ITERATIONS`` Halley steps from the far-field
   guess θ = δ/2, clamped to the bracket, followed by one Newton step converge to machine
   precision with no transcendental function per step (the last steps only on the points that
   ``HALLEY_CERTIFIED_ITERATIONS`` steps leave uncertified). A point is accepted when that last Newton
   step is below ``HALLEY_STEP_TOLERANCE`` and it verifies (step 5, with g in its trigonometric
   form); every other candidate (none in 10⁶ random configurations, see the benchmark) is solved
   again by the quartic path, steps 4-6.
4. Quartic path (``method="aberth"``, or ``"eigvals"``, and the fallback of 3): solve (Q) for all
   points at once by a vectorized Aberth–Ehrlich iteration, or companion-matrix eigenvalues of an
   (n, 4, 4) stack (slower; tests/bench/bench_alhazen.py measures all three), and select the root
   (|z| ≈ 1, θ in [θ_lo, θ_hi] within tolerance; the one closest to the unit circle if several
   qualify); polish θ with ``newton_steps`` Newton steps on g(θ), clamped to [θ_lo, θ_hi].
5. Verify: the reflected ray must pass within ``MISS_TOLERANCE``·|p − S| of p, and C and p must
   be on the outer side of the tangent at z.
6. Points that fail (only ever seen near the grazing limit, where two roots merge) are solved again
   by bisection on g over [θ_lo, θ_hi] and verified again; whatever still fails is flagged invalid.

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
#: Points processed per block (bounds the temporaries: about 4 MB of workspace per block).
CHUNK_SIZE = 1 << 14
#: Block of solve_plane_cosines, which the radiance pipeline calls from several threads at once:
#: larger blocks mean fewer numpy calls, hence fewer round trips through the GIL.
PLANE_COSINES_CHUNK_SIZE = 1 << 15
#: Default solver: bracketed Halley steps on the half-angle quartic G(t), then one Newton step
#: whose size must be at most HALLEY_STEP_TOLERANCE (in t = tan(θ/2)) to accept the point
#: without the fallback (Halley converges cubically, so a few steps suffice away from grazing).
HALLEY_ITERATIONS = 3
HALLEY_STEP_TOLERANCE = 1e-12
#: Of those HALLEY_ITERATIONS, the number run on every point of a block before a first Newton
#: certification; only the points it does not certify run the remaining ones (on a gathered subset).
#: Two suffice unless p or C is close to the sphere: 0 of the 2.1 M points of the sample room's
#: lat-long map (ρ >= 7.7, c = 22) and ~10 % of random configurations with ρ down to 1.2 need a third
#: (tests/bench/bench_alhazen.py); the results are those of HALLEY_ITERATIONS steps on every point.
HALLEY_CERTIFIED_ITERATIONS = 2
#: Single precision (``solve_plane_cosines(single=True)``, the lat-long registration's solve): the
#: Halley iteration, its certifying Newton step and the verification run in float32, which halves
#: the cost of every numpy pass (and sqrt's by 3x). The certificate and the verification are then
#: accepted at float32's scale: a last Newton step of at most SINGLE_STEP_TOLERANCE in t, and a
#: miss of at most SINGLE_MISS_TOLERANCE·|p − S| (float32 rounding of the residual is ~1e-6 of
#: that scale), far below a probe pixel.
#: Validity decisions are the float64 ones: the visibility test runs in float64, and every point
#: the float32 iteration does not certify or verify goes to the float64 quartic path.
SINGLE_STEP_TOLERANCE = 1e-5
SINGLE_MISS_TOLERANCE = 1e-5
#: Points with |cos δ − cos(visibility limit)| below this get the exact visibility test on δ.
VISIBILITY_MARGIN = 1e-9
#: Methods of solve_reflection_points / solve_plane_angles.
METHODS = ("halley", "aberth", "eigvals")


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
    """The root of (Q) on the unit circle with θ in [θ_lo, θ_hi].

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


def _solve_plane_angles_quartic(c, rho, delta, newton_steps, method):
    """solve_plane_angles through the quartic (Q): roots, selection, Newton polish, bisection."""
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
# The default solver: Halley iteration on the half-angle form of the reflection law
# --------------------------------------------------------------------------------------------
#
# With t = tan(θ/2) (cos θ = (1 − t²)/(1 + t²), sin θ = 2t/(1 + t²)) the reflection law
# g(θ) = cρ sin(δ − 2θ) + c sin θ − ρ sin(δ − θ) = Im[(c − z)(P − z) z^{-2}] becomes, times (1 + t²)²,
# a real quartic in t (Im P = ρ sin δ = k, Re P = ρ cos δ = r):
#
#     G(t) = k(c + 1) t⁴ + 2(2cr + c + r) t³ − 6ck t² + 2(c + r − 2cr) t + k(c − 1)
#
# The bracket [θ_lo, θ_hi] maps to [t_lo, t_hi] ⊂ [0, 1) (θ_hi <= acos(1/c) < π/2) without any
# trigonometry, G(t_lo) >= 0 >= G(t_hi), and the physical root is the one in the bracket. Halley
# steps from the far-field guess θ = δ/2, clamped to the bracket, converge cubically; a last
# Newton step certifies it. No transcendental function is evaluated per step: the whole solve is
# about a hundred multiply-adds per point. Points whose last step is not below
# HALLEY_STEP_TOLERANCE, or that do not verify, are handed to the quartic path above.

#: Rows of the per-block workspace used by _half_angle_solve: its 18 scratch rows, then 1/ρ and
#: sin acos(1/ρ) = sqrt(1 − 1/ρ²), which _candidates computes and the bracket reuses.
_HALF_ANGLE_ROWS = 20
#: Rows of the float32 workspace of the single-precision solve: _half_angle_solve's, then ρ, cos δ
#: and sin δ rounded to float32.
_SINGLE_ROWS = _HALF_ANGLE_ROWS + 3


def _quartic_and_slope(t, a4, a3, a2, a1, a0, d3, d2, d1, value, slope) -> None:
    """G(t) = a4 t⁴ + a3 t³ + a2 t² + a1 t + a0 and G'(t) = d3 t³ + d2 t² + d1 t + a1 (Horner,
    in place into ``value`` and ``slope``: no temporaries)."""
    _horner_into(value, t, a4, a3, a2, a1, a0)
    _horner_into(slope, t, d3, d2, d1, a1)


def _horner_into(out, t, leading, *coefficients) -> None:
    """out = (((leading t + c1) t + c2) t + ...) + c_last, in place."""
    np.multiply(leading, t, out=out)
    for coefficient in coefficients[:-1]:
        out += coefficient
        out *= t
    out += coefficients[-1]


def _halley_steps(count, t, a4, a3, a2, a1, a0, d3, d2, d1, h2, low, high, value, slope, curve, tmp) -> None:
    """``count`` Halley steps t −= 2GG' / (2G'² − GG'') = GG' / (G'² − G·G''/2), each clamped to
    [low, high], in place (h2 = 6 a4, so that G''/2 = (h2 t + d2) t + a2 with d2 = 3 a3)."""
    for _ in range(count):
        _quartic_and_slope(t, a4, a3, a2, a1, a0, d3, d2, d1, value, slope)  # G, G'
        np.multiply(h2, t, out=curve)
        curve += d2
        curve *= t
        curve += a2                                                      # G''/2
        curve *= value
        np.multiply(slope, slope, out=tmp)
        tmp -= curve                                                     # G'² − G·G''/2
        slope *= value                                                   # GG'
        slope /= tmp
        t -= slope
        np.maximum(t, low, out=t)
        np.minimum(t, high, out=t)


def _half_angle_solve(c, rho, cos_delta, sin_delta, work, step_tolerance=None, miss_tolerance=None):
    """Root t = tan(θ/2) of G in [t_lo, t_hi], then cos θ, sin θ and the verification.

    c : (1,) or (m,); rho, cos_delta, sin_delta : (m,); all of work's dtype (float64, or float32
    with the single-precision tolerances)
    step_tolerance, miss_tolerance : the certificate and the verification (default
    HALLEY_STEP_TOLERANCE, MISS_TOLERANCE)
    work : (_HALF_ANGLE_ROWS, m) scratch (every temporary lives there; numpy is slow when
           a block allocates dozens of fresh arrays); its last two rows hold 1/ρ and
           sqrt(1 − 1/ρ²) on entry (from :func:`_candidates`)
    returns : cos_theta, sin_theta (views into ``work``), ok (m,) bool: converged (last Newton
              step <= step_tolerance, inside the bracket) and verified (the reflected ray
              passes within miss_tolerance·|p − S| of p, by the trigonometric residual g, which is
              independent of G; C and p on the outer side of the tangent, slack ANGLE_TOLERANCE).
              Meaningless (but harmless) where the inputs have no reflection: the caller masks.
    """
    k, r, a4, a3, a2, a1, a0, d3, d2, d1, h2, low, high, t, value, slope, curve, tmp, inverse_rho, point_sine = work
    step_tolerance = HALLEY_STEP_TOLERANCE if step_tolerance is None else step_tolerance
    miss_tolerance = MISS_TOLERANCE if miss_tolerance is None else miss_tolerance
    # Expressions of c alone are formed on c's shape: one value for the usual single camera, instead
    # of a pass over the block each.
    # ---- coefficients of G, G' = d3 t³ + d2 t² + d1 t + a1, G''/2 = h2 t² + d2 t + a2
    np.multiply(rho, sin_delta, out=k)                                   # Im P
    np.multiply(rho, cos_delta, out=r)                                   # Re P
    np.multiply(k, c + 1.0, out=a4)                                      # k(c + 1)
    np.multiply(k, c - 1.0, out=a0)                                      # k(c − 1)
    np.multiply(k, -6.0 * c, out=a2)                                     # −6ck
    np.multiply(r, 2.0 * c, out=tmp)                                     # 2cr
    np.add(r, c, out=a1)
    np.add(a1, tmp, out=a3)
    a3 += a3                                                             # 2(2cr + c + r)
    a1 -= tmp
    a1 += a1                                                             # 2(c + r − 2cr)
    np.multiply(a4, 4.0, out=d3)
    np.multiply(a3, 3.0, out=d2)
    np.add(a2, a2, out=d1)
    np.multiply(a4, 6.0, out=h2)                                          # G''/2 = (h2 t + d2) t + a2
    # ---- bracket and start: t_hi = min(tan(δ/2), tan(acos(1/c)/2)), t_lo = tan(max(0, δ − acos(1/ρ))/2)
    np.add(cos_delta, 1.0, out=tmp)
    np.divide(sin_delta, tmp, out=high)                                  # tan(δ/2)
    np.multiply(high, high, out=t)
    t += 1.0
    np.sqrt(t, out=t)
    t += 1.0
    np.divide(high, t, out=t)                                            # tan(δ/4): θ = δ/2
    np.minimum(high, np.sqrt((c - 1.0) / (c + 1.0)), out=high)           # tan(acos(1/c)/2)
    np.multiply(sin_delta, inverse_rho, out=curve)
    np.multiply(cos_delta, point_sine, out=tmp)
    curve -= tmp                                                         # sin(δ − acos(1/ρ))
    np.multiply(cos_delta, inverse_rho, out=tmp)
    np.multiply(sin_delta, point_sine, out=low)
    tmp += low
    tmp += 1.0                                                           # 1 + cos(δ − acos(1/ρ))
    np.divide(curve, tmp, out=low)
    np.maximum(low, 0.0, out=low)
    np.maximum(t, low, out=t)
    np.minimum(t, high, out=t)
    # ---- Halley steps t −= 2GG' / (2G'² − GG''), clamped to the bracket; the first
    # HALLEY_CERTIFIED_ITERATIONS on every point, the rest only where a Newton step does not yet
    # certify convergence (numpy has no early exit per element: a full-array step costs the same for
    # converged points)
    coefficients = (a4, a3, a2, a1, a0, d3, d2, d1, h2)
    first = min(HALLEY_CERTIFIED_ITERATIONS, HALLEY_ITERATIONS)
    _halley_steps(first, t, *coefficients, low, high, value, slope, curve, tmp)
    # ---- a Newton step: its size certifies convergence (the error after it is ~ step²)
    _quartic_and_slope(t, a4, a3, a2, a1, a0, d3, d2, d1, value, slope)
    value /= slope
    np.abs(value, out=curve)
    ok = curve <= step_tolerance                                         # False for NaN
    slow = np.flatnonzero(~ok) if HALLEY_ITERATIONS > first else np.empty(0, dtype=np.intp)
    if slow.size:
        # the remaining Halley steps and the certifying Newton step on the uncertified points,
        # from their iterate before the Newton step (as if every point had run all the steps)
        subset = work[2:18, slow]                                        # a gathered copy (a4 ... tmp)
        *sub_coefficients, sub_low, sub_high, sub_t, sub_value, sub_slope, sub_curve, sub_tmp = subset
        _halley_steps(HALLEY_ITERATIONS - first, sub_t, *sub_coefficients, sub_low, sub_high, sub_value, sub_slope,
                      sub_curve, sub_tmp)
        _quartic_and_slope(sub_t, *sub_coefficients[:8], sub_value, sub_slope)
        sub_value /= sub_slope
        t[slow] = sub_t
        value[slow] = sub_value
        ok[slow] = np.abs(sub_value) <= step_tolerance
    t -= value
    low -= step_tolerance
    high += step_tolerance
    ok &= t >= low
    ok &= t <= high
    # ---- cos θ, sin θ and the verification in the trigonometric form (buffers reused)
    t_square, inverse, cos_theta, sin_theta, sin_1, cos_1 = a4, a3, a2, a1, a0, d3
    np.multiply(t, t, out=t_square)
    np.add(t_square, 1.0, out=inverse)
    np.divide(1.0, inverse, out=inverse)
    np.subtract(1.0, t_square, out=cos_theta)
    cos_theta *= inverse                                                 # cos θ
    np.add(t, t, out=sin_theta)
    sin_theta *= inverse                                                 # sin θ
    np.multiply(sin_delta, cos_theta, out=sin_1)
    np.multiply(cos_delta, sin_theta, out=tmp)
    sin_1 -= tmp                                                         # sin(δ − θ)
    np.multiply(cos_delta, cos_theta, out=cos_1)
    np.multiply(sin_delta, sin_theta, out=tmp)
    cos_1 += tmp                                                         # cos(δ − θ)
    np.multiply(sin_1, cos_theta, out=value)
    np.multiply(cos_1, sin_theta, out=tmp)
    value -= tmp                                                         # sin(δ − 2θ)
    value *= rho
    value += sin_theta
    value *= c
    np.multiply(rho, sin_1, out=tmp)
    value -= tmp                                                         # g(θ)
    np.abs(value, out=value)
    # (miss_tolerance |c − z|)² = miss_tolerance² (c² + 1 − 2c cos θ)
    np.multiply(cos_theta, -2.0 * miss_tolerance**2 * c, out=tmp)
    tmp += miss_tolerance**2 * (c * c + 1.0)
    np.sqrt(tmp, out=tmp)                                                # miss_tolerance |c − z|
    tmp *= rho
    ok &= value <= tmp                                                   # |g| / (|c − z||P|)
    np.multiply(c, cos_theta, out=tmp)
    ok &= tmp >= 1.0 - ANGLE_TOLERANCE                                   # Re A > 0: C outside
    np.multiply(rho, cos_1, out=tmp)
    ok &= tmp >= 1.0 - ANGLE_TOLERANCE                                   # Re B > 0: p outside
    return cos_theta, sin_theta, ok


def _candidates(c, rho, cos_delta, delta_at, work):
    """Inputs with a reflection: finite, camera and point outside the sphere, δ within the
    visibility limit acos(1/c) + acos(1/ρ) (paper 4.3), decided exactly as the quartic path does.

    Most points are decided by cos δ against cos(limit) = 1/(cρ) − sqrt(1 − 1/c²) sqrt(1 − 1/ρ²)
    (cos is decreasing on [0, π] and the limit is below π), which needs no arccos; the few within
    VISIBILITY_MARGIN of the limit are decided by the exact test on δ = delta_at(indices).
    c : (1,) or (m,); rho, cos_delta : (m,); work : (_HALF_ANGLE_ROWS, m) scratch: leaves 1/ρ and
    sqrt(1 − 1/ρ²) in its last two rows for :func:`_half_angle_solve`
    returns : (m,) bool
    """
    margin, inverse_rho, point_sine = work[0], work[-2], work[-1]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        basic = rho > 1.0 + SURFACE_TOLERANCE                            # False for NaN
        basic &= rho < np.inf
        camera_ok = (c > 1.0 + SURFACE_TOLERANCE) & (c < np.inf)         # on c's shape
        if camera_ok.size == 1:
            if not camera_ok[0]:
                basic[:] = False
        else:
            basic &= camera_ok
        inverse_c = 1.0 / c
        np.divide(1.0, rho, out=inverse_rho)
        np.multiply(inverse_rho, inverse_rho, out=point_sine)
        np.subtract(1.0, point_sine, out=point_sine)
        np.sqrt(point_sine, out=point_sine)                              # sin acos(1/ρ)
        np.multiply(point_sine, np.sqrt(1.0 - inverse_c * inverse_c), out=margin)  # sin acos(1/c) sin acos(1/ρ)
        np.multiply(inverse_rho, inverse_c, out=work[1])
        margin -= work[1]                                                # −cos(limit)
        margin += cos_delta                                              # cos δ − cos(limit)
        candidate = margin > VISIBILITY_MARGIN
        candidate &= basic
        np.abs(margin, out=margin)
        unsure = margin <= VISIBILITY_MARGIN                             # False for NaN, like before
        unsure &= basic
    unsure = np.flatnonzero(unsure)
    if unsure.size:
        delta = delta_at(unsure)
        c_unsure = np.broadcast_to(c, rho.shape)[unsure]
        with np.errstate(invalid="ignore", divide="ignore"):
            limit = np.arccos(1.0 / c_unsure) + np.arccos(1.0 / rho[unsure])
        candidate[unsure] = (delta >= 0.0) & (delta <= limit)
    return candidate


def _solve_plane_halley(c, rho, cos_delta, sin_delta, delta_at, on_axis, newton_steps, work, single=None):
    """cos θ, sin θ (NaN where invalid), valid, and the number of points solved by the fallback.

    c : (1,) or (m,); rho, cos_delta, sin_delta : (m,), with sin δ >= 0; delta_at(indices) : δ of
    those points (computed only for the few that need it); on_axis : (m,) bool, δ = 0 (θ = 0);
    work : (_HALF_ANGLE_ROWS, m) float64 scratch
    single : None, or a (_SINGLE_ROWS, m) float32 scratch: the Halley iteration, its certificate and
        the verification then run in float32 (SINGLE_STEP_TOLERANCE, SINGLE_MISS_TOLERANCE); the
        visibility test stays float64, and so does the fallback for the points float32 leaves out
    """
    candidate = _candidates(c, rho, cos_delta, delta_at, work)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if single is None:
            cos_theta, sin_theta, valid = _half_angle_solve(c, rho, cos_delta, sin_delta, work)
        else:
            rows = _HALF_ANGLE_ROWS
            single[rows - 2:rows] = work[rows - 2:rows]                  # 1/ρ, sqrt(1 − 1/ρ²), rounded
            single[rows], single[rows + 1], single[rows + 2] = rho, cos_delta, sin_delta
            cos_single, sin_single, valid = _half_angle_solve(
                c.astype(np.float32), single[rows], single[rows + 1], single[rows + 2], single[:rows],
                SINGLE_STEP_TOLERANCE, SINGLE_MISS_TOLERANCE,
            )
            cos_theta, sin_theta = work[0], work[1]                      # float64 (the fallback's too)
            cos_theta[:], sin_theta[:] = cos_single, sin_single
    valid &= candidate
    on_axis = on_axis & candidate                                        # θ = 0, facing the camera
    if on_axis.any():
        cos_theta[on_axis], sin_theta[on_axis], valid[on_axis] = 1.0, 0.0, True
    retry = np.flatnonzero(candidate > valid)                            # candidate and not valid
    if retry.size:
        # the quartic path (Aberth roots, selection, polish, bisection, verification)
        theta_retry, valid_retry = _solve_plane_angles_quartic(
            np.broadcast_to(c, rho.shape)[retry], rho[retry], delta_at(retry), newton_steps, "aberth"
        )
        cos_theta[retry], sin_theta[retry], valid[retry] = np.cos(theta_retry), np.sin(theta_retry), valid_retry
    if not valid.all():
        invalid = ~valid
        cos_theta[invalid] = np.nan
        sin_theta[invalid] = np.nan
    return cos_theta, sin_theta, valid, retry.size


def _workspace(rows: int, n: int) -> np.ndarray:
    return np.empty((rows, min(max(n, 1), CHUNK_SIZE)))


def solve_plane_angles(
    c: np.ndarray,
    rho: np.ndarray,
    delta: np.ndarray,
    *,
    newton_steps: int = 3,
    method: str = "halley",
    info: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Angle θ of the reflection point in the plane frame (S origin, R unit, C = c on the real axis).

    c : (m,) float64, D/R > 1; rho : (m,) float64, |p − S|/R > 1; delta : (m,) float64 in [0, π]
    newton_steps : polish steps of the quartic path ("aberth", "eigvals", and the fallback)
    method : "halley" (default: Halley iteration on the half-angle form, the quartic path as the
             fallback for points that do not converge), "aberth" or "eigvals" (roots of (Q))
    info : if a dict is given, ``info["fallbacks"]`` is set to the number of points that the
           "halley" method handed to the quartic path (0 for the other methods)
    returns : theta (m,) float64, radians from S->C towards p (NaN where invalid); valid (m,) bool
    """
    if method not in METHODS:
        raise ValueError(f"solve_plane_angles: unknown method {method!r}")
    shape = np.broadcast_shapes(np.shape(c), np.shape(rho), np.shape(delta))
    c, rho, delta = (np.broadcast_to(np.asarray(x, dtype=np.float64), shape).reshape(-1) for x in (c, rho, delta))
    if info is not None:
        info["fallbacks"] = 0
    if method != "halley":
        theta, valid = _solve_plane_angles_quartic(c, rho, delta, newton_steps, method)
        return theta.reshape(shape), valid.reshape(shape)
    theta = np.empty(c.shape)
    valid = np.empty(c.shape, dtype=bool)
    work = _workspace(_HALF_ANGLE_ROWS + 2, c.size)
    for start in range(0, c.size, CHUNK_SIZE):
        block = slice(start, min(start + CHUNK_SIZE, c.size))
        m = block.stop - block.start
        cos_delta, sin_delta = work[_HALF_ANGLE_ROWS:, :m]
        d = delta[block]
        with np.errstate(invalid="ignore"):
            np.cos(d, out=cos_delta)
            np.sin(d, out=sin_delta)
        in_range = (d >= 0.0) & (d <= np.pi)                             # where cos δ determines δ
        cos_theta, sin_theta, valid[block], count = _solve_plane_halley(
            c[block], np.where(in_range, rho[block], np.nan), cos_delta, sin_delta, d.__getitem__,
            d <= AXIS_TOLERANCE, newton_steps, work[:_HALF_ANGLE_ROWS, :m],
        )
        np.arctan2(sin_theta, cos_theta, out=theta[block])
        if info is not None:
            info["fallbacks"] += count
    return theta.reshape(shape), valid.reshape(shape)


def solve_plane_cosines(
    c: np.ndarray,
    rho: np.ndarray,
    cos_delta: np.ndarray,
    sin_delta: np.ndarray,
    *,
    newton_steps: int = 3,
    single: bool = False,
    info: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`solve_plane_angles` with δ given by its cosine and sine, returning cos θ and sin θ.

    For callers that know cos δ and sin δ without δ: seen from the sphere centre, δ depends only on
    the direction of p, so a lat-long map gets cos δ and sin δ from its separable direction grid
    and never needs an arccos or an arctan2 per point (the solver itself works on them; δ is only
    formed, by arctan2, for the rare points near the visibility limit or handed to the fallback).

    c : scalar or (m,) float64, D/R; rho : (m,) float64, |p − S|/R; cos_delta, sin_delta : (m,)
    float64, with sin δ >= 0 and cos² δ + sin² δ = 1 to rounding (p on the C–S axis in front of the
    sphere: sin δ <= ``AXIS_TOLERANCE`` and cos δ > 0, θ = 0)
    newton_steps, info : as in :func:`solve_plane_angles`
    single : run the Halley iteration in float32 (about twice as fast; θ to ~2e-7 rad, the miss
             verified to SINGLE_MISS_TOLERANCE·|p − S|, see SINGLE_STEP_TOLERANCE): for callers that
             need a pixel, not the last digit -- the lat-long registration
    returns : cos_theta, sin_theta (m,) float64 (NaN where invalid), valid (m,) bool -- the
              decisions of ``solve_plane_angles(c, rho, arctan2(sin_delta, cos_delta))``
    """
    rho, cos_delta, sin_delta = (np.asarray(x, dtype=np.float64).reshape(-1) for x in (rho, cos_delta, sin_delta))
    c = np.asarray(c, dtype=np.float64).reshape(-1)
    m = rho.size
    cos_theta, sin_theta = np.empty(m), np.empty(m)
    valid = np.empty(m, dtype=bool)
    if info is not None:
        info["fallbacks"] = 0
    work = np.empty((_HALF_ANGLE_ROWS, min(max(m, 1), PLANE_COSINES_CHUNK_SIZE)))
    single_work = np.empty((_SINGLE_ROWS, work.shape[1]), dtype=np.float32) if single else None
    for start in range(0, m, PLANE_COSINES_CHUNK_SIZE):
        block = slice(start, min(start + PLANE_COSINES_CHUNK_SIZE, m))
        cos_block, sin_block = cos_delta[block], sin_delta[block]
        with np.errstate(invalid="ignore"):
            in_front = (sin_block <= AXIS_TOLERANCE) & (cos_block > 0.0)     # δ = 0

        def delta_at(indices, cos_block=cos_block, sin_block=sin_block, in_front=in_front):
            return np.where(in_front[indices], 0.0, np.arctan2(sin_block[indices], cos_block[indices]))

        size = block.stop - block.start
        block_cos, block_sin, valid[block], count = _solve_plane_halley(
            c if c.size == 1 else c[block], rho[block], cos_block, sin_block, delta_at, in_front, newton_steps,
            work[:, :size], None if single_work is None else single_work[:, :size],
        )
        cos_theta[block], sin_theta[block] = block_cos, block_sin
        if info is not None:
            info["fallbacks"] += count
    return cos_theta, sin_theta, valid


# --------------------------------------------------------------------------------------------
# World-space front ends
# --------------------------------------------------------------------------------------------


def _any_perpendicular(axes: np.ndarray) -> np.ndarray:
    """A unit vector ⟂ each unit row of ``axes`` (for points on the C–S axis, where e2 is free)."""
    helper = np.where(np.abs(axes[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    perpendicular = np.cross(axes, helper)
    return perpendicular / np.linalg.norm(perpendicular, axis=1, keepdims=True)


def _solve_block_quartic(scene_points, camera_center, sphere_center, sphere_radius, newton_steps, method):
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
    theta, valid = _solve_plane_angles_quartic(
        camera_distance / sphere_radius, point_distance / sphere_radius, delta, newton_steps, method
    )
    valid &= finite_axis & np.isfinite(e2).all(axis=1)
    reflection_points = sphere_center + sphere_radius[:, None] * (
        np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
    )
    reflection_points[~valid] = np.nan
    return reflection_points, valid


#: Rows of the per-block workspace of _solve_block_halley (its own 14, then _half_angle_solve's).
_BLOCK_ROWS = 13 + _HALF_ANGLE_ROWS


def _solve_block_halley(scene_points, camera_center, sphere_center, sphere_radius, newton_steps, out, work):
    """One block of solve_reflection_points by the Halley path, written into ``out`` (m, 3).

    scene_points : (m, 3); camera_center, sphere_center : (1, 3) or (m, 3); sphere_radius : (1,)
    or (m,); work : (_BLOCK_ROWS, m) scratch. Works on coordinate rows (contiguous (m,) arrays:
    numpy is slow on (m, 3) arrays, whose inner loops have length 3).
    returns : valid (m,) bool, the number of points solved by the fallback
    """
    q, perpendicular = work[0:3], work[3:6]
    along, across, point_distance, cos_delta, sin_delta, rho, c = work[6:13]
    np.subtract(scene_points.T, sphere_center.T, out=q)                  # q = p − S, by rows
    to_camera = camera_center.T - sphere_center.T                        # (3, 1) or (3, m)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        camera_distance = np.sqrt(np.einsum("i...,i...->...", to_camera, to_camera))   # D
        e1 = to_camera / camera_distance                                 # unit S -> C, by rows
        np.multiply(q[0], e1[0], out=along)
        for i in (1, 2):
            np.multiply(q[i], e1[i], out=cos_delta)
            along += cos_delta                                           # |q| cos δ
        np.multiply(e1, along, out=perpendicular)
        np.subtract(q, perpendicular, out=perpendicular)                 # q − (q·e1) e1
        np.einsum("ij,ij->j", perpendicular, perpendicular, out=across)
        np.sqrt(across, out=across)                                      # |q| sin δ
        np.einsum("ij,ij->j", q, q, out=point_distance)
        np.sqrt(point_distance, out=point_distance)                      # |q|
        on_axis = ~(across > AXIS_TOLERANCE * point_distance)
        in_front = on_axis & (along > 0)                                 # δ = 0

        def delta_at(indices):                                           # δ, only where needed
            return np.where(in_front[indices], 0.0, np.arctan2(across[indices], along[indices]))

        np.divide(along, point_distance, out=cos_delta)
        np.divide(across, point_distance, out=sin_delta)
        np.divide(point_distance, sphere_radius, out=rho)
        if camera_distance.shape[0] == 1 and sphere_radius.shape[0] == 1:
            c = camera_distance / sphere_radius                          # (1,): one camera
        else:
            np.divide(camera_distance, sphere_radius, out=c)
        cos_theta, sin_theta, valid, fallbacks = _solve_plane_halley(
            c, rho, cos_delta, sin_delta, delta_at, in_front, newton_steps, work[13:]
        )
        # q = S + R (cos θ e1 + sin θ e2), e2 = perpendicular / |perpendicular|
        across[on_axis] = 1.0                                            # there sin θ = 0
        sin_theta *= sphere_radius
        sin_theta /= across
        cos_theta *= sphere_radius
        for i in range(3):
            column = out[:, i]
            np.multiply(perpendicular[i], sin_theta, out=column)
            np.multiply(cos_theta, e1[i], out=along)
            column += along
            column += sphere_center[:, i]
    out[~valid] = np.nan
    return valid, fallbacks


def solve_reflection_points(
    scene_points: np.ndarray,
    camera_center: np.ndarray,
    sphere_center: np.ndarray,
    sphere_radius: float,
    *,
    newton_steps: int = 3,
    method: str = "halley",
    info: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Reflection points on the sphere whose mirror image of the camera centre reaches each p.

    scene_points : (n, 3) float, world units
    camera_center : (3,) or (n, 3) float, world units (per-point cameras, e.g. for Jacobians)
    sphere_center : (3,) or (n, 3) float, world units
    sphere_radius : float or (n,) float, world units
    newton_steps : Newton polish steps of θ after the quartic (3 reach machine precision), in the
                   quartic methods and the fallback of "halley"
    method : "halley" (default, fastest: bracketed Halley iteration on the half-angle form, the
             quartic path with Aberth roots as the fallback for points that do not converge),
             "aberth" or "eigvals" (roots of (Q) for every point; see the module docstring)
    info : if a dict is given, ``info["fallbacks"]`` is set to the number of points that the
           "halley" method handed to the quartic path (0 for the other methods)
    returns : reflection_points (n, 3) float64, world units, on the sphere (NaN where invalid);
              valid (n,) bool (False: inside the sphere, in the blind cone, non-finite, or
              unverified; see the module docstring)
    """
    reflection_points, valid, blocks = _solve_in_blocks(
        scene_points, camera_center, sphere_center, sphere_radius, newton_steps, method
    )
    fallbacks = sum(count for _, count in blocks)
    if info is not None:
        info["fallbacks"] = fallbacks
    return reflection_points, valid


def _solve_in_blocks(scene_points, camera_center, sphere_center, sphere_radius, newton_steps, method):
    """solve_reflection_points block by block: returns the (n, 3) and (n,) outputs and a generator
    that fills them, yielding (block slice, fallback count) after each block, so that a caller can
    post-process a block while it is in cache (numpy is several times slower on whole arrays of
    millions of rows, which allocate and fault fresh pages for every temporary)."""
    if method not in METHODS:
        raise ValueError(f"solve_reflection_points: unknown method {method!r}")
    scene_points = np.asarray(scene_points, dtype=np.float64).reshape(-1, 3)
    n = scene_points.shape[0]

    def rows(array, width):
        array = np.asarray(array, dtype=np.float64).reshape((-1, width) if width else (-1,))
        return array if array.shape[0] == 1 else np.broadcast_to(array, (n, width) if width else (n,))

    camera_center, sphere_center, sphere_radius = rows(camera_center, 3), rows(sphere_center, 3), rows(sphere_radius, 0)
    reflection_points = np.empty((n, 3))
    valid = np.empty(n, dtype=bool)

    def blocks():
        work = _workspace(_BLOCK_ROWS, n) if method == "halley" else None
        for start in range(0, n, CHUNK_SIZE):
            block = slice(start, min(start + CHUNK_SIZE, n))
            m = block.stop - block.start
            per_block = [a if a.shape[0] == 1 else a[block] for a in (camera_center, sphere_center, sphere_radius)]
            if method == "halley":
                valid[block], count = _solve_block_halley(
                    scene_points[block], *per_block, newton_steps, reflection_points[block], work[:, :m]
                )
            else:
                camera, center = (np.broadcast_to(a, (m, 3)) for a in per_block[:2])
                reflection_points[block], valid[block] = _solve_block_quartic(
                    scene_points[block], camera, center, np.broadcast_to(per_block[2], (m,)), newton_steps, method
                )
                count = 0
            yield block, count

    return reflection_points, valid, blocks()


def scene_points_to_pixels(
    scene_points: np.ndarray,
    intrinsics: Intrinsics,
    camera_rotation: np.ndarray,
    camera_center: np.ndarray,
    sphere_center: np.ndarray,
    sphere_radius: float,
    *,
    method: str = "halley",
    info: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel of each scene point in the lightprobe photograph (paper 4.3).

    scene_points : (n, 3) float, world units
    intrinsics : camera.Intrinsics of the probe photograph
    camera_rotation : (3, 3) world-from-camera; camera_center : (3,) world units
    sphere_center : (3,) world units; sphere_radius : float, world units
    method, info : as in solve_reflection_points
    returns : pixels (n, 2) float64 (top-left origin, centres at +0.5; NaN where invalid);
              valid (n,) bool: a verified reflection point exists, faces the camera
              ((q − S)·(C − q) > 0, within rounding at grazing) and projects in front of it. Pixels outside the image bounds
              are still valid: cropping is the caller's choice.
    """
    camera_center = np.asarray(camera_center, dtype=np.float64)
    sphere_center = np.asarray(sphere_center, dtype=np.float64)
    reflection_points, valid, blocks = _solve_in_blocks(
        scene_points, camera_center, sphere_center, sphere_radius, 3, method
    )
    pixels = np.empty((reflection_points.shape[0], 2))
    fallbacks = 0
    for block, count in blocks:                                          # while the block is in cache
        fallbacks += count
        points = reflection_points[block]
        # facing the camera: (q − S)·(C − q) >= 0, within rounding at grazing (the silhouette)
        dot, normal_2, camera_2 = (np.zeros(points.shape[0]) for _ in range(3))
        for i in range(3):
            normal = points[:, i] - sphere_center[i]
            to_camera = camera_center[i] - points[:, i]
            dot += normal * to_camera
            normal *= normal
            normal_2 += normal
            to_camera *= to_camera
            camera_2 += to_camera
        normal_2 *= camera_2
        np.sqrt(normal_2, out=normal_2)
        normal_2 *= -SURFACE_TOLERANCE
        block_pixels, in_front = project_points(points, intrinsics, camera_rotation, camera_center)
        ok = valid[block]                                                # a view: updates valid
        with np.errstate(invalid="ignore"):
            ok &= dot >= normal_2
        ok &= in_front
        ok &= np.isfinite(block_pixels[:, 0])
        ok &= np.isfinite(block_pixels[:, 1])
        block_pixels[~ok] = np.nan
        pixels[block] = block_pixels
    if info is not None:
        info["fallbacks"] = fallbacks
    return pixels, valid
