"""The relight stage, the lighting variants, the render command and the Fig. 13 example."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import usdrelight  # noqa: F401  (schemas)
from pxr import Sdf, Usd, UsdGeom, UsdLux

from usdrelight.cli import main
from usdrelight.errors import InputError
from usdrelight.io import compare
from usdrelight.io.exr import read_exr
from usdrelight.render import bridge
from usdrelight.usd import radiance_outputs, triangle_ids
from usdrelight.usd import lighting as lighting_usd
from usdrelight.usd import tokens

VIEWS = ("morning", "evening", "night", "relight")
LIGHTINGS = {"morning", "evening", "night", "relight", "StudioRig"}


def _result(processed_room: Path) -> Path:
    return processed_room / "stage.usdrelight" / "result.usda"


# ---------------------------------------------------------------------------------------------
# scoring (pure numpy)
# ---------------------------------------------------------------------------------------------

def test_scores_of_a_known_error():
    rng = np.random.default_rng(0)
    photo = rng.uniform(0.2, 1.0, size=(20, 30, 3))
    rendered = photo * 1.1
    mask = np.ones(photo.shape[:2], dtype=bool)
    mask[:5] = False
    score = compare.score(rendered, photo, mask, np.arange(600).reshape(20, 30))
    assert score.pixels == 450
    assert score.mean_relative_error == pytest.approx(0.1, rel=1e-6)  # the error image is float32
    assert score.p95_relative_error == pytest.approx(0.1, rel=1e-6)
    assert score.triangle_relative_error == pytest.approx(0.1, rel=1e-9)
    assert score.triangle_mean_relative_error == pytest.approx(0.1, rel=1e-9)
    peak = np.percentile(photo[mask].mean(axis=-1), compare.PSNR_PEAK_PERCENTILE)
    mse = np.mean((0.1 * photo[mask]) ** 2)
    assert score.psnr == pytest.approx(10 * np.log10(peak**2 / mse), rel=1e-9)
    error = compare.relative_error_image(rendered, photo, mask)
    assert np.isnan(error[:5]).all() and np.allclose(error[5:], 0.1)


def test_per_triangle_figures_weigh_each_triangle_by_its_pixels():
    photo = np.ones((4, 10, 3))
    ids = np.zeros((4, 10), dtype=np.int64)
    ids[:, :4] = 1  # triangle 0: 24 pixels 10 % too bright; triangle 1: 16 pixels 30 % too dark
    rendered = photo * np.where(ids == 0, 1.1, 0.7)[..., None]
    median, mean = compare.triangle_relative_error(rendered, photo, np.ones((4, 10), bool), ids, with_mean=True)
    assert median == pytest.approx(0.2)
    assert mean == pytest.approx((24 * 0.1 + 16 * 0.3) / 40)


def test_dark_pixels_are_measured_against_a_floor():
    photo = np.full((4, 4, 3), 1.0)
    photo[0, 0] = 0.0  # a black pixel: an absolute error of 0.01 must not become infinite
    rendered = photo + 0.01
    error = compare.relative_error_image(rendered, photo, np.ones((4, 4), bool))
    assert error[0, 0] == pytest.approx(0.03 / (compare.DARK_FLOOR_FRACTION * 3.0))
    assert error[1, 1] == pytest.approx(0.01)


# ---------------------------------------------------------------------------------------------
# the lighting variants on the processed sample
# ---------------------------------------------------------------------------------------------

def test_lighting_variants_cover_every_probe_and_rig(processed_room):
    stage = Usd.Stage.Open(os.fspath(_result(processed_room)))
    assert set(lighting_usd.authored_lightings(stage)) == LIGHTINGS
    variant_set = stage.GetDefaultPrim().GetVariantSets().GetVariantSet(tokens.LIGHTING_VARIANT_SET)
    assert variant_set.GetVariantSelection() == "relight"  # the relighting probe
    for name in LIGHTINGS:
        with lighting_usd.lighting_selected(stage, name) as lighting:
            expected_kind = tokens.LIGHTING_KIND_RIG if name == "StudioRig" else tokens.LIGHTING_KIND_PROBE
            assert (lighting.kind, Sdf.Path(lighting.source).name) == (expected_kind, name)
            for view in VIEWS:
                render = stage.GetPrimAtPath(lighting_usd.renders_scope(stage).AppendChild(view))
                assert render.HasAPI(tokens.RENDER_API)
                image = render.GetAttribute(tokens.RENDER_IMAGE).Get()
                assert read_exr(image.resolvedPath).rgb().shape == (240, 320, 3)
                assert Path(render.GetAttribute(tokens.RENDER_PREVIEW).Get().resolvedPath).is_file()
            rig = UsdGeom.Imageable(stage.GetPrimAtPath("/Room/Lighting/StudioRig"))
            assert rig.ComputeVisibility() == (UsdGeom.Tokens.inherited if name == "StudioRig"
                                               else UsdGeom.Tokens.invisible)


def test_per_lighting_opinions_are_authored_only_inside_the_variants(processed_room):
    layer = Sdf.Layer.FindOrOpen(os.fspath(processed_room / "stage.usdrelight" / "relight.usda"))
    outside = []

    def visit(path):
        if not path.ContainsPrimVariantSelection():
            outside.append(path)

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    # Outside the variants there is only the default prim's over (variant set + selection).
    assert [p for p in outside if p != Sdf.Path.absoluteRootPath] == [Sdf.Path("/Room")]


def _estimated_score(processed_room, name: str):
    """compare.score of lighting ``name``'s scored render (the view photographed under it) over the
    estimated surfaces, recomputed from its render EXR, the error EXR's triangle channel and the
    photo; and the ``relight:score:*`` figures the stage authored for it."""
    stage = Usd.Stage.Open(os.fspath(_result(processed_room)))
    with lighting_usd.lighting_selected(stage, name):
        render = stage.GetPrimAtPath(lighting_usd.renders_scope(stage).AppendChild(name))
        figure = {f"{s}:{f}": render.GetAttribute(tokens.SCORE_FIGURE.format(surfaces=s, figure=f)).Get()
                  for s in ("estimated", "neutral") for f in tokens.SCORE_FIGURES}
        image = read_exr(render.GetAttribute(tokens.RENDER_IMAGE).Get().resolvedPath).rgb()
        ids = read_exr(render.GetAttribute(tokens.SCORE_ERROR_IMAGE).Get().resolvedPath).channels["triangle"]
    photo = read_exr(processed_room / "images" / f"{name}_view.exr").rgb()
    ids = ids.astype(np.int64)
    on_estimated = (ids >= 0) & triangle_ids.estimated_triangles(stage)[np.clip(ids, 0, None)]
    return compare.score(image, photo, on_estimated, ids), figure


def test_relit_render_under_the_relighting_probe_matches_the_comparison_photo(processed_room):
    """Paper section 5.4: the relighting probe's radiance lights the estimated scene; the render of the
    comparison view is scored against its photograph I_r (never used by any stage)."""
    score, figure = _estimated_score(processed_room, "relight")
    assert score.mean_relative_error == pytest.approx(figure["estimated:meanRelativeError"], rel=1e-5)
    # Per triangle (Monte Carlo noise of the render and of the path-traced photo averaged out).
    # Measured with the sky the sphere did not see fitted to the walls it saw (radiance_field.
    # fit_unseen_sky, the unmeasured texels lit by a first fit, the patches quarter triangles):
    # median 1.8 %, pixel-weighted mean 2.4 %, per pixel 18.2 %; with the nearest seen sky instead
    # 5.6 %, 20.6 % and 35.7 % (its sun-lit patches off by 30-100 %)
    assert score.triangle_relative_error < 0.025
    assert score.triangle_mean_relative_error < 0.03
    assert figure["estimated:meanRelativeError"] < 0.3  # per pixel: includes the noise of both images
    assert figure["neutral:meanRelativeError"] < 0.5


@pytest.mark.parametrize("name, median, mean", [("morning", 0.03, 0.03), ("evening", 0.025, 0.03),
                                                 ("night", 0.015, 0.02)])
def test_each_capture_lighting_re_renders_its_own_input_view(processed_room, name, median, mean):
    """Issue 5 section 5: the input view re-rendered under its own probe's lighting (neutral surfaces
    as emitters, the estimated ones with their coherent albedo, the unseen sky fitted) against its
    path-traced photo, per triangle; the issue's target is a mean under 3 %. Measured (median /
    pixel-weighted mean): morning 2.4 % / 2.7 %, evening 1.6 % / 1.9 %, night 1.1 % / 1.2 %. Before
    the atlas read the view first (the probe's blurred texels of the back wall's top corner read
    30 % bright) and the fit took quarter triangles: 3.1 % / 3.5 %, 2.6 % / 3.1 %, 1.2 % / 1.7 %;
    before the fit lit the unmeasured box face as the renderer does, the morning was 6.0 % / 6.4 %."""
    score, _ = _estimated_score(processed_room, name)
    print(f"{name}: per triangle median {score.triangle_relative_error:.3f}, "
          f"mean {score.triangle_mean_relative_error:.3f}")
    assert score.triangle_relative_error < median
    assert score.triangle_mean_relative_error < mean


def test_an_unknown_unseen_sky_method_is_an_input_error(processed_room):
    from usdrelight.stages import relight

    stage = Usd.Stage.Open(os.fspath(_result(processed_room)))
    lighting = next(l for l in lighting_usd.find_lightings(stage) if l.name == "relight")
    with pytest.raises(InputError, match="unknown unseen-sky method 'closest'"):
        relight.lighting_environment(stage, lighting, method="closest")


def test_the_comparison_photo_never_enters_a_relighting_probes_radiance(processed_room):
    """The relighting score compares a render under LP_r with its photograph I_r: I_r must not have
    lit the scene. A capture probe's atlas fills what the sphere missed from its own input view
    (§5.2.1); a relighting probe's holds sphere texels only, and the unseen-sky fit observes only
    those (stages/unseen_sky.unseen_sky)."""
    from usdrelight.radiance.backprojection import SOURCE_PROBE, SOURCE_VIEW
    from usdrelight.usd.capture import read_capture

    stage = Usd.Stage.Open(os.fspath(_result(processed_room)))
    probes = read_capture(stage).probes
    assert {probe.usage for probe in probes} == {tokens.USAGE_ESTIMATE, tokens.USAGE_RELIGHT}
    for probe in probes:
        source = radiance_outputs.radiance_atlas(stage, probe.path).source
        assert (source == SOURCE_PROBE).any(), probe.path
        if probe.usage == tokens.USAGE_RELIGHT:
            assert not (source == SOURCE_VIEW).any(), probe.path
        else:
            assert (source == SOURCE_VIEW).any(), probe.path  # the fill exists: the check above can fail


# ---------------------------------------------------------------------------------------------
# the render command
# ---------------------------------------------------------------------------------------------

def _render(stage_path, out, *extra):
    return main(["render", os.fspath(stage_path), "--camera", "/Room/Capture/Views/relight", "-o", os.fspath(out),
                 "--resolution", "48", "36", "--spp", "4", "-q", *extra])


def test_render_command_is_deterministic_per_seed(processed_room, tmp_path):
    result = _result(processed_room)
    assert _render(result, tmp_path / "a.exr", "--lighting", "relight", "--preview", os.fspath(tmp_path / "a.png")) == 0
    assert _render(result, tmp_path / "b.exr", "--lighting", "relight") == 0
    assert _render(result, tmp_path / "c.exr", "--lighting", "relight", "--seed", "1") == 0
    a, b, c = (read_exr(tmp_path / f"{n}.exr").rgb() for n in "abc")
    assert a.shape == (36, 48, 3) and (tmp_path / "a.png").is_file()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("arguments, message", [
    (["--lighting", "sunday"], "choose one of: StudioRig, evening, morning, night, relight"),
    (["--lighting", "relight", "--camera", "/Room/Geometry/Box"], "not a UsdGeomCamera"),
    (["--lighting", "relight", "--camera", "/Room/Nothing"], "no prim at /Room/Nothing"),
])
def test_render_command_bad_input_exits_2_and_writes_nothing(processed_room, tmp_path, capsys, arguments, message):
    out = tmp_path / "out.exr"
    assert _render(_result(processed_room), out, *arguments) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_render_command_wants_an_exr(processed_room, tmp_path, capsys):
    assert _render(_result(processed_room), tmp_path / "out.png", "--lighting", "relight") == 2
    assert ".exr" in capsys.readouterr().err


def test_a_relighting_probe_that_is_not_calibrated_is_reported(processed_room, tmp_path, capsys):
    layer = Sdf.Layer.CreateNew(os.fspath(tmp_path / "uncalibrated.usda"))
    layer.subLayerPaths = [os.fspath(_result(processed_room))]
    layer.Save()
    stage = Usd.Stage.Open(layer)
    stage.GetPrimAtPath("/Room/Capture/Probes/relight").GetAttribute(tokens.CAMERA_DISTANCE).Block()
    stage.Save()
    assert _render(tmp_path / "uncalibrated.usda", tmp_path / "out.exr", "--lighting", "relight") == 2
    err = capsys.readouterr().err
    assert "/Room/Capture/Probes/relight" in err and "not calibrated" in err


def test_each_probe_variant_holds_its_estimated_distant_radiance_as_a_dome_light(processed_room):
    """The unseen sky is the relight stage's estimate, authored in each probe variant: an EXR
    (``relight:lighting:distantRadiance``), the same file as the texture of the variant's UsdLux
    DomeLight, and for a kept sun a UsdLux DistantLight; made again, the estimate is the same."""
    from usdrelight.stages.relight import lighting_environment

    stage = Usd.Stage.Open(os.fspath(_result(processed_room)))
    for name in LIGHTINGS - {"StudioRig"}:
        with lighting_usd.lighting_selected(stage, name) as lighting:
            authored = lighting_usd.read_distant_lighting(stage, lighting)
            scope = stage.GetPrimAtPath(lighting_usd.lighting_scope(stage))
            assert scope.GetAttribute(tokens.LIGHTING_UNSEEN_SKY).Get() == "fit"
            height, width, channels = authored.radiance.shape
            assert (width, channels) == (2 * height, 3)
            assert np.all(np.isfinite(authored.radiance)) and authored.radiance.min() >= 0.0
            dome = UsdLux.DomeLight(stage.GetPrimAtPath(scope.GetPath().AppendChild(tokens.LIGHTING_DISTANT_LIGHT)))
            assert dome and dome.GetTextureFormatAttr().Get() == UsdLux.Tokens.latlong
            assert dome.GetPrim().GetAttribute(tokens.LIGHTING_ROLE).Get() == tokens.LIGHTING_ROLE_DISTANT
            assert dome.GetTextureFileAttr().Get().resolvedPath == \
                scope.GetAttribute(tokens.LIGHTING_DISTANT_RADIANCE).Get().resolvedPath
    with lighting_usd.lighting_selected(stage, "relight") as lighting:
        estimated, sky = lighting_environment(stage, lighting)
        authored = lighting_usd.read_distant_lighting(stage, lighting)
        np.testing.assert_array_equal(authored.radiance, estimated.radiance)
        assert (authored.source_direction is None) == (estimated.source_direction is None)
        if estimated.source_direction is not None:
            np.testing.assert_allclose(authored.source_direction, estimated.source_direction, atol=1e-6)
            np.testing.assert_allclose(authored.source_irradiance, estimated.source_irradiance, rtol=1e-6)
    with lighting_usd.lighting_selected(stage, "StudioRig") as lighting:
        assert lighting_usd.read_distant_lighting(stage, lighting) is None


def test_probe_variants_hold_their_lighting_as_plain_usd(processed_room):
    """Each probe variant: the neutral surfaces' radiance on one emissive UsdPreviewSurface mesh (a
    UsdUVTexture of the filled atlas, black diffuse) whose faces are exactly the neutral triangles,
    their source meshes hidden, the estimated ones visible; an inactive ProbeDome at the sphere
    centre; the relighting rig hidden. The capture's triangle numbering is the same under every
    lighting as in the materials stage's result."""
    from pxr import UsdShade

    from usdrelight.usd.capture import world_pose

    stage = Usd.Stage.Open(os.fspath(_result(processed_room)))
    materials_stage = Usd.Stage.Open(os.fspath(processed_room / "stage.usda"))
    materials_stage.GetRootLayer()  # the capture alone: its own numbering (mesh order) is the reference
    reference = triangle_ids.mesh_offsets(materials_stage)
    estimated = triangle_ids.estimated_triangles(stage)
    for name in LIGHTINGS:
        with lighting_usd.lighting_selected(stage, name) as lighting:
            assert list(triangle_ids.mesh_offsets(stage)) == list(reference)  # same meshes, same order
            if lighting.kind != tokens.LIGHTING_KIND_PROBE:
                continue
            scope = lighting_usd.lighting_scope(stage)
            mesh = UsdGeom.Mesh(stage.GetPrimAtPath(scope.AppendChild(tokens.LIGHTING_NEUTRAL_RADIANCE)
                                                    .AppendChild("Surfaces")))
            ids = np.asarray(mesh.GetPrim().GetAttribute(tokens.LIGHTING_SOURCE_TRIANGLE_PRIMVAR).Get())
            np.testing.assert_array_equal(np.sort(ids), np.flatnonzero(~estimated))
            shader = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()[0].ComputeSurfaceSource()[0]
            assert tuple(shader.GetInput("diffuseColor").Get()) == (0.0, 0.0, 0.0)
            texture = UsdShade.Shader(shader.GetInput("emissiveColor").GetConnectedSource()[0].GetPrim())
            assert texture.GetIdAttr().Get() == "UsdUVTexture" and texture.GetInput("sourceColorSpace").Get() == "raw"
            assert read_exr(texture.GetInput("file").Get().resolvedPath).rgb().max() > 0
            offsets = triangle_ids.mesh_offsets(stage)
            for path, first in offsets.items():
                if not path:
                    continue
                visible = UsdGeom.Imageable(stage.GetPrimAtPath(path)).ComputeVisibility() != UsdGeom.Tokens.invisible
                assert visible == bool(estimated[first]), path  # the sample's meshes are wholly one or the other
            dome = stage.GetPrimAtPath(scope.AppendChild(tokens.LIGHTING_PROBE_DOME))
            assert dome and not dome.IsActive()
            assert dome.GetAttribute(tokens.LIGHTING_ROLE).Get() == tokens.LIGHTING_ROLE_PROBE_DOME
            translation = np.array(UsdGeom.Xformable(dome).GetLocalTransformation().ExtractTranslation())
            np.testing.assert_allclose(translation, world_pose(stage.GetPrimAtPath(lighting.source))[1], atol=1e-6)
            assert UsdGeom.Imageable(stage.GetPrimAtPath("/Room/Lighting/StudioRig")).ComputeVisibility() == \
                UsdGeom.Tokens.invisible


