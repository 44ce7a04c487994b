"""Hostile input and scale: every case gets a clear message or a correct score, never a traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_evaluation import make_scene, perturb

from histscene.cli import main
from histscene.evaluation import PredictionsError, evaluate, format_summary, load_predictions, parse_predictions
from histscene.evaluation import metrics as M
from histscene.evaluation.leaderboard import build_leaderboard, latex_table2
from histscene.evaluation.text import TEX_SPECIALS, terminal, tex

REPO = Path(__file__).resolve().parents[1]
Q = "demo/demo-h000"


def doc(entries=None, **top):
    d = {"format": "histscene-predictions/1", "method": "m", "predictions": entries or {}}
    d.update(top)
    return d


def strict_loads(text: str):
    def refuse(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


# --------------------------------------------------------------------------- bootstrap in chunks


def test_chunked_bootstrap_draws_the_same_resamples_as_one_draw():
    whole = np.random.default_rng(4).integers(0, 37, size=(300, 37))
    chunks = list(M.bootstrap_indices(37, 300, 4, chunk_cells=37 * 7))
    assert len(chunks) == 43 and max(len(c) for c in chunks) == 7
    np.testing.assert_array_equal(np.concatenate(chunks), whole)


def test_bootstrap_intervals_do_not_depend_on_the_chunk_size():
    import dataclasses

    rng = np.random.default_rng(1)
    t, r = rng.exponential(3, 200), rng.exponential(30, 200)
    t[::9] = r[::9] = np.nan
    small = dataclasses.replace(M.DEFAULT_THRESHOLDS, bootstrap_chunk_cells=500)
    assert M.score_errors(t, r, small)["ci95"] == M.score_errors(t, r)["ci95"]


def test_bootstrap_sums_match_direct_resampling():
    rng = np.random.default_rng(3)
    values = rng.normal(size=(50, 2))
    flags = rng.random((50, 5)) < 0.4
    sums, counts = M.bootstrap_sums(values, flags, samples=30, seed=9, chunk_cells=120)
    idx = np.random.default_rng(9).integers(0, 50, size=(30, 50))
    np.testing.assert_allclose(sums, values[idx].sum(axis=1), rtol=1e-12)
    np.testing.assert_array_equal(counts, flags[idx].sum(axis=1))


# --------------------------------------------------------------------------- strict JSON


@pytest.mark.parametrize("value", [1e308, -1e308, 1.7e308, 2e9])
def test_huge_translation_is_refused_not_scored_to_infinity(value):
    with pytest.raises(PredictionsError, match=r"tvec: \|component\|.*above 1e\+09"):
        parse_predictions(json.dumps(doc({Q: {"qvec_wxyz": [1, 0, 0, 0], "tvec": [value, 0, 0]}})))


def test_largest_allowed_translation_scores_to_strict_json(tmp_path):
    gt = make_scene(tmp_path / "root", n=2)
    entries = {q: {"qvec_wxyz": list(p.qvec_wxyz), "tvec": [1e9, -1e9, 1e9]} for q, p in gt.items()}
    (tmp_path / "p.json").write_text(json.dumps(doc(entries)))
    s = evaluate(tmp_path / "p.json", root=tmp_path / "root", out_dir=tmp_path / "o")
    assert np.isfinite(s["scenes"]["demo"]["mte"])
    strict_loads((tmp_path / "o" / "summary.json").read_text())


@pytest.mark.parametrize(
    "meta,where",
    [
        ('{"a": NaN}', "metadata['a']"),
        ('{"x": [1, {"y": Infinity}]}', "metadata['x'][1]['y']"),
        ('{"z": -Infinity}', "metadata['z']"),
        ('{"big": 1e999}', "metadata['big']"),
        ('{"n": ' + "9" * 400 + "}", "metadata['n']: integer of 400 digits"),
    ],
)
def test_non_finite_metadata_is_refused(meta, where):
    text = '{"format": "histscene-predictions/1", "method": "m", "metadata": ' + meta + ', "predictions": {}}'
    with pytest.raises(PredictionsError) as exc:
        parse_predictions(text)
    assert where in str(exc.value)


def test_summary_and_cli_json_are_strict(tmp_path, capsys):
    gt = make_scene(tmp_path / "root", n=3)
    write = {q: perturb(p, [0.1, 0, 0], 1) for q, p in gt.items()}
    from histscene.evaluation import write_predictions

    write_predictions(tmp_path / "p.json", "m", dict(list(write.items())[:1]), metadata={"v": 1.5})
    assert main(["eval", str(tmp_path / "p.json"), "--root", str(tmp_path / "root"), "--json"]) == 0
    printed = capsys.readouterr().out
    strict_loads(printed)
    strict_loads((tmp_path / "p-eval" / "summary.json").read_text())  # None where a metric is undefined


# --------------------------------------------------------------------------- names, terminal, LaTeX


@pytest.mark.parametrize("key", ["./demo-h000", "../demo-h000", "demo/..", "demo/.", "../..", "demo/../x"])
def test_dot_scene_names_and_ids_are_refused(key):
    with pytest.raises(PredictionsError, match="neither"):
        parse_predictions(json.dumps(doc({key: {"failed": True}})))


@pytest.mark.parametrize("scene", [".", "..", "a/b", ""])
def test_dot_scene_option_is_refused(tmp_path, scene):
    make_scene(tmp_path / "root", n=1)
    (tmp_path / "p.json").write_text(json.dumps(doc({Q: {"failed": True}})))
    with pytest.raises(ValueError, match="scene name"):
        evaluate(tmp_path / "p.json", root=tmp_path / "root", scene=scene)


def test_dotted_names_that_stay_inside_are_fine():
    p = parse_predictions(json.dumps(doc({"demo.v2/..h0": {"failed": True}, "a...b/x.": {"failed": True}})))
    assert p.scenes == ["a...b", "demo.v2"]


def test_control_characters_in_method_are_escaped_for_the_terminal(tmp_path, capsys):
    gt = make_scene(tmp_path / "root", n=2)
    method = "evil\x1b[2J\x1b]0;title\x07\r\u202eend\x00"
    (tmp_path / "p.json").write_text(json.dumps(doc(dict.fromkeys(gt, {"failed": True}), method=method)))
    assert main(["eval", str(tmp_path / "p.json"), "--root", str(tmp_path / "root")]) == 0
    out = capsys.readouterr().out
    assert not any(ord(c) < 32 and c != "\n" or c in "\x7f\u202e" for c in out)
    assert "evil\\x1b[2J" in out and "\\u202eend\\x00" in out
    s = json.loads((tmp_path / "p-eval" / "summary.json").read_text())
    assert s["method"] == method  # the data keeps the name exactly; only its display is escaped
    assert terminal("a\tb") == "a\\tb"


def test_latex_escaping_covers_every_special_character():
    nasty = "a$b{c}d^e~f_g%h&i#j\\k<l>m|n"
    out = tex(nasty)
    rest = out
    for rep in sorted(TEX_SPECIALS.values(), key=len, reverse=True):
        rest = rest.replace(rep, "")
    assert not set(rest) & set(TEX_SPECIALS), rest
    assert out.startswith(r"a\$b\{c\}d\textasciicircum{}e\textasciitilde{}f\_g\%h\&i\#j\textbackslash{}k")
    assert tex("x\x1by") == r"x\textbackslash{}x1by"


def test_latex_tables_escape_the_method_name(tmp_path):
    gt = make_scene(tmp_path / "root", n=2)
    (tmp_path / "p.json").write_text(json.dumps(doc(dict.fromkeys(gt, {"failed": True}), method="m$^{~}_%")))
    evaluate(tmp_path / "p.json", root=tmp_path / "root", out_dir=tmp_path / "o")
    build_leaderboard([tmp_path / "o" / "summary.json"], tmp_path / "lb", plots=False)
    t2 = latex_table2([json.loads((tmp_path / "o" / "summary.json").read_text())])
    assert r"m\$\textasciicircum{}\{\textasciitilde{}\}\_\%" in t2
    md = (tmp_path / "lb" / "README.md").read_text()
    assert "| m$^{~}\\_% |" in md


# --------------------------------------------------------------------------- numbers and files


def test_huge_integer_names_the_file(tmp_path):
    p = tmp_path / "p.json"
    p.write_text('{"format": "histscene-predictions/1", "method": "m", "predictions": {"' + Q + '": '
                 '{"qvec_wxyz": [1, 0, 0, 0], "tvec": [' + "1" * 4301 + ", 0, 0]}}}")  # fmt: skip
    with pytest.raises(PredictionsError) as exc:
        load_predictions(p)
    assert str(exc.value).startswith(f"{p}: 1 problem") and "too long" in str(exc.value)


def test_huge_integer_in_ground_truth_names_the_file(tmp_path):
    gt = make_scene(tmp_path / "root", n=1)
    path = tmp_path / "root" / "demo" / "gt" / "test.json"
    path.write_text(path.read_text().replace('"tvec": [', '"tvec": [' + "7" * 5000 + ", ", 1))
    (tmp_path / "p.json").write_text(json.dumps(doc(dict.fromkeys(gt, {"failed": True}))))
    with pytest.raises(PredictionsError, match=str(path)):
        evaluate(tmp_path / "p.json", root=tmp_path / "root")


def test_directory_fifo_and_dev_null(tmp_path):
    with pytest.raises(PredictionsError, match="is a directory, not a predictions file"):
        load_predictions(tmp_path)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(PredictionsError, match="is a FIFO"):
        load_predictions(fifo)
    with pytest.raises(PredictionsError, match="character device"):
        load_predictions("/dev/null")
    with pytest.raises(FileNotFoundError, match="no such predictions file"):
        load_predictions(tmp_path / "absent.json")
    assert main(["eval", str(tmp_path), "--root", str(tmp_path)]) == 2


def test_threshold_tolerance_puts_rounding_on_the_within_side():
    e = np.array([1.0 - 3e-15, 1.0, 1.0 + 3e-15, 1.0 + 1e-6, np.nan])
    np.testing.assert_allclose(M.recall_at(e, [1.0], rel_tol=1e-9), [3 / 5])
    np.testing.assert_allclose(M.recall_at(e, [1.0], rel_tol=1e-9, inclusive=False), [0.0])
    s = M.score_errors(e, np.array([5.0 + 5e-14, 5, 5, 5, np.nan]))
    assert s["recall_translation"][1] == pytest.approx(3 / 5) and s["recall_rotation"][0] == pytest.approx(4 / 5)


def test_eval_piped_into_head_ends_quietly(tmp_path):
    gt = make_scene(tmp_path / "root", n=2)
    big = {"notes": "x" * 300_000}  # the summary printed with --json is far larger than a pipe buffer
    (tmp_path / "p.json").write_text(json.dumps(doc(dict.fromkeys(gt, {"failed": True}), metadata=big)))
    cmd = (
        f"set -o pipefail; {sys.executable} -m histscene.cli eval {tmp_path / 'p.json'} --root {tmp_path / 'root'} "
        f"--json | head -1"
    )
    res = subprocess.run(
        ["bash", "-c", cmd], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}
    )
    assert res.stdout == "{\n" and "BrokenPipe" not in res.stderr and "Traceback" not in res.stderr
    assert res.returncode == 0


# --------------------------------------------------------------------------- mutation battery


def _mutations(base: dict):
    """Every field of a valid document replaced by hostile values, one at a time (deterministic)."""
    hostile = [None, True, 0, -1, 1e308, -1e308, float("nan"), float("inf"), 10**400, "", "x\x1b[0m", [], {},
               [[]], [1e308] * 3, [float("nan")] * 4, [0, 0, 0, 0], ["1", "0", "0", "0"], {"failed": True}, "..",
               "a/../b"]  # fmt: skip
    yield base
    for top in ("format", "method", "metadata", "predictions", "convention", "extra"):
        for v in hostile:
            yield {**base, top: v}
    for qid, entry in base["predictions"].items():
        for field in ("qvec_wxyz", "tvec", "rotation_matrix", "failed", "reason", "focal_px", "confidence"):
            for v in hostile:
                yield {**base, "predictions": {**base["predictions"], qid: {**entry, field: v}}}
        for v in hostile:
            yield {**base, "predictions": {**base["predictions"], qid: v}}
        for bad_key in ("..", "../x", "./x", "demo/..", "demo/x\x00", "demo", "demo/a/b"):
            yield {**base, "predictions": {bad_key: entry}}


def test_mutation_battery_never_crashes(tmp_path):
    gt = make_scene(tmp_path / "root", n=3)
    q0, q1, q2 = sorted(gt)
    base = doc(
        {
            q0: {"qvec_wxyz": list(gt[q0].qvec_wxyz), "tvec": list(gt[q0].translation), "focal_px": 50.0},
            q1: {"rotation_matrix": gt[q1].rotation.tolist(), "tvec": list(gt[q1].translation)},
            q2: {"failed": True, "reason": "none"},
        }
    )
    crashes, scored, refused = [], 0, 0
    for k, d in enumerate(_mutations(base)):
        path = tmp_path / f"m{k}.json"
        path.write_text(json.dumps(d, allow_nan=True))
        try:
            s = evaluate(path, root=tmp_path / "root", out_dir=tmp_path / "out")
            strict_loads((tmp_path / "out" / "summary.json").read_text())
            format_summary(s)
            scored += 1
        except (PredictionsError, ValueError) as err:
            assert str(err)
            refused += 1
        except Exception as err:  # noqa: BLE001 - the battery counts every other exception as a crash
            crashes.append(f"mutation {k}: {type(err).__name__}: {err}")
    assert crashes == [] and refused > 300 and scored > 10
