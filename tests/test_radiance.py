"""The radiance stage against ray-traced truth: registration, naive map, distortion, back-projection."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

from usdrelight import cli
from usdrelight.radiance.backprojection import (FILLED_CHANNELS, SOURCE_PROBE, SOURCE_VIEW, ViewImage, _from_view,
                                               backproject)
from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.io.exr import read_exr, write_exr
from usdrelight.io.image_reader import read_image
from usdrelight.optics import latlong
from usdrelight.optics.image_sampling import naive_directions_to_pixels
from usdrelight.samplegen import scoring
from usdrelight.stages import radiance as radiance_stage
from usdrelight.usd import tokens
from usdrelight.usd.capture import read_calibration, read_capture
from usdrelight.usd.validate import validate


def _result(folder):
    return Usd.Stage.Open(os.fspath(folder / "stage.usdrelight" / "result.usda"))


def _asset(prim, token):
    return read_exr(prim.GetAttribute(token).Get().resolvedPath)


def _position_map(image):
    position = np.dstack([image.channels[c] for c in "RGB"]).astype(np.float64)
    pixels = np.dstack([image.channels["probe_x"], image.channels["probe_y"]]).astype(np.float64)
    return position, pixels


def test_outputs_are_authored_with_the_documented_names(processed_room):
    stage = _result(processed_room)
    capture = read_capture(stage)
    for probe in capture.probes:
        prim = stage.GetPrimAtPath(probe.path)
        latlong_map = _asset(prim, tokens.RADIANCE_LATLONG)
        assert {"R", "G", "B", "A"} <= set(latlong_map.channels)
        assert latlong_map.width == 2 * latlong_map.height
        position = _asset(prim, tokens.RADIANCE_POSITION_MAP)
        assert {"R", "G", "B", "A", "triangle", "probe_x", "probe_y", "distant"} <= set(position.channels)
        assert {"Y"} <= set(_asset(prim, tokens.RADIANCE_DISTORTION).channels)
        assert {"R", "G", "B", "A"} <= set(_asset(prim, tokens.RADIANCE_NAIVE_LATLONG).channels)
        atlas = _asset(prim, tokens.RADIANCE_ATLAS)
        assert {"R", "G", "B", "A", "source", *FILLED_CHANNELS} <= set(atlas.channels)
        # the fill is beside the measurement: equal where known, an estimate for most of the rest
        known = atlas.channels["A"] > 0.5
        filled = np.dstack([atlas.channels[name] for name in FILLED_CHANNELS[:3]])
        np.testing.assert_array_equal(filled[known], atlas.rgb()[known])
        assert np.all(atlas.rgb()[~known] == 0) and np.all(atlas.channels["source"][~known] == 0)
        filled_valid = atlas.channels["filled.A"] > 0.5
        assert np.all(filled_valid[known]) and filled_valid.sum() > known.sum()
        # distant pixels (the window) are valid radiance but not hits
        distant = position.channels["distant"] > 0.5
        assert distant.any() and np.all(position.channels["A"][distant] == 0)
        assert np.all(latlong_map.channels["A"][distant].mean() > 0.9)
        assert prim.GetAttribute(tokens.RADIANCE_VALID_FRACTION).Get() > 0.95
    layer = Sdf.Layer.FindOrOpen(os.fspath(processed_room / "stage.usdrelight" / "radiance.usdc"))
    assert layer.customLayerData[tokens.WORKING_COLOR_SPACE_KEY] == "lin_rec709"
    assert [f for f in validate(processed_room / "stage.usdrelight" / "result.usda") if f.severity == "error"] == []


def test_proxies_show_each_probe_in_a_variant(processed_room):
    """Under a rig's lighting (a probe's lighting variant hides the neutral meshes too, behind its
    NeutralRadiance emitter) the set is as modelled until a probe's radiance variant is selected."""
    from usdrelight.usd.lighting import lighting_selected

    stage = _result(processed_room)
    with lighting_selected(stage, "StudioRig"):
        _check_proxy_variants(stage)


def _check_proxy_variants(stage):
    holder = stage.GetDefaultPrim()
    root = holder.GetChild(tokens.RADIANCE_SCOPE)
    variant_set = holder.GetVariantSets().GetVariantSet(tokens.RADIANCE_VARIANT_SET)
    names = variant_set.GetVariantNames()
    assert tokens.RADIANCE_VARIANT_NONE in names and {"morning", "evening", "night", "relight"} <= set(names)
    assert variant_set.GetVariantSelection() == tokens.RADIANCE_VARIANT_NONE  # the set as modelled
    floor = stage.GetPrimAtPath("/Room/Geometry/Floor")
    assert UsdGeom.Imageable(floor).ComputeVisibility() == UsdGeom.Tokens.inherited
    assert not [p for p in Usd.PrimRange(root) if p.IsA("Mesh")]
    variant_set.SetVariantSelection("evening")
    meshes = [p for p in Usd.PrimRange(root) if p.IsA("Mesh")]
    assert meshes and all(p.HasAPI(tokens.RADIANCE_PROXY_API) for p in meshes)
    assert all(str(p.GetPath()).startswith(str(root.GetPath().AppendChild("evening"))) for p in meshes)
    assert UsdGeom.Imageable(floor).ComputeVisibility() == UsdGeom.Tokens.invisible  # replaced by its proxy


def test_registration_matches_ray_traced_truth_and_beats_the_naive_map(processed_room):
    stage = _result(processed_room)
    truth = scoring.load_truth(processed_room)
    capture = read_capture(stage)
    for probe in capture.probes:
        name, entry = scoring.probe_truth(truth, probe.path)
        prim = stage.GetPrimAtPath(probe.path)
        image = _asset(prim, tokens.RADIANCE_POSITION_MAP)
        position, pixels = _position_map(image)
        valid = (image.channels["A"] > 0.5) & np.isfinite(pixels[..., 0])
        corrected = scoring.score_registration(processed_room, entry, position, pixels, valid)
        # the naive map reads, for the same direction, the orthographic mirror-ball pixel
        calibration = read_calibration(stage, probe)
        height, width = valid.shape
        directions = latlong.latlong_grid_directions(width, height, up_axis=capture.up_axis).reshape(-1, 3)
        naive_pixels, naive_ok = naive_directions_to_pixels(directions, calibration.camera_rotation,
                                                           calibration.sphere_center_pixel,
                                                           calibration.sphere_radius_pixels)
        naive = scoring.score_registration(processed_room, entry, position,
                                           naive_pixels.reshape(height, width, 2), valid & naive_ok.reshape(valid.shape))
        print(f"{name}: corrected median {corrected.median_m * 1000:.2f} mm, p99 {corrected.p99_m * 1000:.2f} mm; "
              f"naive median {naive.median_m * 1000:.1f} mm, p99 {naive.p99_m * 1000:.1f} mm")
        assert corrected.median_m < 0.01 and corrected.p99_m < 0.01
        assert naive.median_m > 5 * corrected.median_m and naive.p99_m > 5 * corrected.p99_m


