"""Leaderboards from evaluator summaries only (never from predictions or ground truth).

Output folder layout (stable; docs/EVALUATION.md):

    <out>/README.md              Markdown tables (MTE/MAE per scene, recall per scene, coverage)
    <out>/table2_mte_mae.tex     LaTeX, paper Table 2 style: MTE/MAE per scene, best per column in bold
    <out>/table4_recall.tex      LaTeX, paper Table 4 style: recall with \\heatcell colours (macro included)
    <out>/results.csv            one row per (method, scene incl. "pooled"), every metric
    <out>/index.html             standalone page with the same tables and the plots
    <out>/paper_tables.md        with paper_tables=True (baseline publish): the paper's Tables 2 and 4, each row
                                 beside its baseline's measured figures (histscene.evaluation.paper_tables)
    <out>/plots/cumulative_<scene>.png|.svg   cumulative error curves, one per method
"""

from __future__ import annotations

import html
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd

from histscene.errors import HistsceneError
from histscene.evaluation.evaluate import SUMMARY_FORMAT
from histscene.evaluation.paper import PAPER_SCENES
from histscene.evaluation.text import markdown as md_text
from histscene.evaluation.text import terminal, tex
from histscene.layout import atomic_path

CIRCULAR_MARK = "†"  # after a method scored on the ground truth its own pipeline made
CIRCULAR_NOTE = (
    "† circular: the method is the pipeline that made this ground truth; its score measures agreement with "
    "itself, not accuracy"
)

HEATCELL_MACRO = r"""% \heatcell{value}: green cell shading by recall level (needs \usepackage[table]{xcolor})
\providecommand{\heatcell}[1]{%
  \ifdim #1pt > 75pt \cellcolor{green!50}#1%
  \else\ifdim #1pt > 50pt \cellcolor{green!30}#1%
  \else\ifdim #1pt > 25pt \cellcolor{green!15}#1%
  \else\ifdim #1pt > 0pt \cellcolor{green!5}#1%
  \else #1\fi\fi\fi\fi}
"""
# the same levels for HTML/Markdown-free renderings: (lower bound in %, CSS colour), first match wins
HEAT_LEVELS = ((75.0, "#80d080"), (50.0, "#b3e3b3"), (25.0, "#d9f1d9"), (0.0, "#f2faf2"))


def load_summaries(paths: list[str | os.PathLike]) -> list[dict]:
    """Read summaries; each gets ``_dir`` (its folder, to resolve the per-query file). ValueError on bad ones."""
    out, seen = [], {}
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such summary")
        try:
            s = json.loads(p.read_text())
        except json.JSONDecodeError as err:
            raise HistsceneError(f"{p}: not valid JSON ({err})") from err
        if not isinstance(s, dict) or s.get("format") != SUMMARY_FORMAT:
            raise HistsceneError(f"{p}: not a {SUMMARY_FORMAT} summary")
        if s["method"] in seen:
            raise HistsceneError(f"{p}: method {s['method']!r} already given by {seen[s['method']]}")
        seen[s["method"]] = p
        s["_dir"] = p.parent
        out.append(s)
    if not out:
        raise HistsceneError("no summaries given")
    splits = {s["split"] for s in out}
    if len(splits) > 1:
        raise HistsceneError(f"summaries mix splits {sorted(splits)}; build one leaderboard per split")
    for sc in _scenes(out):
        kinds = {_truth(s, sc) for s in out if sc in s["scenes"]}
        if len(kinds) > 1:
            raise HistsceneError(
                f"summaries score scene {sc!r} against different truths ({', '.join(sorted(kinds))}); "
                "build one leaderboard per truth (histscene eval --truth)"
            )
    return out


def _truth(s: dict, scene: str) -> str:
    """Which truth scored ``scene`` in summary ``s`` ("exact" | "pipeline"; "not recorded" before 1.1)."""
    return s["scenes"][scene].get("truth", "not recorded")


