"""What the remote sources share: option parsing, the candidate -> filter -> download -> manifest path.

A source module lists *candidates* (manifest rows with a download URL, before any download), then
``finish_ingest`` applies the filters, writes the raw manifest of the source, downloads, de-duplicates by
bytes and by perceptual hash, and returns the manifest rows (docs/CONTRACTS.md "Manifests").
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from histscene.config import ConfigError, SceneConfig, SourceConfig, from_dict
from histscene.geometry import enu_to_geodetic
from histscene.layout import SceneLayout, write_json, write_parquet
from histscene.sources import MANIFEST_COLUMNS, manifest_frame
from histscene.sources import filters as F
from histscene.sources.download import DownloadOptions, DownloadTask, download_all
from histscene.sources.http import HttpClient, HttpConfig

log = logging.getLogger(__name__)


@dataclass(kw_only=True)
class CommonOptions:
    """Options every remote source accepts (in its ``[sources.options]`` table)."""

    max_images: int | None = None  # keep at most this many candidates (sorted by id), None: all
    base_url: str | None = None  # API endpoint override (tests, mirrors); None: the real endpoint
    filters: F.FilterOptions = field(default_factory=F.FilterOptions)
    download: DownloadOptions = field(default_factory=DownloadOptions)
    http: HttpConfig = field(default_factory=HttpConfig)


def parse_options(cls, source: SourceConfig, where: str):
    """``source.options`` as an instance of ``cls`` (a kw-only dataclass); unknown keys name the key."""
    try:
        return from_dict(cls, dict(source.options), where)
    except TypeError as err:
        raise ConfigError(f"{where}: {err}") from None


def resolved_role(source: SourceConfig, default: str) -> str:
    return default if source.role == "both" else source.role


def scene_bbox(scene: SceneConfig) -> tuple[float, float, float, float]:
    """The scene area as (min_lon, min_lat, max_lon, max_lat), degrees WGS84."""
    if scene.area.bbox is not None:
        x0, y0, x1, y1 = scene.area.bbox
        return float(x0), float(y0), float(x1), float(y1)
    r = float(scene.area.radius_m or 150.0)
    return radius_bbox(scene.origin.lat, scene.origin.lon, r)


def radius_bbox(lat: float, lon: float, radius_m: float) -> tuple[float, float, float, float]:
    import numpy as np

    corners = np.array([[-radius_m, -radius_m, 0.0], [radius_m, radius_m, 0.0]])
    ll = np.asarray(enu_to_geodetic(corners, (lat, lon, 0.0)))  # (2, 3): lat, lon, alt
    return float(ll[0, 1]), float(ll[0, 0]), float(ll[1, 1]), float(ll[1, 0])


def empty_manifest() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=t) for c, t in MANIFEST_COLUMNS.items()})


def to_manifest(rows: list[dict]) -> pd.DataFrame:
    """Rows -> a DataFrame with exactly the manifest columns and dtypes, sorted by image id."""
    return manifest_frame(rows) if rows else empty_manifest()


def _clean(v):
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def apply_metadata_filters(
    cands: list[dict], *, opts: F.FilterOptions, before_year: int | None, historic: bool
) -> tuple[list[dict], list[dict]]:
    """Candidates that pass licence, date, mime, resolution and same-URL filters, and the rejected ones.

    Each candidate carries ``licence`` (raw string or URL), ``year``, ``mime``, ``width``/``height`` when the
    API gives them, and ``url``. Rejections are ``{image_id, reason}``.
    """
    kept, rejected, seen_url = [], [], {}
    for c in sorted(cands, key=lambda c: c["image_id"]):
        lic = F.normalise_licence(c.get("licence_raw") or c.get("licence"))
        c["licence"] = lic.name
        c["licence_url"] = c.get("licence_url") or lic.url
        reason = None
        if not F.licence_allowed(lic, opts.licences):
            reason = f"licence {lic.name!r} (family {lic.family}) not in allowed {opts.licences}"
        elif historic and before_year is not None:
            y = c.get("year")
            if y is None and not opts.keep_unknown_year:
                reason = "no date: cannot show it is historic"
            elif y is not None and y >= before_year:
                reason = f"year {y} is not before {before_year}"
        if reason is None and c.get("mime") and c["mime"] not in opts.mime_types:
            reason = f"mime type {c['mime']} not in {opts.mime_types}"
        small = c.get("width") and c.get("height") and min(int(c["width"]), int(c["height"])) < opts.min_side_px
        if reason is None and small:
            reason = f"{c['width']}x{c['height']} px: shorter side below {opts.min_side_px} px"
        if reason is None and c["url"] in seen_url:
            reason = f"same URL as {seen_url[c['url']]}"
        if reason is None and not c.get("url"):
            reason = "no downloadable URL"
        if reason is None:
            seen_url[c["url"]] = c["image_id"]
            kept.append(c)
        else:
            rejected.append({"image_id": c["image_id"], "reason": reason})
    return kept, rejected


def finish_ingest(
    *,
    source_kind: str,
    role: str,
    cands: list[dict],
    common: CommonOptions,
    pre_rejected: list[dict] | None = None,
    scene: SceneConfig,
    layout: SceneLayout,
    client: HttpClient,
    headers: dict[str, str] | None = None,
    dry_run: bool = False,
    overwrite: bool = False,
) -> pd.DataFrame:
    """Filter, record, download and de-duplicate one source's candidates; return its manifest rows."""
    historic = role == "historic"
    if not cands:
        log.warning("%s: the search returned no usable candidates for scene %r", source_kind, scene.name)
    kept, rejected = apply_metadata_filters(
        cands, opts=common.filters, before_year=scene.historic_before_year, historic=historic
    )
    rejected = list(pre_rejected or []) + rejected
    if common.max_images is not None and len(kept) > common.max_images:
        for c in kept[common.max_images :]:
            rejected.append({"image_id": c["image_id"], "reason": f"over max_images={common.max_images}"})
        kept = kept[: common.max_images]
    for c in kept:
        c["role"] = role
        c["source"] = source_kind
        c["attribution"] = c.get("attribution") or attribution_line(c)
    if dry_run:
        df = to_manifest(kept)
        rejected.sort(key=lambda r: r["image_id"])
        write_parquet(layout.raw_manifest(source_kind), df)
        write_json(layout.raw_rejected(source_kind), {"source": source_kind, "dry_run": True, "rejected": rejected})
        return df
    images_dir = layout.images_dir(role)
    if overwrite:
        for c in kept:
            for p in images_dir.glob(f"{c['image_id']}.*"):
                p.unlink()
        layout.download_ledger(source_kind).unlink(missing_ok=True)
    tasks = [
        DownloadTask(
            image_id=c["image_id"],
            url=c["url"],
            dest_dir=images_dir,
            headers=dict(headers or {}),
            expected_sha1=c.pop("expected_sha1", None),
        )
        for c in kept
    ]
    results = download_all(
        tasks,
        client=client,
        ledger_path=layout.download_ledger(source_kind),
        root=layout.dir,
        options=common.download,
        desc=f"{source_kind} images",
    )
    rows, hashes = [], {}
    by_sha: dict[str, str] = {}
    from PIL import Image

    for c in kept:
        r = results[c["image_id"]]
        if not r.ok:
            rejected.append({"image_id": c["image_id"], "reason": f"download failed: {r.error}"})
            continue
        if r.mime not in common.filters.mime_types:
            rejected.append({"image_id": c["image_id"], "reason": f"stored mime type {r.mime} not allowed"})
            continue
        if min(r.width, r.height) < common.filters.min_side_px:
            rejected.append(
                {"image_id": c["image_id"], "reason": f"{r.width}x{r.height} px below {common.filters.min_side_px}"}
            )
            continue
        if r.sha256 in by_sha:
            rejected.append({"image_id": c["image_id"], "reason": f"identical bytes to {by_sha[r.sha256]}"})
            continue
        by_sha[r.sha256] = c["image_id"]
        with Image.open(r.path) as im:
            hashes[c["image_id"]] = F.dhash(im)
        row = dict(c)
        row.update(path=layout.rel(r.path), width=r.width, height=r.height, sha256=r.sha256)
        if row.get("focal_norm") is not None:  # focal length / long side -> pixels of the stored file
            row["focal_px"] = float(row["focal_norm"]) * max(r.width, r.height)
        extra = json.loads(row.get("extra") or "{}")
        extra.update(dhash=f"{hashes[c['image_id']]:016x}", size_bytes=r.size_bytes, mime=r.mime)
        row["extra"] = json.dumps(extra, sort_keys=True)
        rows.append(row)
    dups = F.near_duplicate_groups(hashes, common.filters.near_duplicate_bits)
    final = []
    for row in rows:
        if row["image_id"] in dups:
            rejected.append({"image_id": row["image_id"], "reason": f"near-duplicate of {dups[row['image_id']]}"})
        else:
            final.append(row)
    df = to_manifest(final)
    write_parquet(layout.raw_manifest(source_kind), df)
    rejected.sort(key=lambda r: r["image_id"])
    write_json(layout.raw_rejected(source_kind), {"source": source_kind, "dry_run": False, "rejected": rejected})
    log.info(
        "%s: %d images kept, %d rejected (%s)", source_kind, len(df), len(rejected), layout.raw_rejected(source_kind)
    )
    return df


