"""``paper_tables.md``: every row of the paper's Tables 2 and 4 beside the matching baseline's measured figures.

The paper's numbers (``histscene.evaluation.paper``) are the paper's, on its own scenes; the measured ones
are read from evaluator summaries (a summary's method is its baseline's name, as ``histscene baseline
publish`` writes them) on whatever scene those summaries score. A paper row whose baseline has no summary
reads "not run"; a row with no registered baseline reads "no baseline".
"""

from __future__ import annotations

from histscene.evaluation import paper
from histscene.evaluation.leaderboard import (
    CIRCULAR_MARK,
    CIRCULAR_NOTE,
    _any_partial,
    _circular,
    _fmt,
    _judged,
    _pc,
    _recall_cell,
    _scenes,
    _unit,
    truth_line,
)
from histscene.evaluation.text import markdown as md_text

NOT_RUN = "not run"
NO_BASELINE = "no baseline"


def _paper_label() -> str:
    return (
        f"**Paper**: the paper's own numbers on its own data (its scenes {', '.join(paper.PAPER_SCENES)}), "
        "transcribed, not recomputed."
    )


def _measured_label(scenes: list[str]) -> str:
    where = "scene" if len(scenes) == 1 else "scenes"
    return (
        f"**Measured**: the matching baseline here, on the published {where} ({', '.join(scenes)}), scored by "
        "`histscene eval`; not the paper's scenes, so the two are not expected to agree."
    )


def _baseline_cell(name: str | None) -> str:
    return NO_BASELINE if name is None else md_text(name)


def _missing(name: str | None, by_method: dict, scene: str) -> str | None:
    """Why a paper row has no measured figure on ``scene`` (None when it has one)."""
    if name is None:
        return NO_BASELINE
    if name not in by_method or scene not in by_method[name]["scenes"]:
        return NOT_RUN
    return None


def _scene_label(summaries: list[dict], scene: str) -> str:
    return scene if _unit(summaries, scene) == "m" else f"{scene} (model units)"


def _table2(summaries: list[dict], by_method: dict, scenes: list[str]) -> list[str]:
    paper_cols = [f"paper: {sc} {what}" for sc in paper.PAPER_SCENES for what in ("MTE (m)", "MAE (°)")]
    measured_cols = []
    for sc in scenes:
        unit = "m" if _unit(summaries, sc) == "m" else "model units"
        measured_cols += [f"measured: {sc} MTE ({unit})", f"measured: {sc} MAE (°)", f"measured: {sc} coverage (%)"]
    cols = ["paper method", "setting", "baseline", *paper_cols, *measured_cols]
    out = [
        f"## Table 2 (`{paper.TABLE2_LABEL}`): MTE (m) and MAE (°)",
        "",
        _paper_label(),
        "",
        _measured_label(scenes) + " MTE/MAE are means over localised queries only; coverage = localised / "
        "queries in the split.",
        "",
        "| " + " | ".join(cols) + " |",
        "|---|---|---|" + "---:|" * (len(paper_cols) + len(measured_cols)),
    ]
    for row, by_scene in paper.TABLE2_MTE_MAE.items():
        name = paper.BASELINE_OF[row]
        cells = [md_text(row), paper.TABLE2_SETTING[row], _baseline_cell(name)]
        cells += [f"{v:.3f}" if k == 0 else f"{v:.1f}" for sc in paper.PAPER_SCENES for k, v in enumerate(by_scene[sc])]
        for sc in scenes:
            why = _missing(name, by_method, sc)
            if why:
                cells += [why] * 3
                continue
            s = by_method[name]
            m = s["scenes"][sc]
            mark = f" {CIRCULAR_MARK}" if _circular(s, sc) else ""
            cells += [_fmt(m.get("mte"), 3) + mark, _fmt(m.get("mae_deg"), 1), _fmt(_pc(m.get("coverage")), 1)]
        out.append("| " + " | ".join(cells) + " |")
    return out


