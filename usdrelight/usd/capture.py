"""The capture contract: read and check the user's stage (probes, input views, meshes).

A user's stage is a root layer whose sublayers hold the scene geometry (UsdGeomMesh prims) and the
capture prims: ``RelightLightProbe`` prims (one mirror-sphere photograph each, with its
``relight:camera`` intrinsics and correspondences) and UsdGeomCameras with ``RelightCaptureAPI``
(the input views). See docs/data-model.md, "The capture contract".

Everything is read in the stage's own units and axes (``metersPerUnit``, ``upAxis``): the optics
are unit-free, so a scene in centimetres or Z-up gives the same results up to that change of units.

:func:`find_problems` lists every problem (for ``usdrelight validate``); :func:`read_capture`
raises the first error as an :class:`~usdrelight.errors.InputError` (for ``usdrelight process``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom

from usdrelight.errors import CaptureError, ImageError, InputError
from usdrelight.optics.camera import Intrinsics
from usdrelight.usd import tokens

#: Relative tolerance between horizontalAperture / verticalAperture and the image aspect ratio.
APERTURE_ASPECT_TOLERANCE = 0.01
#: The paper's minimum number of correspondences for the linear registration (section 4.2).
MIN_CORRESPONDENCES = 6


@dataclass(frozen=True)
class Problem:
    """One violation of the capture contract."""

    where: str  # prim path, attribute or file
    message: str  # what is wrong
    fix: str  # what to do
    severity: str = "error"  # "error" or "warning"
    kind: str = "capture"  # "capture" or "image"

    def as_error(self) -> InputError:
        cls = ImageError if self.kind == "image" else CaptureError
        return cls(self.message, where=self.where, fix=self.fix)

    def __str__(self) -> str:
        return f"{self.severity}: {self.where}: {self.message} -- {self.fix}"


@dataclass
class CameraData:
    """A UsdGeomCamera as arrays. ``camera_rotation``/``camera_center``: see optics/camera.py."""

    path: str
    focal_length: float
    horizontal_aperture: float
    vertical_aperture: float | None
    camera_rotation: np.ndarray | None = None  # (3, 3) world-from-camera; None if no pose authored
    camera_center: np.ndarray | None = None  # (3,) world

    def intrinsics(self, width: int, height: int) -> Intrinsics:
        vertical = self.vertical_aperture
        if vertical is None:
            vertical = self.horizontal_aperture * height / width
        return Intrinsics(self.focal_length, self.horizontal_aperture, vertical, int(width), int(height))


@dataclass
class InputView:
    path: str
    camera: CameraData
    image: Path
    color_space: str
    exposure: float
    image_size: tuple[int, int]  # (width, height)


@dataclass
class ProbeData:
    path: str
    image: Path
    color_space: str
    image_size: tuple[int, int]  # (width, height)
    sphere_radius: float  # scene units
    camera: CameraData
    scene_points: np.ndarray  # (n, 3) float64 world
    image_points: np.ndarray  # (n, 2) float64 pixels
    usage: str
    reflectance: np.ndarray  # (3,)
    input_view: str | None
    sphere_center_pixel: np.ndarray | None  # (2,) or None (to detect)
    sphere_radius_pixels: float | None
    #: relight:reflectance has an authored value (else ``reflectance`` is the schema's fallback, 1)
    reflectance_authored: bool = True

    @property
    def intrinsics(self) -> Intrinsics:
        return self.camera.intrinsics(*self.image_size)


@dataclass
class MeshData:
    path: str
    points_world: np.ndarray  # (v, 3) float64
    triangles: np.ndarray  # (t, 3) int64, indices into points_world
    triangle_faces: np.ndarray  # (t,) int64: the authored face each triangle comes from
    material_cluster: str | None
    role: str


@dataclass
class Capture:
    stage: Usd.Stage
    meters_per_unit: float
    up_axis: str
    probes: list[ProbeData] = field(default_factory=list)
    views: list[InputView] = field(default_factory=list)
    meshes: list[MeshData] = field(default_factory=list)

    def probe(self, path: str) -> ProbeData:
        for probe in self.probes:
            if probe.path == path:
                return probe
        raise KeyError(path)


# ------------------------------------------------------------------------------------------------
# small readers
# ------------------------------------------------------------------------------------------------

def world_pose(prim: Usd.Prim) -> tuple[np.ndarray, np.ndarray]:
    """(rotation (3,3) world-from-local with unit columns, origin (3,)) of an Xformable prim.

    Scale is divided out of the rotation: cameras and probes are rigid.
    """
    matrix = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64)
    rotation = matrix[:3, :3].T.copy()  # USD row vectors -> column convention
    rotation /= np.linalg.norm(rotation, axis=0, keepdims=True)
    return rotation, matrix[3, :3].copy()


def _authored(prim: Usd.Prim, name: str):
    attribute = prim.GetAttribute(name)
    if not attribute or not attribute.HasAuthoredValue():
        return None
    return attribute.Get()


def _asset_path(prim: Usd.Prim, name: str) -> tuple[Path | None, str | None]:
    """(resolved path or None, authored string or None)."""
    value = _authored(prim, name)
    if value is None or not value.path:
        return None, None
    return (Path(value.resolvedPath) if value.resolvedPath else None), value.path


def _triangulate(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons: (t, 3) vertex indices and (t,) source face ids (vectorized)."""
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    triangles_per_face = np.maximum(counts - 2, 0)
    face_of_triangle = np.repeat(np.arange(counts.size), triangles_per_face)
    # k-th triangle of a face: (v0, v_{k+1}, v_{k+2})
    first_triangle = np.concatenate([[0], np.cumsum(triangles_per_face)[:-1]])
    k = np.arange(face_of_triangle.size) - first_triangle[face_of_triangle]
    base = starts[face_of_triangle]
    triangles = np.stack([indices[base], indices[base + k + 1], indices[base + k + 2]], axis=1)
    return triangles, face_of_triangle


