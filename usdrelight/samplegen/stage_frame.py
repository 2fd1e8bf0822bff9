"""The frame a generated capture is authored in: its length unit and its up axis.

The generator builds every room in its own frame: metres, +Y up (:mod:`room_scene`). A
:class:`StageFrame` maps that frame onto the stage's (``metersPerUnit``, ``upAxis``) when the USD
layers are written, so that a capture in centimetres or Z-up shows the same room in the same
photographs (the images never change with the frame):

    p_stage = scale · rotation · p_generator + offset   (points, (3,) metres -> stage units)
    d_stage = rotation · d_generator                     (directions, unit-free)
    R_stage = rotation · R_generator                     (camera rotations, world-from-camera)

``scale`` = 1 / metersPerUnit. ``rotation`` = U · Y(yaw): a turn by ``yaw_degrees`` about the
generator's up axis (+Y), then U, the identity for Y up and, for Z up, the proper (right-handed)
rotation by +90° about +X, (x, y, z) -> (x, −z, y): generator +Y becomes stage +Z, as a
``DomeLight`` with a Y pole turns on a Z-up stage (optics/latlong.py's module docstring).
``offset`` (stage units) places the room away from the origin. Yaw and offset are how a set
scanned in a site's coordinates arrives: walls at any angle to the axes, the origin far away.
Focal lengths and apertures stay in millimetres (USD's custom; the optics use their ratio only).

truth.json stays in the generator's frame (metres, Y up) and records the frame as
``stage_frame`` (:meth:`StageFrame.to_json`) so that a scorer maps truth into stage coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Stage units by name -> metersPerUnit (USD's metre and centimetre; the generator's lengths are metres).
METERS_PER_UNIT = {"m": 1.0, "cm": 0.01}
#: Stage units by name -> stage units per metre (exact: 1 / metersPerUnit).
UNITS_PER_METRE = {"m": 1.0, "cm": 100.0}
#: Up axes by name -> the rotation (3, 3) from the generator's Y-up frame to the stage's.
UP_AXIS_ROTATIONS = {
    "Y": np.eye(3),
    "Z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),  # +90° about +X: (x, y, z) -> (x, -z, y)
}


@dataclass(frozen=True)
class StageFrame:
    """A capture's length unit (``units``: "m" or "cm") and up axis (``up_axis``: "Y" or "Z").

    The default (metres, Y up) is the generator's own frame: every mapping returns its input
    unchanged (the committed sample's layers stay byte for byte as they are).
    """

    units: str = "m"
    up_axis: str = "Y"
    yaw_degrees: float = 0.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        offset = tuple(float(v) for v in np.asarray(self.offset, dtype=np.float64).reshape(3))
        if not all(np.isfinite(offset)) or not np.isfinite(self.yaw_degrees):
            raise ValueError(f"yaw and offset must be finite, got {self.yaw_degrees!r}, {self.offset!r}")
        object.__setattr__(self, "offset", offset)
        object.__setattr__(self, "yaw_degrees", float(self.yaw_degrees))
        if self.units not in METERS_PER_UNIT:
            raise ValueError(f"stage units must be one of {sorted(METERS_PER_UNIT)}, got {self.units!r}")
        if self.up_axis not in UP_AXIS_ROTATIONS:
            raise ValueError(f"up axis must be one of {sorted(UP_AXIS_ROTATIONS)}, got {self.up_axis!r}")

    @property
    def is_default(self) -> bool:
        """Metres, Y up, no yaw, no offset: the generator's frame."""
        return self.units == "m" and self.up_axis == "Y" and self.yaw_degrees == 0.0 and not any(self.offset)

    @property
    def meters_per_unit(self) -> float:
        return METERS_PER_UNIT[self.units]

    @property
    def scale(self) -> float:
        """Stage units per metre."""
        return UNITS_PER_METRE[self.units]

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64 generator-to-stage rotation (det +1): U · Y(yaw)."""
        yaw = np.radians(self.yaw_degrees)
        about_up = np.array([[np.cos(yaw), 0.0, np.sin(yaw)], [0.0, 1.0, 0.0], [-np.sin(yaw), 0.0, np.cos(yaw)]])
        return UP_AXIS_ROTATIONS[self.up_axis] @ about_up

    def points(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) float64 stage coordinates of (..., 3) generator points (metres, Y up)."""
        if self.is_default:
            return points
        return self.local_points(points) + np.asarray(self.offset)

    def local_points(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) float64 stage coordinates of (..., 3) points local to a prim whose translation is
        authored separately (rotated and scaled, not offset)."""
        if self.is_default:
            return points
        return self.scale * (np.asarray(points, dtype=np.float64) @ self.rotation.T)

    def directions(self, directions: np.ndarray) -> np.ndarray:
        """(..., 3) float64 stage directions of (..., 3) generator directions (not rescaled)."""
        if self.is_default:
            return directions
        return np.asarray(directions, dtype=np.float64) @ self.rotation.T

    def length(self, length: float) -> float:
        """A generator length (metres) in stage units."""
        return length if self.is_default else float(length) * self.scale

    def rotate(self, rotation: np.ndarray) -> np.ndarray:
        """(3, 3) stage rotation (world-from-local) of a generator one: ``rotation_frame @ rotation``."""
        return rotation if self.is_default else self.rotation @ np.asarray(rotation, dtype=np.float64)

    def usd_matrix(self, rotation: np.ndarray, translation) -> np.ndarray:
        """(4, 4) USD row-vector local-to-world matrix in the stage of a generator rigid transform
        (``rotation`` (3, 3) world-from-local, ``translation`` (3,) metres): M[:3, :3] = (F R)^T,
        M[3, :3] = scale F t, F the frame's rotation. No scale is put in the matrix: local lengths
        (a light's size, a sphere's radius) are authored in stage units by :meth:`length`."""
        matrix = np.eye(4)
        matrix[:3, :3] = self.rotate(rotation).T
        matrix[3, :3] = self.points(np.asarray(translation, dtype=np.float64))
        return matrix

    def to_json(self) -> dict:
        """truth.json's ``stage_frame``: how a scorer maps truth (metres, Y up) into the stage."""
        return {
            "units": self.meters_per_unit, "meters_per_unit": self.meters_per_unit, "up_axis": self.up_axis,
            "scale": self.scale, "rotation": self.rotation.tolist(), "yaw_degrees": self.yaw_degrees,
            "offset": list(self.offset),
            "rule": "truth positions are metres in the generator's Y-up frame; in the stage: "
                    "p_stage = scale * rotation @ p_truth + offset, d_stage = rotation @ d_truth, camera rotation "
                    "(world-from-camera) R_stage = rotation @ R_truth; scale = 1 / metersPerUnit; "
                    "pixels, intrinsics (mm) and radiance do not change",
        }


#: The generator's own frame (metres, Y up), the default of every writer.
DEFAULT_FRAME = StageFrame()


def frame_from_truth(truth: dict) -> tuple[float, np.ndarray]:
    """(scale, (3, 3) rotation) of a truth.json's ``stage_frame`` (absent: metres, Y up: (1, I));
    the translation is :func:`offset_from_truth`."""
    entry = truth.get("stage_frame")
    if entry is None:
        return 1.0, np.eye(3)
    return float(entry["scale"]), np.asarray(entry["rotation"], dtype=np.float64)


def offset_from_truth(truth: dict) -> np.ndarray:
    """(3,) the stage_frame's offset in stage units (absent: 0)."""
    entry = truth.get("stage_frame") or {}
    return np.asarray(entry.get("offset", (0.0, 0.0, 0.0)), dtype=np.float64)