def _triangle_sums(image: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    triangles = np.unique(ids[ids >= 0])
    order = np.searchsorted(triangles, ids[ids >= 0])
    sums = np.zeros((len(triangles), 3))
    np.add.at(sums, order, image[ids >= 0])
    return triangles, sums.sum(axis=1)


def test_each_lighting_flattened_and_stripped_renders_the_relight_stages_image(processed_room, tmp_path):
    """Issue 22: every lighting variant, flattened with it selected (``usdrelight flatten --strip``:
    no ``relight:*`` property, no ``Relight*`` API schema left), renders with ``usdrelight render``
    (its own UsdLux lights and emissive materials) to the relight stage's image of a view: the mean
    per-triangle difference is under 1 % (the relighting view: scored at 256 spp under the
    relighting probe, 16 spp under the others)."""
    stage = Usd.Stage.Open(os.fspath(_result(processed_room)))
    for name in sorted(LIGHTINGS):
        with lighting_usd.lighting_selected(stage, name):
            view = "relight"
            render = stage.GetPrimAtPath(lighting_usd.renders_scope(stage).AppendChild(view))
            reference = read_exr(render.GetAttribute(tokens.RENDER_IMAGE).Get().resolvedPath).rgb()
            spp = int(render.GetAttribute(tokens.RENDER_SPP).Get())
            ids = bridge.render_triangle_ids(stage, f"/Room/Capture/Views/{view}", reference.shape[1],
                                             reference.shape[0])
        flattened = tmp_path / f"{name}.usda"
        assert main(["flatten", os.fspath(_result(processed_room)), "--lighting", name, "-o", os.fspath(flattened),
                     "--strip"]) == 0
        layer = Sdf.Layer.FindOrOpen(os.fspath(flattened))
        leftovers = []

        def visit(path):
            spec = layer.GetObjectAtPath(path)
            if path.IsPropertyPath() and "relight" in path.name.split(":"):
                leftovers.append(str(path))
            elif path.IsPrimPath() and any(s.startswith("Relight") for s in
                                           spec.GetInfo("apiSchemas").GetAddedOrExplicitItems()):
                leftovers.append(str(path))

        layer.Traverse(Sdf.Path.absoluteRootPath, visit)
        assert leftovers == []
        assert not Usd.Stage.Open(layer).GetDefaultPrim().GetVariantSets().GetNames()  # no variants left
        out = tmp_path / f"{name}.exr"
        assert main(["render", os.fspath(flattened), "--camera", f"/Room/Capture/Views/{view}", "-o", os.fspath(out),
                     "--spp", str(spp), "--resolution", str(reference.shape[1]), str(reference.shape[0])]) == 0
        image = read_exr(out).rgb()
        triangles, rendered = _triangle_sums(image, ids)
        _, expected = _triangle_sums(reference, ids)
        lit = expected > 0
        assert lit.sum() > 50
        difference = np.abs(rendered[lit] - expected[lit]) / expected[lit]
        assert difference.mean() < 0.01, (name, view, difference.mean())


def test_validate_wants_a_light_in_every_lighting_variant(processed_room, tmp_path):
    """``usdrelight validate`` on the result: no error; a layer over it that deactivates a probe
    variant's lights and emitters: an error naming that variant."""
    from usdrelight.usd.validate import validate

    findings = validate(_result(processed_room))
    assert not [f for f in findings if f.severity == "error"], findings
    # (the new layer itself lacks stage metadata: USD's own validators say so; only ours count here)
    layer = Sdf.Layer.CreateNew(os.fspath(tmp_path / "dark.usda"))
    layer.subLayerPaths = [os.fspath(_result(processed_room))]
    layer.Save()
    stage = Usd.Stage.Open(layer)
    variant_set = stage.GetPrimAtPath("/Room").GetVariantSets().GetVariantSet(tokens.LIGHTING_VARIANT_SET)
    variant_set.SetVariantSelection("night")
    with variant_set.GetVariantEditContext():  # opinions inside the 'night' variant only
        for child in stage.GetPrimAtPath(lighting_usd.lighting_scope(stage)).GetChildren():
            child.SetActive(False)
    stage.Save()
    errors = [f for f in validate(tmp_path / "dark.usda") if f.severity == "error" and f.source == "usdrelight"]
    assert len(errors) == 1 and "'night'" in errors[0].message and "no UsdLux light" in errors[0].message


def test_an_authored_unseen_source_reads_back_as_the_source_it_was(tmp_path):
    """author_distant_lighting's DistantLight, under a rotated and scaled parent on a Z-up stage,
    reads back as the direction and irradiance it was given, both through usd/lighting's reader and
    through the bridge's generic UsdLux conversion (bridge.distant_light)."""
    from pxr import Gf, UsdLux

    stage = Usd.Stage.CreateNew(os.fspath(tmp_path / "lighting.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    parent = UsdGeom.Xform.Define(stage, "/World")
    parent.AddTransformOp().Set(Gf.Matrix4d().SetScale(Gf.Vec3d(2.0, 0.5, 3.0)) *
                                Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Vec3d(1, 2, 3), 40.0)))
    scope = UsdGeom.Scope.Define(stage, "/World/" + tokens.LIGHTING_SCOPE).GetPrim()
    stage.SetDefaultPrim(parent.GetPrim())
    towards_sun = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    irradiance = np.array([7.0, 5.5, 3.25])
    lighting_usd.author_distant_lighting(stage, scope, lighting_usd.DistantLighting(
        np.zeros((4, 8, 3), np.float32), "fit", towards_sun, irradiance), "sky.exr")
    light = UsdLux.DistantLight(stage.GetPrimAtPath(scope.GetPath().AppendChild(tokens.LIGHTING_UNSEEN_SOURCE)))
    generic = bridge.distant_light(light)
    np.testing.assert_allclose(generic["direction"], -towards_sun, atol=1e-6)
    np.testing.assert_allclose(generic["irradiance"]["value"], irradiance, rtol=1e-6)
    assert scope.GetAttribute(tokens.LIGHTING_DISTANT_RADIANCE).Get().path == "sky.exr"
    assert scope.GetAttribute(tokens.LIGHTING_UNSEEN_SKY).Get() == "fit"


def test_a_result_relit_without_plain_lighting_asks_for_the_relight_stage(processed_room, tmp_path, capsys):
    """A probe variant without lights or emitters (a result relit by an older usdrelight): the
    render command exits 2 asking for the relight stage, and writes nothing."""
    layer = Sdf.Layer.CreateNew(os.fspath(tmp_path / "old.usda"))
    layer.subLayerPaths = [os.fspath(_result(processed_room))]
    layer.Save()
    stage = Usd.Stage.Open(layer)
    with lighting_usd.lighting_selected(stage, "relight"):
        scope = stage.GetPrimAtPath(lighting_usd.lighting_scope(stage))
        for child in scope.GetChildren():
            if child.GetName() != tokens.LIGHTING_RENDERS_SCOPE:
                child.SetActive(False)
    stage.Save()
    out = tmp_path / "out.exr"
    assert _render(tmp_path / "old.usda", out, "--lighting", "relight") == 2
    err = capsys.readouterr().err
    assert "older usdrelight" in err and "--stages relight" in err
    assert not out.exists()


def test_lightings_need_unique_names(tmp_path):
    stage = Usd.Stage.CreateInMemory()
    stage.DefinePrim("/World/Probes/key", tokens.LIGHT_PROBE)
    stage.DefinePrim("/World/Rigs/key", "Xform").ApplyAPI(tokens.LIGHTING_RIG_API)
    with pytest.raises(InputError, match="two lightings are named 'key'"):
        lighting_usd.find_lightings(stage)


def test_an_unseen_sun_renders_as_a_directional_light_of_its_irradiance():
    """sky_fit.SkyFit's compact source goes to Mitsuba as bridge.directional_light (direction
    towards the sun, irradiance E⊥ on a plane facing it): a Lambertian plane of albedo ρ tilted
    by θ from the sun must reflect L = ρ E⊥ cos θ / π (the sign of the direction decides between
    that and black)."""
    import mitsuba as mi

    bridge.select_variant()
    towards_sun = np.array([0.3, 0.2, 1.0])
    irradiance, albedo = np.array([2.0, 1.0, 0.5]), 0.6
    scene = {"type": "scene", "integrator": {"type": "path", "max_depth": 2},
             "plane": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                                                         "value": [albedo] * 3}}},
             "sun": bridge.directional_light(towards_sun, irradiance),
             "sensor": {"type": "perspective", "fov": 20.0,
                        "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
                        "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}}}}
    image = bridge.render(scene, spp=4)
    expected = albedo * irradiance * (towards_sun[2] / np.linalg.norm(towards_sun)) / np.pi
    np.testing.assert_allclose(image.reshape(-1, 3).mean(axis=0), expected, rtol=0.01)


# ---------------------------------------------------------------------------------------------
# Fig. 13: virtual objects and a material edit over the result
# ---------------------------------------------------------------------------------------------

def _ids_and_image(stage_path, lighting):
    stage = Usd.Stage.Open(os.fspath(stage_path))
    from usdrelight.render import relight

    with lighting_usd.lighting_selected(stage, lighting) as selected:
        image, ids, _ = relight.render_lighting(stage, selected, "/Room/Capture/Views/relight", 160, 120, 32, seed=2)
    return image, ids


def test_virtual_objects_shadow_the_floor_and_the_edited_box_turns_to_clay(processed_room):
    edited = processed_room / "virtual_objects.usda"
    base_image, base_ids = _ids_and_image(_result(processed_room), "StudioRig")
    image, ids = _ids_and_image(edited, "StudioRig")
    virtual = ids == bridge.VIRTUAL_ID
    assert virtual.sum() > 200  # both objects stand in the view
    stage = Usd.Stage.Open(os.fspath(_result(processed_room)))
    offsets = triangle_ids.mesh_offsets(stage)
    floor = (base_ids >= offsets["/Room/Geometry/Floor"]) & (base_ids < offsets["/Room/Geometry/Ceiling"]) & \
        (ids == base_ids)
    # The floor within 3 px of the objects is darker with them: their contact shadows under the
    # soft box (measured: 0.82-0.86 of the floor without them).
    near = np.zeros_like(virtual)
    for dy in range(-3, 4):
        for dx in range(-3, 4):
            near |= np.roll(np.roll(virtual, dy, axis=0), dx, axis=1)
    shadowed = near & floor
    assert shadowed.sum() > 100
    assert image[shadowed].mean() < 0.9 * base_image[shadowed].mean()
    box = (base_ids >= offsets["/Room/Geometry/Box"]) & (base_ids < offsets["/Room/Geometry/CeilingLight"]) & \
        (ids == base_ids)
    assert box.sum() > 50
    base_ratio = base_image[box].mean(axis=0)
    edited_ratio = image[box].mean(axis=0)
    # estimated white box ~ (0.82, 0.81, 0.82); clay (0.72, 0.55, 0.45): blue / red drops to ~0.6
    assert base_ratio[2] / base_ratio[0] > 0.85
    assert edited_ratio[2] / edited_ratio[0] < 0.75


def test_a_result_with_lighting_variants_needs_lighting_named(processed_room, tmp_path, capsys):
    """Without ``--lighting``, a stage with a ``lighting`` VariantSet is not rendered under a guess:
    invalid input (exit 2) naming every variant, and nothing written."""
    out = tmp_path / "out.exr"
    assert _render(_result(processed_room), out) == 2
    err = capsys.readouterr().err
    assert "--lighting" in err and all(name in err for name in ("morning", "evening", "night", "relight", "StudioRig"))
    assert not out.exists()


@pytest.mark.parametrize("arguments, out_name, message", [
    ([], "flat.usda", "--lighting NAME"),
    (["--lighting", "noon"], "flat.usda", "unknown lighting 'noon'"),
    (["--lighting", "relight"], "flat.exr", "must be a USD file"),
])
def test_flatten_bad_input_exits_2_and_writes_nothing(processed_room, tmp_path, capsys, arguments, out_name, message):
    """``usdrelight flatten`` on a result with variants wants one named; an unknown name or a
    non-USD output is invalid input naming what to do; nothing is written."""
    out = tmp_path / out_name
    assert main(["flatten", os.fspath(_result(processed_room)), "-o", os.fspath(out), *arguments]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
