"""The plain-text report ``histscene eval`` prints (every submitted string escaped for the terminal)."""

from __future__ import annotations

from histscene.evaluation.text import terminal


def format_summary(summary: dict) -> str:
    """A readable plain-text table of a summary: metrics, recalls with their judged-query counts, warnings."""
    th = summary["thresholds"]
    lines = [
        f"method: {terminal(summary['method'])}    split: {summary['split']}    "
        f"evaluator {summary['evaluator_version']}"
    ]
    for name, t in (summary.get("truth") or {}).items():
        lines.append(f"truth for {name}: {t['kind']} ({t['file']})")
    for w in summary["convention_warnings"] + summary.get("warnings", []):
        lines += ["", "!" * 100, terminal(w), "!" * 100]
    header = f"{'scene':<16}{'queries':>8}{'cover.':>8}{'MTE':>10}{'med TE':>10}{'MAE °':>8}{'med AE °':>9}  units"
    lines += ["", header, "-" * len(header)]
    blocks = list(summary["scenes"].items()) + [("pooled", summary["pooled"])]
    for name, s in blocks:
        units = s.get("translation_units") or "n/a (no metric scene)"
        lines.append(
            f"{name:<16}{s['queries']:>8}{_pct(s['coverage']):>8}{_num(s['mte'], 3):>10}{_num(s['median_te'], 3):>10}"
            f"{_num(s['mae_deg'], 1):>8}{_num(s['median_ae_deg'], 1):>9}  {units}"
        )
    lines.append("MTE/MAE: means over localised queries only; 95 % bootstrap intervals in the summary JSON.")
    rh = "".join(f"{t:>7g}°" for t in th["rotation_deg"])
    thh = "".join(f"{t:>7g}" for t in th["translation"])
    jh = "".join(f"{a:g}/{b:g}°".rjust(10) for a, b in th["joint_translation_rotation"])
    lines += ["", "recall % (failed and missing queries count as misses)", f"{'scene':<16}{rh} |{thh} |{jh}"]
    partial = []
    for name, s in blocks:
        lines.append(
            f"{name:<16}{''.join(_pct(v).rjust(8) for v in s['recall_rotation'])} |"
            f"{''.join(_pct(v).rjust(7) for v in s['recall_translation'])} |"
            f"{''.join(_pct(v).rjust(10) for v in s['recall_joint'])}"
        )
        judged = [s.get(f"judged_{k}") or [] for k in ("rotation", "translation", "joint")]
        if any(j < s["queries"] for group in judged for j in group):
            partial.append(
                f"{'  judged':<16}{''.join(str(j).rjust(8) for j in judged[0])} |"
                f"{''.join(str(j).rjust(7) for j in judged[1])} |{''.join(str(j).rjust(10) for j in judged[2])}"
                f"   ({name})"
            )
            lines.append(partial[-1])
    if partial:
        k = th.get("judging", {}).get("sigma_k", 3)
        lines.append(
            f"judged: queries whose ground truth can judge the threshold (threshold >= {k:g} sigma); "
            "each recall is over them"
        )
    nonmetric = [n for n, s in summary["scenes"].items() if not s["metric"]]
    if nonmetric:
        lines.append(
            f"non-metric scene(s) {', '.join(nonmetric)}: translation in model units, not metres; "
            "excluded from pooled translation metrics"
        )
    return "\n".join(lines)


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def _num(v, digits: int) -> str:
    return "–" if v is None else f"{v:.{digits}f}"
