"""The materials stage against the sample's true albedos."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdShade

from usdrelight.samplegen import scoring
from usdrelight.reflectance.coherence import (EXTRAPOLATED_SHARE_SCALE, MIN_LOG_SPREAD, OUTLIER_SIGMAS, choose_views,
                                          coherent_albedo, coherence_weights, explained_estimates,
                                          illumination_cluster_weights, weighted_median)
from usdrelight.stages.materials.clusters import cluster_status
from usdrelight.stages.materials.render_compare import rendered_albedo
from usdrelight.usd import tokens
from usdrelight.usd.validate import validate

#: Accuracy measured on the committed sample after the rendered iterations (default parameters,
#: with the refined triangulation of section 5.1): red wall 0.001, blue wall 0.004, white box 0.005
#: (max absolute error per channel; the issue's target is 0.015). This test's bound is loose: it
#: checks the authored materials; the grey-start test below holds the figures to the target.
INITIAL_TOLERANCE = 0.04


def _result(folder):
    stage = Usd.Stage.Open(os.fspath(folder / "stage.usdrelight" / "result.usda"))
    stage.Reload()
    return stage


def test_estimated_clusters_match_the_true_albedos(processed_room):
    stage = _result(processed_room)
    truth = scoring.load_truth(processed_room)
    scope = stage.GetDefaultPrim().GetChild("RelightMaterials")
    materials = {p.GetAttribute(tokens.MATERIAL_CLUSTER).Get(): p for p in scope.GetChildren() if p.IsA(UsdShade.Material)}
    estimated = {name for name, entry in truth["materials"].items() if entry["role"] == "estimate"}
    assert set(materials) == estimated
    rows = []
    for name in sorted(estimated):
        material = UsdShade.Material(materials[name])
        shader = UsdShade.Shader(stage.GetPrimAtPath(material.GetPath().AppendChild("PreviewSurface")))
        value = np.asarray(shader.GetInput("diffuseColor").Get())
        true = np.asarray(truth["materials"][name]["albedo"])
        history = materials[name].GetAttribute(tokens.ESTIMATE_HISTORY).Get()
        rows.append(f"{name}: true {true.tolist()} estimated {np.round(value, 4).tolist()} "
                    f"(|error| max {np.abs(value - true).max():.4f}, {len(history)} history entries)")
        assert np.abs(value - true).max() < INITIAL_TOLERANCE, rows[-1]
        assert len(history) >= 2  # the initial estimate, then each rendered iteration
        for mesh_name in truth["materials"][name]["meshes"]:
            mesh = stage.GetPrimAtPath(f"/Room/Geometry/{mesh_name}")
            bound, _ = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()
            assert bound.GetPath() == material.GetPath()
            albedo = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("relight:albedo")
            assert albedo.GetInterpolation() == UsdGeom.Tokens.uniform
            assert len(albedo.Get()) == len(UsdGeom.Mesh(mesh).GetFaceVertexCountsAttr().Get())
            # section 5.1: the walls' large triangles are refined (0.125 m² > refine_max_area), the
            # box's (0.045 m², homogeneous enough) are not (tests/test_refinement.py checks the rest)
            assert mesh.HasAPI("RelightRefinedMeshAPI") == (mesh_name != "Box"), mesh_name
    print("\n".join(rows))
    layer = processed_room / "stage.usdrelight" / "materials.usda"
    assert Sdf.Layer.FindOrOpen(os.fspath(layer)).customLayerData[tokens.WORKING_COLOR_SPACE_KEY] == "lin_rec709"
    assert [f for f in validate(layer) if f.severity == "error"] == []
    assert [f for f in validate(processed_room / "stage.usdrelight" / "result.usda") if f.severity == "error"] == []


def test_light_the_probe_never_captured_is_told_from_noise_by_the_other_views():
    """explained_estimates: three conditions see 200 triangles of true albedo 0.6 (locked-off: all
    three views show every triangle) with 4 % log-normal noise; in the second condition a sun patch
    the probe did not see adds 1.5x to 5x the light of 30 of them, and 10 triangles seen only by that
    view read 1.3 (impossible). Unexplained exactly where the patch is (no false alarm beyond the 3
    sigma rate) and sigma measured from the capture's own pairs, near 4 %."""
    rng = np.random.default_rng(4)
    views, triangles = 3, 210
    estimates = np.full((views, triangles, 3), 0.6) * np.exp(rng.normal(0.0, 0.04, (views, triangles, 1)))
    candidates = np.ones((views, triangles), dtype=bool)
    candidates[[0, 2], 200:] = False  # seen by the sunny view only
    sunlit = np.zeros((views, triangles), dtype=bool)
    sunlit[1, :30] = True
    estimates[1, :30] *= rng.uniform(1.5, 5.0, (30, 1))
    estimates[1, 200:] = 1.3
    explained, sigma = explained_estimates(estimates, candidates)
    assert 0.03 < sigma < 0.05, sigma
    assert not explained[1, :30].any() and not explained[1, 200:].any()
    false_alarms = (candidates & ~sunlit & ~explained)[:, :200].sum()
    assert false_alarms <= 0.02 * 3 * 170, false_alarms
    # a whole lighting off (a lamp its probe did not resolve: every estimate of view 2 doubled) is
    # unexplained everywhere, and does not inflate sigma
    shifted = estimates.copy()
    shifted[2] *= 2.0
    explained, sigma = explained_estimates(shifted, candidates)
    assert 0.03 < sigma < 0.05 and not explained[2, :200].any() and explained[0, 30:200].mean() > 0.95
    # a view whose light was mostly guessed (x = 0.5: five times x0) flags no other view 30 % above it
    guessed = np.zeros((views, triangles))
    guessed[0] = 0.5
    low = estimates.copy()
    low[0] *= 0.77
    assert explained_estimates(low, candidates, guessed)[0][1:, 30:200].mean() > 0.95
    assert explained_estimates(low, candidates)[0][1:, 30:200].mean() < 0.2
    # alone and possible, a triangle is explained: the floor of the tolerance is MIN_LOG_SPREAD
    single = np.full((1, 2, 3), 0.95)
    single[0, 1] = np.exp(OUTLIER_SIGMAS * MIN_LOG_SPREAD) * 1.01
    assert explained_estimates(single, np.ones((1, 2), bool))[0].tolist() == [[True, False]]


