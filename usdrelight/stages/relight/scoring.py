"""The relight stage's renders on disk and their scores against the photographs (EXR, PNG previews,
the relative error image, the side-by-side comparison; usdrelight/io/compare.py).
"""

from __future__ import annotations

import numpy as np
from pxr import Sdf

from usdrelight.io import compare, ldr, preview
from usdrelight.io.exr import write_exr
from usdrelight.io.image_reader import read_image
from usdrelight.optics.image_sampling import resample_image
from usdrelight.stages.context import StageContext


#: Relative error shown as the top of the false-colour scale.
ERROR_PREVIEW_MAX = 0.2  # display scale only


def render_resolution(image_size: tuple[int, int], scale: float) -> tuple[int, int]:
    width, height = image_size
    return max(8, int(round(width * scale))), max(8, int(round(height * scale)))


def read_photo(view, width: int, height: int) -> np.ndarray:
    """The view's photograph in working-space radiance (exposure undone), at the render's size."""
    image = read_image(view.image, view.color_space)
    radiance = np.where(image.valid[..., None], image.rgb * np.float32(2.0 ** -view.exposure), np.nan)
    if (image.width, image.height) != (width, height):
        radiance = resample_image(radiance, width, height)
    return radiance.astype(np.float32)


def _stem(lighting, view_path: str) -> str:
    return f"{lighting.name}_{Sdf.Path(view_path).name}"


def write_render(context: StageContext, lighting, view_path: str, image: np.ndarray, photo) -> dict:
    stem = _stem(lighting, view_path)
    exr_path, exr_asset = context.asset(f"{stem}.exr")
    write_exr(exr_path, image)
    png_path, png_asset = context.asset(f"{stem}.png")
    # A scored render uses its photo's exposure, so that the two PNGs compare by eye.
    reference = photo if photo is not None else image
    exposure = preview.auto_exposure(np.nan_to_num(reference), np.all(np.isfinite(reference), axis=-1))
    preview.write_preview_png(png_path, image, exposure=exposure)
    return {"image": exr_asset, "preview": png_asset, "exposure": exposure,
            "png": context.asset_dir / png_path.name}


def score_render(context: StageContext, lighting, view_path: str, image, photo, ids, estimated) -> dict:
    """Relative error image and figures over the estimated and the neutral surfaces."""
    stem = _stem(lighting, view_path)
    capture_ids = np.where(ids >= 0, ids, 0)
    on_scene = (ids >= 0) & (ids < len(estimated))
    masks = {"estimated": on_scene & estimated[capture_ids], "neutral": on_scene & ~estimated[capture_ids]}
    scores = {name: compare.score(image, photo, mask, ids) for name, mask in masks.items()}
    error = compare.relative_error_image(image, photo, on_scene)
    error_path, error_asset = context.asset(f"{stem}_error.exr")
    write_exr(error_path, {"Y": error, "triangle": ids.astype(np.float32)})
    error_png, error_png_asset = context.asset(f"{stem}_error.png")
    preview.write_false_color_png(error_png, error, vmin=0.0, vmax=ERROR_PREVIEW_MAX, mask=on_scene)
    entry = {"scores": scores, "error_image": error_asset, "error_preview": error_png_asset}
    if context.parameters["preview"]:
        entry["comparison_png"] = _comparison_png(context, stem, photo, image, error, on_scene)
    return entry


def _comparison_png(context: StageContext, stem: str, photo, image, error, mask):
    """photo | render | relative error (0 - 20 %), one PNG."""
    finite = np.all(np.isfinite(photo), axis=-1)
    exposure = preview.auto_exposure(np.nan_to_num(photo), finite)
    panels = [preview.display_encode(np.nan_to_num(photo), exposure=exposure),
              preview.display_encode(image, exposure=exposure),
              np.where(mask[..., None], preview.viridis(np.nan_to_num(error) / ERROR_PREVIEW_MAX), 0.15)]
    gap = np.ones((photo.shape[0], 4, 3), dtype=np.float32)
    strip = np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
    path, _ = context.asset(f"{stem}_comparison.png")
    ldr.write_png(path, np.clip(np.rint(strip * 255.0), 0, 255).astype(np.uint8))
    return context.asset_dir / path.name


def render_figures(entry: dict) -> dict:
    figures = {"view": entry["view"], "spp": entry["spp"], "resolution": list(entry["resolution"]),
               "samples_per_second": entry["samples_per_second"]}
    if "scores" in entry:
        figures["scores"] = {name: score.as_dict() for name, score in entry["scores"].items()}
    return figures


def score_line(lighting, view_path: str, entry: dict) -> str:
    parts = []
    for name, score in entry["scores"].items():
        parts.append(f"{name} mean {score.mean_relative_error:.1%}, p95 {score.p95_relative_error:.1%}, "
                     f"PSNR {score.psnr:.1f} dB, per triangle {score.triangle_relative_error:.1%} "
                     f"(mean {score.triangle_mean_relative_error:.1%})")
    return f"lighting '{lighting.name}' vs photo {view_path}: " + "; ".join(parts)
