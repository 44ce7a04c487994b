"""Panorama structure of street-level frames: groups, duplicates, stitch-aware pairs and camera rigs.

Street View style sources cut several frames (headings) out of one panorama: they share one camera centre, so
pairs inside a panorama are pure rotations (no triangulation, but exact relative orientation) and every useful
baseline lies *between* panoramas. Plain GPS-nearest pairing then spends its budget on frames of the same
panorama (they are all at distance 0) and the model falls apart into fragments. Here:

- :func:`pano_groups` assigns each frame a group: the manifest's ``extra.pano_id`` where the source gives one,
  else the frames' identical GPS position;
- :func:`duplicate_primary` finds byte-identical frames (same ``sha256``), which such sources emit when a
  panorama is requested more than once; a duplicate is matched only with its primary (it registers with the
  same pose at the cost of one pair);
- :func:`pano_pairs` pairs all frames of one panorama with each other and with all frames of the
  ``neighbours`` nearest other panoramas (GPS, within ``max_distance_m``);
- :func:`write_pano_rigs` models each panorama as a camera rig (one centre).

Rotations and focal lengths from the pure-rotation homographies inside a panorama:
:mod:`histscene.build.pano_rotations`.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd


def _extra(row) -> dict:
    """A manifest row's ``extra`` JSON object ({} when absent or malformed)."""
    raw = getattr(row, "extra", None)
    try:
        extra = json.loads(raw) if isinstance(raw, str) and raw else {}
    except json.JSONDecodeError:
        return {}
    return extra if isinstance(extra, dict) else {}


def pano_groups(manifest: pd.DataFrame) -> dict[str, str]:
    """Image path -> panorama group key (``pano:<id>`` from ``extra.pano_id``, else ``gps:<lat>,<lon>``).

    Images with neither a pano id nor GPS get their own group (``img:<path>``).
    """
    groups: dict[str, str] = {}
    for row in manifest.itertuples():
        pano = _extra(row).get("pano_id")
        if pano:
            groups[row.path] = f"pano:{pano}"
        elif np.isfinite(row.lat) and np.isfinite(row.lon):
            groups[row.path] = f"gps:{row.lat:.7f},{row.lon:.7f}"
        else:
            groups[row.path] = f"img:{row.path}"
    return groups


def heading_ranges(manifest: pd.DataFrame) -> dict[str, tuple[float, float]]:
    """Image path -> (lo, hi) degrees clockwise from north, for frames the source gives a heading *range*
    (``extra.heading_range_deg``, e.g. a GPS CSV's ``225:270``); the range may wrap through north."""
    out = {}
    for row in manifest.itertuples():
        rng = _extra(row).get("heading_range_deg")
        if isinstance(rng, list) and len(rng) == 2:
            out[row.path] = (float(rng[0]), float(rng[1]))
    return out


def heading_of(cam_from_world_rotation: np.ndarray) -> float:
    """Heading (degrees clockwise from north, [0, 360)) of a camera's optical axis in the ENU frame."""
    axis = np.asarray(cam_from_world_rotation, float).T @ np.array([0.0, 0.0, 1.0])
    return float(np.degrees(np.arctan2(axis[0], axis[1])) % 360)


def heading_drift(model, manifest: pd.DataFrame, *, max_p90_deg: float) -> dict | None:
    """How far the model's frames face from their recorded headings (the optical axis' azimuth, ENU, degrees).

    Only frames with a recorded heading (``compass_deg``) count; the model must be in the ENU frame (the
    known-pose mapper's). ``flagged``: the 90th percentile exceeds ``max_p90_deg``, i.e. the rig rotations drifted
    (the bundle adjustment turned whole panoramas, as a weak GPS prior allows) and the model's headings are not
    the recorded ones. None when no frame has both.
    """
    recorded = dict(zip(manifest["path"], manifest["compass_deg"], strict=True)) if "compass_deg" in manifest else {}
    drift = {}
    for image in model.images.values():
        h = recorded.get(image.name)
        if h is None or not np.isfinite(h) or not image.has_pose:
            continue
        got = heading_of(image.cam_from_world().rotation.matrix())
        drift[image.name] = abs((got - float(h) + 180) % 360 - 180)
    if not drift:
        return None
    d = np.array(list(drift.values()))
    p90 = float(np.percentile(d, 90))
    worst = sorted(drift, key=drift.get, reverse=True)[:5]
    return {
        "frames": len(d),
        "median_deg": round(float(np.median(d)), 2),
        "p90_deg": round(p90, 2),
        "max_deg": round(float(d.max()), 2),
        "bound_p90_deg": max_p90_deg,
        "flagged": p90 > max_p90_deg,
        "worst": {n: round(drift[n], 2) for n in worst},
    }


def heading_in_range(heading: float, rng: tuple[float, float], margin_deg: float) -> bool:
    """Whether ``heading`` lies in the (possibly wrapping) range ``rng`` grown by ``margin_deg`` each side."""
    lo, hi = rng
    width = (hi - lo) % 360
    return (heading - lo + margin_deg) % 360 <= width + 2 * margin_deg


def duplicate_primary(manifest: pd.DataFrame) -> dict[str, str]:
    """Duplicate image path -> its primary (the first path, in sorted order, with the same ``sha256``)."""
    out: dict[str, str] = {}
    if "sha256" not in manifest:
        return out
    first: dict[str, str] = {}
    for path, digest in sorted(zip(manifest["path"], manifest["sha256"], strict=True)):
        if not isinstance(digest, str) or not digest:
            continue
        if digest in first:
            out[path] = first[digest]
        else:
            first[digest] = path
    return out