def test_a_triangle_is_estimated_from_a_view_that_explains_it_and_ties_go_to_the_least_guessed_light():
    counts = np.array([[50, 50, 80, 10], [50, 50, 20, 10], [50, 60, 20, 0]])
    extrapolated = np.array([[0.3, 0.0, 0.0, 0.0], [0.1, 0.0, 0.0, 0.0], [0.2, 0.5, 0.0, 0.0]])
    explained = np.array([[True, True, False, False], [True, True, True, False], [True, True, True, False]])
    # tie -> least guessed (1); most pixels wins over less guess (2); the most pixels only if explained
    # (view 0 sees triangle 2 best, but its estimate is unexplained); no view explains triangle 3
    assert choose_views(counts, extrapolated, explained).tolist() == [1, 2, 1, -1]
    clusters = {"seen": np.array([0, 1]), "sunlit": np.array([2, 3]), "hidden": np.array([4])}
    status = cluster_status(clusters, np.array([True, True, False, False, False]),
                            np.array([True, True, True, True, False]))
    assert status == {"seen": "estimated", "sunlit": "unexplained", "hidden": "unobserved"}


def test_coherent_estimate_is_the_weighted_mean_without_outliers():
    rng = np.random.default_rng(0)
    albedo = np.clip(rng.normal([0.6, 0.1, 0.08], 0.01, (40, 3)), 0, None)
    albedo[:3] = [2.0, 1.5, 1.2]  # lit by a sun the probe did not see
    weights = rng.uniform(0.5, 2.0, 40)
    value, kept = coherent_albedo(albedo, weights)
    assert not kept[:3].any() and kept[3:].all()
    expected = (weights[3:, None] * albedo[3:]).sum(axis=0) / weights[3:].sum()
    assert np.allclose(value, expected)
    assert np.allclose(weighted_median(np.array([[1.0], [2.0], [10.0]]), np.array([1.0, 1.0, 5.0])), [10.0])


