"""The remote sources (Mapillary, Europeana, Commons), filters, downloader, CLI verbs and dataset card.

Every client runs for real against a loopback HTTP server (tests/fixtures/api/loopback.py) that answers in
the shapes the APIs document (recorded in tests/fixtures/api/*.json).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import sys
from pathlib import Path

import pandas as pd
import pytest
from PIL import Image

from histscene import cli
from histscene.config import ConfigError, builtin_scenes, load_config, parse_scene_config
from histscene.layout import SceneLayout
from histscene.sources import base, commons, europeana, filters, mapillary
from histscene.sources.card import write_dataset_card
from histscene.sources.download import DownloadTask, download_all, safe_id, verify_image
from histscene.sources.http import HttpClient, HttpConfig, MissingCredentialError, RetryPolicy, redact

sys.path.insert(0, str(Path(__file__).parent / "fixtures" / "api"))
from loopback import Loopback, World, make_jpeg  # noqa: E402

TOKEN = "MLY|424242|secret-token-abcdef"
KEY = "eu-secret-key-98765"

FAST_HTTP = {
    "requests_per_second": 5000.0,
    "retry": {"max_retries": 14, "backoff_base_s": 0.001, "backoff_max_s": 0.004, "timeout_s": 0.3},
}
COMMON = {"http": FAST_HTTP, "filters": {"min_side_px": 200}, "download": {"progress": False, "workers": 4}}


def scene_dict(url: str, **over) -> dict:
    d = {
        "scene": {
            "name": "testgate",
            "origin": {"lat": 52.516275, "lon": 13.377704, "alt": 73.0},
            "area": {"radius_m": 150.0},
            "historic_before_year": 1960,
        },
        "sources": [
            {
                "kind": "mapillary",
                "role": "contemporary",
                "options": {
                    **COMMON,
                    "base_url": f"{url}/mapillary",
                    "limit": 5,
                    "max_tile_deg2": 0.00002,
                },
            },
            {
                "kind": "europeana",
                "role": "historic",
                "options": {**COMMON, "base_url": f"{url}/europeana", "queries": ["Tor"], "rows": 7},
            },
            {
                "kind": "commons",
                "role": "historic",
                "options": {**COMMON, "base_url": f"{url}/commons/w/api.php", "categories": ["Gate"], "depth": 2},
            },
        ],
    }
    d.update(over)
    return d


def make_scene(url: str, **over):
    return parse_scene_config(scene_dict(url, **over), "test scene")


@pytest.fixture
def keys(monkeypatch):
    monkeypatch.setenv("MAPILLARY_ACCESS_TOKEN", TOKEN)
    monkeypatch.setenv("EUROPEANA_API_KEY", KEY)


@pytest.fixture
def server():
    with Loopback(World(token=TOKEN, key=KEY)) as srv:
        yield srv


def ingest_all(scene, layout, **kw) -> dict[str, pd.DataFrame]:
    out = {}
    for s in scene.sources:
        mod = {"mapillary": mapillary, "europeana": europeana, "commons": commons}[s.kind]
        out[s.kind] = mod.ingest(scene=scene, source=s, layout=layout, **kw)
    return out


# --------------------------------------------------------------------------- filters


@pytest.mark.parametrize(
    "text,family,name",
    [
        ("http://creativecommons.org/licenses/by-sa/4.0/", "cc-by-sa", "CC BY-SA 4.0"),
        ("https://creativecommons.org/licenses/by/3.0/deed.de", "cc-by", "CC BY 3.0"),
        ("http://creativecommons.org/publicdomain/zero/1.0/", "cc0", "CC0 1.0"),
        ("http://creativecommons.org/publicdomain/mark/1.0/", "public-domain", "Public domain"),
        ("http://rightsstatements.org/vocab/InC/1.0/", "rs-inc", "RightsStatements InC"),
        ("CC-BY-SA-3.0-de", "cc-by-sa", "CC BY-SA 3.0"),
        ("cc by-sa 4.0", "cc-by-sa", "CC BY-SA 4.0"),
        ("CC BY-NC 2.0", "cc-by-nc", "CC BY-NC 2.0"),
        ("Public domain", "public-domain", "Public domain"),
        ("PD-old-100", "public-domain", "Public domain"),
        ("CC0", "cc0", "CC0 1.0"),
        ("All rights reserved", "unknown", "All rights reserved"),
        (None, "unknown", "unknown"),
    ],
)
def test_normalise_licence(text, family, name):
    lic = filters.normalise_licence(text)
    assert (lic.family, lic.name) == (family, name)


def test_allow_list_default_excludes_nc_and_in_copyright():
    allowed = filters.DEFAULT_LICENCES
    assert filters.licence_allowed(filters.normalise_licence("CC BY 4.0"), allowed)
    assert not filters.licence_allowed(filters.normalise_licence("CC BY-NC 4.0"), allowed)
    assert not filters.licence_allowed(filters.normalise_licence("http://rightsstatements.org/vocab/InC/1.0/"), allowed)


@pytest.mark.parametrize(
    "value,year",
    [("1905", 1905), (["1890", "1910"], 1910), ("circa 1900", 1900), ("1890-1910", 1910),
     ('<time class="dtstart" datetime="1923-05-01">1 May 1923</time>', 1923), ("unknown", None), (None, None),
     ("12345", None)],
)  # fmt: skip
def test_parse_year(value, year):
    assert filters.parse_year(value) == year


def test_dhash_near_duplicates_and_distinct():
    a = Image.open(io.BytesIO(make_jpeg(1)))
    smaller = a.resize((200, 150))
    recompressed = io.BytesIO()
    a.save(recompressed, "JPEG", quality=40)
    other = Image.open(io.BytesIO(make_jpeg(2)))
    ha = filters.dhash(a)
    assert filters.hamming(ha, filters.dhash(smaller)) <= 4
    assert filters.hamming(ha, filters.dhash(Image.open(recompressed))) <= 4
    assert filters.hamming(ha, filters.dhash(other)) > 12
    dup = filters.near_duplicate_groups({"b": ha, "a": filters.dhash(smaller), "c": filters.dhash(other)}, 6)
    assert dup == {"b": "a"}


def test_safe_id_blocks_path_traversal():
    for bad in ["../../etc/passwd", "/abs/path", "a/b\\c", "..", ".hidden", "x" * 400, "é€ü"]:
        s = safe_id(bad)
        assert "/" not in s and "\\" not in s and not s.startswith(".") and s not in ("", ".", "..")
        assert len(s) <= 150


def test_verify_image_rejects_truncated_and_html():
    good = make_jpeg(3)
    assert verify_image(good)[:2] == (320, 240)
    with pytest.raises(ValueError, match="not a complete image"):
        verify_image(good[: len(good) // 2])
    with pytest.raises(ValueError, match="not a complete image"):
        verify_image(b"<html>error</html>")


# --------------------------------------------------------------------------- http


def test_redact_and_retry_after():
    url = "https://api.europeana.eu/x?query=a&wskey=abc123&rows=1&access_token=MLY|1|2"
    r = redact(url, ["zzz"])
    assert "abc123" not in r and "MLY|1|2" not in r and "query=a" in r
    assert redact("token is s3cr3t!", ["s3cr3t!"]) == "token is REDACTED"
    from histscene.sources.http import retry_after_seconds

    assert retry_after_seconds("7") == 7.0
    assert retry_after_seconds("Wed, 21 Oct 2015 07:28:00 GMT", now=1445412470.0) == pytest.approx(10.0)
    assert retry_after_seconds("soon") is None


def test_backoff_is_seeded_exponential_and_honours_retry_after():
    pol = RetryPolicy(backoff_base_s=1.0, backoff_max_s=10.0, jitter=0.2, max_retry_after_s=30.0, seed=3)
    a = [HttpClient(HttpConfig(retry=pol)).backoff_s(i) for i in range(6)]
    b = [HttpClient(HttpConfig(retry=pol)).backoff_s(i) for i in range(6)]
    assert a == b  # seeded
    for i, d in enumerate(a):
        nominal = min(10.0, 2.0**i)
        assert 0.8 * nominal <= d <= 1.2 * nominal
    c = HttpClient(HttpConfig(retry=pol))
    assert c.backoff_s(0, retry_after_s=12.0) == 12.0
    assert c.backoff_s(0, retry_after_s=500.0) == 30.0


def test_client_retries_429_with_retry_after(server):
    server.world.faults.max_per_url = 3
    server.world.faults.kinds = ["429-retry-after"]
    slept = []
    client = HttpClient(
        HttpConfig(requests_per_second=1000, retry=RetryPolicy(max_retries=5, backoff_base_s=5.0)),
        sleep=slept.append,
    )
    tasks = [
        DownloadTask(image_id=f"m{i}", url=f"{server.url}/img/m{i}.jpg", dest_dir=Path("/nonexistent"))
        for i in range(4)
    ]
    for t in tasks:
        client.get_json("x", t.url.replace("/img/m", "/commons/w/api.php?titles=Category:Gate&x="))
    # Retry-After: 0 was honoured instead of the 5-s backoff
    assert slept and all(s == 0.0 for s in slept)
    assert server.world.faults.counts.get("429-retry-after", 0) == len(slept)


# --------------------------------------------------------------------------- sources end to end


def test_ingest_all_sources(server, keys, tmp_path):
    scene = make_scene(server.url)
    layout = SceneLayout.of(scene.name, tmp_path)
    out = ingest_all(scene, layout)
    m, e, c = out["mapillary"], out["europeana"], out["commons"]
    world = server.world
    # Mapillary: every non-panorama image exactly once, despite tiling and recursive splits
    expected = sorted(f"mapillary-{it['id']}" for it in world.mapillary if it["camera_type"] == "perspective")
    assert m["image_id"].tolist() == expected
    assert set(m["licence"]) == {"CC BY-SA 4.0"} and m["creator"].str.startswith("user").all()
    first = world.mapillary[0]
    row = m.set_index("image_id").loc["mapillary-1000"]
    assert row["lat"] == pytest.approx(first["computed_geometry"]["coordinates"][1])
    assert row["focal_px"] == pytest.approx(0.85 * 320)
    assert row["year"] == 2020 and row["role"] == "contemporary"
    # Europeana: PD / BY-SA / CC0 before 1960, not the in-copyright ones
    keep = [i for i, it in enumerate(world.europeana) if i % 4 != 3 and int(it["year"][0]) < 1960]
    assert e["image_id"].tolist() == sorted(f"europeana-2048128_item_{i}" for i in keep)
    assert (e["year"] < 1960).all() and set(e["role"]) == {"historic"}
    # Commons: recursive categories (cycle included), no NC licence, dates parsed
    keep_c = [i for i in range(25) if i % 3 != 2 and 1890 + 3 * i < 1960]
    assert c["image_id"].tolist() == sorted(f"commons-{5000 + i}" for i in keep_c)
    assert c["creator"].eq("Waldemar Titzenthaler").all()
    for df in out.values():
        for _, r in df.iterrows():
            data = layout.abs(r["path"]).read_bytes()
            assert hashlib.sha256(data).hexdigest() == r["sha256"]
        assert list(df.columns) == list(base.MANIFEST_COLUMNS)
    rej = json.loads(layout.raw_rejected("europeana").read_text())["rejected"]
    assert any("not in allowed" in r["reason"] for r in rej)
    rej_c = json.loads(layout.raw_rejected("commons").read_text())["rejected"]
    assert any("not before 1960" in r["reason"] for r in rej_c)  # Europeana filters by year server-side:
    assert any("YEAR%3A%5B1000+TO+1959%5D" in p for p, _ in world.requests if "europeana" in p)
    assert pd.read_parquet(layout.raw_manifest("commons")).equals(c)
    # a rerun touches no image URL (all resumed from the ledger)
    n_img = sum(p.startswith("/img/") for p, _ in world.requests)
    again = ingest_all(scene, layout)
    assert sum(p.startswith("/img/") for p, _ in world.requests) == n_img
    for k in out:
        assert again[k].equals(out[k])


def test_secrets_never_written_or_sent_elsewhere(server, keys, tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    server.world.faults.max_per_url = 2
    scene = make_scene(server.url)
    layout = SceneLayout.of(scene.name, tmp_path)
    ingest_all(scene, layout)
    write_dataset_card(scene, layout)
    for p in layout.dir.rglob("*"):
        if p.is_file():
            data = p.read_bytes()
            assert TOKEN.encode() not in data and KEY.encode() not in data, p
    assert TOKEN not in caplog.text and KEY not in caplog.text
    for path, headers in server.world.requests:
        assert TOKEN not in path and KEY not in path  # never in a URL
        if path.startswith("/img/"):  # never sent to the image hosts
            assert TOKEN not in json.dumps(headers) and KEY not in json.dumps(headers)


def test_wrong_key_error_is_redacted(server, monkeypatch, tmp_path):
    monkeypatch.setenv("MAPILLARY_ACCESS_TOKEN", TOKEN)
    monkeypatch.setenv("EUROPEANA_API_KEY", "wrong-key-777")
    scene = make_scene(server.url)
    with pytest.raises(ValueError) as err:
        europeana.ingest(scene=scene, source=scene.sources[1], layout=SceneLayout.of("x", tmp_path))
    assert "401" in str(err.value) and "wrong-key-777" not in str(err.value)  # the server echoes the key


def test_missing_keys_name_every_variable(server, monkeypatch, tmp_path):
    monkeypatch.delenv("MAPILLARY_ACCESS_TOKEN", raising=False)
    monkeypatch.delenv("EUROPEANA_API_KEY", raising=False)
    scene = make_scene(server.url)
    with pytest.raises(MissingCredentialError) as err:
        mapillary.ingest(scene=scene, source=scene.sources[0], layout=SceneLayout.of("x", tmp_path))
    msg = str(err.value)
    assert "MAPILLARY_ACCESS_TOKEN" in msg and "https://www.mapillary.com/dashboard/developers" in msg
    assert "EUROPEANA_API_KEY" in msg and "https://pro.europeana.eu/pages/get-api" in msg
    assert not (tmp_path / "x").exists()
    monkeypatch.setenv("EUROPEANA_API_KEY", KEY)
    with pytest.raises(MissingCredentialError) as err:
        commons.ingest(scene=scene, source=scene.sources[2], layout=SceneLayout.of("x", tmp_path))
    assert "MAPILLARY_ACCESS_TOKEN" in str(err.value) and "EUROPEANA_API_KEY" not in str(err.value)


def test_cli_manifests_dry_run_and_card(server, keys, tmp_path, capsys):
    cfg = tmp_path / "gate.toml"
    from histscene.config import dump_toml

    cfg.write_text(dump_toml(make_scene(server.url)))
    assert cli.main(["manifests", str(cfg), "--dry-run", "--root", str(tmp_path / "data")]) == 0
    out = capsys.readouterr().out
    assert "mapillary: 27 images (dry run" in out and "per decade:" in out and "1880s" in out
    layout = SceneLayout.of("testgate", tmp_path / "data")
    assert not layout.images_dir("historic").exists() and not layout.images_dir("contemporary").exists()
    assert not any(p.startswith("/img/") for p, _ in server.world.requests)
    assert cli.main(["dataset-card", str(cfg), "--root", str(tmp_path / "data")]) == 0
    text = layout.dataset_card.read_text()
    assert "| 27 |" in text and "mapillary-1000" in text and "user0" in text and "CC BY-SA 4.0" in text


def test_dataset_card_reads_splits(server, keys, tmp_path):
    scene = make_scene(server.url)
    layout = SceneLayout.of(scene.name, tmp_path)
    out = ingest_all(scene, layout)
    hist = sorted(out["europeana"]["image_id"].tolist() + out["commons"]["image_id"].tolist())
    from histscene.layout import write_json

    write_json(layout.splits, {"format": "histscene-splits/1", "scene": scene.name, "test": hist[:3],
                               "train": hist[3:], "targets": [], "how": {"test": "accepted in review"}})  # fmt: skip
    text = write_dataset_card(scene, layout).read_text()
    assert f"| 27 | {len(hist)} | 3 | {len(hist) - 3} |" in text
    for iid in hist + out["mapillary"]["image_id"].tolist():
        assert f"| {iid} |" in text


# --------------------------------------------------------------------------- bad input


def test_malformed_json_is_a_clear_error_and_writes_nothing(server, keys, tmp_path):
    server.world.malformed["/mapillary/"] = b'{"data": [{"id": "1", '
    scene = make_scene(server.url)
    layout = SceneLayout.of(scene.name, tmp_path)
    with pytest.raises(ValueError, match="malformed JSON"):
        mapillary.ingest(scene=scene, source=scene.sources[0], layout=layout)
    server.world.malformed["/mapillary/"] = b'{"images": []}'
    with pytest.raises(ValueError, match="no 'data' list"):
        mapillary.ingest(scene=scene, source=scene.sources[0], layout=layout)
    assert not layout.dir.exists()


def test_missing_fields_rejected_with_reasons(server, keys, tmp_path):
    w = server.world
    del w.mapillary[0]["geometry"], w.mapillary[0]["computed_geometry"]
    del w.europeana[0]["edmIsShownBy"]
    scene = make_scene(server.url)
    layout = SceneLayout.of(scene.name, tmp_path)
    out = ingest_all(scene, layout)
    assert "mapillary-1000" not in set(out["mapillary"]["image_id"])
    assert "europeana-2048128_item_0" not in set(out["europeana"]["image_id"])
    rej_m = {r["image_id"]: r["reason"] for r in json.loads(layout.raw_rejected("mapillary").read_text())["rejected"]}
    rej_e = {r["image_id"]: r["reason"] for r in json.loads(layout.raw_rejected("europeana").read_text())["rejected"]}
    assert rej_m["mapillary-1000"] == "no geometry" and rej_m["mapillary-1009"].startswith("panorama")
    assert rej_e["europeana-2048128_item_0"] == "no downloadable URL"


def test_licence_allow_list_is_configurable(server, keys, tmp_path):
    d = scene_dict(server.url)
    d["sources"] = [d["sources"][2]]
    d["sources"][0]["options"]["filters"] = {"min_side_px": 200, "licences": ["public-domain"]}
    scene = parse_scene_config(d, "t")
    df = commons.ingest(scene=scene, source=scene.sources[0], layout=SceneLayout.of("t", tmp_path))
    assert set(df["licence"]) == {"Public domain"}


def test_missing_commons_category(server, keys, tmp_path):
    d = scene_dict(server.url)
    d["sources"][2]["options"]["categories"] = ["Gate", "Does not exist"]
    scene = parse_scene_config(d, "t")
    with pytest.raises(ValueError, match=r"Category:Does not exist.*do not exist"):
        commons.ingest(scene=scene, source=scene.sources[2], layout=SceneLayout.of("t", tmp_path))
    assert not (tmp_path / "t").exists()


def test_empty_result_gives_an_empty_manifest(server, keys, tmp_path):
    server.world.europeana.clear()
    scene = make_scene(server.url)
    layout = SceneLayout.of(scene.name, tmp_path)
    df = europeana.ingest(scene=scene, source=scene.sources[1], layout=layout)
    assert len(df) == 0 and list(df.columns) == list(base.MANIFEST_COLUMNS)


def test_unknown_option_and_impossible_bbox(server, keys, tmp_path):
    d = scene_dict(server.url)
    d["sources"][0]["options"]["colour"] = "red"
    scene = parse_scene_config(d, "t")
    with pytest.raises(ConfigError, match="colour"):
        mapillary.ingest(scene=scene, source=scene.sources[0], layout=SceneLayout.of("t", tmp_path))
    d = scene_dict(server.url)
    d["sources"][0]["options"]["bbox"] = [13.38, 52.51, 13.37, 52.52]
    scene = parse_scene_config(d, "t")
    with pytest.raises(ValueError, match="impossible bounding box"):
        mapillary.ingest(scene=scene, source=scene.sources[0], layout=SceneLayout.of("t", tmp_path))
    d = scene_dict(server.url)
    d["scene"]["area"] = {"bbox": [13.38, 52.51, 13.37, 52.52]}
    with pytest.raises(ConfigError, match="impossible"):
        parse_scene_config(d, "t")
    assert not (tmp_path / "t").exists()


def test_mapillary_tiles_respect_area_limit():
    ts = mapillary.tiles((2.29, 48.87, 2.31, 48.88), 0.01 * 0.001)
    for x0, y0, x1, y1 in ts:
        assert (x1 - x0) * (y1 - y0) < 0.01 * 0.001
    assert sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in ts) == pytest.approx(0.02 * 0.01)


@pytest.mark.parametrize("name", ["arc-de-triomphe", "brandenburg-gate", "piazza-del-duomo"])
def test_paper_scenes_load(name):
    cfg = load_config(builtin_scenes()[name])
    kinds = {s.kind: s for s in cfg.sources}
    assert set(kinds) == {"mapillary", "europeana", "commons"}
    mapillary_opts = base.parse_options(mapillary.MapillaryOptions, kinds["mapillary"], name)
    assert base.parse_options(europeana.EuropeanaOptions, kinds["europeana"], name).queries
    assert base.parse_options(commons.CommonsOptions, kinds["commons"], name).categories
    x0, y0, x1, y1 = base.radius_bbox(cfg.origin.lat, cfg.origin.lon, mapillary_opts.radius_m)
    assert x0 < cfg.origin.lon < x1 and y0 < cfg.origin.lat < y1
    assert cfg.historic_before_year == 1960


def test_build_without_keys_names_variables(monkeypatch, tmp_path, capsys):
    monkeypatch.delenv("MAPILLARY_ACCESS_TOKEN", raising=False)
    monkeypatch.delenv("EUROPEANA_API_KEY", raising=False)
    rc = cli.main(["manifests", "brandenburg-gate", "--dry-run", "--root", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "MAPILLARY_ACCESS_TOKEN" in err and "EUROPEANA_API_KEY" in err
    assert "mapillary.com/dashboard/developers" in err and "pro.europeana.eu/pages/get-api" in err
    assert not (tmp_path / "brandenburg-gate").exists()


def test_download_all_rejects_bad_content_after_retries(server, tmp_path):
    server.world.images["bad.jpg"] = make_jpeg(7)[:900]  # always truncated
    client = HttpClient(HttpConfig(requests_per_second=1000, retry=RetryPolicy(max_retries=2, backoff_base_s=0.001)))
    tasks = [
        DownloadTask(image_id="bad", url=f"{server.url}/img/bad.jpg", dest_dir=tmp_path / "img"),
        DownloadTask(image_id="page", url=f"{server.url}/nowhere", dest_dir=tmp_path / "img"),
        DownloadTask(image_id="ok", url=f"{server.url}/img/m1.jpg", dest_dir=tmp_path / "img"),
    ]
    from histscene.sources.download import DownloadOptions

    res = download_all(tasks, client=client, ledger_path=tmp_path / "l.jsonl", root=tmp_path,
                       options=DownloadOptions(progress=False))  # fmt: skip
    assert "not a complete image" in res["bad"].error and "404" in res["page"].error and res["ok"].ok
    assert sorted(p.name for p in (tmp_path / "img").iterdir()) == ["ok.jpg"]


def test_duplicates_and_published_checksum(server, keys, tmp_path):
    w = server.world
    im = Image.open(io.BytesIO(w.images["c0.jpg"]))
    buf = io.BytesIO()
    im.resize((300, 225)).save(buf, "JPEG", quality=60)  # the same photo, rescaled and recompressed
    w.images["c1.jpg"] = buf.getvalue()
    w.images["c3.jpg"] = w.images["c0.jpg"]  # identical bytes under another URL
    for i in (1, 3):
        w.commons_pages[5000 + i]["imageinfo"][0]["sha1"] = hashlib.sha1(w.images[f"c{i}.jpg"]).hexdigest()
    w.commons_pages[5004]["imageinfo"][0]["sha1"] = "0" * 40  # published checksum that does not match
    d = scene_dict(server.url)
    d["sources"] = [d["sources"][2]]
    d["sources"][0]["options"]["http"] = {**FAST_HTTP, "retry": {**FAST_HTTP["retry"], "max_retries": 2}}
    scene = parse_scene_config(d, "t")
    layout = SceneLayout.of("t", tmp_path)
    df = commons.ingest(scene=scene, source=scene.sources[0], layout=layout)
    rej = {r["image_id"]: r["reason"] for r in json.loads(layout.raw_rejected("commons").read_text())["rejected"]}
    assert rej["commons-5001"] == "near-duplicate of commons-5000"
    assert rej["commons-5003"] == "identical bytes to commons-5000"
    assert "sha1 differs" in rej["commons-5004"]
    assert "commons-5000" in set(df["image_id"]) and not {"commons-5001", "commons-5003"} & set(df["image_id"])
    assert not list(layout.images_dir("historic").glob("commons-5004*"))


def test_key_is_not_sent_through_a_redirect(server, keys, tmp_path):
    d = scene_dict(server.url)
    d["sources"][1]["options"]["base_url"] = f"{server.url}/moved"
    scene = parse_scene_config(d, "t")
    with pytest.raises(ValueError, match="redirects elsewhere") as err:
        europeana.ingest(scene=scene, source=scene.sources[1], layout=SceneLayout.of("t", tmp_path))
    assert KEY not in str(err.value)