def triangle_corner_indices(mesh: UsdGeom.Mesh) -> np.ndarray:
    """(t, 3) int64 face-vertex (corner) index of each fan triangle's vertices, in the order of the
    triangles :func:`read_capture` reads (left-handed meshes re-wound right-handed): where a
    triangle's faceVarying data lives."""
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
    corners, _ = _triangulate(counts, np.arange(int(counts.sum()), dtype=np.int64))
    if mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
        corners = corners[:, [0, 2, 1]]
    return corners


# ------------------------------------------------------------------------------------------------
# checks
# ------------------------------------------------------------------------------------------------

def _check_camera(prim: Usd.Prim, role: str, problems: list[Problem], need_pose: bool) -> CameraData | None:
    where = str(prim.GetPath())
    if not prim.IsA(UsdGeom.Camera):
        problems.append(Problem(where, f"{role} is a {prim.GetTypeName() or 'typeless prim'}, not a UsdGeomCamera",
                                "point the relationship at a Camera prim"))
        return None
    focal = _authored(prim, "focalLength")
    horizontal = _authored(prim, "horizontalAperture")
    vertical = _authored(prim, "verticalAperture")
    missing = [n for n, v in (("focalLength", focal), ("horizontalAperture", horizontal)) if v is None]
    if missing:
        problems.append(Problem(where, f"{role} has no authored {' or '.join(missing)} (intrinsics unknown)",
                                "author focalLength and horizontalAperture/verticalAperture (same unit, e.g. mm)"))
        return None
    for name, value in (("focalLength", focal), ("horizontalAperture", horizontal), ("verticalAperture", vertical)):
        if value is not None and not value > 0:
            problems.append(Problem(f"{where}.{name}", f"{name} = {value} must be > 0", "author a positive value"))
            return None
    camera = CameraData(where, float(focal), float(horizontal), None if vertical is None else float(vertical))
    if need_pose:
        camera.camera_rotation, camera.camera_center = world_pose(prim)
    return camera