def test_backprojected_radiance_matches_the_input_view(processed_room):
    """Diffuse surfaces: radiance is view-independent, so where the input view (same light) also
    sees a texel that the probe resolved, the two must agree (median relative error < 5%)."""
    stage = _result(processed_room)
    capture = read_capture(stage)
    scene = SceneMesh.from_capture(capture)
    caster = RayCaster(scene)
    views = {v.path: v for v in capture.views}
    for probe in capture.probes:
        calibration = read_calibration(stage, probe)
        probe_view, _ = radiance_stage._probe_view(probe, calibration)
        projected = backproject(scene, caster, probe_view, None)
        atlas = projected.atlas
        texels = np.flatnonzero(projected.source.ravel() == SOURCE_PROBE)
        triangle = atlas.texel_triangle.ravel()[texels]
        uv = atlas.texel_barycentric.reshape(-1, 2)[texels]
        corners = scene.triangle_vertices[triangle]
        points = corners[:, 0] * (1 - uv[:, :1] - uv[:, 1:]) + corners[:, 1] * uv[:, :1] + corners[:, 2] * uv[:, 1:]
        view = radiance_stage._view_image(views[probe.input_view])
        seen, view_values = _from_view(caster, view, points)
        # per triangle (both photos are path-traced, ~10-20% noise per pixel): mean luminance of the
        # texels that both the probe and the view see
        probe_sum = projected.radiance.reshape(-1, 3)[texels][seen].sum(axis=1)
        view_sum = view_values[seen].sum(axis=1)
        triangles = triangle[seen]
        counts = np.bincount(triangles, minlength=scene.triangle_count)
        probe_mean = np.bincount(triangles, probe_sum, scene.triangle_count) / np.maximum(counts, 1)
        view_mean = np.bincount(triangles, view_sum, scene.triangle_count) / np.maximum(counts, 1)
        resolved = (counts >= 20) & (view_mean > 1e-3)
        relative = np.abs(probe_mean[resolved] - view_mean[resolved]) / view_mean[resolved]
        print(f"{probe.path}: {resolved.sum()} triangles seen by both, median relative error {np.median(relative):.3f}, "
              f"90th percentile {np.percentile(relative, 90):.3f}")
        assert resolved.sum() > 20
        assert np.median(relative) < 0.05


def test_radiance_needs_calibration(sample_copy, capsys):
    assert cli.main(["process", os.fspath(sample_copy), "--stages", "radiance"]) == 2
    assert "calibrate" in capsys.readouterr().err
    assert not (sample_copy.parent / "stage.usdrelight" / "radiance.usdc").exists()


def test_an_instanced_floor_registers_and_hides_like_the_modelled_one(sample_copy, tmp_path):
    """The quick room with its floor moved into an instanceable reference (an instance proxy, at
    the same world position): the probes' corrected lat-long maps and distant shares are those of
    the plain room, and selecting a probe's radiance variant hides the instance (its proxy shows)."""
    from test_capture_contract import instance_mesh

    from usdrelight.pipeline import process

    instanced = tmp_path / "instanced"
    shutil.copytree(sample_copy.parent, instanced)
    floor = instance_mesh(instanced / sample_copy.name, "geometry.usda", "/Room/Geometry/Floor", translate=(0.5, 0, -0.25))
    plain_result = process(sample_copy, stages=["calibrate", "radiance"]).result_path
    instanced_result = process(instanced / sample_copy.name, stages=["calibrate", "radiance"]).result_path
    plain, inst = Usd.Stage.Open(os.fspath(plain_result)), Usd.Stage.Open(os.fspath(instanced_result))
    assert floor in [m.path for m in read_capture(inst).meshes]
    for probe in read_capture(plain).probes:
        a, b = plain.GetPrimAtPath(probe.path), inst.GetPrimAtPath(probe.path)
        assert b.GetAttribute(tokens.RADIANCE_DISTANT_FRACTION).Get() == pytest.approx(
            a.GetAttribute(tokens.RADIANCE_DISTANT_FRACTION).Get(), abs=1e-6)
        np.testing.assert_allclose(_asset(b, tokens.RADIANCE_LATLONG).rgb(), _asset(a, tokens.RADIANCE_LATLONG).rgb(),
                                   rtol=1e-4, atol=1e-5)
    from usdrelight.usd import radiance_variants

    probe_path = read_capture(inst).probes[0].path
    with radiance_variants.probe_selected(inst, probe_path) as selected:
        assert selected
        assert UsdGeom.Imageable(inst.GetPrimAtPath(floor)).ComputeVisibility() == UsdGeom.Tokens.invisible
    assert UsdGeom.Imageable(inst.GetPrimAtPath(floor)).ComputeVisibility() == UsdGeom.Tokens.inherited


def test_masked_probe_pixels_are_reported_and_a_misplaced_sphere_is_invalid_not_a_crash(sample_copy, caplog):
    from usdrelight.pipeline import process

    out = sample_copy.parent / "out"
    process(sample_copy, out, stages=["calibrate"])
    # NaN in a quarter of the first probe photo
    stage = Usd.Stage.Open(os.fspath(out / "result.usda"))
    probe = read_capture(stage).probes[0]
    image = read_exr(probe.image)
    rgb = image.rgb().copy()
    rgb[: rgb.shape[0] // 2, : rgb.shape[1] // 2] = np.nan
    write_exr(probe.image, rgb)
    # move the second probe's sphere far outside the room (as a wrong calibration would)
    second = read_capture(stage).probes[1]
    layer = Sdf.Layer.FindOrOpen(os.fspath(out / "calibration.usda"))
    edit = Usd.Stage.Open(layer)
    attribute = edit.GetPrimAtPath(second.path).GetAttribute("xformOp:transform")
    matrix = attribute.Get()
    matrix.SetRow(3, matrix.GetRow(3) + (50.0, 0.0, 0.0, 0.0))
    attribute.Set(matrix)
    layer.Save()
    # (the calibrate stage is not rerun: run only radiance on top of the edited calibration)
    process(sample_copy, out, stages=["radiance"])
    result = Usd.Stage.Open(os.fspath(out / "result.usda"))
    result.Reload()  # this process still holds the result.usda it read before the radiance stage
    assert result.GetPrimAtPath(probe.path).GetAttribute(tokens.RADIANCE_MASKED_PHOTO_FRACTION).Get() > 0.05
    assert result.GetPrimAtPath(second.path).GetAttribute(tokens.RADIANCE_VALID_FRACTION).Get() == 0.0
    assert "outside the scene's bounds" in caplog.text or "inside geometry" in caplog.text


def test_latlong_map_as_an_environment_reproduces_the_view_from_the_sphere_centre(processed_room):
    """Render the corrected lat-long map as an environment (Mitsuba ``envmap``, identity transform)
    seen by a camera at the sphere centre, and the true room (no sphere) from the same camera: they
    must agree -- which also checks the orientation convention: UsdLuxDomeLight's ``latlong``
    (OpenEXR: longitude atan2(x, z), +Z at the centre column, +X at u = 0.25) is Mitsuba's
    envmap mapping (u = atan2(x, -z) / 2π), measured by the sample generator. The naive map does
    clearly worse."""
    from usdrelight.optics.camera import Intrinsics, look_at_rotation
    from usdrelight.samplegen import raytrace, room_scene

    mi = raytrace.mitsuba()
    stage = _result(processed_room)
    truth = scoring.load_truth(processed_room)
    probe = read_capture(stage).probes[1]  # evening: the ceiling light is on
    name, entry = scoring.probe_truth(truth, probe.path)
    condition = next(c for c in room_scene.CONDITIONS if c.name == name)
    center = np.asarray(entry["sphere_center"])
    intrinsics = Intrinsics(18.0, 36.0, 24.0, 96, 64)
    errors = {}
    for target in ((0.0, 1.5, -1.75), (-2.0, 1.5, 0.0), (2.0, 1.0, 0.5)):  # walls seen from S
        rotation = look_at_rotation(center, np.asarray(target))
        sensor = raytrace.sensor_dict(intrinsics, rotation, center)
        reference = room_scene.render(room_scene.mitsuba_scene_dict(room_scene.build_room_surfaces(), condition,
                                                                    room_scene.hdri_directory(), sensor), 256, 1)
        for token in (tokens.RADIANCE_LATLONG, tokens.RADIANCE_NAIVE_LATLONG):
            image = _asset(stage.GetPrimAtPath(probe.path), token)
            path = processed_room / f"_env_{name}_{token.split(':')[-1]}.exr"
            write_exr(path, np.ascontiguousarray(image.rgb()))
            scene = mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": 2},
                                  "environment": {"type": "envmap", "filename": os.fspath(path), "scale": 1.0},
                                  "sensor": sensor})
            render = np.array(mi.render(scene, spp=16, seed=0), dtype=np.float32)[..., :3]
            # 4x4-pixel block means: both sides are path-traced (noise), the orientation is global
            blocks = lambda image: image.sum(-1).reshape(16, 4, 24, 4).mean(axis=(1, 3))  # noqa: E731
            relative = np.abs(blocks(render) - blocks(reference[..., :3])) / np.maximum(blocks(reference[..., :3]), 1e-3)
            errors.setdefault(token, []).append(float(np.median(relative)))
    corrected, naive = np.mean(errors[tokens.RADIANCE_LATLONG]), np.mean(errors[tokens.RADIANCE_NAIVE_LATLONG])
    print(f"median relative error of the environment render: corrected {corrected:.3f}, naive {naive:.3f}")
    assert corrected < 0.06
    assert naive > 1.3 * corrected


