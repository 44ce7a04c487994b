"""Panorama structure of street-level frames: groups, duplicates, stitch-aware pairs and focal self-calibration.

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
- :func:`focal_from_rotation` recovers the focal length from the homography of a pure-rotation pair
  (``K⁻¹ H K`` must be a rotation), so every frame gets a focal prior even without EXIF.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from histscene.geometry import rotation_angle_deg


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


def _rotation_defect(h: np.ndarray, f: float, c: np.ndarray) -> float:
    """How far ``K⁻¹ H K`` (scaled to unit determinant) is from a rotation (Frobenius norm of M Mᵀ − I)."""
    k = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])
    m = np.linalg.inv(k) @ h @ k
    det = np.linalg.det(m)
    if not np.isfinite(det) or abs(det) < 1e-12:
        return np.inf
    m = m / np.cbrt(det)
    return float(np.linalg.norm(m @ m.T - np.eye(3)))


def focal_from_rotation(h: np.ndarray, width: int, height: int, *, lo: float = 0.2, hi: float = 5.0) -> float:
    """Focal length (px) that makes the pure-rotation homography ``h`` (3, 3; pixels) a rotation.

    Searched on a log grid between ``lo`` and ``hi`` × max(width, height), principal point at the centre,
    then refined by golden-section search. Returns NaN when the best fit is not a rotation (defect > 0.05)
    or lies on the search boundary.
    """
    c = np.array([width / 2.0, height / 2.0])
    size = max(width, height)
    grid = size * np.geomspace(lo, hi, 80)
    costs = np.array([_rotation_defect(h, f, c) for f in grid])
    i = int(np.argmin(costs))
    if i in (0, len(grid) - 1) or not np.isfinite(costs[i]):
        return float("nan")
    a, b = grid[i - 1], grid[i + 1]
    g = (np.sqrt(5) - 1) / 2
    for _ in range(40):
        x1, x2 = b - g * (b - a), a + g * (b - a)
        if _rotation_defect(h, x1, c) < _rotation_defect(h, x2, c):
            b = x2
        else:
            a = x1
    f = (a + b) / 2
    return float(f) if _rotation_defect(h, f, c) < 0.05 else float("nan")


def cam_from_enu_heading(heading_deg: float) -> np.ndarray:
    """cam_from_world rotation (3, 3) of a level camera (OpenCV axes) looking ``heading_deg`` clockwise from north.

    World frame ENU (x east, y north, z up); the camera's z axis is (sin h, cos h, 0), its y axis points down.
    """
    h = np.radians(heading_deg)
    z = np.array([np.sin(h), np.cos(h), 0.0])
    y = np.array([0.0, 0.0, -1.0])
    x = np.cross(y, z)
    return np.stack([x, y, z])


def nearest_rotation(m: np.ndarray) -> tuple[np.ndarray, float]:
    """The rotation (3, 3) nearest to ``m`` (3, 3; any scale or sign) and how far ``m`` is from a scaled
    rotation: the ratio of its largest to its smallest singular value (1 for a rotation)."""
    u, sv, vt = np.linalg.svd(m)
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = -r
    return r, float(sv[0] / sv[2]) if sv[2] > 0 else float("inf")


def panorama_rotations(
    edges: dict[tuple[str, str], tuple[np.ndarray, int]],
    recorded: dict[str, np.ndarray],
    *,
    max_residual_deg: float = 3.0,
    sweeps: int = 30,
) -> tuple[dict[str, np.ndarray], dict]:
    """cam_from_enu (3, 3) of the frames of one panorama, from the relative rotations of its sibling pairs.

    ``edges``: (a, b) -> (b_from_a rotation (3, 3), weight: homography inliers); ``recorded``: frame ->
    cam_from_enu of its recorded heading (level camera). The frames connected by edges are rotated relative
    to each other by a maximum-weight spanning tree, then refined by weighted chordal averaging over every
    edge (Gauss-Seidel sweeps, the tree's root fixed); while an edge disagrees with the result by more than
    ``max_residual_deg``, the worst is dropped and the frames solved again. Each component with at least one
    recorded frame is put into ENU as a whole (``_root_from_enu``: the vertical from the axis its frames turn
    about, the yaw from the recorded headings); components without one are left out. Returns (rotations,
    diagnostics).
    """
    edges = dict(edges)
    dropped = 0
    while True:
        nodes = sorted({n for e in edges for n in e})
        adj: dict[str, list[tuple[str, np.ndarray, int]]] = {n: [] for n in nodes}
        for (a, b), (r_ba, w) in edges.items():
            adj[a].append((b, r_ba, w))  # x_b = r_ba x_a
            adj[b].append((a, r_ba.T, w))
        rel: dict[str, np.ndarray] = {}  # cam_from_root within each component
        component: dict[str, str] = {}
        for start in sorted(nodes, key=lambda n: (-sum(w for _, _, w in adj[n]), n)):
            if start in rel:
                continue
            rel[start], component[start] = np.eye(3), start
            frontier = [(w, start, b, r) for b, r, w in adj[start]]
            while frontier:  # Prim: the heaviest edge out of the tree next
                frontier.sort(key=lambda e: (e[0], e[2]))
                w, a, b, r = frontier.pop()
                if b in rel:
                    continue
                rel[b], component[b] = r @ rel[a], start
                frontier += [(w2, b, c, r2) for c, r2, w2 in adj[b] if c not in rel]
            for _ in range(sweeps):
                for n in sorted(m for m in rel if component[m] == start and m != start):
                    acc = sum(w * (r.T @ rel[m]) for m, r, w in adj[n])  # n_from_m = (m_from_n)ᵀ
                    rel[n] = nearest_rotation(acc)[0]
        residual = {e: float(rotation_angle_deg(r_ba @ rel[e[0]], rel[e[1]])) for e, (r_ba, _) in edges.items()}
        worst = max(residual, key=residual.get, default=None)
        if worst is None or residual[worst] <= max_residual_deg:
            break
        del edges[worst]
        dropped += 1
    out: dict[str, np.ndarray] = {}
    pitch: list[float] = []
    for root in sorted(set(component.values())):
        members = [n for n in rel if component[n] == root]
        known = [n for n in members if n in recorded]
        if not known:
            continue
        g = _root_from_enu(rel, members, known, recorded)
        out.update({n: rel[n] @ g for n in members})
        # elevation of the optical axis (camera z) above the horizon, in degrees
        pitch += [float(np.degrees(np.arcsin(np.clip(out[n][2, 2], -1, 1)))) for n in members]
    change = [float(rotation_angle_deg(out[n], recorded[n])) for n in out if n in recorded]
    diag = {
        "pairs": len(edges),
        "pairs_dropped": dropped,
        "pair_residual_deg_max": round(max(residual.values(), default=0.0), 3),
        "frames": len(out),
        "change_from_recorded_deg": [round(c, 2) for c in change],
        "elevation_deg": [round(p, 2) for p in pitch],
    }
    return out, diag


def _root_from_enu(
    rel: dict[str, np.ndarray], members: list[str], known: list[str], recorded: dict[str, np.ndarray]
) -> np.ndarray:
    """The rotation ``g`` (root camera from ENU) that puts a panorama's frames ``rel`` (cam_from_root) into ENU.

    Frames cut from one panorama at several headings turn about the world's vertical, so the axis of their
    relative rotations is the vertical in the root camera (whatever pitch the frames were cut at): ``g`` maps
    ENU up onto it, and its yaw is the least-squares fit to the recorded headings. With no such axis (all frames
    at about one heading) it is the chordal mean of ``rel[n]ᵀ recorded[n]``.
    """
    axes = []
    for n in members:
        rv = Rotation.from_matrix(rel[n]).as_rotvec()  # cam_n_from_root: its axis in root-camera coordinates
        angle = np.linalg.norm(rv)
        if angle > np.radians(20):
            axes.append(rv / angle * np.sin(angle / 2))
    mean = nearest_rotation(sum(rel[n].T @ recorded[n] for n in known))[0]
    if len(axes) < 2:
        return mean
    ref_up = mean @ np.array([0.0, 0.0, 1.0])  # ENU up in the root camera by the recorded headings (level)
    up = sum(a if a @ ref_up >= 0 else -a for a in axes)
    up /= np.linalg.norm(up)
    # g0: any rotation with g0 @ e_up = up; then g = g0 @ R_z(psi), psi fitted to the recorded rotations
    x = np.cross([0.0, 1.0, 0.0] if abs(up[1]) < 0.9 else [1.0, 0.0, 0.0], up)
    x /= np.linalg.norm(x)
    g0 = np.stack([x, np.cross(up, x), up], axis=1)  # columns: ENU x, y, z in root-camera coordinates
    a = sum(recorded[n].T @ rel[n] @ g0 for n in known)
    psi = np.arctan2(a[0, 1] - a[1, 0], a[0, 0] + a[1, 1])
    c, s = np.cos(psi), np.sin(psi)
    return g0 @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_from_rotation_homography(h: np.ndarray, focal_px: float, width: int, height: int) -> float:
    """Heading change (degrees, clockwise seen from above) from image 1 to image 2 of a pure-rotation pair.

    ``h`` (3, 3) maps image-1 pixels to image-2 pixels; ``K⁻¹ h K`` ∝ cam2_from_cam1, whose rotation about
    the (level) camera's y axis is the heading change. NaN when the rotation is not close to a pure yaw.
    """
    k = np.array([[focal_px, 0, width / 2.0], [0, focal_px, height / 2.0], [0, 0, 1.0]])
    r, _ = nearest_rotation(np.linalg.inv(k) @ h @ k)
    yaw = np.degrees(np.arctan2(-r[0, 2], r[0, 0]))
    tilt = np.degrees(np.arccos(np.clip(r[1, 1], -1, 1)))  # rotation away from the y (vertical) axis
    return float(yaw) if tilt < 10 else float("nan")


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