def _circular(s: dict, scene: str | None = None) -> bool:
    m = s["pooled"] if scene is None or scene == "pooled" else s["scenes"].get(scene, {})
    return bool(m.get("circular"))


def _label(s: dict, scene: str | None = None) -> str:
    """The method name (raw) plus the circular mark where it applies."""
    return s["method"] + (f" {CIRCULAR_MARK}" if _circular(s, scene) else "")


def truth_line(summaries: list[dict]) -> str:
    """One sentence naming the truth of each scene (what every leaderboard file states)."""
    parts = []
    for sc in _scenes(summaries):
        s = next(x for x in summaries if sc in x["scenes"])
        kind = _truth(s, sc)
        what = {"exact": "exact truth (the demo's true poses)", "pipeline": "the dataset's ground truth"}
        parts.append(f"{sc}: {what.get(kind, kind)}")
    return "Scored against: " + "; ".join(parts) + "."


def _judged(m: dict, group: str) -> list[int]:
    """Judged-query counts of a recall group; all queries for summaries written before judged counts existed."""
    n = len(m[f"recall_{group}"])
    return m.get(f"judged_{group}") or [m["queries"]] * n


def _any_partial(summaries: list[dict], scene: str | None = None) -> bool:
    """Whether any recall (of ``scene``, default: of any block) judges fewer queries than the split has."""
    if scene is None:
        blocks = [m for s in summaries for m in [*s["scenes"].values(), s["pooled"]]]
    else:
        blocks = [s["scenes"][scene] for s in summaries if scene in s["scenes"]]
    return any(j < m["queries"] for m in blocks for g in ("rotation", "translation", "joint") for j in _judged(m, g))


def _scenes(summaries: list[dict]) -> list[str]:
    return sorted({n for s in summaries for n in s["scenes"]})


def results_frame(summaries: list[dict]) -> pd.DataFrame:
    """One row per (method, scene) including "pooled"; recall columns in %, errors in the scene's units."""
    rows = []
    for s in summaries:
        th = s["thresholds"]
        for name, m in list(s["scenes"].items()) + [("pooled", s["pooled"])]:
            row = {
                "method": terminal(s["method"]),
                "scene": name,
                "truth": s["pooled"].get("truth", "not recorded") if name == "pooled" else _truth(s, name),
                "circular": _circular(s, name),
                "queries": m["queries"],
                "localised": m["localised"],
                "coverage_pct": _pc(m["coverage"]),
                "translation_units": m.get("translation_units"),
                "mte": m["mte"],
                "mte_ci_low": m["ci95"]["mte"][0],
                "mte_ci_high": m["ci95"]["mte"][1],
                "median_te": m["median_te"],
                "mae_deg": m["mae_deg"],
                "mae_ci_low": m["ci95"]["mae_deg"][0],
                "mae_ci_high": m["ci95"]["mae_deg"][1],
                "median_ae_deg": m["median_ae_deg"],
            }
            for group, names in _recall_names(th).items():
                for col, v, j in zip(names, m[f"recall_{group}"], _judged(m, group), strict=True):
                    row[f"recall_{col}_pct"] = _pc(v)
                    row[f"judged_{col}"] = j
            row["evaluator_version"] = s["evaluator_version"]
            row["convention_warning"] = bool(s.get("convention_warnings"))
            rows.append(row)
    return pd.DataFrame(rows)


def _recall_names(th: dict) -> dict[str, list[str]]:
    """Column stems of each recall group: R5deg, t0.5, t0.25_R2deg, ..."""
    return {
        "rotation": [f"R{t:g}deg" for t in th["rotation_deg"]],
        "translation": [f"t{t:g}" for t in th["translation"]],
        "joint": [f"t{a:g}_R{b:g}deg" for a, b in th["joint_translation_rotation"]],
    }


def _pc(v):
    return None if v is None else 100.0 * v


def _fmt(v, digits):
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{digits}f}"