def _measured_recalls(m: dict, thresholds: dict) -> list[str]:
    """The 13 Table 4 cells of one measured scene block; "–" at a paper threshold the summary did not score."""
    cells = []
    for group, key, wanted in (
        ("rotation", "rotation_deg", paper.RECALL_ROTATION_DEG),
        ("translation", "translation", paper.RECALL_TRANSLATION_M),
    ):
        have = [float(t) for t in thresholds[key]]
        values, judged = m[f"recall_{group}"], _judged(m, group)
        for t in wanted:
            i = next((k for k, h in enumerate(have) if abs(h - t) <= 1e-9), None)
            cells.append("–" if i is None else _recall_cell(values[i], judged[i], m["queries"]))
    return cells


def _table4(summaries: list[dict], by_method: dict, scenes: list[str]) -> list[str]:
    cols = [f"{t:g}°" for t in paper.RECALL_ROTATION_DEG] + [f"{t:g} m" for t in paper.RECALL_TRANSLATION_M]
    judged_note = (
        " A measured `66.7 (12/15)`: a recall over the 12 of 15 queries whose ground truth can judge that threshold."
        if any(_any_partial(summaries, sc) for sc in scenes)
        else ""
    )
    out = [
        f"## Table 4 (`{paper.TABLE4_LABEL}`): cumulative recall (%)",
        "",
        _paper_label(),
        "",
        _measured_label(scenes) + " Failed and missing queries count as misses." + judged_note,
        "",
        "Angular thresholds in degrees, translation thresholds in metres (a scene marked model units: in its "
        "model units).",
        "",
        "| figures | scene | paper method | baseline | " + " | ".join(cols) + " |",
        "|---|---|---|---|" + "---:|" * len(cols),
    ]
    for row, by_scene in paper.TABLE4_RECALL_PCT.items():
        name = paper.BASELINE_OF[row]
        head = f"{md_text(row)} | {_baseline_cell(name)}"
        for sc in paper.PAPER_SCENES:
            out.append(f"| paper | {sc} | {head} | " + " | ".join(f"{v:.1f}" for v in by_scene[sc]) + " |")
        for sc in scenes:
            why = _missing(name, by_method, sc)
            if why:
                cells = [why] * len(cols)
            else:
                s = by_method[name]
                cells = _measured_recalls(s["scenes"][sc], s["thresholds"])
                if _circular(s, sc):
                    cells[0] += f" {CIRCULAR_MARK}"
            out.append(f"| measured | {_scene_label(summaries, sc)} | {head} | " + " | ".join(cells) + " |")
    return out


def markdown(summaries: list[dict]) -> str:
    """paper_tables.md: Table 2 and Table 4 of the paper, each row beside its baseline's measured figures."""
    by_method = {s["method"]: s for s in summaries}
    scenes = _scenes(summaries)
    mapped = {n for n in paper.BASELINE_OF.values() if n is not None}
    out = [
        "# The paper's Tables 2 and 4 beside the measured baselines",
        "",
        "Every row of the HistReNeRF paper's Table 2 and Table 4. The **paper** numbers are the paper's, measured "
        f"by the paper on its own data (its scenes {', '.join(paper.PAPER_SCENES)}); the **measured** numbers are "
        f"those of the baseline that implements the row, run here on {', '.join(scenes)}. Different scenes and data: a "
        "row sets the same method on two sets of scenes side by side; it does not check the paper's numbers.",
        "",
        truth_line(summaries),
        "",
    ]
    if any(_circular(by_method[n], sc) for n in mapped & set(by_method) for sc in by_method[n]["scenes"]):
        out += [CIRCULAR_NOTE + ".", ""]
    out += _table2(summaries, by_method, scenes)
    out += [""]
    out += _table4(summaries, by_method, scenes)
    out += [""]
    return "\n".join(out)
