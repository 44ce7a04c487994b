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