def _best(values: list) -> set[int]:
    ok = [v for v in values if v is not None]
    if not ok:
        return set()
    lo = min(ok)
    return {i for i, v in enumerate(values) if v is not None and v <= lo + 1e-12}


def _unit(summaries, scene) -> str:
    for s in summaries:
        if scene in s["scenes"]:
            return s["scenes"][scene]["translation_units"]
    return "m"


def markdown(summaries: list[dict], *, paper_tables: bool = False) -> str:
    """Markdown tables for leaderboards/README.md; ``paper_tables``: with a section linking paper_tables.md."""
    scenes = _scenes(summaries)
    th = summaries[0]["thresholds"]
    out = [
        f"# Leaderboard (split `{summaries[0]['split']}`)",
        "",
        "Generated by `histscene leaderboard` from evaluator summaries. MTE/MAE are means over localised "
        "queries only; coverage = localised / queries in the split; recalls count failed and missing queries "
        "as misses. Best per column in bold.",
        "",
        truth_line(summaries),
        "",
    ]
    if _any_circular(summaries):
        out += [CIRCULAR_NOTE + ".", ""]
    head = (
        "| method | "
        + " | ".join(f"{sc} MTE ({_unit(summaries, sc)}) | {sc} MAE (°) | {sc} coverage (%)" for sc in scenes)
        + " |"
    )
    out += ["## MTE / MAE per scene", "", head, "|---|" + "---:|" * (3 * len(scenes))]
    cells = {}
    for sc in scenes:
        for key in ("mte", "mae_deg"):
            vals = [s["scenes"].get(sc, {}).get(key) for s in summaries]
            cells[(sc, key)] = (vals, _best(vals))
    for i, s in enumerate(summaries):
        parts = []
        for sc in scenes:
            for key, d in (("mte", 3), ("mae_deg", 1)):
                vals, best = cells[(sc, key)]
                txt = _fmt(vals[i], d)
                parts.append(f"**{txt}**" if i in best else txt)
            cov = s["scenes"].get(sc, {}).get("coverage")
            parts.append(_fmt(_pc(cov), 1))
        warn = " ⚠ convention" if s.get("convention_warnings") else ""
        mark = f" {CIRCULAR_MARK}" if _circular(s) else ""
        out.append(f"| {md_text(s['method'])}{mark}{warn} | " + " | ".join(parts) + " |")
    rcols = (
        [f"{t:g}°" for t in th["rotation_deg"]]
        + [f"{t:g}" for t in th["translation"]]
        + [f"{a:g}/{b:g}°" for a, b in th["joint_translation_rotation"]]
    )
    k = th.get("judging", {}).get("sigma_k", 3)
    judged_note = (
        " `66.7 (12/15)`: a recall over the 12 of 15 queries whose ground truth can judge that threshold "
        f"(threshold ≥ {k:g} σ); a cell without a count judges every query."
        if _any_partial(summaries)
        else " Every query is judged at every threshold (no ground-truth σ limits any)."
    )
    out += [
        "",
        "## Cumulative recall (%)",
        "",
        "Angular thresholds in degrees; translation thresholds in the scene's units (m unless marked); "
        "joint = translation AND rotation." + judged_note,
        "",
        "| scene | method | " + " | ".join(rcols) + " |",
        "|---|---|" + "---:|" * len(rcols),
    ]
    for sc in scenes + ["pooled"]:
        for s in summaries:
            m = s["pooled"] if sc == "pooled" else s["scenes"].get(sc)
            if m is None:
                continue
            vals = [_recall_cell(v, j, m["queries"]) for g in GROUPS for v, j in _recalls(m, g)]
            label = sc if sc == "pooled" or _unit(summaries, sc) == "m" else f"{sc} (model units)"
            out.append(f"| {label} | {md_text(_label(s, sc))} | " + " | ".join(vals) + " |")
    if paper_tables:
        out += [
            "",
            "## The paper's Tables 2 and 4",
            "",
            "[paper_tables.md](paper_tables.md): every row of the paper's Table 2 (MTE in m, MAE in °) and Table 4 "
            f"(recall in %), the paper's own numbers on its own data (its scenes {', '.join(PAPER_SCENES)}), each "
            f"beside the matching baseline's figures measured here on {', '.join(scenes)}.",
        ]
    out += [
        "",
        "Versions: "
        + ", ".join(
            f"{md_text(s['method'])}: evaluator {s['evaluator_version']}, dataset "
            + ", ".join(f"{k} {v}" for k, v in s["dataset_versions"].items())
            for s in summaries
        ),
        "",
    ]
    return "\n".join(out)


