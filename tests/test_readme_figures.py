"""The README's measured figures are what tools/readme_figures.py generates from benchmark/results/, and the
published leaderboard and Table 3 agree with the results files they were measured into."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import readme_figures  # noqa: E402

from histscene.review.table3 import to_markdown  # noqa: E402


def test_the_readme_shows_the_figures_of_the_results_files():
    readme = (REPO / "README.md").read_text()
    generated = readme_figures.with_section(readme, readme_figures.measured_section())
    assert readme == generated, "README.md's measured figures are stale: run python tools/readme_figures.py"


def test_a_changed_results_file_changes_the_readme_and_check_fails(tmp_path, capsys):
    results = tmp_path / "results"
    shutil.copytree(REPO / "benchmark" / "results", results)
    build = json.loads((results / "build_demo.json").read_text())
    build["wall_s"] = 987.6
    (results / "build_demo.json").write_text(json.dumps(build))
    neural = json.loads((results / "neural_demo_cpu_real-build.json").read_text())
    neural["ray_cache"]["median_normal_error_deg"] = 33.33
    (results / "neural_demo_cpu_real-build.json").write_text(json.dumps(neural))
    section = readme_figures.measured_section(results)
    assert "**987.6 s** end to end" in section and "median normal error of 33.3°" in section
    readme = tmp_path / "README.md"
    shutil.copy(REPO / "README.md", readme)
    args = ["--readme", str(readme), "--results", str(results)]
    assert readme_figures.main(["--check", *args]) == 1
    assert "+**`histscene build demo`**" in capsys.readouterr().err  # the diff shows the generated line
    assert readme_figures.main(args) == 0 and readme_figures.main(["--check", *args]) == 0
    (results / "features.json").unlink()
    with pytest.raises(FileNotFoundError, match="features.json"):
        readme_figures.measured_section(results)


def test_the_section_needs_its_markers():
    with pytest.raises(ValueError, match="expected one"):
        readme_figures.with_section("# a README without markers\n", "x")


def test_the_published_leaderboard_and_table3_are_those_of_the_results_files():
    board = json.loads((REPO / "benchmark" / "results" / "leaderboard_demo.json").read_text())
    published = pd.read_csv(REPO / "leaderboards" / "results.csv")
    published = published[published.scene == board["scene"]].set_index("method")
    assert sorted(published.index) == sorted(board["methods"])
    for method, v in board["methods"].items():
        row = published.loc[method]
        assert (row.queries, row.localised) == (v["queries"], v["localised"]), method
        assert row.mte == pytest.approx(v["mte_m"], rel=1e-5) and row.mae_deg == pytest.approx(v["mae_deg"], rel=1e-5)
    table3 = json.loads((REPO / "benchmark" / "results" / "table3_demo.json").read_text())
    assert (REPO / "leaderboards" / "table3.md").read_text() == to_markdown(table3["rows"])
