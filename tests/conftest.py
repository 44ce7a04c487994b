"""Shared fixtures: one real build of the tiny demo with its neural scene, built once per test session.

The learned features' weights folder points at an empty folder for every test, so that ``features = "auto"``
resolves the same way (SIFT) whether or not the machine running the tests has `histscene weights` installed; a
test of the learned path writes its own checkpoints and names their folder.
"""

import os
import tempfile

import pytest

from histscene.layout import SceneLayout

os.environ["HISTSCENE_LIGHTGLUE_WEIGHTS"] = tempfile.mkdtemp(prefix="histscene-no-weights-")


@pytest.fixture(scope="session")
def tiny_neural(tmp_path_factory):
    """``demo-tiny`` built by the real pipeline (what `histscene build demo-tiny` runs), then
    `histscene neural demo-tiny --preset tiny`: its layout (a few minutes on 2 CPU cores)."""
    from histscene.build.run import build_scene
    from histscene.neural import build_neural_scene

    root = tmp_path_factory.mktemp("tiny-neural")
    build_scene("demo-tiny", root=root)
    layout = SceneLayout.of("demo-tiny", root)
    build_neural_scene(layout, "tiny", progress=False)
    return layout


def published_weights_folder():
    """The folder `histscene weights` installs into (torch's hub cache) when it holds the published ALIKED and
    LightGlue files, else None (the tests that need them are skipped, with that reason)."""
    from pathlib import Path

    import torch

    from histscene.build.learned.choice import WeightsMismatch, installed_weights
    from histscene.config import LearnedConfig, RegisterConfig

    folder = Path(torch.hub.get_dir()) / "checkpoints"
    try:
        _, ok = installed_weights(RegisterConfig(learned=LearnedConfig(weights_dir=str(folder))))
    except WeightsMismatch:
        ok = False
    return folder if ok else None


@pytest.fixture(scope="session")
def published_weights():
    folder = published_weights_folder()
    if folder is None:
        pytest.skip("the published ALIKED + LightGlue weights are not installed (`histscene weights`)")
    return folder
