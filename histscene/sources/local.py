"""The ``local`` source: a user's own folders of contemporary and historic photographs.

Options (``[sources.options]`` or ``histscene build NAME --contemporary DIR --historic DIR [--gps FILE]``):
``contemporary`` and ``historic`` folders, and an optional ``gps`` CSV with one row per contemporary image
(columns ``image`` (file name), ``lat``, ``lon``, optional ``alt``, ``heading_deg``, ``pano_id``; common aliases
accepted). ``pano_id`` (frames cut from one panorama, sharing one camera centre) goes into the manifest's
``extra`` JSON as ``{"pano_id": ...}``.
Without GPS the scene is built but cannot be metric: every later number says so.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from histscene.config import SceneConfig, SourceConfig, from_dict
from histscene.errors import HistsceneError
from histscene.io import IMAGE_SUFFIXES, sha256_file
from histscene.layout import SceneLayout, atomic_path

log = logging.getLogger("histscene.sources.local")

_ALIASES = {
    "image": ("image", "name", "file", "filename", "image_name"),
    "lat": ("lat", "latitude"),
    "lon": ("lon", "lng", "long", "longitude"),
    "alt": ("alt", "altitude", "height"),
    "compass_deg": ("heading_deg", "heading", "compass", "compass_deg", "compass_angle"),
    "pano_id": ("pano_id", "panorama", "panorama_id", "group"),
}


@dataclass(kw_only=True)
class LocalOptions:
    contemporary: str | None = None  # folder of contemporary photos (street-level, phone, ...)
    historic: str | None = None  # folder of historic photos (scans, postcards, ...)
    gps: str | None = None  # CSV of contemporary GPS positions (WGS84); without it the scene is non-metric
    copy: bool = True  # copy files into the scene folder (so the scene folder is self-contained)


def safe_id(stem: str) -> str:
    """A file-name-safe id fragment from a file stem."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._")
    return s or "image"


