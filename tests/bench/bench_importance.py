"""Benchmark of importance sampling the textured area emitters (paper §5.2.3; a script, not a test).

    python tests/bench/bench_importance.py [--processed OUTDIR] [--views evening night morning]
        [--spp 4 16 64] [--reference-spp 512] [--scale 0.25] [--repeats 2]

The materials stage re-renders the input views with the neutral geometry as a 'black emitter'
carrying its back-projected radiance (§5.2.1). The paper extends PBRT so that those textured area
lights are sampled in proportion to their radiance ("more samples where the radiance is high");
the bridge gets this from Mitsuba: an ``area`` emitter whose radiance is a spatially varying
texture samples positions from a 2D distribution over the texels' luminance.

This script renders each input view of the committed sample (processed into a temporary OUTDIR by
the calibrate and radiance stages, or an existing processed OUTDIR given with ``--processed``)
exactly as ``materials.render_compare._render_view`` builds it (``bridge.build_scene(..., lights=probe,
emitter_triangles=neutral ids, fill_unseen_sky=True)``; true albedos on the estimated meshes) and
again with the SAME emitter mesh and texture but *uniform area sampling*: the texture is wrapped in
a small Python texture that reports itself as not spatially varying, so Mitsuba's ``area`` emitter
takes its other branch -- a point uniformly by area on the mesh (``Shape::sample_direction``), the
radiance looked up there -- with the matching ``pdf_direction`` (so MIS with BSDF sampling stays
consistent). Everything else (BSDF sampling, MIS, emitter selection and, but in (c) below, the
environment map and its own importance sampling) is identical.

Prints, per view and at each equal spp, the MSE over the estimated surfaces (the pixels the stage
compares with the photograph) against a reference (the mean of two importance-sampled renders at
``--reference-spp`` with other seeds; its own noise, estimated from their difference, is
subtracted), the ratio uniform / importance, the seconds per render and the equal-time ratio; three
times: (a) the scene as the stage renders it, the uniform strategy changing only the back-projected
emitter; (b) without the distant environment (the sky seen through the window), which (a) samples
identically in both and which otherwise dominates the MSE; (c) as (a), but with *every* emitter
uniform: the environment becomes a far sphere mesh (1000 x the scene's size) with the same lat-long
radiance in the envmap's own mapping, sampled uniformly by area (:func:`_uniform_environment`;
against the envmap it renders the same mean within 0.15 % at 1024 spp, morning and evening). Also
how concentrated the emitted power is, and a check that both strategies agree in the mean (both
are unbiased).

What it measured, and what that means for the >= 4x target: docs/notes/2026-12-13-importance-sampling.md.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "room"


def _processed(out_dir: Path | None) -> Path:
    """result.usda of a processed copy of the sample (calibrate + radiance are all the renders need)."""
    import usdrelight

    if out_dir is not None:
        return Path(out_dir) / "result.usda"
    folder = Path(tempfile.mkdtemp(prefix="bench_importance_")) / "room"
    shutil.copytree(SAMPLE, folder, ignore=shutil.ignore_patterns("stage.usdrelight"))
    started = time.perf_counter()
    result = usdrelight.process(folder / "stage.usda", out_dir=folder / "out", stages=["calibrate", "radiance"])
    print(f"processed the sample (calibrate, radiance) in {time.perf_counter() - started:.1f} s -> {result.out_dir}")
    return result.result_path


def _register_uniform_texture():
    """The ``uniform_area_sampling`` texture: evaluates like the wrapped texture, but reports that it
    is not spatially varying, so that an ``area`` emitter samples its shape uniformly by area."""
    import mitsuba as mi

    class UniformAreaSampling(mi.Texture):
        def __init__(self, props):
            mi.Texture.__init__(self, props)
            self.inner = props["inner"]

        def eval(self, si, active=True):
            return self.inner.eval(si, active)

        def eval_1(self, si, active=True):
            return self.inner.eval_1(si, active)

        def eval_3(self, si, active=True):
            return self.inner.eval_3(si, active)

        def mean(self):
            return self.inner.mean()

        def is_spatially_varying(self):
            return False

        def traverse(self, callback):
            pass

        def to_string(self):
            return f"UniformAreaSampling[{self.inner}]"

    mi.register_texture("uniform_area_sampling", lambda props: UniformAreaSampling(props))


def _uniform_copy(mesh):
    """The same emitter mesh (positions, faces, uv, black BSDF, atlas) with uniform area sampling."""
    import mitsuba as mi

    params = mi.traverse(mesh)
    emitter_params = mi.traverse(mesh.emitter())
    atlas = np.array(emitter_params["radiance.data"], dtype=np.float32)
    texture = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(atlas), "raw": True, "wrap_mode": "clamp"})
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}})
    props["emitter"] = mi.load_dict({"type": "area",
                                     "radiance": {"type": "uniform_area_sampling", "inner": texture}})
    copy = mi.Mesh(mesh.id() + "_uniform", mesh.vertex_count(), mesh.face_count(), props,
                   has_vertex_normals=False, has_vertex_texcoords=True)
    copy_params = mi.traverse(copy)
    for key in ("vertex_positions", "faces", "vertex_texcoords"):
        copy_params[key] = params[key]
    copy_params.update()
    copy.set_id(mesh.id())
    return copy, atlas, np.array(params["vertex_positions"]).reshape(-1, 3), \
        np.array(params["faces"]).reshape(-1, 3), np.array(params["vertex_texcoords"]).reshape(-1, 2)


def _uniform_environment(environment: dict, center: np.ndarray, radius: float, rows: int = 128):
    """The bridge's ``envmap`` dict as an area emitter sampled *uniformly*: a sphere mesh of
    ``radius`` (far outside the scene) around ``center``, facing inwards, textured with the same
    lat-long radiance in the envmap's own mapping (u = atan2(v.x, -v.z) / 2π, v = acos(v.y) / π of
    the local direction), wrapped in ``uniform_area_sampling``. Uniform by area on a sphere is
    uniform in direction from its centre, and nearly so from anywhere inside it (the angle between
    a point's ray and the centre's is below |x - c| / radius). Same ``sampling_weight``, so the
    emitter choice is unchanged; MIS with BSDF sampling stays consistent (the area pdf)."""
    import mitsuba as mi

    from usdrelight.render import bridge

    radiance = np.array(environment["bitmap"], dtype=np.float32)
    to_world = np.array(environment["to_world"].matrix, dtype=np.float64)[:3, :3]
    columns = 2 * rows
    u, v = np.meshgrid(np.linspace(0.0, 1.0, columns + 1), np.linspace(0.0, 1.0, rows + 1))
    theta, phi = np.pi * v, 2.0 * np.pi * u
    local = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)], axis=-1)
    points = (center + radius * local.reshape(-1, 3) @ to_world.T)
    index = np.arange((rows + 1) * (columns + 1)).reshape(rows + 1, columns + 1)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    # each quad (a b / c d) as (a, c, d) and (a, d, b), but for the degenerate ones at the poles:
    # the first row's a and b are the north pole, the last row's c and d the south pole
    towards_south = np.stack([a, c, d], axis=-1)[:-1]
    towards_north = np.stack([a, d, b], axis=-1)[1:]
    triangles = np.concatenate([towards_south.reshape(-1, 3), towards_north.reshape(-1, 3)])
    corners = points[triangles]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    if np.sum(normal * (center - corners[:, 0])) < 0:  # face inwards: area emitters emit on the front
        triangles = triangles[:, ::-1]
    # Mitsuba's envmap interpolates its rows as samples at v = row / (H - 1) (poles on the first and
    # last rows' centres; columns at pixel centres, wrapping), a bitmap texture at pixel centres
    # (row + 0.5) / H: the texture coordinate that reads what the envmap reads in direction v
    height = radiance.shape[0]
    texture_v = (v * (height - 1) + 0.5) / height
    st = np.stack([u.ravel(), 1.0 - texture_v.ravel()], axis=-1)[triangles]  # USD st (t = 0 at the bottom)
    texture = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(radiance), "raw": True,
                            "filter_type": "bilinear", "wrap_mode": "repeat"})
    emitter = {"type": "area", "radiance": {"type": "uniform_area_sampling", "inner": texture},
               "sampling_weight": float(environment.get("sampling_weight", 1.0))}
    return bridge.make_mesh("uniform_environment", points, triangles, uv=st,
                            bsdf={"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
                            emitter=emitter)


def _power_concentration(atlas, positions, faces, uv, samples=400_000, seed=0):
    """Radiance (luminance) at points uniform by area on the emitter mesh (nearest texel): what a
    uniform sampler sees. returns (coefficient of variation, {area fraction: power fraction})."""
    rng = np.random.default_rng(seed)
    corners = positions[faces]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    triangle = rng.choice(len(faces), samples, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random(samples)), rng.random(samples)
    b = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    point_uv = np.einsum("ij,ijk->ik", b, uv[faces[triangle]])
    height, width = atlas.shape[:2]
    x = np.clip((point_uv[:, 0] * width).astype(int), 0, width - 1)
    y = np.clip((point_uv[:, 1] * height).astype(int), 0, height - 1)
    luminance = atlas[y, x, :3] @ np.array([0.2126, 0.7152, 0.0722])
    ordered = np.sort(luminance)[::-1]
    cumulative = np.cumsum(ordered) / max(ordered.sum(), 1e-30)
    shares = {f: float(cumulative[max(int(f * samples) - 1, 0)]) for f in (0.001, 0.01, 0.05, 0.2)}
    return float(luminance.std() / max(luminance.mean(), 1e-30)), shares, float(areas.sum())


def _measure(scene_dict, uniform_dict, surfaces, spps, reference_spp, repeats, seed=1000):
    """{"rows": [(spp, mse imp., mse unif., s imp., s unif.)], "noise": reference noise, "bias": rel.}:
    MSE over the estimated surfaces against the mean of two importance-sampled references."""
    from usdrelight.render import bridge

    def render(which, spp, render_seed):
        started = time.perf_counter()
        return bridge.render(which, spp, render_seed)[surfaces], time.perf_counter() - started

    reference_a, _ = render(scene_dict, reference_spp, seed)
    reference_b, _ = render(scene_dict, reference_spp, seed + 1)
    reference = 0.5 * (reference_a + reference_b)
    # E|a - b|^2 = 2 sigma^2 / N; the mean of a and b has noise sigma^2 / (2 N): a quarter of it
    noise = float(np.mean((reference_a - reference_b) ** 2) / 4)
    # both strategies are unbiased: the uniform one's mean must agree with the reference within noise
    uniform_check, _ = render(uniform_dict, reference_spp, seed + 2)
    bias = float(uniform_check.mean() / reference.mean() - 1.0)
    rows = []
    for spp in spps:
        mse, seconds = {"importance": 0.0, "uniform": 0.0}, {"importance": 0.0, "uniform": 0.0}
        for repeat in range(repeats):
            for name, which in (("importance", scene_dict), ("uniform", uniform_dict)):
                image, elapsed = render(which, spp, 10 * spp + repeat)
                mse[name] += (float(np.mean((image - reference) ** 2)) - noise) / repeats
                seconds[name] += elapsed / repeats
        rows.append((spp, mse["importance"], mse["uniform"], seconds["importance"], seconds["uniform"]))
    # sigma of the check's mean: the uniform render's variance per value at reference_spp over the
    # pixel count (R, G, B of a pixel share their paths: one independent value per pixel; the heavy
    # tails of the uniform strategy still make it an underestimate)
    check_sigma = float(np.sqrt(rows[-1][2] * rows[-1][0] / reference_spp / len(uniform_check)) / reference.mean())
    return {"rows": rows, "noise": noise, "bias": bias, "bias_sigma": check_sigma}


def _texel_density(atlas, positions, faces, uv):
    """Atlas texels per unit of world area, per emitter triangle: Mitsuba's texture sampling is
    proportional to luminance per *texel*, so per world area to luminance x this density."""
    corners, corner_uv = positions[faces], uv[faces] * np.array([atlas.shape[1], atlas.shape[0]])
    world = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    edge_a, edge_b = corner_uv[:, 1] - corner_uv[:, 0], corner_uv[:, 2] - corner_uv[:, 0]
    texels = 0.5 * np.abs(edge_a[:, 0] * edge_b[:, 1] - edge_a[:, 1] * edge_b[:, 0])
    density = texels / np.maximum(world, 1e-12)
    return np.percentile(density, [5, 50, 95])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--processed", type=Path, default=None, help="an OUTDIR already processed (calibrate, radiance)")
    parser.add_argument("--views", nargs="+", default=["evening", "night", "morning"], help="input views (and their probes): morning, evening, night")
    parser.add_argument("--spp", type=int, nargs="+", default=[4, 16, 64])
    parser.add_argument("--reference-spp", type=int, default=512, help="spp of each of the two reference renders")
    parser.add_argument("--scale", type=float, default=0.25, help="render resolution relative to the input view")
    parser.add_argument("--repeats", type=int, default=2, help="renders (seeds) per spp, MSE averaged")
    args = parser.parse_args()

    from pxr import Usd

    import usdrelight  # noqa: F401  (schemas)
    from usdrelight.scene.scene_mesh import SceneMesh
    from usdrelight.render import bridge
    from usdrelight.usd import triangle_ids
    from usdrelight.render.mitsuba_env import select_variant
    from usdrelight.samplegen.scoring import load_truth
    from usdrelight.stages.materials.clusters import estimated_triangles as _estimated_triangles
    from usdrelight.usd.capture import read_capture

    started = time.perf_counter()
    result_path = _processed(args.processed)
    stage = Usd.Stage.Open(str(result_path))
    capture = read_capture(stage)
    scene_mesh = SceneMesh.from_capture(capture)
    estimated = _estimated_triangles(capture, scene_mesh)
    neutral = np.flatnonzero(~estimated)
    truth = load_truth(SAMPLE)
    offsets = triangle_ids.mesh_offsets(stage)
    ends = dict(zip(scene_mesh.mesh_paths, scene_mesh.mesh_offsets[1:]))
    albedo = {}  # the true albedos on the estimated meshes: the image the iteration converges to
    for entry in truth["materials"].values():
        if entry["role"] == "estimate":
            for name in entry["meshes"]:
                path = f"/Room/Geometry/{name}"
                albedo[path] = np.tile(entry["albedo"], (ends[path] - offsets[path], 1))
    variant = select_variant()
    lower, upper = scene_mesh.vertices.min(axis=0), scene_mesh.vertices.max(axis=0)
    scene_center, scene_size = 0.5 * (lower + upper), float(np.linalg.norm(upper - lower))
    _register_uniform_texture()

    summary = []
    for view_name in args.views:
        probe = next(p for p in capture.probes if p.path.endswith("/" + view_name))
        view = next(v for v in capture.views if v.path == probe.input_view)
        width, height = (max(8, int(round(s * args.scale))) for s in view.image_size)
        scene_dict = bridge.build_scene(stage, camera=view.path, width=width, height=height, spp=args.spp[0],
                                        lights=probe.path, albedo=albedo, emitter_triangles=neutral,
                                        fill_unseen_sky=True)
        emitter_key = next(k for k in scene_dict if k.startswith("radiance_"))
        uniform_dict = dict(scene_dict)
        uniform_dict[emitter_key], atlas, positions, faces, uv = _uniform_copy(scene_dict[emitter_key])
        surfaces = np.isin(bridge.render_triangle_ids(scene_dict), np.flatnonzero(estimated))
        variation, shares, area = _power_concentration(atlas, positions, faces, uv)
        density = _texel_density(atlas, positions, faces, uv)
        print(f"\nview {view.path} lit by {probe.path}: {width}x{height} px ({variant}), MSE over the "
              f"{int(surfaces.sum())} pixels of estimated surfaces; reference 2 x {args.reference_spp} spp importance-sampled")
        print(f"  back-projected emitter: {len(faces)} triangles, {area:.1f} m2, atlas {atlas.shape[1]}x{atlas.shape[0]}; "
              f"radiance over its area: coefficient of variation {variation:.2f}, "
              + ", ".join(f"brightest {100 * f:g}% of the area emits {100 * s:.0f}%" for f, s in shares.items())
              + f"; atlas texels per m2 (5/50/95 %): {density[0]:.0f} / {density[1]:.0f} / {density[2]:.0f}")
        # (a) the scene as the materials stage renders it; (b) without the distant environment, which
        # is sampled identically in both (its own envmap importance sampling) and so only adds
        # the same variance to both: (b) isolates what §5.2.3 is about
        without_sky = {k: v for k, v in scene_dict.items() if k != "distant_environment"}
        uniform_without_sky = {k: v for k, v in uniform_dict.items() if k != "distant_environment"}
        # (c) as (a), but the uniform strategy samples the distant sky uniformly too (every emitter
        # uniform): what luminance importance sampling buys the stage's renders as a whole
        uniform_everything = dict(uniform_dict)
        uniform_everything["distant_environment"] = _uniform_environment(
            scene_dict["distant_environment"], scene_center, 1000.0 * scene_size)
        for label, pair in (("as the stage renders it (emitter + distant sky)", (scene_dict, uniform_dict)),
                            ("back-projected emitter only (sky removed in both)", (without_sky, uniform_without_sky)),
                            ("every emitter uniform (emitter + distant sky, both uniform)",
                             (scene_dict, uniform_everything))):
            measured = _measure(*pair, surfaces, args.spp, args.reference_spp, args.repeats)
            print(f"  {label}: reference noise {measured['noise']:.2e} (subtracted), uniform ({args.reference_spp} spp) vs "
                  f"reference mean {measured['bias']:+.2%} (noise ~{measured['bias_sigma']:.2%})")
            print(f"    {'spp':>5} {'MSE importance':>15} {'MSE uniform':>12} {'ratio':>7} {'s imp.':>7} {'s unif.':>8} "
                  f"{'equal-time ratio':>17}")
            for spp, importance, uniform, seconds_importance, seconds_uniform in measured["rows"]:
                print(f"    {spp:5d} {importance:15.3e} {uniform:12.3e} {uniform / importance:6.2f}x {seconds_importance:7.2f} "
                      f"{seconds_uniform:8.2f} {uniform * seconds_uniform / (importance * seconds_importance):16.2f}x")
            ratio = float(np.exp(np.mean([np.log(r[2] / r[1]) for r in measured["rows"]])))
            summary.append((view_name, label.split(" (")[0], ratio))
    print("\nMSE ratio uniform / importance at equal spp (geometric mean over spp; issue target >= 4x):")
    for view_name, label, ratio in summary:
        print(f"  {view_name:8s} {label:36s} {ratio:6.2f}x")
    print(f"total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
