"""The paper's Tables 2 and 4 as transcribed (shape, the paper's own source where present) and paper_tables.md."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
from test_evaluation import make_scene, perturb

from baselines.registry import BASELINES
from histscene.evaluation import DEFAULT_THRESHOLDS
from histscene.evaluation import paper as P

# the paper's LaTeX source (not part of the repository): HISTSCENE_PAPER_TEX=path/to/histrenerf.tex runs the
# check of the transcription against it; without it that test is skipped
PAPER_TEX = Path(os.environ.get("HISTSCENE_PAPER_TEX", "histrenerf.tex"))


def test_every_row_has_three_scenes_of_mte_mae_and_thirteen_recalls():
    assert len(P.TABLE2_MTE_MAE) == 12 and set(P.TABLE2_SETTING) == set(P.TABLE2_MTE_MAE)
    for row, by_scene in P.TABLE2_MTE_MAE.items():
        assert tuple(by_scene) == P.PAPER_SCENES, row
        for mte, mae in by_scene.values():
            assert 0 < mte < 100 and 0 <= mae <= 180, row  # metres, degrees
    assert len(P.TABLE4_RECALL_PCT) == 6
    n_rot, n_t = len(P.RECALL_ROTATION_DEG), len(P.RECALL_TRANSLATION_M)
    for row, by_scene in P.TABLE4_RECALL_PCT.items():
        assert tuple(by_scene) == P.PAPER_SCENES, row
        for values in by_scene.values():
            assert len(values) == n_rot + n_t == 13 and all(0 <= v <= 100 for v in values), row
            # cumulative recalls: never fall as a threshold grows
            for group in (values[:n_rot], values[n_rot:]):
                assert list(group) == sorted(group), row


def test_the_paper_thresholds_are_the_evaluator_s():
    assert DEFAULT_THRESHOLDS.rotation_deg == P.RECALL_ROTATION_DEG
    assert DEFAULT_THRESHOLDS.translation_m == P.RECALL_TRANSLATION_M


def test_every_paper_row_maps_to_a_registered_baseline():
    assert set(P.BASELINE_OF) == set(P.TABLE2_MTE_MAE) | set(P.TABLE4_RECALL_PCT)
    assert set(P.BASELINE_OF.values()) <= set(BASELINES)
    assert P.BASELINE_OF["HistReNeRF"] == P.BASELINE_OF["Emb. CycleGAN"] == "histrenerf"
    assert P.BASELINE_OF["HistReNeRF + iNeRF"] == "histrenerf+inerf"
    for row4, row2 in P.TABLE2_ROW_OF.items():
        assert P.BASELINE_OF[row4] == P.BASELINE_OF[row2]
    assert set(P.TABLE2_ROW_OF) == set(P.TABLE4_RECALL_PCT)


def _tex_block(tex: str, label: str, end: str) -> str:
    i = tex.index(f"\\label{{{label}}}")
    return tex[i : tex.index(end, i)]


def test_the_transcription_is_the_paper_s_source_number_for_number():
    if not PAPER_TEX.is_file():
        pytest.skip(f"{PAPER_TEX} (the paper's LaTeX source) is not on this machine")
    tex = PAPER_TEX.read_text()
    table2 = {}
    for line in _tex_block(tex, P.TABLE2_LABEL, "\\end{tabularx}").splitlines():
        if "\\textit{" not in line:
            continue
        cells = [c.strip() for c in line.split("\\\\")[0].split("&")]
        setting = re.sub(r"\\textit\{(.*)\}", r"\1", cells[1]).replace("---", "—")
        nums = [float(re.sub(r"\\textbf\{(.*)\}", r"\1", c).replace("°", "")) for c in cells[2:]]
        assert len(nums) == 6, line
        table2[cells[0]] = (setting, {sc: tuple(nums[2 * k : 2 * k + 2]) for k, sc in enumerate(P.PAPER_SCENES)})
    assert list(table2) == list(P.TABLE2_MTE_MAE)  # every row, in the paper's order
    for row, (setting, by_scene) in table2.items():
        assert P.TABLE2_SETTING[row] == setting and P.TABLE2_MTE_MAE[row] == by_scene, row
    table4, scene = {}, None
    for line in _tex_block(tex, P.TABLE4_LABEL, "\\end{tabular}").splitlines():
        if m := re.search(r"\\multirow\{\d+\}\{\*\}\{(\w+)\}", line):
            scene = m.group(1)
        if line.strip().startswith("&") and "\\heatcell{" in line:
            values = tuple(float(v) for v in re.findall(r"\\heatcell\{([\d.]+)\}", line))
            table4.setdefault(line.split("&")[1].strip(), {})[scene] = values
    assert table4 == P.TABLE4_RECALL_PCT and list(table4) == list(P.TABLE4_RECALL_PCT)
    header = _tex_block(tex, P.TABLE4_LABEL, "\\end{tabular}")
    assert "5° & 15° & 30° & 45° & 60° & 90° & & 0.5 & 1.0 & 2.5 & 4.0 & 5.0 & 7.5 & 10.0" in header


def test_publish_writes_the_paper_s_rows_beside_the_measured_ones(tmp_path, monkeypatch):
    """publish of two baselines on a synthetic scene (stand-in predictions): paper_tables.md pairs each paper
    row with its baseline's figures, "not run" where none ran, "no baseline" for a row without one."""
    from baselines import registry
    from baselines.publish import publish
    from histscene.layout import SceneLayout

    gt = make_scene(tmp_path / "root", n=6)
    moves = {"cyclegan": (0.5, 3.0), "munit+inerf": (2.0, 20.0)}

    def fake(name):
        shift, deg = moves[name]
        return lambda *, layout, split="test": registry.BaselineOutput(
            poses={q: perturb(p, [shift, 0, 0], deg) for q, p in gt.items()}
        )

    monkeypatch.setattr(registry, "get_baseline", fake)
    monkeypatch.setitem(P.BASELINE_OF, "Img. UNIT", None)  # a row that no registered baseline implements
    out = tmp_path / "lb"
    res = publish(SceneLayout.of("demo", tmp_path / "root"), out, names=list(moves))
    assert "paper_tables.md" in res["files"]
    md = (out / "paper_tables.md").read_text()
    assert "the paper's own numbers on its own data (its scenes Arc, Brandenburg, Duomo)" in md
    assert "on the published scene (demo)" in md
    assert "paper: Arc MTE (m)" in md and "measured: demo MTE (m)" in md and "measured: demo MAE (°)" in md
    rows = {line.split(" | ")[0].removeprefix("| "): line for line in md.splitlines() if "| Historic —" in line}
    assert rows["Img. CycleGAN"].endswith("| 7.179 | 88.6 | 4.809 | 25.6 | 1.799 | 72.3 | 0.500 | 3.0 | 100.0 |")
    munit_inerf = "| 8.686 | 124.7 | 7.441 | 38.3 | 3.238 | 119.1 | 2.000 | 20.0 | 100.0 |"
    assert rows["Img. MUNIT + iNeRF"].endswith(munit_inerf)
    assert rows["Img. CUT"].endswith("| not run | not run | not run |")
    assert rows["HistReNeRF"].endswith("| not run | not run | not run |")
    assert rows["Img. UNIT"].endswith("| no baseline | no baseline | no baseline |")
    assert len(rows) == len(P.TABLE2_MTE_MAE)
    # Table 4: the paper's three scenes, then the measured row of the same method
    cyc = [line for line in md.splitlines() if "| Img. CycleGAN | cyclegan |" in line]
    assert cyc[0].startswith("| paper | Arc |") and cyc[0].endswith("| 0.0 | 0.0 | 0.0 | 11.5 | 26.9 | 65.4 | 80.8 |")
    # 0.5 m, 3°: within every angular threshold and every translation threshold from 0.5 m
    assert cyc[3].startswith("| measured | demo |") and cyc[3].endswith(" | 100.0" * 13 + " |")
    assert any(line.startswith("| measured | demo | Img. CUT | cut | not run |") for line in md.splitlines())
    readme = (out / "README.md").read_text()
    assert "[paper_tables.md](paper_tables.md)" in readme and "its scenes Arc, Brandenburg, Duomo" in readme


