"""The build pipeline reruns a stage exactly when something it declares as an input changed, and every later
stage with it; `plan` (build --dry-run, status) says which stages would run and why.

The stages here are recording stand-ins for the real modules: what is tested is the pipeline's bookkeeping
(fingerprints, markers, invalidation) with the real stage declarations and the real scene config. Also: the
scene log takes COLMAP's lines."""

import dataclasses
import json
import logging
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from histscene.build import pipeline
from histscene.build.pipeline import STAGE_INPUTS, STAGES, build, plan, scene_log, upstream
from histscene.config import ConfigError, get_scene_config
from histscene.layout import SceneLayout

ALL = list(STAGES)


@pytest.fixture
def ran(monkeypatch):
    """Replace every stage module by one that records its name when it runs."""
    calls: list[str] = []

    def load(stage):
        return types.SimpleNamespace(run=lambda *, scene, layout, overwrite=False: calls.append(stage) or {"n": 1})

    monkeypatch.setattr(pipeline, "_load_stage", load)
    return calls


@pytest.fixture
def scene_and_layout(tmp_path):
    return get_scene_config("demo-tiny"), SceneLayout(tmp_path / "demo-tiny")


def _run(scene, layout, calls, **kw) -> list[str]:
    calls.clear()
    build(scene, layout, stages=ALL, **kw)
    return list(calls)


def _from(stage: str) -> list[str]:
    """What a build runs when ``stage`` must: the stage and the stages that read its outputs, in order."""
    return [s for s in ALL if s == stage or stage in upstream(s)]


def _reasons(scene, layout, stage) -> list[str]:
    return next(s.reasons for s in plan(scene, layout, stages=ALL) if s.stage == stage)


def _with_learned_keypoints_doubled(reg):
    """The register config with its ALIKED keypoint budget doubled, wherever the config keeps it (a nested
    [build.register.learned] table or a flat learned_* key)."""
    names = {f.name for f in dataclasses.fields(reg)}
    if "learned" in names:
        return dataclasses.replace(
            reg, learned=dataclasses.replace(reg.learned, max_keypoints=2 * reg.learned.max_keypoints)
        )
    return dataclasses.replace(reg, learned_max_keypoints=2 * reg.learned_max_keypoints)


def _register_field_reconstruct_does_not_read(reg) -> str:
    """A number field of [build.register] that only the register stage reads."""
    paths = [
        *STAGE_INPUTS["reconstruct"]["config"],
        *(p for *_, ps in STAGE_INPUTS["reconstruct"]["config_if"] for p in ps),
    ]
    read_by_reconstruct = {p.split(".")[-1] for p in paths if p.startswith("build.")}
    for f in dataclasses.fields(reg):
        value = getattr(reg, f.name)
        numeric = isinstance(value, int | float) and not isinstance(value, bool)
        if numeric and not any(f.name == r or f.name.startswith(f"{r}_") for r in read_by_reconstruct):
            return f.name
    raise AssertionError("no such field")


def test_a_second_build_runs_nothing(ran, scene_and_layout):
    scene, layout = scene_and_layout
    assert _run(scene, layout, ran) == ALL
    assert _run(scene, layout, ran) == []
    assert all(not s.run for s in plan(scene, layout, stages=ALL))
    marker = json.loads(layout.stage_marker("split").read_text())
    assert set(marker["inputs"]) == {"config", "files", "stages"} and "decisions" in marker["inputs"]["files"]