def test_a_views_guessed_light_is_one_guess_its_many_triangles_do_not_outvote_a_few_well_lit_ones():
    """Illumination-cluster weights (coherence.illumination_cluster_weights): with no guessed light
    they are the paper's 1/d weights unchanged; with a view whose light was 40 % guessed, its 100
    triangles weigh together what one triangle of it would alone with its error shared, W =
    mean(1/d) / (1/n + (x/x₀)²), and 5 triangles of a view with 1 % guessed light outweigh them."""
    rng = np.random.default_rng(3)
    distance = rng.uniform(1.0, 3.0, 105)
    group = np.repeat([0, 1], [100, 5])
    measured = np.zeros(105)
    plain = coherence_weights("distance", distance, measured, np.zeros(105))
    assert np.allclose(coherence_weights("distance", distance, measured, np.zeros(105), group), plain, rtol=1e-9)
    guessed = np.where(group == 0, 0.4, 0.01)
    weights = coherence_weights("distance", distance, guessed, np.zeros(105), group)
    for view, share in ((0, 0.4), (1, 0.01)):
        members = group == view
        expected = np.mean(1.0 / distance[members]) / (1.0 / members.sum() + (share / EXTRAPOLATED_SHARE_SCALE) ** 2)
        assert np.isclose(weights[members].sum(), expected, rtol=1e-6)
        ratio = weights[members] * distance[members]  # within a view: still 1/d
        assert np.allclose(ratio, ratio[0])
    assert weights[group == 1].sum() > 10 * weights[group == 0].sum()
    per_triangle = coherence_weights("distance", distance, guessed, np.zeros(105))
    assert per_triangle[group == 1].sum() < 2 * per_triangle[group == 0].sum()  # what the clusters correct
    unassigned = np.r_[group, -1]
    kept = illumination_cluster_weights(np.r_[weights, 0.25], np.r_[distance, 1.0], np.r_[guessed, 0.0], unassigned)
    assert kept[-1] == 0.25


def test_renders_show_each_estimate_drawn_to_its_cluster_as_far_as_its_light_was_guessed():
    albedo = np.array([[0.6, 0.1, 0.1], [0.2, 0.1, 0.1], [0.4, 0.4, 0.4], [np.nan, np.nan, np.nan], [0.9, 0.9, 0.9]])
    clusters = {"wall": np.array([0, 1, 3]), "pattern": np.array([2, 4])}
    coherent = {"wall": np.array([0.5, 0.1, 0.1]), "pattern": np.array([0.6, 0.6, 0.6])}
    shown = rendered_albedo(albedo, clusters, coherent, {"wall": np.array([1.0, 0.25, 0.5])})
    assert np.allclose(shown[0], albedo[0])  # measured light: its own estimate
    assert np.allclose(shown[1], 0.25 * albedo[1] + 0.75 * coherent["wall"])
    assert np.isnan(shown[3]).all()  # unestimated stays unestimated (the renderer's grey)
    assert np.allclose(shown[[2, 4]], albedo[[2, 4]])  # patterned: its triangles differ by design


