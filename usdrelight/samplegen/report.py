"""Measured results on a generated sample, for the README (so its figures stay true).

    python -m usdrelight.samplegen.report [SAMPLE_DIR] [--readme README.md]

Processes a copy of the sample (every stage), scores every stage against the sample's
ray-traced truth, writes pictures to ``SAMPLE_DIR/results/`` and rewrites the README section
between ``<!-- results:begin -->`` and ``<!-- results:end -->``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
REPO = Path(__file__).resolve().parents[2]


def _montage(paths: list[Path], target: Path) -> None:
    from usdrelight.images.ldr import read_bitmap_pixels, write_png

    images = [read_bitmap_pixels(p)[..., :3] for p in paths]
    width = max(i.shape[1] for i in images)
    padded = [np.pad(i, ((0, 4), (0, width - i.shape[1]), (0, 0))) for i in images]
    write_png(target, np.concatenate(padded, axis=0))


def _triple(values) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in np.asarray(values).ravel()) + ")"


def measure(sample_dir: Path, results_dir: Path) -> str:
    """Run the pipeline on a copy of ``sample_dir`` and return the README section (markdown)."""
    from pxr import Usd

    from usdrelight.images.exr import read_exr
    from usdrelight.optics import latlong
    from usdrelight.optics.probe_sampling import naive_directions_to_pixels
    from usdrelight.pipeline import process
    from usdrelight.samplegen import scoring
    from usdrelight.usd import tokens
    from usdrelight.usd.capture import read_calibration, read_capture

    results_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:
        copy = Path(scratch) / "sample"
        shutil.copytree(sample_dir, copy, ignore=shutil.ignore_patterns("*.usdrelight", "results"))
        started = time.perf_counter()
        result = process(copy / "stage.usda", parameters={"calibrate.preview": True})
        seconds = {o.name: o.seconds for o in result.outcomes}
        total = time.perf_counter() - started
        stage = Usd.Stage.Open(os.fspath(result.result_path))
        truth = scoring.load_truth(copy)
        capture = read_capture(stage)
        rows, registration_rows = [], []
        for probe in capture.probes:
            name, entry = scoring.probe_truth(truth, probe.path)
            calibration = read_calibration(stage, probe)
            prim = stage.GetPrimAtPath(probe.path)
            center_error = np.linalg.norm(calibration.sphere_center - entry["sphere_center"])
            camera_error = np.linalg.norm(calibration.camera_center - entry["camera"]["center"])
            rms = prim.GetAttribute(tokens.RMS_ERROR).Get()
            rows.append(f"| {name} | {center_error * 1000:.2f} | {camera_error * 1000:.2f} | {rms:.3f} |")
            image = read_exr(prim.GetAttribute(tokens.RADIANCE_POSITION_MAP).Get().resolvedPath)
            position = np.dstack([image.channels[c] for c in "RGB"]).astype(np.float64)
            pixels = np.dstack([image.channels["probe_x"], image.channels["probe_y"]]).astype(np.float64)
            valid = (image.channels["A"] > 0.5) & np.isfinite(pixels[..., 0])
            corrected = scoring.score_registration(copy, entry, position, pixels, valid)
            height, width = valid.shape
            directions = latlong.latlong_grid_directions(width, height, up_axis=capture.up_axis).reshape(-1, 3)
            naive_pixels, naive_ok = naive_directions_to_pixels(
                directions, calibration.camera_rotation, calibration.sphere_center_pixel, calibration.sphere_radius_pixels)
            naive = scoring.score_registration(copy, entry, position, naive_pixels.reshape(height, width, 2),
                                               valid & naive_ok.reshape(valid.shape))
            registration_rows.append(
                f"| {name} | {corrected.median_m * 1000:.2f} | {corrected.p99_m * 1000:.1f} | "
                f"{naive.median_m * 1000:.1f} | {naive.p99_m * 1000:.1f} |")
        albedo_rows = []
        from pxr import UsdShade

        scope = stage.GetDefaultPrim().GetChild("RelightMaterials")
        for material_prim in (scope.GetChildren() if scope else []):
            name = material_prim.GetAttribute(tokens.MATERIAL_CLUSTER).Get()
            shader = UsdShade.Shader(stage.GetPrimAtPath(material_prim.GetPath().AppendChild("PreviewSurface")))
            value = np.asarray(shader.GetInput("diffuseColor").Get())
            history = material_prim.GetAttribute(tokens.ESTIMATE_HISTORY).Get()
            true = np.asarray(truth["materials"][name]["albedo"])
            albedo_rows.append(f"| {name} | {_triple(true)} | {_triple(history[0])} | {_triple(value)} "
                               f"| {len(history) - 1} | {np.abs(value - true).max():.3f} |")
        relight_rows = []
        relight_figures = next(o.report.figures for o in result.outcomes if o.name == "relight")
        for lighting_name, lighting_figures in relight_figures.items():
            for render in lighting_figures["renders"]:
                if "scores" not in render:
                    continue
                cells = []
                for surfaces in ("estimated", "neutral"):
                    score = render["scores"][surfaces]
                    cells += [f"{score['meanRelativeError']:.1%}", f"{score['p95RelativeError']:.1%}",
                              f"{score['psnr']:.1f}", f"{score['triangleRelativeError']:.1%}"]
                kind = "relighting probe" if lighting_name == "relight" else "capture condition"
                relight_rows.append(f"| {lighting_name} ({kind}) | {render['spp']} | " + " | ".join(cells) + " |")
        relight_assets = next((result.out_dir / "relight").iterdir())
        shutil.copyfile(relight_assets / "relight_relight_comparison.png", results_dir / "relight_comparison.png")
        from usdrelight.render.relight import render_view

        fig13 = render_view(copy / "virtual_objects.usda", "/Room/Capture/Views/relight", "relight",
                            Path(scratch) / "fig13.exr", spp=256, preview_path=results_dir / "fig13.png")
        rig = render_view(copy / "virtual_objects.usda", "/Room/Capture/Views/relight", "StudioRig",
                          Path(scratch) / "fig13_rig.exr", spp=256, preview_path=Path(scratch) / "fig13_rig.png")
        _montage([results_dir / "fig13.png", Path(scratch) / "fig13_rig.png"], results_dir / "fig13.png")
        first = capture.probes[0].path.strip("/").replace("/", "_")
        calibrate_assets = next((result.out_dir / "calibrate").iterdir())
        radiance_assets = next((result.out_dir / "radiance").iterdir())
        shutil.copyfile(calibrate_assets / f"{first}_calibration.png", results_dir / "calibration.png")
        _montage([radiance_assets / f"{first}_{kind}.png" for kind in ("latlong", "naive_latlong", "distortion")],
                 results_dir / "latlong_naive_distortion.png")

    relative = os.path.relpath(results_dir, REPO).replace(os.sep, "/")
    return "\n".join([
        BEGIN,
        f"Measured by `python -m usdrelight.samplegen.report` on `{os.path.relpath(sample_dir, REPO)}` "
        f"(whole `process`: {total:.1f} s here; "
        + ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items()) + ").",
        "",
        "**Calibration** (no outline authored: the cone is fitted to the 32 ray-traced clicks) against the true "
        "sphere and camera:",
        "",
        "| probe | sphere centre error (mm) | camera error (mm) | RMS reprojection (px) |",
        "| --- | --- | --- | --- |",
        *rows,
        "",
        f"![calibration preview]({relative}/calibration.png)",
        "",
        "**Radiance registration**: for every valid lat-long pixel, the distance between its scene point p "
        "and the point that the chosen probe pixel reflects in truth (ray-traced through the true sphere); "
        "naive = HDRShop-style mirror-ball mapping (scene and camera at infinity):",
        "",
        "| probe | corrected median (mm) | corrected p99 (mm) | naive median (mm) | naive p99 (mm) |",
        "| --- | --- | --- | --- | --- |",
        *registration_rows,
        "",
        f"![corrected lat-long, naive lat-long, distortion image]({relative}/latlong_naive_distortion.png)",
        "",
        "Top to bottom: the corrected lat-long map LL_i, the naive map, the distortion image |p − b| (paper §4.5).",
        "",
        "**Reflectance** (eq. 2 initial estimate, then rendered iterations with Mitsuba; coherent per cluster):",
        "",
        "| cluster | true albedo | initial (eq. 2) | estimated | iterations | max abs. error |",
        "| --- | --- | --- | --- | --- | --- |",
        *albedo_rows,
        "",
        "**Relighting** (paper §5.4): each scored lighting rendered in the view photographed under it and "
        "compared with that photo (`relight:score:*`; per pixel: relative error Σ|Î − I| / ΣI, which includes "
        "the Monte Carlo noise of the render and of the path-traced photo; per triangle: the median over "
        "triangles of |ΣÎ − ΣI| / ΣI, noise averaged out). The relighting probe's photo I_r is used by no stage.",
        "",
        "| lighting | spp | estimated: mean | p95 | PSNR (dB) | per triangle | neutral: mean | p95 | PSNR (dB) | per triangle |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *relight_rows,
        "",
        f"![relit comparison view: photo I_r, render under the relighting probe, relative error 0-20 %]"
        f"({relative}/relight_comparison.png)",
        "",
        "Photo I_r | render under the relighting probe | relative error (0–20 %).",
        "",
        f"![Fig. 13: virtual chrome ball and clay blob, box edited to clay]({relative}/fig13.png)",
        "",
        f"Paper Fig. 13 (`samples/room/virtual_objects.usda`): a virtual chrome ball and clay blob, and the box "
        f"re-bound to clay, under the relighting probe (top, {fig13['seconds']:.1f} s at {fig13['width']}x"
        f"{fig13['height']}, {fig13['spp']} spp) and under the `StudioRig` UsdLux rig (bottom, {rig['seconds']:.1f} s).",
        END,
    ])


def update_readme(readme: Path, section: str) -> None:
    text = readme.read_text()
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        text = head + section + tail
    else:
        text = text.rstrip() + "\n\n## Results\n\n" + section + "\n"
    readme.write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sample", nargs="?", type=Path, default=REPO / "samples" / "room")
    parser.add_argument("--readme", type=Path, default=REPO / "README.md")
    args = parser.parse_args(argv)
    import usdrelight  # noqa: F401  (schemas)

    section = measure(args.sample.resolve(), args.sample.resolve() / "results")
    update_readme(args.readme, section)
    print(section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