def test_learned_matching_settings_rerun_reconstruct(ran, scene_and_layout):
    """With learned features, reconstruct matches the contemporary frames with the register stage's
    learned-matcher settings; with SIFT it does not read them."""
    scene, layout = scene_and_layout
    scene.build.reconstruct = dataclasses.replace(scene.build.reconstruct, features="aliked-lightglue")
    _run(scene, layout, ran)
    scene.build.register = _with_learned_keypoints_doubled(scene.build.register)
    assert _reasons(scene, layout, "reconstruct") == ["config build.register.learned.max_keypoints changed"]
    assert _run(scene, layout, ran) == _from("reconstruct")
    # a setting of registering a photo (frames matched per photo) is not one of the features'
    reg = scene.build.register
    if "learned" in {f.name for f in dataclasses.fields(reg)}:
        scene.build.register = dataclasses.replace(
            reg, learned=dataclasses.replace(reg.learned, top_k=reg.learned.top_k + 1)
        )
        assert _reasons(scene, layout, "reconstruct") == []
        assert _reasons(scene, layout, "register") == ["config build.register changed"]
        _run(scene, layout, ran)
    scene.build.reconstruct = dataclasses.replace(scene.build.reconstruct, features="sift")
    _run(scene, layout, ran)
    scene.build.register = _with_learned_keypoints_doubled(scene.build.register)
    assert _run(scene, layout, ran) == _from("register")


def test_a_marker_keyed_by_a_whole_table_still_vouches_for_its_keys(ran, scene_and_layout, monkeypatch):
    """Markers written when reconstruct read all of [build.register.learned]: after STAGE_INPUTS narrowed to the
    learned features' keys, nothing reruns for the new keying alone. A build rewrites such markers in the new
    keying, so a later change of a key reconstruct does not read reruns only the stages that read it."""
    scene, layout = scene_and_layout
    scene.build.reconstruct = dataclasses.replace(scene.build.reconstruct, features="aliked-lightglue")
    decl = STAGE_INPUTS["reconstruct"]
    (cond, values, paths), *rest = decl["config_if"]
    whole = tuple(p for p in paths if not p.startswith("build.register.learned.")) + ("build.register.learned",)
    monkeypatch.setitem(STAGE_INPUTS, "reconstruct", {**decl, "config_if": ((cond, values, whole), *rest)})
    _run(scene, layout, ran)

    def keys() -> dict:
        return json.loads(layout.stage_marker("reconstruct").read_text())["inputs"]["config"]

    assert "build.register.learned" in keys()
    monkeypatch.setitem(STAGE_INPUTS, "reconstruct", decl)  # the narrowed declaration
    assert all(not s.run for s in plan(scene, layout, stages=ALL))
    assert "build.register.learned" in keys()  # planning writes nothing
    assert _run(scene, layout, ran) == []  # a build migrates the markers and runs nothing
    assert "build.register.learned" not in keys() and "build.register.learned.max_keypoints" in keys()
    assert all(not s.run for s in plan(scene, layout, stages=ALL))
    reg = scene.build.register
    if "learned" in {f.name for f in dataclasses.fields(reg)}:
        scene.build.register = dataclasses.replace(
            reg, learned=dataclasses.replace(reg.learned, top_k=reg.learned.top_k + 1)
        )
        assert _run(scene, layout, ran) == _from("register")


def test_a_register_only_setting_leaves_reconstruct_done(ran, scene_and_layout):
    scene, layout = scene_and_layout
    _run(scene, layout, ran)
    name = _register_field_reconstruct_does_not_read(scene.build.register)
    reg = scene.build.register
    scene.build.register = dataclasses.replace(reg, **{name: getattr(reg, name) + 1})
    # the stages that read the registration rerun; the target filter (it reads only the manifests) stays done
    assert _run(scene, layout, ran) == _from("register") == ["register", "validate", "split", "audit"]
    assert layout.stage_marker("filter").exists()
    # so does a rerun of the register stage alone (--only register): the filter's marker is left as it was
    _run(scene, layout, ran, only=["register"], overwrite=True)
    assert layout.stage_marker("filter").exists() and not layout.stage_marker("validate").exists()
    assert _run(scene, layout, ran) == ["validate", "split", "audit"]


def test_review_decisions_rerun_split(ran, scene_and_layout):
    scene, layout = scene_and_layout
    _run(scene, layout, ran)
    layout.decisions.parent.mkdir(parents=True, exist_ok=True)
    layout.decisions.write_text(json.dumps({"format": "x", "decisions": {"h1": {"decision": "reject"}}}))
    steps = {s.stage: s for s in plan(scene, layout, stages=ALL)}
    assert steps["split"].reasons == ["validation/decisions.json changed"]
    assert steps["audit"].reasons == ["inputs of split changed", "an earlier stage (split) runs"]
    assert not steps["validate"].run
    assert _run(scene, layout, ran) == ["split", "audit"]
    assert _run(scene, layout, ran) == []


