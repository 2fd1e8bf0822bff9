"""USD shading -> Mitsuba BSDFs: UsdPreviewSurface (dispatch on the shader id) and UsdUVTexture.

Only ``diffuseColor`` authored -> ``diffuse``; a specular input authored -> ``principled``
(specular = F0 / 0.08, F0 = ((ior - 1) / (ior + 1))²); ``opacity`` < 1 -> ``mask``; a constant
``emissiveColor`` (a value or a texture) -> emitted radiance. UsdUVTexture ``file`` -> ``bitmap`` (``raw`` -> raw).
Unbound meshes render ``diffuse`` :data:`DEFAULT_ALBEDO`. See :mod:`usdrelight.render.bridge`.
"""

from __future__ import annotations

import logging

import numpy as np
from pxr import UsdShade

from usdrelight.errors import UnsupportedShading
from usdrelight.render.conversion import asset_file, mitsuba, rgb

logger = logging.getLogger(__name__)

#: Albedo of meshes without a bound material.
DEFAULT_ALBEDO = (0.5, 0.5, 0.5)
#: Mitsuba's principled BSDF: F0 = 0.08 · specular.
PRINCIPLED_F0_PER_SPECULAR = 0.08


def diffuse_bsdf(albedo) -> dict:
    return {"type": "diffuse", "reflectance": rgb(albedo)}


def _input_value(shader: UsdShade.Shader, name: str):
    """(value or None, connected source shader or None, source output name)."""
    shader_input = shader.GetInput(name)
    if not shader_input:
        return None, None, None
    if shader_input.HasConnectedSource():
        source, output, _ = shader_input.GetConnectedSource()
        return None, UsdShade.Shader(source.GetPrim()), str(output)
    attribute = shader_input.GetAttr()
    return (attribute.Get() if attribute.HasAuthoredValue() else None), None, None


def _texture(shader: UsdShade.Shader, output: str, *, scalar: bool = False) -> dict:
    """A Mitsuba ``bitmap`` for a UsdUVTexture output (rgb, or one channel r/g/b/a)."""
    if shader.GetIdAttr().Get() != "UsdUVTexture":
        raise UnsupportedShading(f"cannot convert texture node {shader.GetPath()} ({shader.GetIdAttr().Get()})")
    asset = shader.GetInput("file").Get()
    path = asset_file(asset)
    space = shader.GetInput("sourceColorSpace").Get() if shader.GetInput("sourceColorSpace") else "auto"
    wrap = shader.GetInput("wrapS").Get() if shader.GetInput("wrapS") else "repeat"
    wrap_mode = {"clamp": "clamp", "mirror": "mirror", "repeat": "repeat", "black": "clamp"}.get(wrap or "repeat",
                                                                                              "repeat")
    texture = {"type": "bitmap", "wrap_mode": wrap_mode, "raw": space == "raw"}
    if scalar or output in ("r", "g", "b", "a"):
        from usdrelight.io.image_reader import read_image

        image = read_image(path, "raw" if space == "raw" else "auto")
        channel = "rgba".index(output) if output in "rgba" and output else 0
        pixels = image.rgb[..., channel] if channel < 3 else (
            image.alpha if getattr(image, "alpha", None) is not None else np.ones(image.rgb.shape[:2]))
        texture["bitmap"] = mitsuba().Bitmap(np.ascontiguousarray(pixels[..., None], dtype=np.float32))
        texture["raw"] = True
    else:
        texture["filename"] = path
    return texture


def _color_input(shader: UsdShade.Shader, name: str, default) -> dict:
    value, source, output = _input_value(shader, name)
    if source is not None:
        return _texture(shader=source, output=output)
    return rgb(default if value is None else value)


def _float_input(shader, name: str, default: float) -> float | dict:
    value, source, output = _input_value(shader, name)
    if source is not None:
        return _texture(source, output, scalar=True)
    return float(default if value is None else value)