def _check_image(prim: Usd.Prim, attribute: str, problems: list[Problem]) -> tuple[Path | None, str, tuple[int, int] | None]:
    from usdrelight.io import color, image_reader as io

    where = f"{prim.GetPath()}.{attribute}"
    resolved, authored = _asset_path(prim, attribute)
    space = _authored(prim, tokens.COLOR_SPACE) or tokens.COLOR_SPACE_AUTO
    if authored is None:
        problems.append(Problem(where, "no image authored", "author the photograph's file path", kind="image"))
        return None, space, None
    if resolved is None or not resolved.is_file():
        problems.append(Problem(where, f"image file '{authored}' not found (resolved relative to its layer)",
                                "fix the path or copy the file there", kind="image"))
        return None, space, None
    if space != tokens.COLOR_SPACE_AUTO:
        try:
            color.canonical_color_space(space)
        except ImageError as error:
            problems.append(Problem(f"{prim.GetPath()}.{tokens.COLOR_SPACE}", str(error), "use one of the listed names",
                                    kind="image"))
    try:
        io.check_readable(resolved)
        size = io.image_size(resolved)
    except ImageError as error:
        problems.append(Problem(where, str(error), "re-export the image as RGB/RGBA EXR, PNG, JPEG or TIFF", kind="image"))
        return None, space, None
    return resolved, space, size


def _check_aspect(camera: CameraData, size: tuple[int, int], problems: list[Problem]) -> None:
    if camera.vertical_aperture is None:
        return
    width, height = size
    expected = camera.horizontal_aperture * height / width
    if abs(camera.vertical_aperture - expected) > APERTURE_ASPECT_TOLERANCE * expected:
        problems.append(Problem(
            f"{camera.path}.verticalAperture",
            f"horizontalAperture / verticalAperture = {camera.horizontal_aperture / camera.vertical_aperture:.4f} "
            f"does not match the image aspect {width}x{height} = {width / height:.4f} (non-square pixels?)",
            f"set verticalAperture = {expected:.6g} or leave it unauthored"))


def _read_view(prim: Usd.Prim, problems: list[Problem]) -> InputView | None:
    camera = _check_camera(prim, "input view", problems, need_pose=True)
    image, space, size = _check_image(prim, tokens.IMAGE, problems)
    if camera is None or image is None:
        return None
    _check_aspect(camera, size, problems)
    exposure = prim.GetAttribute(tokens.EXPOSURE).Get() if prim.GetAttribute(tokens.EXPOSURE) else 0.0
    return InputView(str(prim.GetPath()), camera, image, space, float(exposure or 0.0), size)


def _single_target(prim: Usd.Prim, name: str) -> Usd.Prim | None:
    relationship = prim.GetRelationship(name)
    targets = relationship.GetForwardedTargets() if relationship else []
    if not targets:
        return None
    return prim.GetStage().GetPrimAtPath(targets[0])