def test_starting_from_grey_converges_to_the_same_estimates(processed_room, tmp_path):
    """The paper's synthetic test: start every estimated triangle at 0.5 grey; the rendered
    iterations must converge (within 4 iterations here; the paper reports < 3) to the estimates the
    eq. 2 start reaches (within render noise) -- the remaining error is the capture's, not the
    initialisation's."""
    import shutil

    from usdrelight.pipeline import process

    copy = tmp_path / "room"
    shutil.copytree(processed_room, copy)
    reference = _result(processed_room)
    result = process(copy / "stage.usda", stages=["materials"],
                     parameters={"materials.initial_albedo": 0.5, "materials.iterations": 4, "materials.preview": False})
    figures = result.outcomes[0].report.figures
    truth = scoring.load_truth(processed_room)
    for name, entry in figures.items():
        if not isinstance(entry, dict) or "history" not in entry:
            continue  # not a cluster: fit_residual, iteration_stop, unusable_views
        history = np.asarray(entry["history"])
        assert np.allclose(history[0], 0.5)
        material = reference.GetDefaultPrim().GetChild("RelightMaterials").GetChild(name)
        expected = np.asarray(material.GetAttribute(tokens.ESTIMATE_HISTORY).Get()[-1])
        print(f"{name}: from grey {np.round(history[-1], 4).tolist()} after {len(history) - 1} iterations; "
              f"from eq. 2 {np.round(expected, 4).tolist()}")
        assert len(history) - 1 <= 4
        # Both starts reach the same per-triangle albedos (each triangle's fixed point does not
        # depend on the start) and the same coherence weights (the irradiance, hence the
        # extrapolated-sky share, is gathered alike): measured < 0.001 apart. (When a constant start
        # gathered with 64 samples instead of 2048, the box came out 0.014 apart.)
        assert np.abs(history[-1] - expected).max() < 0.003
        # the target of 0.015: the eq. 2 start of this fixture measured 0.010 (red) /
        # 0.008 (blue) / 0.006 (box), and the grey start lands within 0.003 of it (above)
        assert np.abs(history[-1] - truth["materials"][name]["albedo"]).max() < 0.015, name


# ------------------------------------------------------------------------------------------------
# bad input (section 7)
# ------------------------------------------------------------------------------------------------

def _cluster_pixels(sample_dir, view: str, mesh: str) -> np.ndarray:
    """(H, W) bool: the pixels of ``view`` that see ``mesh`` (the sample's ray-traced truth)."""
    from usdrelight.io.exr import read_exr

    truth = scoring.load_truth(sample_dir)
    entry = next(m for m in truth["meshes"] if m["name"] == mesh)
    triangle = read_exr(sample_dir / "truth" / f"{view}_view_triangle.exr").channels["triangle"]
    return (triangle >= entry["triangle_offset"]) & (triangle < entry["triangle_offset"] + entry["triangle_count"])


def _as_8bit_png(sample_dir, view: str, saturate: np.ndarray) -> None:
    """Replace the view's EXR with an 8-bit sRGB PNG (exposure compensated), ``saturate`` pixels at 255."""
    from usdrelight.io import color, ldr
    from usdrelight.io.image_reader import read_image

    radiance = read_image(sample_dir / "images" / f"{view}_view.exr").rgb
    scale = 0.9 / float(radiance[~saturate].max())  # nothing else reaches the clipping code value
    encoded = np.clip(color.from_working(np.ascontiguousarray(radiance * scale, dtype=np.float32), "srgb_tx"), 0, 1)
    pixels = np.rint(encoded * 255).astype(np.uint8)
    pixels[saturate] = 255
    ldr.write_png(sample_dir / "images" / f"{view}_view.png", pixels)
    layer = Sdf.Layer.FindOrOpen(os.fspath(sample_dir / "capture.usda"))
    stage = Usd.Stage.Open(layer)
    prim = stage.GetPrimAtPath(f"/Room/Capture/Views/{view}")
    prim.GetAttribute(tokens.IMAGE).Set(Sdf.AssetPath(f"./images/{view}_view.png"))
    prim.GetAttribute(tokens.EXPOSURE).Set(float(np.log2(scale)))  # radiance = pixel * 2^-exposure
    layer.Save()


