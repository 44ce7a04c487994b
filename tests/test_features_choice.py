"""``features = "auto"``: the learned features where their published weights are installed, SIFT (warned) where not."""

import dataclasses
import hashlib
import json

import pytest

from histscene.build.learned import choice as choice_mod
from histscene.build.learned.weights import LEARNED_FILES
from histscene.build.pipeline import _digest, all_inputs, plan
from histscene.config import LearnedConfig, RegisterConfig, get_scene_config
from histscene.layout import SceneLayout, write_json


def _register(folder, **kw) -> RegisterConfig:
    return RegisterConfig(learned=LearnedConfig(weights_dir=str(folder)), **kw)


def _write_weights(folder):
    """Two stand-in checkpoint files under the published names; returns their SHA-256 by role."""
    folder.mkdir(parents=True, exist_ok=True)
    digests = {}
    for role, spec in LEARNED_FILES.items():
        data = f"{role} checkpoint".encode()
        (folder / spec.name).write_bytes(data)
        digests[role] = hashlib.sha256(data).hexdigest()
    return digests


@pytest.fixture
def published(monkeypatch, tmp_path):
    """Stand-in files whose digests are made the published ones (the real files are not on this machine)."""
    digests = _write_weights(tmp_path / "published")
    specs = {role: dataclasses.replace(spec, sha256=digests[role]) for role, spec in LEARNED_FILES.items()}
    monkeypatch.setattr(choice_mod, "LEARNED_FILES", specs)
    return tmp_path / "published"


def test_auto_without_weights_runs_sift_and_says_why(tmp_path):
    c = choice_mod.choose(_register(tmp_path / "empty"), "auto")
    assert (c.register, c.reconstruct("known_poses"), c.weights_installed) == ("sift", "sift", False)
    assert "histscene weights" in c.warning and str(tmp_path / "empty") in c.warning
    assert c.to_json()["requested_register"] == "auto"


def test_auto_with_the_published_weights_runs_the_learned_features(published):
    c = choice_mod.choose(_register(published), "auto")
    assert c.register == "sift+aliked-lightglue" and c.weights_installed and not c.warning
    assert c.reconstruct("known_poses") == "aliked-lightglue"
    assert c.reconstruct("incremental") == "sift"  # learned contemporary matching needs the known-pose mapper
    # explicit choices are used as given; register's sift keeps the model's SIFT tracks it needs
    assert choice_mod.choose(_register(published, features="sift"), "auto").reconstruct("known_poses") == "sift"
    assert choice_mod.choose(_register(published, naive=True), "auto").register == "sift"
    assert choice_mod.choose(_register(published, features="aliked-lightglue"), "sift").reconstruct("x") == "sift"


def test_auto_refuses_installed_weights_that_are_not_the_published_files(tmp_path):
    digests = _write_weights(tmp_path / "other")
    with pytest.raises(choice_mod.WeightsMismatch) as err:
        choice_mod.choose(_register(tmp_path / "other"), "auto")
    message = str(err.value)
    for role, spec in LEARNED_FILES.items():  # each file, the digest found and the published one
        assert str(tmp_path / "other" / spec.name) in message and digests[role] in message and spec.sha256 in message
    # naming the features explicitly runs them (recorded as unpublished by the matcher) without this check
    own = choice_mod.choose(_register(tmp_path / "other", features="aliked-lightglue"), "auto")
    assert own.register == "aliked-lightglue" and own.reconstruct("known_poses") == "aliked-lightglue"


def test_installing_the_weights_reruns_the_stages_whose_features_they_change(published, tmp_path, monkeypatch):
    """A scene built while the weights were absent: once they are installed, reconstruct and register (and what
    follows) would rerun, with the reason."""
    cfg = get_scene_config("demo-tiny")
    empty = tmp_path / "empty"
    cfg.build.register = dataclasses.replace(cfg.build.register, learned=LearnedConfig(weights_dir=str(empty)))
    layout = SceneLayout(tmp_path / "scene")
    before = all_inputs(cfg, layout)
    cfg.build.register = dataclasses.replace(cfg.build.register, learned=LearnedConfig(weights_dir=str(published)))
    after = all_inputs(cfg, layout)
    # the folder moved (a config change) and what it resolves to changed
    assert before["register"]["derived"] != after["register"]["derived"]
    assert before["filter"] == after["filter"]  # the target filter does not read the features
    # same config, the weights appear in the folder it names: only the derived input changes
    cfg.build.register = dataclasses.replace(cfg.build.register, learned=LearnedConfig(weights_dir=str(empty)))
    for stage in ("ingest", "reconstruct", "align", "register"):
        inputs = all_inputs(cfg, layout)[stage]
        write_json(layout.stage_marker(stage), {"stage": stage, "fingerprint": _digest(inputs), "inputs": inputs})
    assert [s.run for s in plan(cfg, layout, stages=["ingest", "reconstruct", "align", "register"])] == [False] * 4
    empty.mkdir()
    for spec in LEARNED_FILES.values():
        (empty / spec.name).write_bytes((published / spec.name).read_bytes())
    steps = {s.stage: s for s in plan(cfg, layout, stages=["ingest", "reconstruct", "align", "register"])}
    assert not steps["ingest"].run
    assert steps["reconstruct"].run and any("resolves to changed" in r for r in steps["reconstruct"].reasons)
    assert steps["register"].run
    assert json.loads(layout.stage_marker("ingest").read_text())["stage"] == "ingest"