def _read_probe(prim: Usd.Prim, problems: list[Problem]) -> ProbeData | None:
    where = str(prim.GetPath())
    count_before = len(problems)
    radius = _authored(prim, tokens.SPHERE_RADIUS)
    if radius is None:
        problems.append(Problem(f"{where}.{tokens.SPHERE_RADIUS}", "sphere radius not authored",
                                "author the mirror sphere's radius in scene units"))
    elif not radius > 0:
        problems.append(Problem(f"{where}.{tokens.SPHERE_RADIUS}", f"sphere radius {radius} must be > 0",
                                "author the measured radius in scene units"))
    camera_prim = _single_target(prim, tokens.CAMERA_REL)
    camera = None
    if camera_prim is None or not camera_prim.IsValid():
        problems.append(Problem(f"{where}.{tokens.CAMERA_REL}", "no camera (or a missing target)",
                                "target a UsdGeomCamera holding the probe photo's intrinsics"))
    else:
        camera = _check_camera(camera_prim, "probe camera", problems, need_pose=False)
    image, space, size = _check_image(prim, tokens.IMAGE, problems)
    if camera is not None and size is not None:
        _check_aspect(camera, size, problems)

    scene_points = np.asarray(_authored(prim, tokens.SCENE_POINTS) or [], dtype=np.float64).reshape(-1, 3)
    image_points = np.asarray(_authored(prim, tokens.IMAGE_POINTS) or [], dtype=np.float64).reshape(-1, 2)
    if len(scene_points) != len(image_points):
        problems.append(Problem(f"{where}.{tokens.SCENE_POINTS}",
                                f"{len(scene_points)} scene points but {len(image_points)} image points",
                                "author one image point per scene point, in the same order"))
    elif len(scene_points) < MIN_CORRESPONDENCES:
        problems.append(Problem(f"{where}.{tokens.SCENE_POINTS}",
                                f"{len(scene_points)} correspondences; calibration needs at least {MIN_CORRESPONDENCES}",
                                "pick more scene-point / probe-pixel pairs (15-20 spread around the sphere work well)"))
    if not (np.all(np.isfinite(scene_points)) and np.all(np.isfinite(image_points))):
        problems.append(Problem(f"{where}.{tokens.SCENE_POINTS}", "correspondences contain NaN or Inf",
                                "remove the non-finite entries"))

    usage_attribute = prim.GetAttribute(tokens.USAGE)
    usage = usage_attribute.Get() if usage_attribute else tokens.USAGE_ESTIMATE
    if usage not in (tokens.USAGE_ESTIMATE, tokens.USAGE_RELIGHT):
        problems.append(Problem(f"{where}.{tokens.USAGE}", f"unknown usage '{usage}'",
                                f"use '{tokens.USAGE_ESTIMATE}' or '{tokens.USAGE_RELIGHT}'"))
    reflectance_attribute = prim.GetAttribute(tokens.REFLECTANCE)
    # not authored: the schema's fallback (1, 1, 1) is no measurement; the radiance stage estimates it
    reflectance_authored = bool(reflectance_attribute and reflectance_attribute.HasAuthoredValue())
    reflectance = np.asarray(reflectance_attribute.Get() if reflectance_attribute else (1, 1, 1), dtype=np.float64)
    if not np.all(reflectance > 0):
        problems.append(Problem(f"{where}.{tokens.REFLECTANCE}", f"reflectance {tuple(reflectance)} must be > 0",
                                "author the sphere's reflectance per channel (chrome: ~0.6-0.9)"))

    view_prim = _single_target(prim, tokens.INPUT_VIEW_REL)
    input_view = None
    if view_prim is not None:
        if not view_prim.IsValid() or not view_prim.HasAPI(tokens.CAPTURE_API):
            problems.append(Problem(f"{where}.{tokens.INPUT_VIEW_REL}",
                                    f"target {view_prim.GetPath()} is not a camera with {tokens.CAPTURE_API}",
                                    f"apply {tokens.CAPTURE_API} to the input-view camera or fix the target"))
        else:
            input_view = str(view_prim.GetPath())
    elif usage == tokens.USAGE_ESTIMATE:
        problems.append(Problem(f"{where}.{tokens.INPUT_VIEW_REL}", "an 'estimate' probe has no input view",
                                "target the input-view camera shot under the same light", severity="warning"))

    center_pixel = _authored(prim, tokens.SPHERE_CENTER_PIXEL)
    radius_pixels = _authored(prim, tokens.SPHERE_RADIUS_PIXELS)
    if radius_pixels is not None and not radius_pixels > 0:
        problems.append(Problem(f"{where}.{tokens.SPHERE_RADIUS_PIXELS}", f"{radius_pixels} must be > 0",
                                "author the outline radius in pixels, or remove it to detect the sphere"))
    if any(p.severity == "error" for p in problems[count_before:]):
        return None
    return ProbeData(
        path=where, image=image, color_space=space, image_size=size, sphere_radius=float(radius), camera=camera,
        scene_points=scene_points, image_points=image_points, usage=usage, reflectance=reflectance,
        input_view=input_view,
        sphere_center_pixel=None if center_pixel is None else np.asarray(center_pixel, dtype=np.float64),
        sphere_radius_pixels=None if radius_pixels is None else float(radius_pixels),
        reflectance_authored=reflectance_authored,
    )