def attribution_line(c: dict[str, Any]) -> str:
    """The credit line CC licences ask for: title, creator, source, licence."""
    parts = []
    if c.get("title"):
        parts.append(f"\u201c{c['title']}\u201d")
    parts.append(f"by {c['creator']}" if c.get("creator") else "creator unknown")
    if c.get("provider"):
        parts.append(f"({c['provider']})")
    parts.append(f"via {c['source'].capitalize()}")
    parts.append(c.get("licence") or "licence unknown")
    return ", ".join(parts)


def options_doc(cls) -> list[tuple[str, Any]]:
    """(name, default) of a source options dataclass, for docs and --help."""
    out = []
    for f in dataclasses.fields(cls):
        d = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        out.append((f.name, d))
    return out


# --------------------------------------------------------------------------- credentials

# source kind -> (option naming the variable, default variable, service, where to get a key)
CREDENTIALS: dict[str, tuple[str, str, str, str]] = {
    "mapillary": (
        "token_env",
        "MAPILLARY_ACCESS_TOKEN",
        "Mapillary",
        "https://www.mapillary.com/dashboard/developers (register an application, copy its client token)",
    ),
    "europeana": ("key_env", "EUROPEANA_API_KEY", "Europeana", "https://pro.europeana.eu/pages/get-api"),
}


def check_credentials(scene: SceneConfig) -> None:
    """Fail before any request if a key that one of the scene's sources needs is missing: name them all."""
    import os

    from histscene.sources.http import MissingCredentialError

    missing = []
    for s in scene.sources:
        if s.kind not in CREDENTIALS:
            continue
        opt, default, service, url = CREDENTIALS[s.kind]
        var = s.options.get(opt, default)
        if not os.environ.get(str(var), "").strip():
            missing.append(f"{var} (for {service}; get one at {url})")
    if missing:
        raise MissingCredentialError(
            f"scene {scene.name!r} needs API keys in environment variables that are not set: "
            + "; ".join(missing)
            + ". Set them, e.g. export "
            + "=... export ".join(m.split(" ")[0] for m in missing)
            + "=..."
        )