def _preview_surface(shader: UsdShade.Shader, face_albedo: bool) -> tuple[dict, dict | None, bool]:
    """(bsdf dict, emitted radiance as a Mitsuba texture dict (``rgb`` or ``bitmap``) or None, uses
    texture coordinates)."""
    authored = {i.GetBaseName() for i in shader.GetInputs() if i.HasConnectedSource() or i.GetAttr().HasAuthoredValue()}
    diffuse = {"type": "mesh_attribute", "name": "face_albedo"} if face_albedo else _color_input(
        shader, "diffuseColor", (0.18, 0.18, 0.18))
    uses_uv = any(_input_value(shader, n)[1] is not None for n in authored)
    if authored & SPECULAR_INPUTS and not _no_specular_lobe(shader):
        ior = float(_input_value(shader, "ior")[0] or 1.5)
        f0 = ((ior - 1) / (ior + 1)) ** 2
        bsdf = {"type": "principled", "base_color": diffuse, "roughness": _float_input(shader, "roughness", 0.5),
                "metallic": _float_input(shader, "metallic", 0.0),
                "specular": min(f0 / PRINCIPLED_F0_PER_SPECULAR, 1.0)}
        if _input_value(shader, "useSpecularWorkflow")[0] and _input_value(shader, "specularColor")[1] is None:
            logger.warning("%s: specular workflow approximated by principled (specularColor ignored)",
                           shader.GetPath())
        clearcoat = _input_value(shader, "clearcoat")[0]
        if clearcoat:
            bsdf["clearcoat"] = float(clearcoat)
            bsdf["clearcoat_gloss"] = 1.0 - float(_input_value(shader, "clearcoatRoughness")[0] or 0.01)
    else:
        bsdf = {"type": "diffuse", "reflectance": diffuse}
    opacity, opacity_source, _ = _input_value(shader, "opacity")
    if opacity_source is not None or (opacity is not None and float(opacity) < 1.0):
        bsdf = {"type": "mask", "opacity": _float_input(shader, "opacity", 1.0), "bsdf": bsdf}
    emission, emission_source, _ = _input_value(shader, "emissiveColor")
    if emission_source is not None:  # emitted radiance = the texture (UsdPreviewSurface: no scale)
        emitted = _color_input(shader, "emissiveColor", (0.0, 0.0, 0.0))
    else:
        emitted = rgb(emission) if emission is not None and np.any(emission) else None
    return bsdf, emitted, uses_uv


#: UsdPreviewSurface inputs that make it more than a Lambertian surface.
SPECULAR_INPUTS = {"metallic", "roughness", "specularColor", "useSpecularWorkflow", "ior", "clearcoat"}


def _no_specular_lobe(shader: UsdShade.Shader) -> bool:
    """True for a UsdPreviewSurface whose specular lobe is zero (the materials stage's estimates:
    ``useSpecularWorkflow = 1``, ``specularColor = 0``, no metal, no clearcoat). It is exactly
    Lambertian, and must render as ``diffuse``: Mitsuba's ``principled`` with specular 0 still has
    the Disney diffuse lobe (retro-reflection at grazing angles), which is not the estimated BRDF."""
    inputs = {name: _input_value(shader, name) for name in ("useSpecularWorkflow", "specularColor", "clearcoat")}
    if any(source is not None for _, source, _ in inputs.values()):
        return False  # a textured input: not a constant zero
    workflow, specular, clearcoat = (inputs[name][0] for name in inputs)
    # the metallic workflow always has the dielectric (ior) lobe; the specular one has specularColor
    return bool(workflow) and not np.any(np.asarray(specular if specular is not None else 0.0, dtype=float)) \
        and not clearcoat


#: shader id -> converter(shader, face_albedo) -> (bsdf, emission, uses_uv)
SHADERS = {"UsdPreviewSurface": _preview_surface}


def material_bsdf(material: UsdShade.Material | None, *, double_sided: bool = False,
                  face_albedo: bool = False) -> tuple[dict, dict | None, bool]:
    """(Mitsuba bsdf dict, emitted radiance as a Mitsuba texture dict or None, uses uv) of a bound
    material (None: the default)."""
    bsdf, emission, uses_uv = (
        {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "face_albedo"}} if face_albedo
        else diffuse_bsdf(DEFAULT_ALBEDO)), None, False
    if material:
        shader = material.ComputeSurfaceSource()[0]
        shader_id = shader.GetIdAttr().Get() if shader else None
        converter = SHADERS.get(shader_id)
        if converter is None:
            logger.warning("%s: surface shader %s is not supported: default diffuse %s", material.GetPath(), shader_id,
                           DEFAULT_ALBEDO)
        else:
            try:
                bsdf, emission, uses_uv = converter(shader, face_albedo)
            except UnsupportedShading as err:
                logger.warning("%s: %s: default diffuse", material.GetPath(), err)
    if double_sided:
        bsdf = {"type": "twosided", "bsdf": bsdf}
    return bsdf, emission, uses_uv


def texture_st_name(material: UsdShade.Material | None) -> str:
    """The primvar a material's textures read their coordinates from: the ``varname`` of the
    ``UsdPrimvarReader_float2`` connected to a UsdUVTexture's ``st`` (the first found), else ``st``.
    One name per material: Mitsuba meshes carry one uv set."""
    shader = material.ComputeSurfaceSource()[0] if material else None
    for surface_input in (shader.GetInputs() if shader else []):
        _, texture, _ = _input_value(shader, surface_input.GetBaseName())
        if texture is None or texture.GetIdAttr().Get() != "UsdUVTexture" or not texture.GetInput("st"):
            continue
        _, reader, _ = _input_value(texture, "st")
        if reader is not None and str(reader.GetIdAttr().Get()).startswith("UsdPrimvarReader"):
            varname = reader.GetInput("varname").Get() if reader.GetInput("varname") else None
            if varname:
                return str(varname)
    return "st"