# ---------------------------------------------------------------------------------------------
# a room lit through a window (numpy geometry, analytic and ray-traced truth)
# ---------------------------------------------------------------------------------------------

ROOM_MIN, ROOM_MAX = np.array([-2.0, 0.0, -1.75]), np.array([2.0, 3.0, 1.75])
WINDOW_X, WINDOW_Y = (-0.75, 0.75), (1.0, 2.0)  # in the front wall z = +1.75


def _quad(corner, u, v, nu=1, nv=1):
    """Triangles (k, 3, 3) of a grid of nu x nv quads spanning corner + [0, 1] u + [0, 1] v."""
    corner, u, v = (np.asarray(a, dtype=np.float64) for a in (corner, u, v))
    triangles = []
    for i in range(nu):
        for j in range(nv):
            p = [corner + ((i + a) / nu) * u + ((j + b) / nv) * v for a, b in ((0, 0), (1, 0), (1, 1), (0, 1))]
            triangles += [(p[0], p[1], p[2]), (p[0], p[2], p[3])]
    return np.array(triangles)


def _window_room(back_wall_cells=(1, 1)) -> SceneMesh:
    """A closed 4 x 3 x 3.5 m room with a 1.5 x 1 m window in its front wall (z = +1.75)."""
    (x0, y0, z0), (x1, y1, z1) = ROOM_MIN, ROOM_MAX
    (wx0, wx1), (wy0, wy1) = WINDOW_X, WINDOW_Y
    pieces = {
        "/Room/Back": _quad((x0, y0, z0), (x1 - x0, 0, 0), (0, y1 - y0, 0), *back_wall_cells),
        "/Room/Floor": _quad((x0, y0, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        "/Room/Ceiling": _quad((x0, y1, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        "/Room/Left": _quad((x0, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),
        "/Room/Right": _quad((x1, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),
        "/Room/Front": np.concatenate([
            _quad((x0, y0, z1), (wx0 - x0, 0, 0), (0, y1 - y0, 0)),
            _quad((wx1, y0, z1), (x1 - wx1, 0, 0), (0, y1 - y0, 0)),
            _quad((wx0, y0, z1), (wx1 - wx0, 0, 0), (0, wy0 - y0, 0)),
            _quad((wx0, wy1, z1), (wx1 - wx0, 0, 0), (0, y1 - wy1, 0))]),
    }
    return SceneMesh.from_arrays([(path, t.reshape(-1, 3), np.arange(t.shape[0] * 3).reshape(-1, 3))
                                  for path, t in pieces.items()])


def _window_probe(scene, caster, wall_radiance=1.0, sky_radiance=100.0, supersampling=4, mesh_radiance=None,
                  pattern=None):
    """A mirror-sphere photo of the window room, ray-traced: every pixel the mean of its
    supersampling² sub-pixel rays (a box filter: edge pixels mix the wall and the sky).
    mesh_radiance : {mesh path: radiance} for meshes brighter or darker than ``wall_radiance``;
    pattern : optional (points (n, 3), triangle (n,)) -> radiance (n,) of the surfaces, instead."""
    from usdrelight.radiance.latlong_registration import ProbeView
    from usdrelight.optics.camera import Intrinsics, look_at_rotation
    from usdrelight.optics.mirror_sphere import reflect_pixels

    center, radius, distance, size = np.array([0.0, 1.5, 0.0]), 0.05, 0.9, 128
    camera_center = center + np.array([0.0, 0.0, distance])  # between the sphere and the window
    rotation = look_at_rotation(camera_center, center)
    half_angle = np.arcsin(radius / distance) * 1.05
    intrinsics = Intrinsics(18.0 / np.tan(half_angle), 36.0, 36.0, size, size)
    offsets = (np.arange(supersampling) + 0.5) / supersampling
    ys, xs = np.mgrid[0:size, 0:size]
    total = np.zeros(size * size)
    on_sphere = np.ones(size * size, dtype=bool)
    for oy in offsets:
        for ox in offsets:
            pixels = np.stack([xs.ravel() + ox, ys.ravel() + oy], axis=1)
            points, directions, hit = reflect_pixels(pixels, intrinsics, rotation, camera_center, center, radius)
            radiance = np.zeros(len(pixels))
            hits = caster.intersect(points[hit], directions[hit], t_min=1e-6)
            seen = np.full(hits.hit.size, wall_radiance)
            for path, value in (mesh_radiance or {}).items():
                on_mesh = hits.hit & (scene.mesh_of_triangle[np.maximum(hits.triangle, 0)]
                                      == scene.mesh_paths.index(path))
                seen[on_mesh] = value
            if pattern is not None and hits.hit.any():
                seen[hits.hit] = pattern(hits.points[hits.hit], hits.triangle[hits.hit])
            radiance[hit] = np.where(hits.hit, seen, sky_radiance)
            total += radiance
            on_sphere &= hit
    image = np.repeat((total / supersampling**2).reshape(size, size, 1), 3, axis=2).astype(np.float32)
    outline = intrinsics.pixel_focal[0] * np.tan(np.arcsin(radius / distance))
    return ProbeView(image, on_sphere.reshape(size, size), intrinsics, rotation, camera_center, center, radius,
                     np.array([size / 2, size / 2]), float(outline))


def test_probe_pixels_that_mix_in_the_sky_are_not_used_for_the_wall_beside_the_window(monkeypatch):
    """A pixel at a window's edge integrates wall and sky: read for the wall beside it, it makes the
    wall as bright as a piece of sky (on the sample: 20-70x near the window, doubling the wall's
    emitted power under relighting). Ray-traced probe photo, walls 1, sky 100: every wall texel the
    probe resolves reads 1; with the mixed pixels allowed (radius 0) some read far more."""
    from usdrelight.radiance import backprojection

    scene = _window_room()
    caster = RayCaster(scene)
    probe = _window_probe(scene, caster)
    front = scene.mesh_of_triangle == scene.mesh_paths.index("/Room/Front")

    def wall_texels(projected):
        texel_triangle = projected.atlas.texel_triangle.ravel()
        known = (projected.source.ravel() == SOURCE_PROBE) & (texel_triangle >= 0)
        known &= front[np.maximum(texel_triangle, 0)]
        return projected.radiance.reshape(-1, 3)[known, 0]

    kept = wall_texels(backproject(scene, caster, probe, None))
    monkeypatch.setattr(backprojection, "MIXED_PIXEL_RADIUS", 0)
    mixed = wall_texels(backproject(scene, caster, probe, None))
    print(f"front-wall texels: {kept.size} kept, max {kept.max():.3f}; without the margin {mixed.size}, "
          f"max {mixed.max():.1f}")
    assert kept.size > 0.8 * mixed.size  # only a strip along the window is left out
    assert kept.max() < 1.0 + 1e-3
    assert mixed.max() > 5.0


def _window_view(scene, caster, pattern, camera_center, target, size=(320, 240), supersampling=3):
    """An input view of the window room, ray-traced like :func:`_window_probe` (box filter), its
    surfaces' radiance ``pattern`` (points, triangle) -> (n,), the window's sky 100."""
    from usdrelight.optics.camera import Intrinsics, look_at_rotation, pixel_rays_world

    width, height = size
    rotation = look_at_rotation(np.asarray(camera_center, dtype=np.float64), np.asarray(target, dtype=np.float64))
    intrinsics = Intrinsics(24.0, 36.0, 27.0, width, height)
    ys, xs = np.mgrid[0:height, 0:width]
    total = np.zeros(width * height)
    for oy in (np.arange(supersampling) + 0.5) / supersampling:
        for ox in (np.arange(supersampling) + 0.5) / supersampling:
            pixels = np.stack([xs.ravel() + ox, ys.ravel() + oy], axis=1)
            origins, directions = pixel_rays_world(pixels, intrinsics, rotation, camera_center)
            hits = caster.intersect(origins, directions)
            radiance = np.full(len(pixels), 100.0)
            radiance[hits.hit] = pattern(hits.points[hits.hit], hits.triangle[hits.hit])
            total += radiance
    image = np.repeat((total / supersampling**2).reshape(height, width, 1), 3, axis=2).astype(np.float32)
    return ViewImage(image, np.ones((height, width), dtype=bool), intrinsics, rotation,
                     np.asarray(camera_center, dtype=np.float64))


def test_a_texel_the_input_view_sees_reads_the_view_not_the_blurrier_probe():
    """A capture probe's atlas reads a texel from its input view where the view sees it, and from
    the sphere elsewhere (section 5.2.1, "from either I_i (when visible in I_i) or LL_i"). The
    view resolves a surface far better: the sphere shows the wall behind it near its rim, where one
    probe pixel covers decimetres (on the sample the back wall's top corner read 30 % bright from
    the probe, and the sky fitted to it lit that corner 1.6-2.2x too much). Ray-traced truth: the
    back wall painted in 0.25 m stripes of radiance 1 and 3, behind the sphere; texels the view
    sees read their point's radiance, the probe's do not."""
    scene = _window_room(back_wall_cells=(8, 6))
    caster = RayCaster(scene)
    back = scene.mesh_paths.index("/Room/Back")

    def stripes(points, triangle):
        on_back = scene.mesh_of_triangle[triangle] == back
        return np.where(on_back & (np.floor(points[:, 0] / 0.25) % 2 == 1), 3.0, 1.0)

    probe = _window_probe(scene, caster, pattern=stripes)
    view = _window_view(scene, caster, stripes, camera_center=(0.5, 1.6, 0.8), target=(0.0, 1.5, -1.75))

    def back_wall_texels(projected):
        atlas = projected.atlas
        texel_triangle = atlas.texel_triangle.ravel()
        inside = np.flatnonzero((texel_triangle >= 0) & (projected.source.ravel() > 0))
        inside = inside[scene.mesh_of_triangle[texel_triangle[inside]] == back]
        uv = atlas.texel_barycentric.reshape(-1, 2)[inside]
        corners = scene.triangle_vertices[texel_triangle[inside]]
        points = corners[:, 0] * (1 - uv[:, :1] - uv[:, 1:]) + corners[:, 1] * uv[:, :1] + corners[:, 2] * uv[:, 1:]
        error = np.abs(projected.radiance.reshape(-1, 3)[inside, 0] - stripes(points, texel_triangle[inside]))
        return error / stripes(points, texel_triangle[inside]), projected.source.ravel()[inside]

    with_view, source = back_wall_texels(backproject(scene, caster, probe, view))
    probe_only, _ = back_wall_texels(backproject(scene, caster, probe, None))
    from_view = source == SOURCE_VIEW
    print(f"back-wall texels: {from_view.mean():.0%} from the view, within 5 % of the truth: "
          f"{np.mean(with_view[from_view] < 0.05):.0%}; probe only {np.mean(probe_only < 0.05):.0%}, "
          f"median error {np.median(with_view[from_view]):.4f} against {np.median(probe_only):.4f}")
    # measured: 98 % from the view, 81 % of them within 5 % (the others within a view pixel of a
    # stripe's edge), median error 0; probe only 10 %, median error 44 %
    assert from_view.mean() > 0.9  # the view sees most of the wall
    assert np.mean(with_view[from_view] < 0.05) > 0.75 and np.median(with_view[from_view]) < 0.01
    assert np.mean(probe_only < 0.05) < 0.3 and np.median(probe_only) > 0.2


def _window_room_with_lamp(corner_xz, size_xz):
    """The window room plus a downward-facing ceiling lamp ``/Room/Lamp`` 1 cm below the ceiling,
    spanning corner_xz + [0, size_xz] (metres, x and z)."""
    room = _window_room()
    lamp = _quad((corner_xz[0], ROOM_MAX[1] - 0.01, corner_xz[1]), (size_xz[0], 0, 0), (0, 0, size_xz[1]))[:, ::-1]
    return SceneMesh.from_arrays(
        [(path, room.vertices[room.triangles[room.mesh_of_triangle == k]].reshape(-1, 3),
          np.arange(int((room.mesh_of_triangle == k).sum()) * 3).reshape(-1, 3))
         for k, path in enumerate(room.mesh_paths)]
        + [("/Room/Lamp", lamp.reshape(-1, 3), np.arange(lamp.shape[0] * 3).reshape(-1, 3))])


def test_probe_pixels_at_a_lamps_edge_are_not_used_for_the_lamp_or_the_ceiling(monkeypatch):
    """Every surface edge blurs like a window's: a pixel at a ceiling lamp's edge mixes lamp and
    ceiling. Read for both, the lamp loses power to a halo on the ceiling (on the sample's night
    probe the lamp emitted 6 % too little). Ray-traced probe photo, a 1 x 0.6 m lamp of radiance 50
    just below a ceiling of 1: the lamp's texels, filled where unknown, emit its true power within
    0.5 %, and no ceiling texel reads more than the ceiling; without the margin the lamp loses 3 %
    of its power (10 % before a texel's taps had to see its own surface) and the ceiling beside it
    reads up to 3x its radiance."""
    from usdrelight.radiance import backprojection

    scene = _window_room_with_lamp((-0.5, -0.3), (1.0, 0.6))
    caster = RayCaster(scene)
    lamp_radiance, lamp_area = 50.0, 0.6
    probe = _window_probe(scene, caster, sky_radiance=1.0, mesh_radiance={"/Room/Lamp": lamp_radiance})
    lamp_mesh, ceiling_mesh = scene.mesh_paths.index("/Room/Lamp"), scene.mesh_paths.index("/Room/Ceiling")

    def lamp_power_and_ceiling_max(projected):
        texel_triangle = projected.atlas.texel_triangle.ravel()
        inside = texel_triangle >= 0
        triangle = texel_triangle[inside]
        value = projected.filled_radiance.reshape(-1, 3)[inside, 0]
        texels = np.bincount(triangle, minlength=scene.triangle_count)
        power = np.bincount(triangle, weights=value * scene.areas[triangle] / texels[triangle],
                            minlength=scene.triangle_count)
        on_ceiling = (scene.mesh_of_triangle[triangle] == ceiling_mesh) & (projected.source.ravel()[inside] > 0)
        return power[scene.mesh_of_triangle == lamp_mesh].sum(), value[on_ceiling].max()

    projected = backproject(scene, caster, probe, None)
    on_lamp = np.isin(projected.atlas.texel_triangle.ravel(), np.flatnonzero(scene.mesh_of_triangle == lamp_mesh))
    assert (projected.source.ravel()[on_lamp] == SOURCE_PROBE).mean() > 0.5  # the probe sees the lamp
    power, ceiling_max = lamp_power_and_ceiling_max(projected)
    monkeypatch.setattr(backprojection, "MIXED_PIXEL_RADIUS", 0)
    power_mixed, ceiling_max_mixed = lamp_power_and_ceiling_max(backproject(scene, caster, probe, None))
    truth = lamp_radiance * lamp_area
    print(f"lamp power {power:.3f} (without the margin {power_mixed:.3f}, true {truth}); ceiling max "
          f"{ceiling_max:.3f} ({ceiling_max_mixed:.2f})")
    assert abs(power / truth - 1.0) < 0.005
    assert ceiling_max < 1.0 + 1e-3
    assert power_mixed / truth < 0.98
    assert ceiling_max_mixed > 2.0


def test_mixed_pixels_are_the_ones_beside_another_surface_a_crease_or_the_sky_not_a_smooth_curve():
    """A box's edge (one mesh, normals 90° apart) mixes like a mesh boundary or the sky; a tessellated
    cylinder (normals turning 3° a pixel) is one surface; pixels off the sphere are no surface."""
    from usdrelight.radiance.backprojection import LABEL_OFF, LABEL_SKY, mixed_pixels

    height, width = 8, 12
    mesh = np.zeros((height, width), dtype=np.int64)
    normal = np.zeros((height, width, 3))
    angle = np.radians(3.0) * np.arange(width)  # a smooth curve along x
    normal[...] = np.stack([np.sin(angle), np.zeros(width), np.cos(angle)], axis=1)
    normal[5:, :, :] = (0.0, 1.0, 0.0)  # rows 5+ : the box's top, beyond a crease
    mesh[:2, 8:] = LABEL_SKY
    mesh[:, 0] = LABEL_OFF
    mixed = mixed_pixels(mesh, normal, 1)
    expected = np.zeros((height, width), dtype=bool)
    expected[4:6, 1:] = True  # either side of the crease
    expected[:3, 7:9] = expected[1:3, 7:] = True  # the sky's edge and the pixels beside it
    assert np.array_equal(mixed, expected), mixed.astype(int)
    wider = mixed_pixels(mesh, normal, 2)
    assert wider[3:7, 1:6].all() and not wider[:3, 1:6].any() and not wider[7:, 1:].any()


def _parallel_rectangle_view_factor(a0, a1, b0, b1, c):
    """View factor from a surface element to a parallel rectangle [a0, a1] x [b0, b1] at distance c
    (coordinates relative to the foot of the element's normal): the corner formula
    f(a, b) = [a/√(a²+c²) atan(b/√(a²+c²)) + b/√(b²+c²) atan(a/√(b²+c²))] / 2π, odd in a and b,
    superposed over the four corners."""
    def f(a, b):
        ra, rb = np.sqrt(a * a + c * c), np.sqrt(b * b + c * c)
        return (a / ra * np.arctan(b / ra) + b / rb * np.arctan(a / rb)) / (2 * np.pi)

    return f(a1, b1) - f(a0, b1) - f(a1, b0) + f(a0, b0)


def test_unseen_sky_fitted_to_a_lit_wall_matches_the_analytic_window_irradiance():
    """Paper 4.4 / 5.2.1 read the other way round (sky_fit.fit_unseen_sky): a black room whose
    back wall (albedo 0.5) is lit only through the window by a sky of radiance 4 above the horizon
    and 1 below (the ground); the probe, hung above the window's top, saw only the ground through
    it. The wall's radiance is exact (the view factors of the window's parts above and below the
    wall point's horizon). The fitted sky must give the irradiance at other points of the
    wall within 5 %; the nearest-seen extrapolation (the sky as 1 everywhere) is far off."""
    from usdrelight.reflectance.radiance_field import Atlas, DistantRadiance, RadianceField, filled_distant_map, sky_visibility
    from usdrelight.sky.sky_fit import fit_unseen_sky
    from usdrelight.sky.surface_observations import subdivision_centroids

    high, low, slope = 4.0, 1.0, 0.0  # the sky is `high` above the plane y = slope z
    scene = _window_room(back_wall_cells=(8, 6))
    caster = RayCaster(scene)
    depth = ROOM_MAX[2] - ROOM_MIN[2]

    def irradiance_true(points):  # back-wall points, normal +z: E = π Σ L F over the window's two parts
        split = np.clip(slope * depth, WINDOW_Y[0] - points[:, 1], WINDOW_Y[1] - points[:, 1])
        a0, a1 = WINDOW_X[0] - points[:, 0], WINDOW_X[1] - points[:, 0]
        b0, b1 = WINDOW_Y[0] - points[:, 1], WINDOW_Y[1] - points[:, 1]
        return np.pi * (low * _parallel_rectangle_view_factor(a0, a1, b0, split, depth)
                        + high * _parallel_rectangle_view_factor(a0, a1, split, b1, depth))

    # what the probe saw: the distant directions from its centre, all below the horizon (radiance 1)
    width, height = 256, 128
    directions = latlong.latlong_grid_directions(width, height).reshape(-1, 3)
    center = np.array([0.0, 2.2, 0.0])
    seen = ~caster.occluded(np.broadcast_to(center, directions.shape), directions, np.inf)
    assert seen.any() and np.all(directions[seen, 1] < slope * directions[seen, 2])
    sky_seen = np.repeat(np.where(seen, low, 0.0)[:, None], 3, axis=1).reshape(height, width, 3)
    distant = DistantRadiance(sky_seen.astype(np.float32), seen.reshape(height, width))
    # observations: the back wall's triangles, radiance ρ E / π averaged over each triangle's quadrature
    back = np.flatnonzero(scene.mesh_of_triangle == scene.mesh_paths.index("/Room/Back"))
    quadrature = subdivision_centroids(3)
    corners = scene.triangle_vertices[back]
    points = (corners[:, None, 0] * (1 - quadrature.sum(1))[None, :, None]
              + corners[:, None, 1] * quadrature[None, :, :1]
              + corners[:, None, 2] * quadrature[None, :, 1:]).reshape(-1, 3) + [0.0, 0.0, 1e-4]
    group = np.repeat(np.arange(back.size), len(quadrature))
    albedo = 0.5
    radiance = albedo / np.pi * np.bincount(group, irradiance_true(points)) / len(quadrature)
    black_room = Atlas(np.zeros((4, 4, 3), np.float32), np.ones((4, 4), bool),
                       np.full((scene.triangle_count, 3, 2), 0.5))
    field = RadianceField(scene, caster, None, black_room, distant)
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    fit = fit_unseen_sky(field, points, normals, group, np.repeat(radiance[:, None], 3, axis=1),
                         np.full((back.size, 3), albedo), scene.areas, seed=1)

    rng = np.random.default_rng(5)
    held_out = np.column_stack([rng.uniform(-1.9, 1.9, 200), rng.uniform(0.1, 2.9, 200),
                                np.full(200, ROOM_MIN[2] + 1e-4)])
    truth = irradiance_true(held_out)

    def predicted(sky_map):
        pair_point, pair_pixel, weight = sky_visibility(caster, held_out, np.tile([0.0, 0.0, 1.0], (200, 1)),
                                                        sky_map.shape[1])
        return np.bincount(pair_point, weight * sky_map.reshape(-1, 3)[pair_pixel, 0], 200)

    lit = truth > 0.05 * truth.max()
    fitted = np.abs(predicted(fit.radiance)[lit] / truth[lit] - 1.0)
    nearest = np.abs(predicted(filled_distant_map(distant, width)[0])[lit] / truth[lit] - 1.0)
    print(f"{fit.observations} patches, weights {fit.weights}, residual {fit.residual:.3f} "
          f"(nearest {fit.residual_nearest:.3f}); held-out irradiance error: fitted median {np.median(fitted):.3f} "
          f"p90 {np.percentile(fitted, 90):.3f}, nearest median {np.median(nearest):.3f}")
    assert fit.observations == back.size
    assert np.median(fitted) < 0.05 and np.percentile(fitted, 90) < 0.10
    assert np.median(nearest) > 0.3


def test_a_closed_room_has_no_unseen_sky_to_fit():
    """A closed room (no opening: no ray leaves it, the sphere saw no distant radiance) is a normal
    capture (paper section 5.3.1): fit_unseen_sky returns a black sky and no compact source instead
    of failing on an empty problem, whatever the lit walls' radiance."""
    from usdrelight.reflectance.radiance_field import Atlas, DistantRadiance, RadianceField
    from usdrelight.sky.sky_fit import fit_unseen_sky

    (x0, y0, z0), (x1, y1, z1) = ROOM_MIN, ROOM_MAX
    pieces = [_quad((x0, y0, z0), (x1 - x0, 0, 0), (0, y1 - y0, 0), 4, 3),
              _quad((x0, y0, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
              _quad((x0, y1, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
              _quad((x0, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),
              _quad((x1, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),
              _quad((x0, y0, z1), (x1 - x0, 0, 0), (0, y1 - y0, 0))]
    scene = SceneMesh.from_arrays([(f"/Room/Face{i}", t.reshape(-1, 3), np.arange(t.shape[0] * 3).reshape(-1, 3))
                                   for i, t in enumerate(pieces)])
    caster = RayCaster(scene)
    distant = DistantRadiance(np.zeros((64, 128, 3), np.float32), np.zeros((64, 128), bool))
    atlas = Atlas(np.full((4, 4, 3), 0.3, np.float32), np.ones((4, 4), bool), np.full((scene.triangle_count, 3, 2), 0.5))
    field = RadianceField(scene, caster, None, atlas, distant)
    back = np.arange(24)  # the back wall's triangles, observed lit
    points = scene.centroids[back] + [0.0, 0.0, 1e-4]
    normals = np.tile([0.0, 0.0, 1.0], (back.size, 1))
    fit = fit_unseen_sky(field, points, normals, np.arange(back.size), np.full((back.size, 3), 0.2),
                         np.full((back.size, 3), 0.5), scene.areas, seed=1)
    assert fit.radiance.shape == (64, 128, 3) and np.all(fit.radiance == 0.0)
    assert fit.source_direction is None and np.all(fit.source_irradiance == 0.0)


def test_a_sun_the_probe_did_not_see_is_found_from_its_window_patch():
    """sky_fit.fit_unseen_sky's compact source: the window room lit through its window by a
    sun (a distant point source, E⊥ = 20) 12° up, which the probe above the window never saw, and a
    dim sky (0.5 above the horizon, 1 below). The back wall's triangle radiances are exact (the
    sun's lit share of each triangle by an analytic window test on a 24² quadrature, the sky by
    view factors). The fit must put the sun within 0.5° and 5 % of its irradiance, and predict the
    irradiance of 0.25 m squares of the wall (another tessellation) within 5 % (median). On the
    5.6° grid alone the sun is lost: a cell bright enough to light its patch would light a wider,
    blurred one, and the unlit triangles around it (lit by the dim sky only) weigh that
    over-prediction relative to their own small irradiance (measured: the lit squares 99.6 % too
    dark)."""
    from usdrelight.reflectance.radiance_field import Atlas, DistantRadiance, RadianceField, sky_visibility
    from usdrelight.sky.sky_fit import fit_unseen_sky
    from usdrelight.sky.surface_observations import subdivision_centroids

    high, low, sun_irradiance = 0.5, 1.0, 20.0
    sun = np.array([0.25, 0.21, 1.0])
    sun /= np.linalg.norm(sun)  # towards the sun, through the window from the back wall
    scene = _window_room(back_wall_cells=(12, 9))
    caster = RayCaster(scene)
    depth = ROOM_MAX[2] - ROOM_MIN[2]

    def irradiance_true(points):  # back-wall points (normal +z): sky by view factors, sun by the window test
        split = np.clip(0.0, WINDOW_Y[0] - points[:, 1], WINDOW_Y[1] - points[:, 1])
        a0, a1 = WINDOW_X[0] - points[:, 0], WINDOW_X[1] - points[:, 0]
        b0, b1 = WINDOW_Y[0] - points[:, 1], WINDOW_Y[1] - points[:, 1]
        sky = np.pi * (low * _parallel_rectangle_view_factor(a0, a1, b0, split, depth)
                       + high * _parallel_rectangle_view_factor(a0, a1, split, b1, depth))
        through = points[:, :2] + (ROOM_MAX[2] - points[:, 2])[:, None] / sun[2] * sun[:2]
        lit = (through[:, 0] > WINDOW_X[0]) & (through[:, 0] < WINDOW_X[1]) & \
            (through[:, 1] > WINDOW_Y[0]) & (through[:, 1] < WINDOW_Y[1])
        return sky + sun_irradiance * sun[2] * lit

    width, height = 256, 128
    directions = latlong.latlong_grid_directions(width, height).reshape(-1, 3)
    seen = ~caster.occluded(np.broadcast_to([0.0, 2.2, 0.0], directions.shape), directions, np.inf)
    assert seen.any() and np.all(directions[seen, 1] < 0) and np.max(directions[seen] @ sun) < np.cos(np.radians(15))
    sky_seen = np.repeat(np.where(seen, low, 0.0)[:, None], 3, axis=1).reshape(height, width, 3)
    distant = DistantRadiance(sky_seen.astype(np.float32), seen.reshape(height, width))
    back = np.flatnonzero(scene.mesh_of_triangle == scene.mesh_paths.index("/Room/Back"))
    corners = scene.triangle_vertices[back]

    def on_triangles(quadrature):
        return (corners[:, None, 0] * (1 - quadrature.sum(1))[None, :, None]
                + corners[:, None, 1] * quadrature[None, :, :1]
                + corners[:, None, 2] * quadrature[None, :, 1:]).reshape(-1, 3) + [0.0, 0.0, 1e-4]

    albedo = 0.5
    exact = subdivision_centroids(24)
    radiance = albedo / np.pi * irradiance_true(on_triangles(exact)).reshape(back.size, -1).mean(axis=1)
    black_room = Atlas(np.zeros((4, 4, 3), np.float32), np.ones((4, 4), bool),
                       np.full((scene.triangle_count, 3, 2), 0.5))
    field = RadianceField(scene, caster, None, black_room, distant)
    quadratures = [on_triangles(subdivision_centroids(n)) for n in (3, 8)]
    groups = [np.repeat(np.arange(back.size), n * n) for n in (3, 8)]
    normals = [np.tile([0.0, 0.0, 1.0], (len(p), 1)) for p in quadratures]
    observed = (np.repeat(radiance[:, None], 3, axis=1), np.full((back.size, 3), albedo), scene.areas)
    fit = fit_unseen_sky(field, quadratures[0], normals[0], groups[0], *observed, seed=1,
                         source_quadrature=(quadratures[1], normals[1], groups[1]))
    grid_only = fit_unseen_sky(field, quadratures[0], normals[0], groups[0], *observed, seed=1,
                               compact_source=False)

    # held out: the wall's 0.25 m squares, each the mean of 4 x 4 stratified points
    u = (np.arange(4) + 0.5) / 4 * 0.25
    cells = np.stack(np.meshgrid(np.arange(-2.0, 2.0, 0.25), np.arange(0.0, 3.0, 0.25)), -1).reshape(-1, 2)
    offsets = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    squares = (cells[:, None] + offsets[None]).reshape(-1, 2)
    held_out = np.column_stack([squares, np.full(len(squares), ROOM_MIN[2] + 1e-4)])
    up = np.tile([0.0, 0.0, 1.0], (len(held_out), 1))
    truth = irradiance_true(held_out).reshape(len(cells), -1).mean(axis=1)

    def predicted(sky_fit):
        pair_point, pair_pixel, weight = sky_visibility(caster, held_out, up, sky_fit.radiance.shape[1], coarse=True)
        values = np.bincount(pair_point, weight * sky_fit.radiance.reshape(-1, 3)[pair_pixel, 0], len(held_out))
        if sky_fit.source_direction is not None:
            d = sky_fit.source_direction
            lit = ~caster.occluded(held_out, np.broadcast_to(d, held_out.shape), np.inf, t_min=1e-4)
            values += sky_fit.source_irradiance[0] * np.maximum(up @ d, 0.0) * lit
        return values.reshape(len(cells), -1).mean(axis=1)

    lit = truth > 0.05 * truth.max()
    fitted = np.abs(predicted(fit)[lit] / truth[lit] - 1.0)
    smeared = np.abs(predicted(grid_only)[lit] / truth[lit] - 1.0)
    angle = np.degrees(np.arccos(np.clip(fit.source_direction @ sun, -1.0, 1.0)))
    print(f"sun found {angle:.2f}° off, E⊥ {fit.source_irradiance[0]:.2f} (true {sun_irradiance}); held out: "
          f"median {np.median(fitted):.3f} p90 {np.percentile(fitted, 90):.3f}; grid only median "
          f"{np.median(smeared):.3f} p90 {np.percentile(smeared, 90):.3f}")
    assert angle < 0.5
    assert abs(fit.source_irradiance[0] / sun_irradiance - 1.0) < 0.05
    assert np.median(fitted) < 0.05
    assert grid_only.source_direction is None and np.median(smeared) > 0.15


@pytest.mark.parametrize("case, cv_ratio, rms_before, rms_after, carried, kept", [
    ("sample morning (sunrise)", 0.92, 0.281, 0.120, 0.90, True),
    ("sample relighting probe (forest)", 0.79, 0.0994, 0.0903, 0.60, True),
    ("seed 5 relighting probe (forest)", 0.81, 0.0833, 0.0723, 0.60, True),
    ("sample evening (sunset)", 1.21, 0.0597, 0.0509, 0.45, False),
    ("sample night", 1.0006, 0.0793, 0.0518, 0.76, False),
    ("window room, a spurious point", 0.84, 0.0228, 0.0199, 0.097, False),
])
def test_a_compact_source_is_kept_on_the_evidence_of_the_fits_measured(case, cv_ratio, rms_before, rms_after, carried,
                                                                         kept):
    """sky_fit.keep_compact_source on the figures its fits measured (quarter-triangle
    patches, view-first atlas; the window room's is the fit of
    test_unseen_sky_fitted_to_a_lit_wall_matches_the_analytic_window_irradiance). The
    seed-5 forest sun (found 0.85° off; its box rendered +14 % without it) is kept only because it
    carries most of the light of the patches it lights: by the held-out error and the residual
    alone it would be lost."""
    from usdrelight.sky.sky_fit import keep_compact_source

    assert keep_compact_source(cv_ratio, rms_before, rms_after, carried) is kept, case
    if case.startswith("seed 5"):
        assert not keep_compact_source(cv_ratio, rms_before, rms_after, 0.0)


def test_a_triangle_measured_in_part_offers_the_sky_fit_its_measured_quarters():
    """surface_observations.surface_observations: a triangle is offered to the sky fit as the patches of
    its 2-fold subdivision, each observed where its look-ups were measured (90 %). A triangle whose
    atlas knows only its quarter at corner 1 (radiance 2; the rest unknown) gives that quarter, with
    its radiance and its quadrature points inside it; as a whole it gives nothing."""
    from usdrelight.reflectance.radiance_field import Atlas
    from usdrelight.sky.surface_observations import subdivision_centroids, subdivision_triangles, surface_observations

    cells = subdivision_triangles(3)
    np.testing.assert_allclose(cells.mean(axis=1), subdivision_centroids(3))  # one order for both
    corners = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    scene = SceneMesh.from_arrays([("/Square", corners, np.array([[0, 1, 2]]))])
    size = 64
    s_of_column = (np.arange(size) + 0.5) / size
    known = np.broadcast_to(s_of_column > 0.45, (size, size)).copy()  # s > 0.45: u > 0.45
    atlas = Atlas(np.repeat(np.where(known[..., None], 2.0, 0.0), 3, axis=2).astype(np.float32), known,
                  np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]]))
    viewpoint = np.array([0.2, 0.2, 1.0])
    whole = surface_observations(scene, atlas, np.array([0]), viewpoint, patches=1)
    quarters = surface_observations(scene, atlas, np.array([0]), viewpoint, patches=2, subdivision=2)
    assert whole.triangle.size == 0
    assert quarters.triangle.tolist() == [0] and quarters.group.tolist() == [0, 0, 0, 0]
    np.testing.assert_allclose(quarters.radiance, [[2.0, 2.0, 2.0]], rtol=1e-6)
    assert np.all(quarters.points[:, 0] > 0.5)  # inside the quarter at corner 1
    np.testing.assert_allclose(quarters.normals, np.tile([0.0, 0.0, 1.0], (4, 1)))  # towards the viewpoint
    np.testing.assert_allclose(quarters.points[:, :2].mean(axis=0), [2 / 3, 1 / 6], atol=1e-9)  # its centroid


def test_a_scans_small_triangles_are_observed_by_the_sky_fit_patch_by_patch():
    """surface_observations.surface_observations with ``units``: the same right triangle as above split
    into 64 (samplegen.tessellation, 4^3), its triangles grouped into the four quarters of its first
    split. Only the quarter at corner 1 lies where the atlas knows the radiance (2): it is the one
    observation, with that radiance, its points inside it, its triangle one of its own; which
    patches are observed does not depend on the points' density (the sky-source quadrature)."""
    from usdrelight.reflectance.radiance_field import Atlas
    from usdrelight.sky.surface_observations import surface_observations
    from usdrelight.samplegen.tessellation import subdivide

    corners = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    vertices, triangles = subdivide(corners, np.array([[0, 1, 2]]), 3, seed=4)
    scene = SceneMesh.from_arrays([("/Square", vertices, triangles)])
    size = 64
    s_of_column = (np.arange(size) + 0.5) / size
    known = np.broadcast_to(s_of_column > 0.45, (size, size)).copy()
    atlas = Atlas(np.repeat(np.where(known[..., None], 2.0, 0.0), 3, axis=2).astype(np.float32), known,
                  vertices[triangles][..., :2])  # st = (x, y) on this triangle
    quarter = np.arange(scene.triangle_count) // 16  # the quarters of the first split, in order
    viewpoint = np.array([0.2, 0.2, 1.0])
    everything = np.arange(scene.triangle_count)
    grouped = surface_observations(scene, atlas, everything, viewpoint, units=quarter, subdivision=2)
    dense = surface_observations(scene, atlas, everything, viewpoint, units=quarter, subdivision=4)
    assert grouped.radiance.shape == (1, 3) and quarter[grouped.triangle[0]] == 1
    np.testing.assert_array_equal(dense.triangle, grouped.triangle)
    np.testing.assert_allclose(grouped.radiance, [[2.0, 2.0, 2.0]], rtol=1e-6)
    assert grouped.points.shape == (4, 3) and np.all(grouped.points[:, 0] > 0.5 - 1e-9)
    np.testing.assert_allclose(grouped.normals, np.tile([0.0, 0.0, 1.0], (4, 1)))
    np.testing.assert_allclose(dense.points[:, :2].mean(axis=0), [2 / 3, 1 / 6], atol=0.05)
    # without units the 64 triangles are 256 quarter cells: per triangle, not per surface area
    per_triangle = surface_observations(scene, atlas, everything, viewpoint)
    assert per_triangle.radiance.shape[0] > 16 * grouped.radiance.shape[0]


def test_an_unmeasured_face_reads_the_light_of_its_own_side():
    """surface_observations.unmeasured_radiance and SidedAtlas: a 1 m square (two triangles, normal +z) alone
    under a uniform sky of radiance 1 and a sun of E⊥ = 2 at 60° from its normal. A diffuse face of
    albedo 0.5 has radiance ρ (π + E⊥ cos 60°) / π on the sun's side and ρ on the other (rendering
    equation, nothing occludes either hemisphere). Its first triangle was measured (radiance 7) and
    keeps that from both sides; the second, unmeasured, reads the side the looking point is on
    instead of the fill (radiance 9)."""
    from usdrelight.reflectance.radiance_field import Atlas, DistantRadiance, RadianceField, SidedAtlas
    from usdrelight.sky.surface_observations import unmeasured_radiance

    scene = SceneMesh.from_arrays([("/Square", _quad((-0.5, -0.5, 0.0), (1, 0, 0), (0, 1, 0)).reshape(-1, 3),
                                    np.arange(6).reshape(-1, 3))])
    caster = RayCaster(scene)
    albedo, sun_irradiance = 0.5, 2.0
    sun = np.array([np.sin(np.radians(60.0)), 0.0, np.cos(np.radians(60.0))])
    width = 256
    sky = DistantRadiance(np.ones((width // 2, width, 3), np.float32), np.ones((width // 2, width), bool))
    # atlas: triangle 0 in the left half (measured, radiance 7), triangle 1 in the right (filled, 9)
    radiance = np.full((8, 8, 3), 9.0, np.float32)
    radiance[:, :4] = 7.0
    measured = np.zeros((8, 8), bool)
    measured[:, :4] = True
    corner_st = np.array([[[0.1, 0.1], [0.4, 0.1], [0.4, 0.9]], [[0.6, 0.1], [0.9, 0.1], [0.9, 0.9]]])
    filled = Atlas(radiance, np.ones((8, 8), bool), corner_st)
    field = RadianceField(scene, caster, None, filled, sky)
    front, back = unmeasured_radiance(field, np.array([1]), np.full((1, 3), albedo), np.ones(2),
                                      source_direction=sun, source_irradiance=np.full(3, sun_irradiance))
    expected_front = albedo * (np.pi + sun_irradiance * np.cos(np.radians(60.0))) / np.pi
    print(f"front {front[0, 0]:.4f} (exact {expected_front:.4f}), back {back[0, 0]:.4f} (exact {albedo:.4f})")
    assert front[0] == pytest.approx(np.full(3, expected_front), rel=0.01)
    assert back[0] == pytest.approx(np.full(3, albedo), rel=0.01)

    nan = np.full((1, 3), np.nan)
    sided = SidedAtlas(filled, measured, np.concatenate([nan, front]), np.concatenate([nan, back]))
    seen = RadianceField(scene, caster, None, sided, sky)
    # look at each triangle's centroid from 1 m above (+z side) and below
    centroids = scene.triangle_vertices.mean(axis=1)
    for height, side in ((1.0, front[0, 0]), (-1.0, back[0, 0])):
        origins = centroids + [0.0, 0.0, height]
        values, known = seen.incoming(origins, centroids - origins, 1e-6)
        assert known.all()
        assert values[0] == pytest.approx(np.full(3, 7.0))  # measured: the same from both sides
        assert values[1] == pytest.approx(np.full(3, side))
    # without a viewer (e.g. a caller that knows no side) the atlas reads as filled
    values, _ = sided.lookup(np.array([1]), np.array([[0.3, 0.3]]))
    assert values[0] == pytest.approx(np.full(3, 9.0))


def test_eq2_irradiance_reads_a_fitted_unseen_sky_and_its_compact_source():
    """radiance_field.irradiance_importance with DistantRadiance.unseen (the materials stage's fitted
    unseen sky): a 1 m square (normal +z) alone under a sky of radiance 1 in the directions the sphere
    saw (x > 0) and 3 in the others, and a sun of E⊥ = 2 at 60° from the normal among the unseen
    ones. Each half of the upper hemisphere gives π L / 2, so E = π (1 + 3) / 2 + 2 cos 60° = 2π + 1
    exactly, of which (3π/2 + 1) / (2π + 1) was guessed. The nearest-seen extrapolation (no
    ``unseen``) continues the seen sky (E ≈ π): the light the materials stage's box front face lost on
    hidden-surface seed 7."""
    from usdrelight.reflectance.radiance_field import DistantRadiance, RadianceField, irradiance_importance

    scene = SceneMesh.from_arrays([("/Square", _quad((-0.5, -0.5, 0.0), (1, 0, 0), (0, 1, 0)).reshape(-1, 3),
                                    np.arange(6).reshape(-1, 3))])
    caster = RayCaster(scene)
    width = 256
    directions = latlong.latlong_pixels_to_directions(
        np.stack(np.meshgrid(np.arange(width) + 0.5, np.arange(width // 2) + 0.5), axis=-1).reshape(-1, 2),
        width, width // 2, up_axis="Z").reshape(width // 2, width, 3)
    seen = directions[..., 0] > 0
    radiance = np.where(seen[..., None], 1.0, 0.0).astype(np.float32) * np.ones(3, np.float32)
    fitted = np.full((width // 2, width, 3), 3.0, np.float32)
    sun = np.array([-np.sin(np.radians(60.0)), 0.0, np.cos(np.radians(60.0))])  # x < 0: unseen
    points = np.array([[0.0, 0.0, 1e-4], [0.3, -0.2, 1e-4]])
    normals = np.tile([0.0, 0.0, 1.0], (2, 1))

    def irradiance(distant):
        field = RadianceField(scene, caster, None, None, distant)
        total, _, guessed = irradiance_importance(field, points, normals, np.ones(2), samples=64)
        return total, guessed

    total, guessed = irradiance(DistantRadiance(radiance, seen, "Z", unseen=fitted, source_direction=sun,
                                                source_irradiance=np.full(3, 2.0)))
    exact = 2.0 * np.pi + 1.0
    print(f"E {total[:, 0]} (exact {exact:.4f}), guessed {guessed} (exact {(1.5 * np.pi + 1) / exact:.4f})")
    np.testing.assert_allclose(total, exact, rtol=0.01)
    np.testing.assert_allclose(guessed, (1.5 * np.pi + 1.0) / exact, rtol=0.01)
    nearest, _ = irradiance(DistantRadiance(radiance, seen, "Z"))
    np.testing.assert_allclose(nearest, np.pi, rtol=0.02)