def test_black_or_saturated_view_pixels_are_not_used_and_named(sample_copy, caplog):
    """The red wall is black in the morning photo and the white box is saturated in the evening
    photo (8-bit, clipped): both are named in a warning, those triangles are estimated from the
    other views or not at all, and the estimates stay close to the truth instead of being dragged
    to 0 (black) or to a clipped value."""
    import logging

    from usdrelight.io.exr import read_exr, write_exr
    from usdrelight.pipeline import process

    sample_dir = sample_copy.parent
    morning = sample_dir / "images" / "morning_view.exr"
    rgb = read_exr(morning).rgb().copy()
    rgb[_cluster_pixels(sample_dir, "morning", "WallLeft")] = 0.0
    write_exr(morning, np.ascontiguousarray(rgb))
    _as_8bit_png(sample_dir, "evening", _cluster_pixels(sample_dir, "evening", "Box"))

    with caplog.at_level(logging.WARNING, logger="usdrelight"):
        result = process(sample_copy, stages=["calibrate", "radiance", "materials"],
                         parameters={"materials.iterations": 0, "materials.preview": False})
    report = next(o.report for o in result.outcomes if o.name == "materials")
    unusable = {(entry["view"], entry["cluster"]): entry for entry in report.figures["unusable_views"]}
    print(report.figures["unusable_views"])
    black = unusable[("/Room/Capture/Views/morning", "red_wall")]
    assert black["triangles"] >= 5 and black["black_pixels"] > 300 and black["saturated_pixels"] == 0
    saturated = unusable[("/Room/Capture/Views/evening", "white_box")]
    assert saturated["triangles"] >= 3 and saturated["saturated_pixels"] > 100
    assert set(unusable) == {("/Room/Capture/Views/morning", "red_wall"), ("/Room/Capture/Views/evening", "white_box")}
    # not estimated from that view: the night and morning views see most of them well enough (a
    # refined triangle they do not see takes the estimate of the rest of its modelled triangle).
    # Measured: 28 of 30 refined red-wall triangles (16 of 17 unrefined), 14 of 15 box triangles.
    assert black["elsewhere"] >= 0.9 * black["triangles"] and saturated["elsewhere"] >= 0.9 * saturated["triangles"]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("/Room/Capture/Views/morning" in w and "'red_wall'" in w and "black" in w for w in warnings), warnings
    assert any("/Room/Capture/Views/evening" in w and "'white_box'" in w and "saturated" in w for w in warnings)

    truth = scoring.load_truth(sample_dir)
    # From the other views only, eq. 2 alone (no rendered iteration): measured 0.007 (red) and 0.043
    # (box); 0.025 and 0.069 while the back-projection left out only the sky's mixed pixels (the
    # lamp's edge then blurred onto the ceiling: backprojection.mixed_pixels). The box is then
    # estimated from the night and morning views, and the morning one is lit mostly by sky the
    # probe never saw (a third of its irradiance, extrapolated). Before unknown texels were filled
    # (backprojection.fill_unknown) they added no light to eq. 2's irradiance: 0.037 and 0.080.
    bounds = {"red_wall": 0.015, "white_box": 0.06}
    for name, bound in bounds.items():
        value = np.asarray(report.figures[name]["albedo"])
        error = np.abs(value - truth["materials"][name]["albedo"]).max()
        print(f"{name}: {np.round(value, 4).tolist()} (|error| max {error:.4f})")
        assert error < bound, name


def _add_mesh(stage_path: Path, path: str, *, cluster: str | None, role: str | None, api: bool = True) -> None:
    layer = Sdf.Layer.FindOrOpen(os.fspath(stage_path.parent / "geometry.usda"))
    stage = Usd.Stage.Open(layer)
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr([(0, 0, 0), (0.5, 0, 0), (0, 0.5, 0)])
    mesh.CreateFaceVertexCountsAttr([3])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2])
    if api:
        mesh.GetPrim().ApplyAPI(tokens.MATERIAL_API)
    if cluster is not None:
        mesh.GetPrim().CreateAttribute(tokens.MATERIAL_CLUSTER, Sdf.ValueTypeNames.Token).Set(cluster)
    if role is not None:
        mesh.GetPrim().CreateAttribute(tokens.ROLE, Sdf.ValueTypeNames.Token, variability=Sdf.VariabilityUniform).Set(role)
    layer.Save()