def _read_mesh(prim: Usd.Prim, problems: list[Problem]) -> MeshData | None:
    where = str(prim.GetPath())
    mesh = UsdGeom.Mesh(prim)
    points = mesh.GetPointsAttr().Get()
    counts = mesh.GetFaceVertexCountsAttr().Get()
    indices = mesh.GetFaceVertexIndicesAttr().Get()
    if not points or not counts or not indices:
        problems.append(Problem(where, "mesh has no points or no faces",
                                "author points, faceVertexCounts and faceVertexIndices, or deactivate the prim"))
        return None
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64)
    if counts.sum() != indices.size or indices.min() < 0 or indices.max() >= len(points) or np.any(counts < 3):
        problems.append(Problem(where, "faceVertexCounts / faceVertexIndices are inconsistent with the points",
                                "re-export the mesh (every face needs >= 3 valid point indices)"))
        return None
    triangles, faces = _triangulate(counts, indices)
    if mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
        triangles = triangles[:, [0, 2, 1]]
    matrix = np.array(mesh.ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64)
    points_world = points @ matrix[:3, :3] + matrix[3, :3]
    _check_degenerate(where, points_world, triangles, problems)
    cluster = _authored(prim, tokens.MATERIAL_CLUSTER) if prim.HasAPI(tokens.MATERIAL_API) else None
    role_attribute = prim.GetAttribute(tokens.ROLE)
    role = role_attribute.Get() if prim.HasAPI(tokens.MATERIAL_API) and role_attribute else tokens.ROLE_NEUTRAL
    instance = instance_root(prim)
    if instance is not None and role == tokens.ROLE_ESTIMATE:
        problems.append(Problem(where, f"mesh has {tokens.ROLE} '{tokens.ROLE_ESTIMATE}' but lies inside the "
                                       f"instance {instance.GetPath()}: its estimated material and per-face primvars "
                                       "cannot be authored on an instance proxy (every instance shares them)",
                                f"set instanceable = false on {instance.GetPath()}, or give the mesh "
                                f"{tokens.ROLE} '{tokens.ROLE_NEUTRAL}'"))
        return None
    return MeshData(where, points_world, triangles, faces, cluster, role)


#: A triangle whose area is below this fraction of its mesh's squared bounding-box diagonal has no
#: area to speak of (double precision resolves ~1e-16; modelling and scan tools leave slivers at
#: ~1e-12 and below): it cannot be seen, lit or estimated.
DEGENERATE_RELATIVE_AREA = 1e-12


def _check_degenerate(where: str, points: np.ndarray, triangles: np.ndarray, problems: list[Problem]) -> None:
    """A warning for a mesh with zero-area triangles (or no area at all): they are kept, and take no
    part in what is seen or estimated."""
    corners = points[triangles]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    degenerate = ~(areas > DEGENERATE_RELATIVE_AREA * diagonal**2) | (diagonal == 0.0)
    if degenerate.all():
        problems.append(Problem(where, f"the mesh has no area (all {len(triangles)} triangles degenerate"
                                       f"{': its points all coincide' if diagonal == 0.0 else ''})",
                                "fix or remove the mesh: nothing can be seen or estimated on it", severity="warning"))
    elif degenerate.any():
        problems.append(Problem(where, f"{int(degenerate.sum())} of {len(triangles)} triangles have zero area "
                                       f"(first: triangle {int(np.flatnonzero(degenerate)[0])})",
                                "clean the mesh (merge or remove degenerate faces); they are ignored",
                                severity="warning"))


