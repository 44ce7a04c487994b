"""A scene whose SfM finds no model stops cleanly: a message naming the scene, no half-written model."""

import numpy as np
from PIL import Image

from histscene.cli import main


def test_featureless_photos_give_a_clear_error_and_no_model(tmp_path, capsys):
    for role, n in (("c", 4), ("h", 1)):
        (tmp_path / role).mkdir()
        for i in range(n):
            grey = np.full((120, 160), 90 + 10 * i, np.uint8)  # uniform: no SIFT feature at all
            Image.fromarray(grey).save(tmp_path / role / f"{role}{i}.jpg")
    root = tmp_path / "root"
    code = main(["build", "blank", "--root", str(root), "--contemporary", str(tmp_path / "c"),
                 "--historic", str(tmp_path / "h")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2
    assert "scene blank: SfM produced no model" in err and "Traceback" not in err
    scene = root / "blank"
    assert (scene / "stages" / "ingest.done.json").exists()  # the finished stage is kept ...
    assert not (scene / "stages" / "reconstruct.done.json").exists()  # ... the failed one has no marker
    assert not (scene / "sfm" / "model").exists()
    assert not list((scene / "sfm").glob("tmp*"))  # no staging folder left behind
