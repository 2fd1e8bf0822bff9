"""The radiance stage's outputs as Mitsuba emitters (paper section 5.2.1).

The probe's proxy meshes as one merged black ``area`` emitter textured with the atlas (raw), a
refined mesh through its lineage; the probe's distant radiance (or a fitted sky) as an ``envmap``.
"""

from __future__ import annotations

import logging

import numpy as np
from pxr import Sdf, UsdGeom

from usdrelight.usd.radiance_outputs import distant_radiance_map, filled_atlas_radiance, probe_prim, proxy_triangles
from usdrelight.usd.triangle_ids import as_stage
from usdrelight.render.conversion import META_KEY, mitsuba, mitsuba_transform
from usdrelight.render.lights import Y_POLE_TO_Z_UP
from usdrelight.render.meshes import make_mesh
from usdrelight.render.shading import diffuse_bsdf

logger = logging.getLogger(__name__)


def radiance_emitters(stage, probe_path, *, triangles=None, two_sided: bool = False,
                      sampling_weight: float = 1.0) -> dict:
    """The probe's back-projected radiance as black textured area emitters (paper §5.2.1).

    triangles : optional (n,) global triangle ids to keep (e.g. the neutral ones); default all
    two_sided : add a back-facing copy of the emitter mesh. Off by default although the proxies are
        authored ``doubleSided`` (for display): in Mitsuba the coincident reversed copy, with its black
        BSDF, occludes the front one about half of the time. Use it only for
        open surfaces seen from both sides, where the wrong side is never seen.
    returns {shape key: mi.Mesh} (one merged mesh, two for two-sided proxies) and, under
    :data:`META_KEY`, {"shapes": {key: (t,) global ids}}
    """
    stage = as_stage(stage)
    probe_path = str(probe_path)
    prim = probe_prim(stage, probe_path)
    ids, corners, st = proxy_triangles(stage, probe_path, triangles)
    points = corners.reshape(-1, 3)
    faces = np.arange(len(points)).reshape(-1, 3)
    atlas = mitsuba().Bitmap(filled_atlas_radiance(prim))
    emitter = {"type": "area", "radiance": {"type": "bitmap", "bitmap": atlas, "raw": True,
                                            "wrap_mode": "clamp"}, "sampling_weight": float(sampling_weight)}
    black = diffuse_bsdf((0.0, 0.0, 0.0))
    name = f"radiance_{Sdf.Path(probe_path).name}"
    result = {name: make_mesh(name, points, faces, uv=st, bsdf=black, emitter=emitter)}
    shapes = {name: ids}
    if two_sided:
        back = f"{name}_back"
        result[back] = make_mesh(back, points, faces[:, [0, 2, 1]], uv=st[:, [0, 2, 1]], bsdf=black, emitter=emitter)
        shapes[back] = ids
    for key, shape in result.items():
        shape.set_id(key)
    result[META_KEY] = {"shapes": shapes}
    return result


def distant_environment(stage, probe_path, *, sampling_weight: float = 1.0, fill_unseen: bool = False,
                        radiance: np.ndarray | None = None) -> dict:
    """The probe's lat-long radiance where its position map says ``distant`` (else 0) as an envmap dict.

    fill_unseen : extrapolate the distant radiance into the directions the sphere did not see as
        distant (geometry_field.filled_distant_map): a surface sees the sky through a window in
        other directions than the sphere does (parallax); scene geometry still occludes them.
    radiance : (H, W, 3) a lat-long map (stage axes, the probe's convention) to use as it is, e.g.
        sky_fit.fit_unseen_sky's (``fill_unseen`` is then ignored)
    """
    stage = as_stage(stage)
    if radiance is None:
        rgb = distant_radiance_map(stage, probe_path, fill_unseen=fill_unseen)
    else:
        probe_prim(stage, str(probe_path))
        rgb = np.asarray(radiance, dtype=np.float32)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[1] != 2 * rgb.shape[0] or \
                not np.all(np.isfinite(rgb)) or np.any(rgb < 0):
            raise ValueError(f"{probe_path}: the environment must be a finite, non-negative (H, 2H, 3) lat-long "
                             f"map, got shape {rgb.shape}")
    to_world = Y_POLE_TO_Z_UP if str(UsdGeom.GetStageUpAxis(stage)) == "Z" else np.eye(4)
    return {"type": "envmap", "bitmap": mitsuba().Bitmap(np.ascontiguousarray(rgb)), "to_world": mitsuba_transform(to_world),
            "sampling_weight": float(sampling_weight)}