def is_virtual(prim: Usd.Prim) -> bool:
    """``relight:role = "virtual"``: an object added for relighting, absent from the photographs."""
    role = prim.GetAttribute(tokens.ROLE)
    return bool(prim.HasAPI(tokens.MATERIAL_API) and role and role.Get() == tokens.ROLE_VIRTUAL)


#: The values of ``relight:role`` (the schema's allowedTokens).
ROLES = (tokens.ROLE_ESTIMATE, tokens.ROLE_NEUTRAL, tokens.ROLE_VIRTUAL)


def _material_opinion(prim: Usd.Prim) -> tuple[str | None, str | None, bool]:
    """(authored materialCluster or None, role or None, RelightMaterialAPI applied) of a Mesh or
    GeomSubset; the role is the schema's fallback ('neutral') when the API is applied unauthored."""
    applied = prim.HasAPI(tokens.MATERIAL_API)
    cluster = _authored(prim, tokens.MATERIAL_CLUSTER)
    role = _authored(prim, tokens.ROLE)
    if applied and role is None:
        role = tokens.ROLE_NEUTRAL
    return cluster, role, applied


def _check_roles(root: Usd.Prim, meshes: list[MeshData], problems: list[Problem]) -> None:
    """Roles and material clusters (paper section 5.1) that cannot be honoured are errors, found
    before any stage runs: an unknown role token (e.g. a typo, which would silently make a surface
    neutral), a role or cluster authored without RelightMaterialAPI (ignored by USD readers of the
    schema), a GeomSubset whose role or cluster differs from its mesh's (roles are per mesh), and a
    material cluster with both 'estimate' and 'neutral' meshes (one material, two contradicting
    instructions: estimate it, or treat it as known emitted radiance)."""
    for prim in scene_prims(root):
        is_subset = prim.IsA(UsdGeom.Subset)
        if not (prim.IsA(UsdGeom.Mesh) or is_subset) or prim.HasAPI(tokens.RADIANCE_PROXY_API) or \
                prim.HasAPI(tokens.LIGHTING_ROLE_API):
            continue
        where = str(prim.GetPath())
        cluster, role, applied = _material_opinion(prim)
        if not applied and (cluster is not None or role is not None):
            problems.append(Problem(where, f"{tokens.ROLE} / {tokens.MATERIAL_CLUSTER} authored without "
                                           f"{tokens.MATERIAL_API}: the opinion is ignored (the surface is neutral)",
                                    f'apply the schema (prepend apiSchemas = ["{tokens.MATERIAL_API}"]) or remove the '
                                    "attributes"))
            continue
        if role is not None and role not in ROLES:
            problems.append(Problem(f"{where}.{tokens.ROLE}", f"unknown role '{role}'",
                                    "use one of " + ", ".join(f"'{r}'" for r in ROLES)))
            continue
        if is_subset and applied:
            mesh_prim = prim.GetParent()
            mesh_cluster, mesh_role, _ = _material_opinion(mesh_prim)
            mesh_role = mesh_role or tokens.ROLE_NEUTRAL
            if role != mesh_role or (cluster is not None and cluster != mesh_cluster):
                problems.append(Problem(
                    where, f"GeomSubset has role '{role}' / cluster '{cluster}' but its mesh {mesh_prim.GetPath()} "
                           f"has role '{mesh_role}' / cluster '{mesh_cluster}': roles and clusters are per mesh",
                    "split the faces into their own Mesh with that role and cluster, or remove the subset's "
                    f"{tokens.ROLE} / {tokens.MATERIAL_CLUSTER}"))
    roles_of: dict[str, dict[str, str]] = {}
    for mesh in meshes:
        if mesh.material_cluster is not None and mesh.role in (tokens.ROLE_ESTIMATE, tokens.ROLE_NEUTRAL):
            roles_of.setdefault(mesh.material_cluster, {}).setdefault(mesh.role, mesh.path)
    for cluster, paths in roles_of.items():
        if len(paths) > 1:
            problems.append(Problem(
                paths[tokens.ROLE_ESTIMATE],
                f"material cluster '{cluster}' has role 'estimate' here but 'neutral' on "
                f"{paths[tokens.ROLE_NEUTRAL]}: one material cannot be both estimated and known radiance",
                f"give both meshes the same {tokens.ROLE}, or put the neutral one in another "
                f"{tokens.MATERIAL_CLUSTER}"))