GROUPS = ("rotation", "translation", "joint")  # the recall groups, in table order


def _recalls(m: dict, group: str) -> list[tuple]:
    """(recall, judged count) per threshold of a group."""
    return list(zip(m[f"recall_{group}"], _judged(m, group), strict=True))


def _any_circular(summaries: list[dict]) -> bool:
    return any(_circular(s) for s in summaries)


def _recall_cell(v, judged: int, queries: int) -> str:
    txt = _fmt(_pc(v), 1)
    return txt if judged >= queries else f"{txt} ({judged}/{queries})"


def latex_table2(summaries: list[dict]) -> str:
    """Paper Table 2 style: MTE and MAE per scene, best per column bold."""
    scenes = _scenes(summaries)
    cols = "X" + "cc" * len(scenes)
    lines = [
        "% generated by histscene leaderboard; needs \\usepackage{tabularx}",
        f"% {truth_line(summaries)}",
        f"\\begin{{tabularx}}{{\\textwidth}}{{{cols}}}",
        "\\hline",
        " & " + " & ".join(f"\\multicolumn{{2}}{{c}}{{{tex(sc)}}}" for sc in scenes) + " \\\\",
        f"\\cline{{2-{1 + 2 * len(scenes)}}}",
        "Method & "
        + " & ".join(f"MTE ({'m' if _unit(summaries, sc) == 'm' else 'units'}) & MAE" for sc in scenes)
        + " \\\\",
        "\\hline",
    ]
    best = {}
    for sc in scenes:
        for key in ("mte", "mae_deg"):
            best[(sc, key)] = _best([s["scenes"].get(sc, {}).get(key) for s in summaries])
    for i, s in enumerate(summaries):
        cells = []
        for sc in scenes:
            m = s["scenes"].get(sc, {})
            for key, d, suffix in (("mte", 3, ""), ("mae_deg", 1, "°")):
                v = m.get(key)
                txt = "--" if v is None else f"{v:.{d}f}{suffix}"
                cells.append(f"\\textbf{{{txt}}}" if i in best[(sc, key)] else txt)
        lines.append(f"{_tex_method(s, None)} & " + " & ".join(cells) + " \\\\")
    lines += ["\\hline", *_tex_notes(summaries, 1 + 2 * len(scenes), partial=False), "\\end{tabularx}", ""]
    return "\n".join(lines)


def _tex_method(s: dict, scene: str | None) -> str:
    return tex(s["method"]) + ("$^\\dagger$" if _circular(s, scene) else "")


def _tex_notes(summaries: list[dict], ncols: int, *, partial: bool) -> list[str]:
    """Footnote rows: the truth used, the circular mark, the judged counts."""
    notes = [tex(truth_line(summaries))]
    if _any_circular(summaries):
        notes.append("$^\\dagger$" + tex(CIRCULAR_NOTE.removeprefix(CIRCULAR_MARK)))
    if partial:
        k = summaries[0]["thresholds"].get("judging", {}).get("sigma_k", 3)
        notes.append(
            "A count in parentheses: the recall is over that many queries, those whose ground truth can judge "
            f"the threshold (threshold $\\geq {k:g}\\sigma$)."
        )
    return [f"\\multicolumn{{{ncols}}}{{l}}{{\\footnotesize {n}}} \\\\" for n in notes]