def _estimate_subset(stage_path: Path) -> None:
    layer = Sdf.Layer.FindOrOpen(os.fspath(stage_path.parent / "geometry.usda"))
    stage = Usd.Stage.Open(layer)
    subset = UsdGeom.Subset.CreateGeomSubset(UsdGeom.Mesh(stage.GetPrimAtPath("/Set/Geometry/Room")), "Floor",
                                             UsdGeom.Tokens.face, [0], familyName="relight")
    subset.GetPrim().ApplyAPI(tokens.MATERIAL_API)
    subset.GetPrim().CreateAttribute(tokens.ROLE, Sdf.ValueTypeNames.Token).Set(tokens.ROLE_ESTIMATE)
    layer.Save()


ROLE_CONFLICTS = {
    # (edit, prim named in the message, text)
    "unknown role token": (lambda p: _add_mesh(p, "/Set/Geometry/Patch", cluster="patch", role="estimated"),
                           "/Set/Geometry/Patch.relight:role", "unknown role 'estimated'"),
    "estimate and neutral in one cluster": (lambda p: _add_mesh(p, "/Set/Geometry/Patch", cluster="walls", role="estimate"),
                                            "/Set/Geometry/Patch", "material cluster 'walls'"),
    "subset role differs from its mesh": (_estimate_subset, "/Set/Geometry/Room/Floor", "roles and clusters are per mesh"),
    "role without the schema": (lambda p: _add_mesh(p, "/Set/Geometry/Patch", cluster=None, role="estimate", api=False),
                                "/Set/Geometry/Patch", "without RelightMaterialAPI"),
}


@pytest.mark.parametrize("case", sorted(ROLE_CONFLICTS))
def test_conflicting_or_unknown_roles_exit_2_before_anything_is_written(case, minimal_capture, capsys):
    from usdrelight import cli
    from usdrelight.errors import CaptureError
    from usdrelight.usd.capture import read_capture

    edit, where, text = ROLE_CONFLICTS[case]
    edit(minimal_capture)
    with pytest.raises(CaptureError) as raised:
        read_capture(Usd.Stage.Open(os.fspath(minimal_capture)))
    assert where in str(raised.value) and text in str(raised.value)
    out_dir = minimal_capture.parent / "out"
    assert cli.main(["process", os.fspath(minimal_capture), "-o", os.fspath(out_dir)]) == 2
    message = capsys.readouterr().err
    assert where in message and text in message and " -- " in message  # what to do follows the problem
    assert not out_dir.exists()


def test_iteration_decision():
    from usdrelight.stages.materials.render_compare import DIVERGENCE_FACTOR, iteration_decision

    # the scores of the diverging run below: 0.969 (white start), then 19.7
    assert iteration_decision(0.969, np.inf, 0.005) == "continue"
    assert iteration_decision(19.7, 0.969, 0.005) == "diverged"
    assert iteration_decision(0.969 * DIVERGENCE_FACTOR * 0.99, 0.969, 0.005) == "continue"  # noise, not divergence
    assert iteration_decision(0.004, 0.06, 0.005) == "converged"
    assert iteration_decision(float("nan"), 0.06, 0.005) == "diverged"