def test_a_config_change_mid_chain_reruns_that_stage_and_every_one_reading_it(ran, scene_and_layout):
    scene, layout = scene_and_layout
    _run(scene, layout, ran)
    field = next(
        f.name for f in dataclasses.fields(scene.build.align) if isinstance(getattr(scene.build.align, f.name), float)
    )
    scene.build.align = dataclasses.replace(scene.build.align, **{field: getattr(scene.build.align, field) * 2 + 1})
    steps = plan(scene, layout, stages=ALL)
    assert [s.stage for s in steps if s.run] == _from("align") and "filter" not in _from("align")
    assert steps[ALL.index("align")].reasons == ["config build.align changed"]
    assert "an earlier stage (align) runs" in steps[ALL.index("split")].reasons
    assert _run(scene, layout, ran) == _from("align")
    # an interrupted stage (no marker) reruns with every one reading it, the others stay done
    layout.stage_marker("filter").unlink()
    assert _run(scene, layout, ran) == _from("filter") == ["filter", "split", "audit"]


def test_dry_run_writes_nothing_and_overwrite_says_so(ran, scene_and_layout):
    scene, layout = scene_and_layout
    steps = plan(scene, layout, stages=ALL)
    assert not layout.dir.exists() and ran == []
    assert steps[0].reasons == ["not run yet"]
    _run(scene, layout, ran)
    assert [s.reasons[0] for s in plan(scene, layout, stages=ALL, overwrite=True, only=["split"])] == ["--overwrite"]
    with pytest.raises(ConfigError, match="unknown build stage"):
        plan(scene, layout, stages=["ingest", "nope"])


def test_every_declared_input_exists():
    """A misspelt declaration would silently leave an input out of the fingerprint."""
    scene = get_scene_config("demo-tiny")
    data = scene.to_dict()
    build_fields = {f.name for f in dataclasses.fields(scene.build)}
    layout = SceneLayout(Path("/nonexistent"))
    assert list(STAGE_INPUTS) == ALL
    for i, (stage, decl) in enumerate(STAGE_INPUTS.items()):
        assert set(decl) - {"config_if", "derived"} == {"config", "stages", "files"}
        assert set(decl.get("derived", ())) <= set(pipeline.DERIVED), stage
        conditional = [(cond, paths) for cond, _, paths in decl.get("config_if", ())]
        assert set(decl["stages"]) <= set(ALL[:i]), stage  # only earlier stages
        for name in decl["files"]:
            assert isinstance(getattr(type(layout), name), property), name
        for path in [*decl["config"], *(p for cond, paths in conditional for p in (cond, *paths))]:
            if path == "build.validate" and "validate" not in build_fields:
                continue  # validate runs with ValidateConfig's defaults until [build.validate] exists
            assert pipeline._config_value(data, path) is not pipeline._MISSING, f"{stage}: {path}"


def test_colmap_lines_go_to_the_scene_log(tmp_path, capfd):
    path = tmp_path / "scene" / "build.log"
    worker = "import pycolmap; pycolmap.logging.info('a line of a worker process')"
    with scene_log(path):
        os.write(2, b"native stderr line\n")
        subprocess.run([sys.executable, "-c", worker], check=True)
        logging.getLogger("histscene.test").warning("a histscene message")
        print("to the terminal", file=sys.stderr)
    os.write(2, b"after the build\n")
    text = path.read_text()
    assert "native stderr line" in text and "a line of a worker process" in text and "a histscene message" in text
    err = capfd.readouterr().err
    assert "to the terminal" in err and "after the build" in err
    assert "native stderr line" not in err and "a line of a worker process" not in err
    assert "to the terminal" not in text