def latex_table4(summaries: list[dict]) -> str:
    """Paper Table 4 style: cumulative recall (%) per scene and method, \\heatcell shading."""
    scenes = _scenes(summaries)
    th = summaries[0]["thresholds"]
    nr, nt = len(th["rotation_deg"]), len(th["translation"])
    lines = [
        HEATCELL_MACRO,
        "% needs \\usepackage[table]{xcolor} and \\usepackage{multirow}",
        f"% {truth_line(summaries)}",
        f"\\begin{{tabular}}{{ll {'c' * nr} c {'c' * nt}}}",
        "\\hline",
        f"& & \\multicolumn{{{nr}}}{{c}}{{Angular (\\%)}} & & \\multicolumn{{{nt}}}{{c}}{{Translation (\\%)}} \\\\",
        f"\\cline{{3-{2 + nr}}} \\cline{{{4 + nr}-{3 + nr + nt}}}",
        "Scene & Method & "
        + " & ".join(f"{t:g}°" for t in th["rotation_deg"])
        + " & & "
        + " & ".join(f"{t:.1f}" for t in th["translation"])
        + " \\\\",
        "\\hline",
    ]
    for sc in scenes:
        rows = [s for s in summaries if sc in s["scenes"]]
        label = tex(sc) if _unit(summaries, sc) == "m" else f"{tex(sc)} (model units)"
        for k, s in enumerate(rows):
            m = s["scenes"][sc]
            first = f"\\multirow{{{len(rows)}}}{{*}}{{{label}}}" if k == 0 else ""
            rr, tt = (" & ".join(_heat(v, j, m["queries"]) for v, j in _recalls(m, g)) for g in GROUPS[:2])
            lines.append(f"{first} & {_tex_method(s, sc)} & {rr} && {tt} \\\\")
        lines.append("\\hline")
    lines += [*_tex_notes(summaries, 3 + nr + nt, partial=_any_partial(summaries)), "\\end{tabular}", ""]
    return "\n".join(lines)


def _heat(v, judged: int, queries: int) -> str:
    cell = "--" if v is None else f"\\heatcell{{{100 * v:.1f}}}"
    return cell if judged >= queries else f"{cell}\\,{{\\scriptsize({judged})}}"


def _heat_css(pct) -> str:
    if pct is None:
        return ""
    for lo, colour in HEAT_LEVELS:
        if pct > lo:
            return f' style="background:{colour}"'
    return ""


def html_page(summaries: list[dict], plots: list[str]) -> str:
    """A standalone HTML page (no external assets except the plot files next to it)."""
    df = results_frame(summaries)
    recall_cols = [c for c in df.columns if c.startswith("recall_")]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in df.columns if c != "evaluator_version")
    body = []
    for _, r in df.iterrows():
        tds = []
        for c in df.columns:
            if c == "evaluator_version":
                continue
            v = r[c]
            style = _heat_css(v) if c in recall_cols and v is not None and not pd.isna(v) else ""
            txt = (
                "–"
                if v is None or (isinstance(v, float) and np.isnan(v))
                else (f"{v:.3f}" if isinstance(v, float) else str(v))
            )
            tds.append(f"<td{style}>{html.escape(txt)}</td>")
        body.append("<tr>" + "".join(tds) + "</tr>")
    imgs = "".join(f'<figure><img src="{html.escape(p)}" alt="{html.escape(p)}"></figure>' for p in plots)
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>histscene leaderboard</title><style>"
        "body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;font-size:12px}"
        "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}img{max-width:900px}</style></head><body>"
        f"<h1>histscene leaderboard — split {html.escape(summaries[0]['split'])}</h1>"
        "<p>MTE/median TE in the scene's translation units (m for metric scenes); MAE in degrees, over "
        "localised queries only. Recalls (%) count failed and missing queries as misses; each recall is over "
        "the queries its ground truth can judge (the judged_* columns count them).</p>"
        f"<p>{html.escape(truth_line(summaries))}</p>"
        + (f"<p>{html.escape(CIRCULAR_NOTE)}; rows marked circular = True.</p>" if _any_circular(summaries) else "")
        + f"<table><tr>{head}</tr>{''.join(body)}</table>{imgs}</body></html>\n"
    )


