"""Mitsuba as the ground-truth oracle of the synthetic samples: variant, cameras, ray casting.

Conventions verified here (and by ``tests/test_sample.py``):

* **Camera frame**: our pose is USD's (looks -Z, +Y up, +X right). Mitsuba's ``perspective``
  sensor looks +Z with +X to the *left* in its local frame, so
  ``to_world = T(camera_center) . [camera_rotation . diag(-1, 1, -1)]``.
* **Field of view**: ``fov_axis = "x"``, ``fov = degrees(2 atan(horizontal_aperture / (2 f)))``.
* **Pixels**: Mitsuba's sample position ``(x / W, y / H)`` is our pixel ``(x, y)`` (origin top-left,
  y down). ``sensor.sample_ray`` starts the ray on the near plane, on our pixel ray.
* **Shapes**: ``SurfaceInteraction3f.shape`` (and the ``shape_index`` AOV) hold Dr.Jit registry
  ids, not the scene order; :func:`shape_registry_ids` maps each shape (by its dict key) to its id.
"""

from __future__ import annotations

import numpy as np

from usdrelight.errors import EnvironmentProblem
from usdrelight.optics.camera import Intrinsics
from usdrelight.render.bridge import sensor_to_world  # one camera convention for truth and bridge

#: The variant used for truth passes: vectorised CPU, float32.
MITSUBA_VARIANT = "llvm_ad_rgb"



def mitsuba():
    """Import Mitsuba with :data:`MITSUBA_VARIANT` set; raise EnvironmentProblem if impossible."""
    try:
        import mitsuba as mi
    except ImportError as err:  # pragma: no cover - environment problem
        raise EnvironmentProblem("mitsuba is not installed: pip install 'mitsuba==3.9.0' 'drjit==1.4.0'") from err
    if mi.variant() != MITSUBA_VARIANT:
        try:
            mi.set_variant(MITSUBA_VARIANT)
        except (ImportError, AttributeError) as err:  # pragma: no cover - environment problem
            raise EnvironmentProblem(
                f"Mitsuba variant {MITSUBA_VARIANT!r} is unavailable ({err}); it needs a shared libLLVM 15 "
                "for mitsuba 3.9.0 (apt-get install libllvm15; docs/development.md)"
            ) from err
    return mi


def horizontal_fov_degrees(intrinsics: Intrinsics) -> float:
    """Full horizontal field of view in degrees (Mitsuba ``fov`` with ``fov_axis = "x"``)."""
    return float(np.degrees(2.0 * np.arctan(intrinsics.horizontal_aperture / (2.0 * intrinsics.focal_length))))


def sensor_dict(
    intrinsics: Intrinsics,
    camera_rotation: np.ndarray,
    camera_center: np.ndarray,
    *,
    sampler: dict | None = None,
) -> dict:
    """Mitsuba ``perspective`` sensor (``box`` filter) for a pinhole camera in our conventions."""
    mi = mitsuba()
    return {
        "type": "perspective",
        "fov": horizontal_fov_degrees(intrinsics),
        "fov_axis": "x",
        "near_clip": 0.001,
        "far_clip": 1000.0,
        "to_world": mi.ScalarTransform4f(sensor_to_world(camera_rotation, camera_center).tolist()),
        "sampler": sampler or {"type": "independent"},
        "film": {
            "type": "hdrfilm",
            "width": intrinsics.width,
            "height": intrinsics.height,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
    }


def sensor_rays(sensor, pixels: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Rays Mitsuba's sensor generates through pixels (our convention).

    pixels : (n, 2) float; returns origins (n, 3) (on the near plane), unit directions (n, 3)
    """
    mi = mitsuba()
    pixels = np.asarray(pixels, dtype=np.float64)
    position = mi.Point2f(
        mi.Float((pixels[:, 0] / intrinsics.width).astype(np.float32)),
        mi.Float((pixels[:, 1] / intrinsics.height).astype(np.float32)),
    )
    ray, _ = sensor.sample_ray(0.0, 0.5, position, mi.Point2f(0.5, 0.5))
    return np.array(ray.o, dtype=np.float64).T, np.array(ray.d, dtype=np.float64).T


def shape_registry_ids(scene) -> dict[str, int]:
    """{shape dict key: Dr.Jit registry id} for every shape of a loaded scene."""
    mi = mitsuba()
    import drjit as dr

    return {shape.id(): int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0]) for shape in scene.shapes()}


def registry_lookup(scene, values_by_key: dict[str, int], default: int) -> np.ndarray:
    """Table ``table[registry_id] = values_by_key[key]`` (``default`` for other ids)."""
    ids = shape_registry_ids(scene)
    table = np.full(max(ids.values()) + 2, default, dtype=np.int64)
    for key, registry_id in ids.items():
        table[registry_id] = values_by_key.get(key, default)
    return table


def cast_rays(scene, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
    """Intersect rays with a Mitsuba scene.

    origins, directions : (n, 3) float (world)
    returns dict: ``valid`` (n,) bool, ``t`` (n,), ``point`` (n, 3), ``normal`` (n, 3) geometric
    normal, ``registry_id`` (n,) int64 (0 where no hit), ``prim_index`` (n,) int64, and
    ``reflected_origin`` / ``reflected_direction`` (n, 3): the mirror reflection
    ``r = d - 2 (d . n) n`` spawned off the surface (Mitsuba's offset against self-intersection).
    """
    mi = mitsuba()
    import drjit as dr

    o = np.asarray(origins, dtype=np.float32)
    d = np.asarray(directions, dtype=np.float32)
    ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.ascontiguousarray(o[:, k])) for k in range(3)]),
                   mi.Vector3f(*[mi.Float(np.ascontiguousarray(d[:, k])) for k in range(3)]))
    si = scene.ray_intersect(ray)
    normal = si.n
    reflected = ray.d - 2.0 * dr.dot(ray.d, normal) * normal
    spawned = si.spawn_ray(reflected)
    registry_id = dr.reinterpret_array(mi.UInt32, si.shape)
    is_valid = si.is_valid()
    dr.eval(is_valid, si.t, si.p, normal, registry_id, si.prim_index, spawned)  # one kernel, not one per field
    valid = np.array(is_valid, dtype=bool)
    return {
        "valid": valid,
        "t": np.where(valid, np.array(si.t, dtype=np.float64), np.inf),
        "point": np.array(si.p, dtype=np.float64).T,
        "normal": np.array(normal, dtype=np.float64).T,
        "registry_id": np.where(valid, np.array(registry_id, dtype=np.int64), 0),
        "prim_index": np.array(si.prim_index, dtype=np.int64),
        "reflected_origin": np.array(spawned.o, dtype=np.float64).T,
        "reflected_direction": np.array(spawned.d, dtype=np.float64).T,
    }


def pixel_centres(width: int, height: int) -> np.ndarray:
    """(height * width, 2) float64 pixel centres, row-major (y outer), our convention."""
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([xs.ravel(), ys.ravel()], axis=1)
