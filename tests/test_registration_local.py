"""The local source carries a GPS CSV's panorama id into the manifest, where the reconstruct stage groups by it."""

import json

import numpy as np
import pandas as pd
from PIL import Image

from histscene.build import ingest
from histscene.build.rigs import duplicate_primary, pano_groups
from histscene.build.run import local_scene_config
from histscene.layout import SceneLayout


def test_pano_id_reaches_the_manifest_and_groups_frames(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "c").mkdir()
    (tmp_path / "h").mkdir()
    pixels = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
    for name in ("f0.png", "f1.png", "f2.png"):
        Image.fromarray((rng.random((48, 64, 3)) * 255).astype(np.uint8)).save(tmp_path / "c" / name)
    Image.fromarray(pixels).save(tmp_path / "c" / "f3.png")
    Image.fromarray(pixels).save(tmp_path / "c" / "f4.png")  # byte-identical to f3: a duplicate
    Image.fromarray(pixels).save(tmp_path / "h" / "old.png")
    pd.DataFrame(
        {
            "image": ["f0.png", "f1.png", "f2.png", "f3.png", "f4.png"],
            "lat": [46.52, 46.52, 46.5201, 46.5201, 46.5201],
            "lon": [6.626] * 5,
            "heading_deg": [0, 45, 0, "225:270", 90],  # an unparseable heading becomes missing
            "pano_id": ["A", "A", "B", "B", "B"],
        }
    ).to_csv(tmp_path / "gps.csv", index=False)
    cfg = local_scene_config("mine", contemporary=tmp_path / "c", historic=tmp_path / "h", gps=tmp_path / "gps.csv")
    layout = SceneLayout(tmp_path / "root" / "mine")
    summary = ingest.run(scene=cfg, layout=layout)
    assert summary["duplicates"] == 1  # f4 is set apart at ingest: every figure counts distinct images
    rejected = json.loads(layout.ingest_report.read_text())["rejected"]
    assert [(r["image_id"], r["duplicate_of"]) for r in rejected] == [("local-f4", "local-f3")]
    c = pd.read_parquet(layout.manifest("contemporary")).sort_values("source_id")
    assert [json.loads(e)["pano_id"] for e in c["extra"]] == ["A", "A", "B", "B"]
    assert np.isnan(c["compass_deg"].iloc[3]) and c["compass_deg"].iloc[2] == 0
    groups = pano_groups(c)
    paths = list(c["path"])
    assert groups[paths[0]] == groups[paths[1]] != groups[paths[2]] == groups[paths[3]]
    assert duplicate_primary(c) == {}
    copy = c.iloc[[3]].assign(path="images/contemporary/local-f4.png")  # a manifest written before ingest did this
    assert duplicate_primary(pd.concat([c, copy])) == {"images/contemporary/local-f4.png": paths[3]}
    h = pd.read_parquet(layout.manifest("historic"))
    assert h["extra"].isna().all()  # historic photos have no panorama