def scene_prims(root: Usd.Prim):
    """Every prim under ``root`` in stage order, the prims inside instances included (as instance
    proxies): an instanced prop is geometry the photographs show like any other."""
    return Usd.PrimRange(root, Usd.TraverseInstanceProxies())


def instance_root(prim: Usd.Prim) -> Usd.Prim | None:
    """The instance (the instanceable prim) that ``prim`` is an instance proxy inside, or None."""
    if not prim.IsInstanceProxy():
        return None
    ancestor = prim.GetParent()
    while ancestor and not ancestor.IsInstance():
        ancestor = ancestor.GetParent()
    return ancestor if ancestor and ancestor.IsInstance() else None


def _check_time_samples(prim: Usd.Prim, checked: set, problems: list[Problem]) -> None:
    """A capture is a still, read at the default time: an attribute of ``prim`` or of an ancestor
    (its transform) that has time samples but no default value would read as unauthored there (a
    camera exported at the photographs' frame would stand at the origin) -- an error; one with both
    is read at its default, the samples ignored -- a warning. ``checked``: prim paths already seen."""
    while prim and not prim.IsPseudoRoot():
        path = prim.GetPath()
        if path in checked:
            return
        checked.add(path)
        for attribute in prim.GetAttributes():
            samples = attribute.GetNumTimeSamples()
            if not samples or attribute.GetName().startswith("primvars:"):  # display data, not the capture's
                continue
            where = str(attribute.GetPath())
            if attribute.Get(Usd.TimeCode.Default()) is None:
                problems.append(Problem(where, f"has {samples} time sample(s) and no default value: a capture is "
                                               "read at the default time, where it has none",
                                        "author its value at the photographs' frame as the default "
                                        "(attribute.Set(attribute.Get(frame))), e.g. when exporting the set"))
            else:
                problems.append(Problem(where, f"has {samples} time sample(s) beside its default: the default is "
                                               "read, the samples are ignored",
                                        "make the default the value at the photographs' frame, or remove the "
                                        "samples", severity="warning"))
        prim = prim.GetParent()