def list_images(folder: Path, role: str) -> list[Path]:
    if not folder.exists():
        raise FileNotFoundError(f"{role} folder {folder} does not exist")
    if not folder.is_dir():
        raise HistsceneError(f"{role} folder {folder} is not a folder")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise HistsceneError(f"{role} folder {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def heading_range(value) -> list[float] | None:
    """``"225:270"`` -> [225.0, 270.0] (degrees clockwise from north, wrapping allowed); else None."""
    if not isinstance(value, str) or value.count(":") != 1:
        return None
    try:
        lo, hi = (float(x) % 360 for x in value.split(":"))
    except ValueError:
        return None
    return [lo, hi]


def read_gps(path: Path) -> pd.DataFrame:
    """The GPS CSV with canonical column names (image, lat, lon[, alt, compass_deg])."""
    if not path.exists():
        raise FileNotFoundError(f"GPS file {path} does not exist")
    try:
        df = pd.read_csv(path)
    except Exception as err:  # pandas raises several types for malformed CSV
        raise HistsceneError(f"GPS file {path}: not a readable CSV ({err})") from err
    lower = {c.lower().strip(): c for c in df.columns}
    out = pd.DataFrame()
    for canon, names in _ALIASES.items():
        col = next((lower[n] for n in names if n in lower), None)
        if col is not None:
            out[canon] = df[col]
    for need in ("image", "lat", "lon"):
        if need not in out:
            raise HistsceneError(f"GPS file {path}: no {need!r} column (accepted names: {', '.join(_ALIASES[need])})")
    out["image"] = out["image"].astype(str).map(lambda s: Path(s).name)
    if "compass_deg" in out:  # "225:270": a frame cut somewhere in that heading range (no single heading)
        out["heading_range"] = out["compass_deg"].map(heading_range)
    for col in ("lat", "lon", "alt", "compass_deg"):
        if col in out:
            out[col] = pd.to_numeric(out[col], errors="coerce")
    bad = out[out["lat"].isna() | out["lon"].isna() | ~out["lat"].between(-90, 90) | ~out["lon"].between(-180, 180)]
    if len(bad):
        rows = ", ".join(f"line {i + 2} ({r.image})" for i, r in bad.head(5).iterrows())
        raise HistsceneError(f"GPS file {path}: invalid lat/lon at {rows}")
    return out


@dataclass(kw_only=True)
class LocalFile:
    role: str  # contemporary | historic
    src: Path  # the user's file
    image_id: str  # local-<safe stem>


def _collect(scene: SceneConfig, source: SourceConfig) -> tuple[LocalOptions, list[LocalFile], pd.DataFrame | None]:
    """The source's options, its files and its GPS table, with every check that needs no copy: the folders
    exist and hold images, ids are unique, the GPS file is readable and at least one row names a contemporary
    file. Raises HistsceneError / FileNotFoundError naming the folder or file."""
    opts = from_dict(LocalOptions, dict(source.options), f"scene {scene.name}: sources[local].options")
    roles = ("contemporary", "historic") if source.role == "both" else (source.role,)
    gps = read_gps(Path(opts.gps)) if opts.gps else None
    files: list[LocalFile] = []
    seen: dict[str, Path] = {}
    for role in roles:
        folder = getattr(opts, role)
        if folder is None:
            raise HistsceneError(f"scene {scene.name}: the local source needs a {role} folder (--{role} DIR)")
        for src in list_images(Path(folder), role):
            image_id = f"local-{safe_id(src.stem)}"
            if image_id in seen:
                raise HistsceneError(
                    f"two images map to the same id {image_id!r}: {seen[image_id]} and {src}; rename one"
                )
            seen[image_id] = src
            files.append(LocalFile(role=role, src=src, image_id=image_id))
    if gps is not None:
        known = {f.src.name for f in files if f.role == "contemporary"}
        unmatched = sorted(set(gps["image"]) - known)
        if not set(gps["image"]) & known:
            raise HistsceneError(f"GPS file {opts.gps}: no row matches any contemporary image file name")
        if unmatched:
            log.warning(
                f"GPS file {opts.gps}: {len(unmatched)} row(s) match no contemporary image and are ignored: "
                + ", ".join(unmatched[:5])
                + (" ..." if len(unmatched) > 5 else "")
            )
    return opts, files, gps


def check(*, scene: SceneConfig, source: SourceConfig) -> None:
    """Fail before anything is written when the folders or the GPS file cannot be used (see ``_collect``)."""
    _collect(scene, source)


def ingest(*, scene: SceneConfig, source: SourceConfig, layout: SceneLayout, overwrite: bool = False) -> pd.DataFrame:
    opts, files, gps = _collect(scene, source)
    rows = []
    for f in files:
        out_dir = layout.images_dir(f.role)
        out_dir.mkdir(parents=True, exist_ok=True)
        dst = out_dir / f"{f.image_id}{f.src.suffix.lower()}"
        if overwrite or not dst.exists() or dst.stat().st_size != f.src.stat().st_size:
            with atomic_path(dst) as tmp:
                shutil.copyfile(f.src, tmp)
        rows.append(
            {
                "image_id": f.image_id,
                "role": f.role,
                "source": "local",
                "source_id": f.src.name,
                "path": layout.rel(dst),
                "url": f.src.resolve().as_uri(),
                "title": f.src.stem,
                "sha256": sha256_file(dst),
            }
        )
    frame = pd.DataFrame(rows)
    if gps is not None:
        gps = gps.drop_duplicates("image").set_index("image")
        for col in ("lat", "lon", "alt", "compass_deg"):
            if col in gps:
                frame[col] = [
                    gps[col].get(sid) if role == "contemporary" else None
                    for sid, role in zip(frame["source_id"], frame["role"], strict=True)
                ]
        if "pano_id" in gps or "heading_range" in gps:
            extras = []
            for sid, role in zip(frame["source_id"], frame["role"], strict=True):
                extra = {}
                if role == "contemporary" and "pano_id" in gps and pd.notna(gps["pano_id"].get(sid)):
                    extra["pano_id"] = str(gps["pano_id"].get(sid))
                rng = gps["heading_range"].get(sid) if role == "contemporary" and "heading_range" in gps else None
                if rng is not None:
                    extra["heading_range_deg"] = rng
                extras.append(json.dumps(extra) if extra else None)
            frame["extra"] = extras
    # the images without a position are counted by the ingest stage, after it has set the unusable files apart
    return frame