def pano_pairs(
    groups: dict[str, str],
    centres_enu: dict[str, np.ndarray],
    duplicates: dict[str, str],
    *,
    neighbours: int,
    max_distance_m: float,
) -> set[tuple[str, str]]:
    """Stitch-aware pairs of image paths (sorted tuples).

    groups: path -> group key; centres_enu: group key -> (3,) ENU position (NaN: unknown, paired with every
    group); duplicates: duplicate path -> primary path. All frames of a group are paired with each other and
    with all frames of its ``neighbours`` nearest groups within ``max_distance_m`` (horizontal metres).
    """
    members: dict[str, list[str]] = {}
    for path, g in sorted(groups.items()):
        if path not in duplicates:
            members.setdefault(g, []).append(path)
    keys = sorted(members)
    xy = np.array([np.asarray(centres_enu.get(k, np.full(3, np.nan)), float)[:2] for k in keys]).reshape(-1, 2)
    known = ~np.isnan(xy).any(axis=1)
    pairs: set[tuple[str, str]] = set()

    def link(a: list[str], b: list[str]) -> None:
        for x in a:
            for y in b:
                if x != y:
                    pairs.add(tuple(sorted((x, y))))

    for i, k in enumerate(keys):
        link(members[k], members[k])
        if not known[i]:
            others = [j for j in range(len(keys)) if j != i]
        else:
            d = np.linalg.norm(xy - xy[i], axis=1)
            d[~known] = 0.0  # groups without GPS are paired with everything
            d[i] = np.inf
            order = np.argsort(d, kind="stable")
            others = [j for j in order[:neighbours] if d[j] <= max_distance_m]
            others += [j for j in np.flatnonzero(~known) if j not in others]
        for j in others:
            link(members[k], members[keys[j]])
    for dup, primary in sorted(duplicates.items()):
        pairs.add(tuple(sorted((dup, primary))))
    return pairs


def cam_from_enu_heading(heading_deg: float) -> np.ndarray:
    """cam_from_world rotation (3, 3) of a level camera (OpenCV axes) looking ``heading_deg`` clockwise from north.

    World frame ENU (x east, y north, z up); the camera's z axis is (sin h, cos h, 0), its y axis points down.
    """
    h = np.radians(heading_deg)
    z = np.array([np.sin(h), np.cos(h), 0.0])
    y = np.array([0.0, 0.0, -1.0])
    x = np.cross(y, z)
    return np.stack([x, y, z])


def write_pano_rigs(
    database,
    manifest: pd.DataFrame,
    headings: dict[str, float] | None = None,
    rotations: dict[str, np.ndarray] | None = None,
    *,
    override_recorded: bool = False,
) -> dict:
    """Model each panorama as a camera rig: its frames share the rig's pose (one centre), each is a sensor
    whose rotation from the rig follows its heading (``compass_deg``; level cameras assumed) or ``rotations``.

    Replaces the database's rigs and frames: one rig + one frame per panorama group of ≥ 2 frames with known
    headings (reference sensor: the first frame); every other image keeps a trivial rig of its own. Returns
    diagnostics (counts). ``headings``: path -> heading (degrees) for frames whose manifest heading is missing;
    ``rotations``: path -> cam_from_enu (3, 3) for frames whose rotation is known in full (they override a
    missing heading, and a recorded one only with ``override_recorded``).
    """
    import pycolmap  # local: rigs.py's pure functions do not need it

    groups = pano_groups(manifest)
    heading = dict(zip(manifest["path"], manifest.get("compass_deg", pd.Series(np.nan, index=manifest.index)),
                       strict=True))  # fmt: skip
    recorded = {p for p, h in heading.items() if h is not None and np.isfinite(h)}
    for path, value in (headings or {}).items():
        if not np.isfinite(heading.get(path, np.nan)):
            heading[path] = value
    rotation = {p: cam_from_enu_heading(h) for p, h in heading.items() if h is not None and np.isfinite(h)}
    rotation.update(
        {p: np.asarray(r, float) for p, r in (rotations or {}).items() if override_recorded or p not in recorded}
    )
    db = pycolmap.Database.open(database)
    try:
        images = sorted(db.read_all_images(), key=lambda im: im.name)
        members: dict[str, list] = {}
        for im in images:
            if im.name in rotation:
                members.setdefault(groups.get(im.name, f"img:{im.name}"), []).append(im)
        rigged = {k: v for k, v in members.items() if len(v) >= 2}
        in_rig = {im.image_id for v in rigged.values() for im in v}
        db.clear_frames()
        db.clear_rigs()
        n_rigs = 0
        for key in sorted(rigged):
            ims = rigged[key]
            ref = ims[0]
            r_ref = rotation[ref.name]
            rig = pycolmap.Rig()
            rig.add_ref_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=ref.camera_id))
            for im in ims[1:]:
                rel = rotation[im.name] @ r_ref.T
                rig.add_sensor(
                    pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=im.camera_id),
                    pycolmap.Rigid3d(pycolmap.Rotation3d(rel), np.zeros(3)),
                )
            rig_id = db.write_rig(rig)
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            for im in ims:
                frame.add_data_id(im.data_id)
            db.write_frame(frame)
            n_rigs += 1
        for im in images:
            if im.image_id in in_rig:
                continue
            rig = pycolmap.Rig()
            rig.add_ref_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=im.camera_id))
            rig_id = db.write_rig(rig)
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(im.data_id)
            db.write_frame(frame)
    finally:
        db.close()
    return {"rigs": n_rigs, "images_in_rigs": len(in_rig), "images_alone": len(images) - len(in_rig)}