def test_publish_with_another_backbone_adds_tagged_rows_beside_the_earlier_ones(tmp_path, monkeypatch):
    """publish --backbone: the neural baselines get the backbone and rows named <name>@<backbone>, the others keep
    their names and get none, and the tables hold the rows of the earlier publish too."""
    from baselines import registry
    from baselines.publish import publish
    from histscene.evaluation import load_predictions
    from histscene.layout import SceneLayout

    gt = make_scene(tmp_path / "root", n=6)
    seen = []

    def fake(name):
        def predict(*, layout, split="test", **options):
            seen.append((name, options))
            shift = 3.0 if options.get("backbone") == "xfeat" else 1.0
            return registry.BaselineOutput(poses={q: perturb(p, [shift, 0, 0], 0.0) for q, p in gt.items()})

        return predict

    monkeypatch.setattr(registry, "get_baseline", fake)
    layout, out = SceneLayout.of("demo", tmp_path / "root"), tmp_path / "lb"
    publish(layout, out, names=["cyclegan"])
    publish(layout, out, names=["cyclegan", "sift_pnp"], backbone="xfeat")
    assert seen == [("cyclegan", {}), ("cyclegan", {"backbone": "xfeat"}), ("sift_pnp", {})]
    assert sorted(p.name for p in (out / "summaries").iterdir()) == ["cyclegan", "cyclegan@xfeat", "sift_pnp"]
    assert load_predictions(layout.dir / "predictions" / "cyclegan@xfeat.json").method == "cyclegan@xfeat"
    rows = {line.split(" | ")[0].removeprefix("| "): line.split(" | ")[1] for line in
            (out / "README.md").read_text().splitlines() if line.startswith("| cyclegan")}  # fmt: skip
    assert rows == {"cyclegan": "**1.000**", "cyclegan@xfeat": "3.000"}  # best in bold


def test_baseline_run_with_a_backbone_names_the_method_and_refuses_a_baseline_without_one(
    tmp_path, monkeypatch, capsys
):
    from baselines import registry
    from histscene.cli import main
    from histscene.evaluation import load_predictions

    gt = make_scene(tmp_path / "root", n=4)
    seen = []

    def fake(name):
        def predict(*, layout, split="test", **options):
            seen.append((name, options))
            return registry.BaselineOutput(poses=dict(gt))

        return predict

    monkeypatch.setattr(registry, "get_baseline", fake)
    root = str(tmp_path / "root")
    assert main(["baseline", "run", "no_adaptation", "demo", "--root", root, "--backbone", "xfeat"]) == 0
    assert seen == [("no_adaptation", {"backbone": "xfeat"})]
    pred = tmp_path / "root" / "demo" / "predictions" / "no_adaptation@xfeat.json"
    assert load_predictions(pred).method == "no_adaptation@xfeat"
    assert main(["baseline", "run", "sift_pnp", "demo", "--root", root, "--backbone", "xfeat"]) != 0
    assert "'sift_pnp' uses no patch backbone" in capsys.readouterr().err
    assert len(seen) == 1  # refused before running