def test_a_diverging_iteration_stops_keeps_the_best_iterate_and_says_so(sample_copy, caplog):
    """A real unstable configuration: every surface but the lamp estimated, all started at albedo 1.
    The first render is far too bright (a white room inter-reflects), so ρ ← E ρ overshoots far
    below the truth and the next render is several times too dark on the worst cluster (the
    ceiling, lit only by the other surfaces): the error grows (max |E - 1| 0.97 -> 4.4, measured;
    19.7 before the triangles whose light a view cannot explain rendered as what it measured) and
    the refinement stops with the best iterate (here the start). Without the guard this run recovers
    in damped oscillations (0.40, 0.66, 0.57, 0.59 over iterations 3-6): the guard is conservative."""
    import logging

    from usdrelight.pipeline import process

    layer = Sdf.Layer.FindOrOpen(os.fspath(sample_copy.parent / "geometry.usda"))
    stage = Usd.Stage.Open(layer)
    for name in ("Floor", "Ceiling", "WallRight", "WallFront"):
        stage.GetPrimAtPath(f"/Room/Geometry/{name}").GetAttribute(tokens.ROLE).Set(tokens.ROLE_ESTIMATE)
    layer.Save()
    with caplog.at_level(logging.WARNING, logger="usdrelight"):
        result = process(sample_copy, stages=["calibrate", "radiance", "materials"],
                         parameters={"materials.initial_albedo": 1.0, "materials.iterations": 3, "materials.tolerance": 0.0,
                                     "materials.render_spp": 16, "materials.preview": False})
    report = next(o.report for o in result.outcomes if o.name == "materials")
    stop = report.figures["iteration_stop"]
    print(stop)
    assert stop["status"] == "diverged" and stop["iteration"] == 2 and stop["best_iterate"] == 0
    assert stop["score"] > 3 * stop["best_score"]  # well past the guard's DIVERGENCE_FACTOR (1.5)
    assert any("stopped because the error diverged at iteration 2" in line and "kept iterate 0" in line
               for line in report.lines), report.lines
    assert any("diverged" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    # the kept iterate everywhere: history cut after it, the authored material is its value
    result_stage = Usd.Stage.Open(os.fspath(result.result_path))
    for name, entry in report.figures.items():
        if not isinstance(entry, dict) or "history" not in entry:
            continue
        assert len(entry["history"]) == 1 and np.allclose(entry["albedo"], 1.0)
        material = result_stage.GetDefaultPrim().GetChild("RelightMaterials").GetChild(name)
        assert len(material.GetAttribute(tokens.ESTIMATE_HISTORY).Get()) == 1
        shader = UsdShade.Shader(material.GetChild("PreviewSurface"))
        assert np.allclose(shader.GetInput("diffuseColor").Get(), entry["albedo"])


def test_a_mesh_the_views_see_from_behind_its_winding_is_counted_as_reversed():
    """observation.back_facing_pixels: a camera at the origin looking down -z at two 1 m squares 2 m
    away, the left one wound towards the camera (normal +z), the right one reversed (normal -z).
    Every pixel of the right square sees the back of its triangles, none of the left one's; the
    pixel counts are the squares' projected areas (ray casting, exact within a pixel row)."""
    from usdrelight.optics.camera import look_at_rotation
    from usdrelight.scene.raycast import RayCaster
    from usdrelight.scene.scene_mesh import SceneMesh
    from usdrelight.stages.materials.observation import back_facing_pixels
    from usdrelight.usd.capture import CameraData, InputView

    def square(x0, reversed_winding):
        corners = np.array([[x0, -0.5, -2.0], [x0 + 1.0, -0.5, -2.0], [x0 + 1.0, 0.5, -2.0], [x0, 0.5, -2.0]])
        faces = np.array([[0, 1, 2], [0, 2, 3]])
        return corners, faces[:, ::-1] if reversed_winding else faces

    scene = SceneMesh.from_arrays([("/Set/Front", *square(-1.0, False)), ("/Set/Reversed", *square(0.0, True))])
    rotation = look_at_rotation(np.zeros(3), np.array([0.0, 0.0, -1.0]))
    width, height = 200, 100
    camera = CameraData("/Set/Camera", focal_length=18.0, horizontal_aperture=36.0, vertical_aperture=18.0,
                        camera_rotation=rotation, camera_center=np.zeros(3))
    view = InputView("/Set/View", camera, Path("unused.exr"), "lin_rec709", 0.0, (width, height))
    shown, back = back_facing_pixels(scene, RayCaster(scene), view)
    # the image spans 4 m x 2 m at 2 m (focal 18 mm, 36 x 18 mm): 50 px per metre, a square 50 x 50 px
    assert back[0] == 0 and back[1] == shown[1]
    assert abs(int(shown[0]) - 2500) <= 100 and abs(int(shown[1]) - 2500) <= 100
