"""Per-texel diffuse maps of patterned surfaces (paper section 5.2.1), pure numpy.

"When a triangle is patterned, a per pixel estimate is carried out ... storing the diffuse BRDF
estimates in a diffuse map (dm) [with] the same dimensions as the radiance texture stored for that
particular triangle ... The update of E is still calculated per triangle (for noise reduction)."

Each patterned triangle t gets a cell of k_t x k_t texels in an atlas (usdrelight/radiance/texel_atlas.py)
at the pixel footprint of the input view it is estimated from. The irradiance E_t is taken as
smooth over a (refined, small) triangle, so with L_r = (ρ / π) E per texel and the triangle's
estimate ρ_t = π L̄_t / E_t (eq. 2, then ρ ← E ρ per rendered iteration):

    ρ_texel = ρ_t · L_texel / L̄_t          (per channel; L̄_t the mean of t's measured texels)

L_texel is the view's radiance at the texel's centre (bilinear between the pixel centres,
probe_sampling.bilinear_sample). A texel
the view does not measure (outside the photo, occluded, next to a pixel of another surface or an
unusable one) takes ρ_t. The functions here take and return arrays; the ray casting that decides
visibility stays with the caller.
"""

from __future__ import annotations

import numpy as np

from usdrelight.radiance.texel_atlas import AtlasLayout, cell_sizes
from usdrelight.optics.image_sampling import bilinear_sample

#: ρ_texel is clamped to the physical range of an albedo.
ALBEDO_RANGE = (0.0, 1.0)


def footprint_cell_sizes(triangle_vertices: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """(T,) int64 cell size k_t: the triangle's longest edge in texels of one pixel footprint.

    triangle_vertices : (T, 3, 3) float64 world; footprint : (T,) world size of a pixel of the view
    at the triangle, d_t / f_px (seen head-on: finer than the photo resolves on oblique surfaces,
    never coarser)
    """
    v = np.asarray(triangle_vertices, dtype=np.float64)
    edges = np.linalg.norm(v[:, [1, 2, 0]] - v, axis=2)
    return cell_sizes(edges, np.asarray(footprint, dtype=np.float64))


def texel_points(atlas: AtlasLayout, triangle_vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The world point each texel of the atlas samples.

    triangle_vertices : (T, 3, 3) world corners of the atlas's triangles (in its numbering)
    returns texel (n,) int64 flat texel index (row-major, of texels inside a cell), triangle (n,) int64
    (atlas numbering), points (n, 3) float64 = (1 − u − v) v0 + u v1 + v v2 (mirrored texels sample
    their mirror's point, so they copy its value)
    """
    texel = np.flatnonzero(atlas.texel_triangle.ravel() >= 0)
    triangle = atlas.texel_triangle.ravel()[texel]
    uv = atlas.texel_barycentric.reshape(-1, 2)[texel]
    v = np.asarray(triangle_vertices, dtype=np.float64)[triangle]
    points = (1.0 - uv[:, :1] - uv[:, 1:]) * v[:, 0] + uv[:, :1] * v[:, 1] + uv[:, 1:] * v[:, 2]
    return texel, triangle, points


def diffuse_map(atlas: AtlasLayout, texel: np.ndarray, triangle: np.ndarray, radiance: np.ndarray, measured: np.ndarray,
                triangle_albedo: np.ndarray) -> np.ndarray:
    """(h, w, 3) float32 the atlas's diffuse map: ρ_texel = ρ_t · L_texel / L̄_t (module docstring).

    texel, triangle : (n,) from :func:`texel_points`; radiance : (n, 3) L_texel; measured : (n,) bool
    triangle_albedo : (T, 3) ρ_t per atlas triangle (finite)
    L̄_t is the mean over t's measured texels of the lower half (the sampled half: the mirrored
    texels repeat them); a channel with L̄_t ≤ 0 and every unmeasured texel take ρ_t. Texels in
    no cell are 0.
    """
    count = len(triangle_albedo)
    sampled = measured & ~atlas.texel_mirrored.ravel()[texel]
    texels = np.bincount(triangle[sampled], minlength=count)
    mean = np.stack([np.bincount(triangle[sampled], radiance[sampled, c], count) for c in range(3)], axis=1)
    mean /= np.maximum(texels, 1)[:, None]
    rho_t = np.asarray(triangle_albedo, dtype=np.float64)[triangle]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = radiance / mean[triangle]
    usable = measured[:, None] & (mean[triangle] > 0) & np.isfinite(ratio)
    rho = np.clip(np.where(usable, rho_t * ratio, rho_t), *ALBEDO_RANGE)
    image = np.zeros((atlas.height * atlas.width, 3), dtype=np.float32)
    image[texel] = rho
    return image.reshape(atlas.height, atlas.width, 3)


def lookup(image: np.ndarray, st: np.ndarray) -> np.ndarray:
    """(n, 3) bilinear look-up of an (h, w, 3) map at USD st (n, 2) (t up: row 0 is t = 1), texel
    centres at (i + 0.5) / w -- how a renderer reads a UsdUVTexture (clamped at the border)."""
    height, width = image.shape[:2]
    pixels = np.stack([np.asarray(st[:, 0]) * width, (1.0 - np.asarray(st[:, 1])) * height], axis=1)
    pixels = np.clip(pixels, 0.5, [width - 0.5 - 1e-6, height - 0.5 - 1e-6])
    return bilinear_sample(image, pixels)[0].astype(np.float64)