def _scan(stage: Usd.Stage) -> tuple[Capture, list[Problem]]:
    problems: list[Problem] = []
    capture = Capture(stage, float(UsdGeom.GetStageMetersPerUnit(stage)), str(UsdGeom.GetStageUpAxis(stage)))
    root = stage.GetPseudoRoot()
    if not stage.HasAuthoredMetadata("metersPerUnit"):
        problems.append(Problem(stage.GetRootLayer().identifier, "metersPerUnit is not authored (USD assumes 0.01)",
                                "author metersPerUnit in the root layer", severity="warning"))
    checked: set = set()
    for prim in scene_prims(root):
        if prim.HasAPI(tokens.RADIANCE_PROXY_API) or prim.HasAPI(tokens.LIGHTING_ROLE_API):
            continue  # the radiance stage's proxies and a lighting variant's emitters are not scene geometry
        if prim.IsA(UsdGeom.Mesh) or prim.GetTypeName() == tokens.LIGHT_PROBE or (
                prim.IsA(UsdGeom.Camera) and prim.HasAPI(tokens.CAPTURE_API)):
            _check_time_samples(prim, checked, problems)
        if prim.IsA(UsdGeom.Mesh) and is_virtual(prim):
            continue  # not in the photographs: only relight and render see it
        if prim.IsA(UsdGeom.Mesh):
            mesh = _read_mesh(prim, problems)
            if mesh is not None:
                capture.meshes.append(mesh)
        elif prim.GetTypeName() == tokens.LIGHT_PROBE:
            probe = _read_probe(prim, problems)
            if probe is not None:
                capture.probes.append(probe)
        if prim.IsA(UsdGeom.Camera) and prim.HasAPI(tokens.CAPTURE_API):
            view = _read_view(prim, problems)
            if view is not None:
                capture.views.append(view)
    _check_roles(root, capture.meshes, problems)
    if not capture.meshes:
        problems.append(Problem(str(stage.GetRootLayer().identifier), "the stage has no UsdGeomMesh with faces",
                                "sublayer the scene geometry into the stage"))
    if not any(p.GetTypeName() == tokens.LIGHT_PROBE for p in scene_prims(root)):
        problems.append(Problem(str(stage.GetRootLayer().identifier), f"the stage has no {tokens.LIGHT_PROBE} prim",
                                "add one probe per mirror-sphere photograph (docs/data-model.md, the capture contract)"))
    return capture, problems


def find_problems(stage: Usd.Stage) -> list[Problem]:
    """Every violation of the capture contract in a composed stage (errors and warnings)."""
    return _scan(stage)[1]


_WARNED: set[tuple[str, str]] = set()


def read_capture(stage: Usd.Stage) -> Capture:
    """Read the capture; raise the first error as InputError (warnings are logged)."""
    import logging

    capture, problems = _scan(stage)
    errors = [p for p in problems if p.severity == "error"]
    for problem in problems:
        key = (stage.GetRootLayer().identifier, str(problem))
        if problem.severity != "error" and key not in _WARNED:
            _WARNED.add(key)  # every stage reads the capture: say each warning once per stage file
            logging.getLogger(__name__).warning(str(problem))
    if errors:
        error = errors[0].as_error()
        if len(errors) > 1:
            error.args = (f"{error.args[0]} (and {len(errors) - 1} more problem(s): run 'usdrelight validate')",)
        raise error
    return capture


# ------------------------------------------------------------------------------------------------
# calibrated probes (authored by the calibrate stage)
# ------------------------------------------------------------------------------------------------

@dataclass
class CalibratedProbe:
    """A probe's pose as the calibrate stage authored it (world space, scene units)."""

    sphere_center: np.ndarray  # (3,) S
    camera_rotation: np.ndarray  # (3, 3) world-from-camera of the probe camera (= the probe's axes)
    camera_center: np.ndarray  # (3,) C
    camera_distance: float  # D = |C - S|
    sphere_center_pixel: np.ndarray | None  # (2,) outline centre, pixels
    sphere_radius_pixels: float | None


def read_calibration(stage: Usd.Stage, probe: ProbeData) -> CalibratedProbe | None:
    """The calibrated pose of ``probe`` in the composed ``stage``, or None if calibrate has not run."""
    prim = stage.GetPrimAtPath(probe.path)
    distance = _authored(prim, tokens.CAMERA_DISTANCE)
    if distance is None:
        return None
    _, sphere_center = world_pose(prim)
    camera_rotation, camera_center = world_pose(stage.GetPrimAtPath(probe.camera.path))
    center_pixel = _authored(prim, tokens.SPHERE_CENTER_PIXEL)
    radius_pixels = _authored(prim, tokens.SPHERE_RADIUS_PIXELS)
    return CalibratedProbe(
        sphere_center=sphere_center, camera_rotation=camera_rotation, camera_center=camera_center,
        camera_distance=float(distance),
        sphere_center_pixel=None if center_pixel is None else np.asarray(center_pixel, dtype=np.float64),
        sphere_radius_pixels=None if radius_pixels is None else float(radius_pixels))
