"""Contemporary street-level images from Mapillary (Graph API v4, ``GET /images?bbox=...``).

The area is cut into tiles no larger than the API's bounding-box limit; a tile that returns as many images
as the per-request limit may have been cut short, so it is split in four and asked again (down to
``min_tile_deg``). Panoramas are skipped unless asked for. Images are CC BY-SA 4.0 (Mapillary's terms);
the creator's user name is kept for attribution. The access token is read from an environment variable and
sent only as an ``Authorization: OAuth`` header to the API host, never to the image CDN, never written.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from dataclasses import dataclass, field

import pandas as pd

from histscene.config import SceneConfig, SourceConfig
from histscene.errors import HistsceneError
from histscene.layout import SceneLayout
from histscene.sources import base
from histscene.sources.download import safe_id
from histscene.sources.http import HttpClient, SourceError, env_credential

log = logging.getLogger(__name__)

API_URL = "https://graph.mapillary.com"  # Graph API v4
LICENCE = "CC BY-SA 4.0"  # all Mapillary imagery (mapillary.com/terms)
LICENCE_URL = "https://creativecommons.org/licenses/by-sa/4.0/"
FIELDS = [
    "id",
    "captured_at",
    "compass_angle",
    "computed_compass_angle",
    "geometry",
    "computed_geometry",
    "altitude",
    "computed_altitude",
    "camera_type",
    "camera_parameters",
    "width",
    "height",
    "creator",
    "sequence",
    "thumb_2048_url",
]
PANORAMA_TYPES = ("spherical", "equirectangular")


@dataclass(kw_only=True)
class MapillaryOptions(base.CommonOptions):
    token_env: str = "MAPILLARY_ACCESS_TOKEN"  # environment variable holding the client token
    radius_m: float | None = None  # search radius about the origin, m; None: the scene's area
    bbox: list[float] | None = None  # [min_lon, min_lat, max_lon, max_lat]; overrides radius_m
    max_tile_deg2: float = 0.01  # API docs: a bbox search must cover less than 0.01 square degrees
    limit: int = 2000  # API docs: at most 2000 images per request
    min_tile_deg: float = 1e-4  # ~10 m: stop splitting below this side, warn that a tile may be truncated
    include_panoramas: bool = False  # spherical/equirectangular images do not fit the pinhole pipeline
    min_year: int | None = None  # only images captured in or after this year (start_captured_at)
    fields: list[str] = field(default_factory=lambda: list(FIELDS))


def tiles(bbox: tuple[float, float, float, float], max_area: float) -> list[tuple[float, float, float, float]]:
    """Split ``bbox`` (min_lon, min_lat, max_lon, max_lat; degrees) into an n x m grid of tiles each <= max_area."""
    import math

    x0, y0, x1, y1 = bbox
    if not (x0 < x1 and y0 < y1):
        raise HistsceneError(f"impossible bounding box {list(bbox)}: need min_lon < max_lon and min_lat < max_lat")
    w, h = x1 - x0, y1 - y0
    n = max(1, math.ceil(math.sqrt(w * h / max_area)))
    while (w / n) * (h / n) >= max_area:
        n += 1
    return [
        (x0 + i * w / n, y0 + j * h / n, x0 + (i + 1) * w / n, y0 + (j + 1) * h / n) for j in range(n) for i in range(n)
    ]


def quarter(b: tuple[float, float, float, float]) -> list[tuple[float, float, float, float]]:
    x0, y0, x1, y1 = b
    xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
    return [(x0, y0, xm, ym), (xm, y0, x1, ym), (x0, ym, xm, y1), (xm, ym, x1, y1)]


def search(
    client: HttpClient, opts: MapillaryOptions, token: str, bbox: tuple[float, float, float, float]
) -> list[dict]:
    """Every image record in ``bbox`` (deduplicated by id), splitting tiles that hit the per-request limit."""
    url = (opts.base_url or API_URL).rstrip("/") + "/images"
    headers = {"Authorization": f"OAuth {token}"}
    found: dict[str, dict] = {}
    stack = list(reversed(tiles(bbox, opts.max_tile_deg2)))
    requests_made = 0
    while stack:
        t = stack.pop()
        params = {"bbox": ",".join(f"{v:.7f}" for v in t), "fields": ",".join(opts.fields), "limit": opts.limit}
        if opts.min_year is not None:
            params["start_captured_at"] = f"{opts.min_year:04d}-01-01T00:00:00Z"
        data = client.get_json(f"Mapillary images in {params['bbox']}", url, params=params, headers=headers)
        requests_made += 1
        if not isinstance(data, dict) or not isinstance(data.get("data"), list):
            keys = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise SourceError(f"Mapillary images search: malformed response, no 'data' list (got {keys})")
        items = data["data"]
        if len(items) >= opts.limit and (t[2] - t[0]) > opts.min_tile_deg:
            stack.extend(reversed(quarter(t)))  # possibly truncated: ask again in smaller pieces
            continue
        if len(items) >= opts.limit:
            log.warning(
                "Mapillary tile %s still returns %d images at the smallest tile size", params["bbox"], len(items)
            )
        for it in items:
            if not isinstance(it, dict) or "id" not in it:
                raise SourceError(f"Mapillary images search: an item without 'id' in tile {params['bbox']}")
            found[str(it["id"])] = it
    log.info("Mapillary: %d images from %d requests", len(found), requests_made)
    return [found[k] for k in sorted(found)]


def _point(geom) -> tuple[float | None, float | None]:
    try:
        lon, lat = geom["coordinates"][:2]
        return float(lat), float(lon)
    except (TypeError, KeyError, ValueError, IndexError):
        return None, None


def candidate(it: dict) -> dict:
    """A manifest candidate from one Graph API image record."""
    lat, lon = _point(it.get("computed_geometry"))  # SfM-refined position, when Mapillary computed one
    pos_from = "computed_geometry"
    if lat is None:
        lat, lon = _point(it.get("geometry"))
        pos_from = "geometry"
    captured = it.get("captured_at")  # ms since the Unix epoch, UTC
    date = year = None
    if isinstance(captured, int | float):
        t = dt.datetime.fromtimestamp(captured / 1000.0, tz=dt.UTC)
        date, year = t.strftime("%Y-%m-%dT%H:%M:%SZ"), t.year
    creator = it.get("creator") or {}
    username = creator.get("username") if isinstance(creator, dict) else None
    params = it.get("camera_parameters")
    focal_norm = float(params[0]) if isinstance(params, list) and params else None  # f / max(w, h)
    alt = it.get("computed_altitude", it.get("altitude"))
    compass = it.get("computed_compass_angle", it.get("compass_angle"))
    extra = {
        "sequence": it.get("sequence"),
        "camera_type": it.get("camera_type"),
        "camera_parameters": params,
        "geometry": it.get("geometry"),
        "computed_geometry": it.get("computed_geometry"),
        "altitude": it.get("altitude"),
        "computed_altitude": it.get("computed_altitude"),
        "compass_angle": it.get("compass_angle"),
        "original_width": it.get("width"),
        "original_height": it.get("height"),
        "creator_id": creator.get("id") if isinstance(creator, dict) else None,
        "position_from": pos_from,
        "link": f"https://www.mapillary.com/app/?pKey={it['id']}",
    }
    return {
        "image_id": safe_id(f"mapillary-{it['id']}"),
        "source_id": str(it["id"]),
        "url": it.get("thumb_2048_url"),
        "licence_raw": LICENCE,
        "licence_url": LICENCE_URL,
        "creator": username,
        "attribution": f"\u00a9 {username or 'unknown contributor'}, Mapillary, {LICENCE}",
        "date": date,
        "year": year,
        "lat": lat,
        "lon": lon,
        "alt": float(alt) if isinstance(alt, int | float) else None,
        "compass_deg": float(compass) if isinstance(compass, int | float) else None,
        "focal_norm": focal_norm,
        "width": it.get("width"),
        "height": it.get("height"),
        "extra": json.dumps(extra, sort_keys=True),
    }


def ingest(
    *, scene: SceneConfig, source: SourceConfig, layout: SceneLayout, overwrite: bool = False, dry_run: bool = False
) -> pd.DataFrame:
    """Search, filter and download the scene's Mapillary images; manifest rows (role contemporary)."""
    where = f"scene {scene.name!r} sources[kind=mapillary].options"
    opts: MapillaryOptions = base.parse_options(MapillaryOptions, source, where)
    base.check_credentials(scene)
    token = env_credential(
        opts.token_env, service="Mapillary", where_to_get="https://www.mapillary.com/dashboard/developers"
    )
    client = HttpClient(opts.http, secrets=[token])
    if opts.bbox is not None:
        if len(opts.bbox) != 4:
            raise HistsceneError(f"{where}.bbox must be [min_lon, min_lat, max_lon, max_lat], got {opts.bbox}")
        bbox = tuple(float(v) for v in opts.bbox)
    elif opts.radius_m is not None:
        bbox = base.radius_bbox(scene.origin.lat, scene.origin.lon, opts.radius_m)
    else:
        bbox = base.scene_bbox(scene)
    items = search(client, opts, token, bbox)  # type: ignore[arg-type]
    cands, skipped = [], []
    for it in items:
        c = candidate(it)
        if it.get("camera_type") in PANORAMA_TYPES and not opts.include_panoramas:
            skipped.append({"image_id": c["image_id"], "reason": f"panorama ({it.get('camera_type')})"})
        elif c["lat"] is None:
            skipped.append({"image_id": c["image_id"], "reason": "no geometry"})
        else:
            cands.append(c)
    return base.finish_ingest(
        source_kind="mapillary",
        role=base.resolved_role(source, "contemporary"),
        cands=cands,
        pre_rejected=skipped,
        common=opts,
        scene=scene,
        layout=layout,
        client=client,
        headers=None,  # the CDN URLs are signed; the token goes to the API host only
        dry_run=dry_run,
        overwrite=overwrite,
    )
