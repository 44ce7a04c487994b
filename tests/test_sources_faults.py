"""Reliability of the remote sources and the downloader under injected faults, kills and resumes."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest

from histscene.layout import SceneLayout
from histscene.sources import commons, europeana, mapillary
from histscene.sources.download import DownloadOptions, DownloadTask, Ledger, download_all
from histscene.sources.http import HttpClient, HttpConfig, RetryPolicy

sys.path.insert(0, str(Path(__file__).parent / "fixtures" / "api"))
from loopback import FAULTS, Loopback, World  # noqa: E402
from test_sources import KEY, TOKEN, make_scene  # noqa: E402

MODULES = {"mapillary": mapillary, "europeana": europeana, "commons": commons}


@pytest.fixture
def keys(monkeypatch):
    monkeypatch.setenv("MAPILLARY_ACCESS_TOKEN", TOKEN)
    monkeypatch.setenv("EUROPEANA_API_KEY", KEY)


def run_all(scene, layout) -> dict[str, pd.DataFrame]:
    return {s.kind: MODULES[s.kind].ingest(scene=scene, source=s, layout=layout) for s in scene.sources}


def check_folder(layout: SceneLayout, manifests: dict[str, pd.DataFrame]) -> None:
    """Every file on disk is in a manifest with its checksum; no temporary file remains."""
    listed = {}
    for df in manifests.values():
        for _, r in df.iterrows():
            listed[r["path"]] = r["sha256"]
    on_disk = {layout.rel(p) for p in (layout.dir / "images").rglob("*") if p.is_file()}
    leftovers = [p for p in layout.dir.rglob("*") if p.name.endswith((".part", ".tmp")) or p.name.startswith(".")]
    assert not leftovers, leftovers
    assert set(listed) <= on_disk
    for rel, sha in listed.items():
        assert hashlib.sha256(layout.abs(rel).read_bytes()).hexdigest() == sha, rel


def test_faulty_run_equals_fault_free_run(keys, tmp_path):
    world = World(n_mapillary=70, n_europeana=50, n_commons=50, token=TOKEN, key=KEY)
    with Loopback(world) as srv:
        scene = make_scene(srv.url)
        for src in scene.sources:  # read timeouts cost the client its whole timeout: keep it short
            src.options["http"] = {**src.options["http"], "retry": {**src.options["http"]["retry"], "timeout_s": 0.15}}
        clean_layout = SceneLayout.of(scene.name, tmp_path / "clean")
        clean = run_all(scene, clean_layout)
        assert sum(len(df) for df in clean.values()) > 90

        world.faults.max_per_url = 4
        world.faults.seed = 11
        world.faults.timeout_sleep_s = 0.25  # the client gives up reading after 0.15 s
        faulty_layout = SceneLayout.of(scene.name, tmp_path / "faulty")
        faulty = run_all(scene, faulty_layout)
        counts = dict(world.faults.counts)
        assert world.faults.total >= 200, counts
        assert set(counts) == set(FAULTS), counts  # every kind of fault was exercised
        for k in clean:
            pd.testing.assert_frame_equal(faulty[k], clean[k])
        check_folder(faulty_layout, faulty)

        # resume after local damage: a changed file and a deleted one are fetched again, nothing else
        m = faulty["mapillary"]
        changed, deleted = faulty_layout.abs(m["path"].iloc[0]), faulty_layout.abs(m["path"].iloc[1])
        changed.write_bytes(changed.read_bytes()[:-10] + b"0123456789")
        deleted.unlink()
        world.requests.clear()
        world.faults.seed = 12  # fresh faults on the resume too
        world.faults.served.clear()
        world.faults._plans.clear()
        again = run_all(scene, faulty_layout)
        fetched = {p.split("?")[0] for p, _ in world.requests if p.startswith("/img/")}
        want = {"/img/" + Path(u).name for u in m["url"].iloc[:2]}
        assert fetched == want
        for k in clean:
            pd.testing.assert_frame_equal(again[k], clean[k])
        check_folder(faulty_layout, again)


KILL_SCRIPT = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from histscene.sources.download import DownloadOptions, DownloadTask, download_all
    from histscene.sources.http import HttpClient, HttpConfig
    url, root, n = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
    tasks = [DownloadTask(image_id=f"img{i:03d}", url=f"{url}/img/m{i}.jpg", dest_dir=root / "images")
             for i in range(n)]
    download_all(tasks, client=HttpClient(HttpConfig(requests_per_second=1000)), ledger_path=root / "ledger.jsonl",
                 root=root, options=DownloadOptions(workers=2, progress=False))
    """
)


def test_killed_run_resumes_with_only_missing_files(tmp_path):
    n = 40
    world = World(n_mapillary=n, n_europeana=0, n_commons=0)
    world.slow_images_s = 0.05
    with Loopback(world) as srv:
        proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, srv.url, str(tmp_path), str(n)])
        ledger = tmp_path / "ledger.jsonl"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if ledger.exists() and len(ledger.read_text().splitlines()) >= 8:
                break
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        done_before = {p.stem for p in (tmp_path / "images").glob("*.jpg")}
        assert 8 <= len(done_before) < n  # killed mid-run
        world.requests.clear()
        world.slow_images_s = 0.0
        tasks = [
            DownloadTask(image_id=f"img{i:03d}", url=f"{srv.url}/img/m{i}.jpg", dest_dir=tmp_path / "images")
            for i in range(n)
        ]
        client = HttpClient(HttpConfig(requests_per_second=1000, retry=RetryPolicy(backoff_base_s=0.001)))
        res = download_all(tasks, client=client, ledger_path=ledger, root=tmp_path,
                           options=DownloadOptions(progress=False))  # fmt: skip
    fetched = {f"img{int(Path(p).stem[1:]):03d}" for p, _ in world.requests}
    assert fetched == {t.image_id for t in tasks} - done_before
    assert all(r.ok for r in res.values())
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == [f"img{i:03d}.jpg" for i in range(n)]
    entries = Ledger(ledger).entries
    for t in tasks:
        data = (tmp_path / "images" / f"{t.image_id}.jpg").read_bytes()
        assert hashlib.sha256(data).hexdigest() == res[t.image_id].sha256 == entries[t.image_id]["sha256"]
        assert data == world.images[Path(t.url).name]


def test_torn_ledger_line_is_ignored(tmp_path):
    p = tmp_path / "l.jsonl"
    p.write_text(json.dumps({"image_id": "a", "sha256": "x"}) + "\n" + '{"image_id": "b", "sha')
    assert set(Ledger(p).entries) == {"a"}