def cumulative_plots(summaries: list[dict], out_dir: Path) -> list[str]:
    """PNG + SVG per scene: cumulative share of queries vs translation and rotation error, one curve per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    frames = {}
    for s in summaries:
        p = Path(s["_dir"]) / s.get("per_query", "per_query.csv")
        if not p.is_file():
            raise FileNotFoundError(f"{p}: per-query errors of {s['method']!r} (named by its summary) not found")
        frames[s["method"]] = pd.read_csv(p)
    labels = {s["method"]: terminal(_label(s)) for s in summaries}
    plt.rcParams["svg.hashsalt"] = "histscene"  # deterministic SVG ids
    for sc in _scenes(summaries):
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        unit = _unit(summaries, sc)
        for method, df in frames.items():
            d = df[df["scene"] == sc]
            if d.empty:
                continue
            n = len(d)
            for ax, col in zip(axes, ("translation_error", "rotation_error_deg"), strict=True):
                e = np.sort(d[col].dropna().to_numpy())
                ax.step(np.concatenate([[0], e]), np.arange(len(e) + 1) / n * 100, where="post", label=labels[method])
        axes[0].set_xlabel(f"translation error ({'m' if unit == 'm' else 'model units, scene not metric'})")
        axes[1].set_xlabel("rotation error (°)")
        for ax in axes:
            ax.set_ylabel("queries within error (%)")
            ax.set_ylim(0, 100)
            ax.grid(alpha=0.3)
        axes[1].set_xlim(0, 180)
        axes[0].legend(fontsize=8)
        s0 = next(s for s in summaries if sc in s["scenes"])
        notes = [f"truth: {_truth(s0, sc)}"]
        if _any_partial(summaries, sc):
            notes.append("curves over all queries; recalls in the tables judge only where threshold ≥ k σ")
        if any(_circular(s, sc) for s in summaries):
            notes.append(f"{CIRCULAR_MARK} circular: scored on its own pipeline's truth")
        fig.suptitle(
            f"{sc}: cumulative error (failed and missing queries never reach the curve)\n" + "; ".join(notes),
            fontsize=10,
        )
        fig.tight_layout()
        for ext in ("png", "svg"):
            target = out_dir / "plots" / f"cumulative_{sc}.{ext}"
            with atomic_path(target) as tmp:
                fig.savefig(tmp, format=ext, dpi=120, metadata={"Date": None} if ext == "svg" else None)
            written.append(f"plots/{target.name}")
        plt.close(fig)
    return written


def build_leaderboard(
    summary_paths: list[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    plots: bool = True,
    paper_tables: bool = False,
) -> dict:
    """Write every leaderboard file (layout in the module docstring) and return {"files": [...]}.

    paper_tables: also write paper_tables.md (the paper's Tables 2 and 4 beside the baselines' figures; the
    summaries' method names are read as baseline names) and link it from README.md.
    """
    summaries = load_summaries(summary_paths)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot_files = cumulative_plots(summaries, out) if plots else []
    texts = {
        "README.md": markdown(summaries, paper_tables=paper_tables),
        "table2_mte_mae.tex": latex_table2(summaries),
        "table4_recall.tex": latex_table4(summaries),
        "index.html": html_page(summaries, [p for p in plot_files if p.endswith(".svg")]),
    }
    if paper_tables:
        from histscene.evaluation.paper_tables import markdown as paper_markdown

        texts["paper_tables.md"] = paper_markdown(summaries)
    for name, text in texts.items():
        with atomic_path(out / name) as tmp:
            tmp.write_text(text)
    with atomic_path(out / "results.csv") as tmp:
        results_frame(summaries).to_csv(tmp, index=False, float_format="%.6g")
    return {"files": sorted([*texts, "results.csv", *plot_files])}
