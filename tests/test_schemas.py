"""The usdRelight codeless schemas: registration, fallbacks, generated files."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import usdrelight  # noqa: F401  (registers the schemas)
from pxr import Sdf, Usd, UsdGeom

from usdrelight.usd import tokens
from usdrelight.usd.genschema import stale_files
from usdrelight.usd.plugin import SCHEMA_DIR

REPO = Path(__file__).resolve().parents[1]


def test_import_registers_the_schemas():
    stage = Usd.Stage.CreateInMemory()
    probe = stage.DefinePrim("/Probe", tokens.LIGHT_PROBE)
    assert probe.IsA(UsdGeom.Xformable)
    definition = Usd.SchemaRegistry().FindConcretePrimDefinition(tokens.LIGHT_PROBE)
    assert definition is not None
    for name in (tokens.IMAGE, tokens.SPHERE_RADIUS, tokens.SCENE_POINTS, tokens.IMAGE_POINTS, tokens.USAGE,
                 tokens.REFLECTANCE, tokens.RADIANCE_LATLONG, tokens.CAMERA_DISTANCE, tokens.INLIERS):
        assert definition.GetPropertyDefinition(name), name
    assert probe.GetAttribute(tokens.USAGE).Get() == tokens.USAGE_ESTIMATE
    assert tuple(probe.GetAttribute(tokens.REFLECTANCE).Get()) == (1, 1, 1)
    assert probe.GetAttribute(tokens.SCENE_POINTS).GetTypeName() == Sdf.ValueTypeNames.Point3fArray
    assert probe.GetAttribute(tokens.IMAGE_POINTS).GetTypeName() == Sdf.ValueTypeNames.Float2Array


def test_api_schemas_apply_to_their_types_only():
    stage = Usd.Stage.CreateInMemory()
    camera = stage.DefinePrim("/Camera", "Camera")
    assert camera.CanApplyAPI(tokens.CAPTURE_API)
    camera.ApplyAPI(tokens.CAPTURE_API)
    assert camera.HasAPI(tokens.CAPTURE_API)
    assert camera.GetAttribute(tokens.EXPOSURE).Get() == 0.0
    mesh = stage.DefinePrim("/Mesh", "Mesh")
    assert not mesh.CanApplyAPI(tokens.CAPTURE_API)
    assert mesh.CanApplyAPI(tokens.MATERIAL_API)
    mesh.ApplyAPI(tokens.MATERIAL_API)
    assert mesh.GetAttribute(tokens.ROLE).Get() == tokens.ROLE_NEUTRAL
    allowed = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(tokens.MATERIAL_API).GetPropertyDefinition(
        tokens.ROLE).GetMetadata("allowedTokens")
    assert set(allowed) == {tokens.ROLE_ESTIMATE, tokens.ROLE_NEUTRAL, tokens.ROLE_VIRTUAL}


def test_generated_schema_files_are_not_stale():
    assert stale_files() == [], "run: python -m usdrelight.usd.genschema"


def test_plugin_path_environment_variable_works_without_our_python(tmp_path):
    """A reader outside usdrelight (e.g. usdview) registers the schemas with PXR_PLUGINPATH_NAME."""
    script = textwrap.dedent("""
        from pxr import Usd
        stage = Usd.Stage.CreateInMemory()
        prim = stage.DefinePrim('/P', 'RelightLightProbe')
        print(prim.IsA('Xformable'), prim.GetAttribute('relight:usage').Get())
    """)
    env = dict(os.environ, PXR_PLUGINPATH_NAME=os.fspath(SCHEMA_DIR.parent))
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, cwd=tmp_path,
                         check=True)
    assert out.stdout.split() == ["True", "estimate"]


def test_readers_without_the_plugin_see_xforms(tmp_path):
    stage = Usd.Stage.CreateNew(os.fspath(tmp_path / "probe.usda"))
    stage.DefinePrim("/Probe", tokens.LIGHT_PROBE)
    stage.WriteFallbackPrimTypes()
    stage.Save()
    script = textwrap.dedent(f"""
        from pxr import Usd, UsdGeom
        stage = Usd.Stage.Open({os.fspath(tmp_path / 'probe.usda')!r})
        prim = stage.GetPrimAtPath('/Probe')
        print(prim.GetTypeName(), prim.IsA(UsdGeom.Xform))
    """)
    env = {k: v for k, v in os.environ.items() if k != "PXR_PLUGINPATH_NAME"}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, cwd=tmp_path,
                         check=True)
    assert out.stdout.split() == ["RelightLightProbe", "True"]
