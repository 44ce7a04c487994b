"""Converters from common pose-file formats to ``histscene-predictions/1``.

Frame conventions of the inputs (all are world-to-camera, i.e. already cam_from_world, OpenCV axes):

- ``ltl``: long-term localisation benchmark submissions (Aachen Day-Night, RobotCar Seasons, visuallocalization.net):
  one line ``name qw qx qy qz tx ty tz`` per image; rotation and translation map world to camera.
- ``colmap``: COLMAP ``images.txt``: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` followed by one line of
  2D points per image (skipped); the pose is cam_from_world.
- ``kapture``: kapture ``trajectories.txt``: ``timestamp, device_id, qw, qx, qy, qz, tx, ty, tz``, the pose is
  device_from_world (world-to-device); the device is taken to be the camera (no rig). Image names come from
  ``records_camera.txt`` (``timestamp, device_id, image_path``) when given, else the device id is the name.

Each name maps to ``<scene>/<prefix><stem of the name>``. The poses must already be in the scene's ENU frame.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from pathlib import Path, PurePosixPath

from histscene.errors import HistsceneError
from histscene.evaluation.thresholds import QUAT_NORM_TOL
from histscene.evaluation.writing import write_predictions
from histscene.geometry import Pose


def _floats(parts: list[str], where: str) -> list[float]:
    try:
        return [float(p) for p in parts]
    except ValueError:
        raise HistsceneError(f"{where}: expected numbers, got {' '.join(parts)!r}") from None


def _lines(path: Path, comment: str = "#") -> Iterator[tuple[int, str]]:
    for no, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if s and not s.startswith(comment):
            yield no, s


def read_ltl(path: Path, **_) -> dict[str, tuple[list[float], list[float]]]:
    """``name qw qx qy qz tx ty tz`` lines -> name -> (qvec_wxyz, tvec), cam_from_world."""
    out = {}
    for no, s in _lines(path):
        parts = s.split()
        if len(parts) != 8:
            raise HistsceneError(f"{path}:{no}: expected 'name qw qx qy qz tx ty tz' (8 fields), got {len(parts)}")
        v = _floats(parts[1:], f"{path}:{no}")
        out[parts[0]] = (v[:4], v[4:])
    return out


def read_colmap(path: Path, **_) -> dict[str, tuple[list[float], list[float]]]:
    """COLMAP images.txt -> name -> (qvec_wxyz, tvec), cam_from_world."""
    out = {}
    lines = list(path.read_text().splitlines())
    pose_line = True
    for no, line in enumerate(lines, 1):
        if line.startswith("#"):
            continue
        if not pose_line:  # the POINTS2D line that follows every image line (may be empty)
            pose_line = True
            continue
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) < 10:
            raise HistsceneError(f"{path}:{no}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
        v = _floats(parts[1:8], f"{path}:{no}")
        out[" ".join(parts[9:])] = (v[:4], v[4:])
        pose_line = False
    return out


def read_kapture(path: Path, *, records: Path | None = None, **_) -> dict[str, tuple[list[float], list[float]]]:
    """kapture trajectories.txt (+ optional records_camera.txt) -> name -> (qvec_wxyz, tvec), cam_from_world."""
    names: dict[tuple[str, str], str] = {}
    if records is not None:
        for no, s in _lines(Path(records)):
            parts = [p.strip() for p in s.split(",")]
            if len(parts) < 3:
                raise HistsceneError(f"{records}:{no}: expected 'timestamp, device_id, image_path'")
            names[(parts[0], parts[1])] = parts[2]
    out = {}
    for no, s in _lines(path):
        parts = [p.strip() for p in s.split(",")]
        if len(parts) != 9:
            raise HistsceneError(f"{path}:{no}: expected 'timestamp, device_id, qw, qx, qy, qz, tx, ty, tz'")
        v = _floats(parts[2:], f"{path}:{no}")
        key = (parts[0], parts[1])
        if records is not None and key not in names:
            raise HistsceneError(f"{path}:{no}: timestamp {parts[0]} device {parts[1]} not in {records}")
        out[names.get(key, parts[1])] = (v[:4], v[4:])
    return out


# format name -> reader (a plain registry)
READERS: dict[str, Callable[..., dict]] = {"ltl": read_ltl, "colmap": read_colmap, "kapture": read_kapture}


def name_to_query_id(name: str, scene: str, prefix: str = "") -> str:
    """``images/query/IMG_12.jpg`` -> ``<scene>/<prefix>IMG_12`` (the stem of the last path part)."""
    return f"{scene}/{prefix}{PurePosixPath(name.replace(chr(92), '/')).stem}"


def convert(
    input_path: str | os.PathLike,
    *,
    fmt: str,
    scene: str,
    method: str,
    out: str | os.PathLike,
    prefix: str = "",
    records: str | os.PathLike | None = None,
) -> dict:
    """Convert a pose file to a predictions file; return {"written", "entries"}. ValueError on bad input."""
    if fmt not in READERS:
        raise HistsceneError(f"unknown input format {fmt!r}; choose from {', '.join(READERS)}")
    src = Path(input_path)
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no such file")
    raw = READERS[fmt](src, records=Path(records) if records else None)
    poses: dict[str, Pose | None] = {}
    origin: dict[str, str] = {}
    for name, (q, t) in raw.items():
        qid = name_to_query_id(name, scene, prefix)
        if qid in poses:
            raise HistsceneError(f"{src}: names {origin[qid]!r} and {name!r} both map to {qid!r}")
        norm = math.sqrt(sum(v * v for v in q))
        if not abs(norm - 1.0) <= QUAT_NORM_TOL:
            raise HistsceneError(f"{src}: {name!r}: quaternion norm {norm:.6g} is not 1 (tolerance {QUAT_NORM_TOL})")
        poses[qid] = Pose.from_qt(q, t)
        origin[qid] = name
    if not poses:
        raise HistsceneError(f"{src}: no poses found")
    metadata = {"converted_from": {"format": fmt, "file": src.name}}
    path = write_predictions(out, method, poses, metadata=metadata)
    return {"written": str(path), "entries": len(poses)}
