"""Historic images from Europeana (Search API, ``GET /record/v2/search.json``).

Each query (free text, or Solr field syntax such as ``title:"Brandenburger Tor"``) runs with
``qf=TYPE:IMAGE``, ``reusability=open``, ``media=true`` and an optional ``YEAR:[a TO b]`` filter, paged with
``cursor=*`` / ``nextCursor``. Records keep title, creator, data provider, year, the rights statement URL
and ``edmIsShownBy`` (the full media file; ``edmPreview`` is the fallback when asked). The API key comes from
an environment variable and travels in the ``X-Api-Key`` header.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field

import pandas as pd

from histscene.config import SceneConfig, SourceConfig
from histscene.errors import HistsceneError
from histscene.layout import SceneLayout
from histscene.sources import base
from histscene.sources.download import safe_id
from histscene.sources.filters import parse_year
from histscene.sources.http import HttpClient, SourceError, env_credential

log = logging.getLogger(__name__)

API_URL = "https://api.europeana.eu"  # Search API host
SEARCH_PATH = "/record/v2/search.json"
KEY_URL = "https://pro.europeana.eu/pages/get-api"


@dataclass(kw_only=True)
class EuropeanaOptions(base.CommonOptions):
    key_env: str = "EUROPEANA_API_KEY"  # environment variable holding the API key (wskey)
    send_key_as: str = "header"  # header (X-Api-Key) | query (wskey=, redacted from every message)
    queries: list[str] = field(default_factory=list)  # free-text or field queries; results are merged
    qf: list[str] = field(default_factory=list)  # extra facet filters, e.g. "COUNTRY:germany"
    reusability: str = "open"  # API: open = PD, CC0, CC BY, CC BY-SA (the licence filter still applies)
    min_year: int | None = None  # YEAR:[min_year TO historic_before_year - 1] sent to the API
    year_filter: bool = True  # send the YEAR range to the API (records without a year field are lost)
    rows: int = 100  # API maximum per page
    max_records: int = 2000  # per query; the cursor is followed until this many or the end
    profile: str = "rich"  # the rich profile carries edmIsShownBy
    use_preview: bool = False  # fall back to edmPreview (a ~400 px thumbnail) when edmIsShownBy is absent


def _first(v):
    if isinstance(v, list):
        return next((x for x in v if x not in (None, "")), None)
    return v


def search(client: HttpClient, opts: EuropeanaOptions, key: str, query: str, year_range) -> list[dict]:
    """All items of one query (cursor paging), as returned by the API."""
    url = (opts.base_url or API_URL).rstrip("/") + SEARCH_PATH
    qf = ["TYPE:IMAGE", *opts.qf]
    if year_range is not None:
        qf.append(f"YEAR:[{year_range[0]} TO {year_range[1]}]")
    params: dict = {
        "query": query,
        "qf": qf,
        "reusability": opts.reusability,
        "media": "true",
        "rows": opts.rows,
        "profile": opts.profile,
        "cursor": "*",
    }
    headers = {}
    if opts.send_key_as == "header":
        headers["X-Api-Key"] = key
    elif opts.send_key_as == "query":
        params["wskey"] = key
    else:
        raise HistsceneError(f"europeana option send_key_as must be 'header' or 'query', got {opts.send_key_as!r}")
    items: list[dict] = []
    seen_cursors = set()
    while True:
        data = client.get_json(f"Europeana search {query!r}", url, params=params, headers=headers)
        if not isinstance(data, dict):
            raise SourceError(f"Europeana search {query!r}: malformed response ({type(data).__name__})")
        if data.get("success") is False:
            raise SourceError(client.redact(f"Europeana search {query!r} failed: {data.get('error', 'no reason')}"))
        page = data.get("items", [])
        if not isinstance(page, list):
            raise SourceError(f"Europeana search {query!r}: 'items' is not a list")
        items.extend(page)
        cursor = data.get("nextCursor")
        if not page or not cursor or cursor in seen_cursors or len(items) >= opts.max_records:
            break
        seen_cursors.add(cursor)
        params["cursor"] = cursor
    return items[: opts.max_records]


def candidate(it: dict, opts: EuropeanaOptions) -> dict | None:
    """A manifest candidate from one search item; None when the item has no id."""
    rid = it.get("id")
    if not isinstance(rid, str) or not rid.strip("/"):
        return None
    url = _first(it.get("edmIsShownBy"))
    preview = _first(it.get("edmPreview"))
    if not url and opts.use_preview:
        url = preview
    year = parse_year(it.get("year")) or parse_year(it.get("edmTimespanLabel"))
    lang_titles = it.get("dcTitleLangAware")
    title = _first(it.get("title")) or (_first(lang_titles.get("def")) if isinstance(lang_titles, dict) else None)
    creator = _first(it.get("dcCreator"))
    provider = _first(it.get("dataProvider"))
    extra = {
        "data_provider": provider,
        "provider": _first(it.get("provider")),
        "rights": _first(it.get("rights")),
        "edmIsShownBy": _first(it.get("edmIsShownBy")),
        "edmPreview": preview,
        "link": it.get("guid") or f"https://www.europeana.eu/item{rid}",
        "place_lat": _first(it.get("edmPlaceLatitude")),  # the depicted place, not the camera
        "place_lon": _first(it.get("edmPlaceLongitude")),
    }
    return {
        "image_id": safe_id("europeana-" + rid.strip("/").replace("/", "_")),
        "source_id": rid,
        "url": url,
        "licence_raw": _first(it.get("rights")),
        "creator": creator,
        "provider": provider,
        "title": title,
        "date": str(year) if year is not None else None,
        "year": year,
        "extra": json.dumps(extra, sort_keys=True),
    }


def ingest(
    *, scene: SceneConfig, source: SourceConfig, layout: SceneLayout, overwrite: bool = False, dry_run: bool = False
) -> pd.DataFrame:
    """Search, filter and download the scene's Europeana images; manifest rows (role historic)."""
    where = f"scene {scene.name!r} sources[kind=europeana].options"
    opts: EuropeanaOptions = base.parse_options(EuropeanaOptions, source, where)
    if not opts.queries:
        raise HistsceneError(f"{where}.queries is empty: give at least one search query")
    base.check_credentials(scene)
    key = env_credential(opts.key_env, service="Europeana", where_to_get=KEY_URL)
    client = HttpClient(opts.http, secrets=[key])
    year_range = None
    if opts.year_filter and scene.historic_before_year is not None:
        year_range = (opts.min_year or 1000, scene.historic_before_year - 1)
    by_id: dict[str, dict] = {}
    bad = []
    for q in opts.queries:
        for it in search(client, opts, key, q, year_range):
            c = candidate(it, opts) if isinstance(it, dict) else None
            if c is None:
                bad.append({"image_id": "?", "reason": f"query {q!r}: an item without 'id'"})
                continue
            by_id.setdefault(c["image_id"], c)
    log.info("Europeana: %d records from %d queries", len(by_id), len(opts.queries))
    return base.finish_ingest(
        source_kind="europeana",
        role=base.resolved_role(source, "historic"),
        cands=list(by_id.values()),
        pre_rejected=bad,
        common=opts,
        scene=scene,
        layout=layout,
        client=client,
        headers=None,  # media files live at the data providers: never send them the key
        dry_run=dry_run,
        overwrite=overwrite,
    )
