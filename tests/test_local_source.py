"""The local source: own folders with and without GPS, and its bad-input messages; the ingest stage's checks
(nothing left behind by a refused first check, no usable historic photo, byte-identical copies, GPS counts)."""

import json
import logging
import shutil

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from histscene.build import ingest
from histscene.build.pipeline import build
from histscene.build.run import local_scene_config
from histscene.cli import main
from histscene.errors import HistsceneError
from histscene.layout import SceneLayout


def write_images(folder, names, seed=0):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for n in names:
        Image.fromarray((rng.random((64, 80, 3)) * 255).astype(np.uint8)).save(folder / n)


@pytest.fixture
def folders(tmp_path):
    write_images(tmp_path / "c", ["a.jpg", "b.jpg", "c.png"])
    write_images(tmp_path / "h", ["old 1.jpg", "old2.jpg"], seed=1)
    return tmp_path


def test_without_gps(folders):
    cfg = local_scene_config("mine", contemporary=folders / "c", historic=folders / "h", gps=None)
    layout = SceneLayout(folders / "root" / "mine")
    summary = ingest.run(scene=cfg, layout=layout)
    assert summary == {"rejected": 0, "duplicates": 0, "contemporary": 3, "historic": 2}
    c = pd.read_parquet(layout.manifest("contemporary"))
    assert c["lat"].isna().all()
    assert list(c["image_id"]) == ["local-a", "local-b", "local-c"]
    h = pd.read_parquet(layout.manifest("historic"))
    assert list(h["image_id"]) == ["local-old2", "local-old_1"]  # sorted, file-name safe
    assert all((layout.dir / p).exists() for p in h["path"])
    assert "non-metric" in cfg.title


def test_with_gps_and_unmatched_rows(folders, caplog):
    gps = folders / "gps.csv"
    gps.write_text("image,latitude,longitude,heading_deg\na.jpg,46.5,6.6,10\nb.jpg,46.5001,6.6001,20\nzz.jpg,1,2,3\n")
    cfg = local_scene_config("mine", contemporary=folders / "c", historic=folders / "h", gps=gps)
    assert cfg.origin.lat == pytest.approx((46.5 + 46.5001 + 1) / 3)
    layout = SceneLayout(folders / "root" / "mine")
    ingest.run(scene=cfg, layout=layout)
    c = pd.read_parquet(layout.manifest("contemporary")).set_index("image_id")
    assert c.loc["local-a", "lat"] == 46.5 and c.loc["local-b", "compass_deg"] == 20
    assert np.isnan(c.loc["local-c", "lat"])
    assert "zz.jpg" in caplog.text  # the unmatched GPS row is named


def test_gps_matching_nothing_is_an_error(folders):
    gps = folders / "gps.csv"
    gps.write_text("image,lat,lon\nnope.jpg,46.5,6.6\n")
    cfg = local_scene_config("mine", contemporary=folders / "c", historic=folders / "h", gps=gps)
    with pytest.raises(ValueError, match="no row matches"):
        ingest.run(scene=cfg, layout=SceneLayout(folders / "root" / "mine"))


def test_gps_bad_columns_and_values(folders):
    bad = folders / "bad.csv"
    bad.write_text("file,y\na.jpg,3\n")
    with pytest.raises(ValueError, match="no 'lat' column"):
        local_scene_config("m", contemporary=folders / "c", historic=folders / "h", gps=bad)
    bad.write_text("image,lat,lon\na.jpg,123,6\n")
    with pytest.raises(ValueError, match=r"line 2 \(a.jpg\)"):
        local_scene_config("m", contemporary=folders / "c", historic=folders / "h", gps=bad)


def test_missing_and_empty_folders(tmp_path, folders):
    cfg = local_scene_config("m", contemporary=tmp_path / "nope", historic=folders / "h", gps=None)
    with pytest.raises(FileNotFoundError, match="contemporary folder .*nope"):
        ingest.run(scene=cfg, layout=SceneLayout(tmp_path / "r" / "m"))
    (tmp_path / "empty").mkdir()
    cfg = local_scene_config("m", contemporary=folders / "c", historic=tmp_path / "empty", gps=None)
    with pytest.raises(ValueError, match="historic folder .*empty holds no images"):
        ingest.run(scene=cfg, layout=SceneLayout(tmp_path / "r" / "m"))


