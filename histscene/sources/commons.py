"""Historic images from Wikimedia Commons (MediaWiki Action API, ``/w/api.php``).

Files come from categories (``list=categorymembers``, descending into sub-categories to ``depth``) and/or
full-text searches in the File namespace (``generator=search``). Their metadata comes from
``prop=imageinfo`` with ``iiprop=url|size|mime|extmetadata|sha1`` (LicenseShortName, LicenseUrl,
DateTimeOriginal, Artist, Credit, GPS), following ``continue`` until done. Requests carry a descriptive
User-Agent, as the Wikimedia User-Agent policy asks. No key is needed.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field

import pandas as pd

from histscene.config import SceneConfig, SourceConfig
from histscene.errors import HistsceneError
from histscene.layout import SceneLayout
from histscene.sources import base
from histscene.sources.filters import parse_year, strip_html
from histscene.sources.http import HttpClient, SourceError

log = logging.getLogger(__name__)

API_URL = "https://commons.wikimedia.org/w/api.php"
EXTMETADATA = [
    "LicenseShortName",
    "LicenseUrl",
    "DateTimeOriginal",
    "Artist",
    "Credit",
    "ObjectName",
    "ImageDescription",
    "GPSLatitude",
    "GPSLongitude",
]
FILE_NS = 6  # MediaWiki namespace of File: pages
CATEGORY_NS = 14


@dataclass(kw_only=True)
class CommonsOptions(base.CommonOptions):
    categories: list[str] = field(default_factory=list)  # with or without the "Category:" prefix
    depth: int = 1  # sub-category levels to descend (0: the named categories only)
    searches: list[str] = field(default_factory=list)  # CirrusSearch queries in the File namespace
    max_search_results: int = 500  # per search
    thumb_width: int = 2048  # px: download Commons' scaled rendition; 0: the original file (sha1-checked)
    batch: int = 50  # titles per imageinfo request (API limit for clients without apihighlimits)


def _query(client: HttpClient, url: str, params: dict, what: str) -> Iterator[dict]:
    """Each response of a MediaWiki query, following ``continue`` (formatversion 2)."""
    p = {"action": "query", "format": "json", "formatversion": "2", **params}
    while True:
        data = client.get_json(what, url, params=p)
        if not isinstance(data, dict):
            raise SourceError(f"{what}: malformed response ({type(data).__name__})")
        if "error" in data:
            err = data["error"]
            raise SourceError(f"{what}: API error {err.get('code')}: {err.get('info')}")
        yield data
        cont = data.get("continue")
        if not isinstance(cont, dict):
            return
        p = {**p, **cont}


def category_title(name: str) -> str:
    name = name.strip()
    return name if name.lower().startswith("category:") else f"Category:{name}"


def check_categories(client: HttpClient, url: str, names: list[str]) -> None:
    """ValueError naming every category that does not exist on Commons."""
    titles = [category_title(n) for n in names]
    missing = []
    for i in range(0, len(titles), 50):
        for data in _query(client, url, {"titles": "|".join(titles[i : i + 50])}, "Commons category check"):
            for page in (data.get("query") or {}).get("pages", []):
                if page.get("missing") or page.get("invalid"):
                    missing.append(page.get("title"))
    if missing:
        raise HistsceneError(
            f"Commons category/categories {missing} do not exist; check the spelling at "
            "https://commons.wikimedia.org/wiki/Special:Categories"
        )


def category_files(client: HttpClient, url: str, name: str, depth: int) -> dict[int, str]:
    """{pageid: title} of files in a category and its sub-categories down to ``depth`` (cycles are safe)."""
    files: dict[int, str] = {}
    seen = set()
    frontier = [(category_title(name), 0)]
    while frontier:
        cat, d = frontier.pop(0)
        if cat in seen:
            continue
        seen.add(cat)
        params = {"list": "categorymembers", "cmtitle": cat, "cmtype": "file|subcat", "cmlimit": "500"}
        for data in _query(client, url, params, f"Commons members of {cat!r}"):
            members = (data.get("query") or {}).get("categorymembers")
            if not isinstance(members, list):
                raise SourceError(f"Commons members of {cat!r}: malformed response, no categorymembers list")
            for m in members:
                if m.get("ns") == FILE_NS and "pageid" in m:
                    files[int(m["pageid"])] = m.get("title", "")
                elif m.get("ns") == CATEGORY_NS and d < depth:
                    frontier.append((m["title"], d + 1))
    return files


def _ii_params(opts: CommonsOptions) -> dict:
    p = {
        "prop": "imageinfo",
        "iiprop": "url|size|mime|extmetadata|sha1",
        "iiextmetadatafilter": "|".join(EXTMETADATA),
    }
    if opts.thumb_width:
        p["iiurlwidth"] = str(opts.thumb_width)
    return p


def _collect_pages(data: dict, pages: dict[int, dict]) -> None:
    for page in (data.get("query") or {}).get("pages", []):
        if "pageid" not in page:
            continue
        got = pages.setdefault(int(page["pageid"]), {"title": page.get("title"), "imageinfo": []})
        got["imageinfo"] += page.get("imageinfo") or []


def imageinfo(client: HttpClient, url: str, pageids: list[int], opts: CommonsOptions) -> dict[int, dict]:
    pages: dict[int, dict] = {}
    for i in range(0, len(pageids), opts.batch):
        ids = "|".join(str(p) for p in pageids[i : i + opts.batch])
        for data in _query(client, url, {"pageids": ids, **_ii_params(opts)}, "Commons imageinfo"):
            _collect_pages(data, pages)
    return pages


def search_files(client: HttpClient, url: str, query: str, opts: CommonsOptions) -> dict[int, dict]:
    params = {
        "generator": "search",
        "gsrsearch": query,
        "gsrnamespace": str(FILE_NS),
        "gsrlimit": "50",
        **_ii_params(opts),
    }
    pages: dict[int, dict] = {}
    for data in _query(client, url, params, f"Commons search {query!r}"):
        _collect_pages(data, pages)
        if len(pages) >= opts.max_search_results:
            break
    return pages


def _meta(ext: dict, key: str) -> str | None:
    v = ext.get(key)
    return strip_html(v.get("value")) if isinstance(v, dict) else None


def candidate(pageid: int, page: dict, opts: CommonsOptions) -> tuple[dict | None, str | None]:
    """(candidate, None) or (None, reason) for one file page with its imageinfo."""
    infos = page.get("imageinfo") or []
    if not infos:
        return None, "no imageinfo (deleted or not a file)"
    ii = infos[0]
    if "url" not in ii:
        return None, "imageinfo without url"
    ext = ii.get("extmetadata") or {}
    title = page.get("title") or ""
    lat, lon = _meta(ext, "GPSLatitude"), _meta(ext, "GPSLongitude")
    use_thumb = bool(opts.thumb_width) and ii.get("thumburl") and (ii.get("width") or 0) > opts.thumb_width
    date = _meta(ext, "DateTimeOriginal")
    creator = _meta(ext, "Artist")
    extra = {
        "link": ii.get("descriptionurl"),
        "original_url": ii["url"],
        "credit": _meta(ext, "Credit"),
        "description": (_meta(ext, "ImageDescription") or "")[:500] or None,
        "original_width": ii.get("width"),
        "original_height": ii.get("height"),
        "original_size_bytes": ii.get("size"),
        "sha1": ii.get("sha1"),
    }
    cand = {
        "image_id": f"commons-{pageid}",
        "source_id": str(pageid),
        "url": ii.get("thumburl") if use_thumb else ii["url"],
        "expected_sha1": None if use_thumb else ii.get("sha1"),
        "licence_raw": _meta(ext, "LicenseShortName") or _meta(ext, "LicenseUrl"),
        "licence_url": _meta(ext, "LicenseUrl"),
        "creator": creator,
        "provider": "Wikimedia Commons",
        "title": _meta(ext, "ObjectName") or title.removeprefix("File:").rsplit(".", 1)[0],
        "date": date,
        "year": parse_year(date),
        "lat": float(lat) if lat and _is_float(lat) else None,
        "lon": float(lon) if lon and _is_float(lon) else None,
        "mime": ii.get("mime"),
        "width": ii.get("width"),
        "height": ii.get("height"),
        "extra": json.dumps(extra, sort_keys=True),
    }
    return cand, None


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def ingest(
    *, scene: SceneConfig, source: SourceConfig, layout: SceneLayout, overwrite: bool = False, dry_run: bool = False
) -> pd.DataFrame:
    """List, filter and download the scene's Commons files; manifest rows (role historic)."""
    where = f"scene {scene.name!r} sources[kind=commons].options"
    opts: CommonsOptions = base.parse_options(CommonsOptions, source, where)
    if not opts.categories and not opts.searches:
        raise HistsceneError(f"{where}: give categories and/or searches")
    base.check_credentials(scene)
    url = opts.base_url or API_URL
    client = HttpClient(opts.http)
    pages: dict[int, dict] = {}
    if opts.categories:
        check_categories(client, url, opts.categories)
        ids: dict[int, str] = {}
        for cat in opts.categories:
            ids.update(category_files(client, url, cat, opts.depth))
        log.info("Commons: %d files in %d categories (depth %d)", len(ids), len(opts.categories), opts.depth)
        pages.update(imageinfo(client, url, sorted(ids), opts))
    for q in opts.searches:
        for pid, page in search_files(client, url, q, opts).items():
            pages.setdefault(pid, page)
    cands, bad = [], []
    for pid in sorted(pages):
        c, reason = candidate(pid, pages[pid], opts)
        if c is None:
            bad.append({"image_id": f"commons-{pid}", "reason": reason})
        else:
            cands.append(c)
    return base.finish_ingest(
        source_kind="commons",
        role=base.resolved_role(source, "historic"),
        cands=cands,
        pre_rejected=bad,
        common=opts,
        scene=scene,
        layout=layout,
        client=client,
        dry_run=dry_run,
        overwrite=overwrite,
    )