def test_truncated_image_is_rejected_with_its_name(folders):
    data = (folders / "c" / "b.jpg").read_bytes()
    (folders / "c" / "b.jpg").write_bytes(data[: len(data) // 2])
    (folders / "c" / "empty.jpg").write_bytes(b"")
    cfg = local_scene_config("m", contemporary=folders / "c", historic=folders / "h", gps=None)
    layout = SceneLayout(folders / "r" / "m")
    summary = ingest.run(scene=cfg, layout=layout)
    assert summary["contemporary"] == 2 and summary["rejected"] == 2
    rejected = json.loads(layout.ingest_report.read_text())["rejected"]
    assert {r["image_id"] for r in rejected} == {"local-b", "local-empty"}
    assert any("truncated" in r["reason"] for r in rejected)


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_a_gps_file_matching_no_image_leaves_no_scene_folder(folders, capsys):
    gps = folders / "gps.csv"
    gps.write_text("image,lat,lon\nnope.jpg,46.5,6.6\n")
    root = folders / "root"
    argv = ["build", "mine", "--root", str(root), "--contemporary", str(folders / "c"), "--historic"]
    assert main([*argv, str(folders / "h"), "--gps", str(gps)]) == 2
    err = capsys.readouterr().err
    assert "no row matches any contemporary image" in err and "Traceback" not in err
    assert not (root / "mine").exists()  # no config.toml, no copied images
    # the same for a folder that does not exist
    assert main([*argv, str(folders / "missing")]) == 2
    assert "historic folder" in capsys.readouterr().err and not (root / "mine").exists()


def test_no_readable_historic_photo_stops_at_ingest(folders):
    for p in (folders / "h").iterdir():
        _truncate(p)
    cfg = local_scene_config("mine", contemporary=folders / "c", historic=folders / "h", gps=None)
    layout = SceneLayout(folders / "root" / "mine")
    with pytest.raises(HistsceneError, match=r"no usable historic image among 2 \(see .*rejected.json\)"):
        build(cfg, layout, stages=["ingest", "reconstruct"])
    assert not layout.stage_marker("ingest").exists() and not layout.sfm_dir.exists()
    rejected = json.loads(layout.ingest_report.read_text())["rejected"]
    assert {r["image_id"] for r in rejected} == {"local-old_1", "local-old2"}


def test_the_gps_warning_counts_usable_images_only(folders, caplog):
    gps = folders / "gps.csv"
    gps.write_text("image,lat,lon\na.jpg,46.5,6.6\nb.jpg,46.5001,6.6001\n")
    _truncate(folders / "c" / "c.png")  # the one image without a position is unusable: no warning
    cfg = local_scene_config("mine", contemporary=folders / "c", historic=folders / "h", gps=gps)
    with caplog.at_level(logging.WARNING):
        summary = ingest.run(scene=cfg, layout=SceneLayout(folders / "r1" / "mine"))
    assert summary["contemporary"] == 2 and summary["rejected"] == 1
    assert "position" not in caplog.text  # neither "no position" nor "no GPS position"
    caplog.clear()
    write_images(folders / "c", ["d.jpg", "e.jpg"], seed=5)  # two usable images without a position
    with caplog.at_level(logging.WARNING):
        ingest.run(scene=cfg, layout=SceneLayout(folders / "r2" / "mine"))
    assert "2 of 4 usable contemporary image(s) of source local have no GPS position" in caplog.text


def test_byte_identical_files_count_once(folders):
    shutil.copyfile(folders / "c" / "a.jpg", folders / "c" / "z-copy.jpg")
    shutil.copyfile(folders / "h" / "old2.jpg", folders / "h" / "old2-again.jpg")
    cfg = local_scene_config("mine", contemporary=folders / "c", historic=folders / "h", gps=None)
    layout = SceneLayout(folders / "root" / "mine")
    summary = ingest.run(scene=cfg, layout=layout)
    assert summary == {"rejected": 2, "duplicates": 2, "contemporary": 3, "historic": 2}
    c = pd.read_parquet(layout.manifest("contemporary"))
    assert list(c["image_id"]) == ["local-a", "local-b", "local-c"] and c["sha256"].is_unique
    h = pd.read_parquet(layout.manifest("historic"))
    assert list(h["image_id"]) == ["local-old2", "local-old_1"]  # the first id in sorted order is kept
    rejected = {r["image_id"]: r for r in json.loads(layout.ingest_report.read_text())["rejected"]}
    assert rejected["local-z-copy"]["duplicate_of"] == "local-a"
    assert rejected["local-old2-again"]["duplicate_of"] == "local-old2"
    assert "byte-identical" in rejected["local-z-copy"]["reason"]


def test_a_file_in_both_roles_stays_in_both_with_a_warning(folders, caplog):
    shutil.copyfile(folders / "c" / "a.jpg", folders / "h" / "a-print.jpg")
    cfg = local_scene_config("mine", contemporary=folders / "c", historic=folders / "h", gps=None)
    with caplog.at_level(logging.WARNING):
        summary = ingest.run(scene=cfg, layout=SceneLayout(folders / "root" / "mine"))
    assert summary["duplicates"] == 0 and summary["historic"] == 3
    assert "local-a and local-a-print are the same file as contemporary and as historic image" in caplog.text
