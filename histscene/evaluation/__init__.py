"""The standard evaluator, leaderboards and format converters.

Public API::

    from histscene.evaluation import evaluate, write_predictions
    write_predictions("preds.json", "my-method", {"demo/demo-h003": pose, "demo/demo-h004": None})
    summary = evaluate("preds.json", root="histscene-data", out_dir="results/my-method")

See docs/EVALUATION.md for the predictions format, the metrics and the output files.
"""

from histscene.evaluation.evaluate import evaluate
from histscene.evaluation.predictions import (
    FORMAT,
    Predictions,
    PredictionsError,
    load_predictions,
    parse_predictions,
)
from histscene.evaluation.report import format_summary
from histscene.evaluation.thresholds import DEFAULT_THRESHOLDS, EVALUATOR_VERSION, Thresholds
from histscene.evaluation.writing import write_predictions

__all__ = [
    "DEFAULT_THRESHOLDS",
    "EVALUATOR_VERSION",
    "FORMAT",
    "Predictions",
    "PredictionsError",
    "Thresholds",
    "evaluate",
    "format_summary",
    "load_predictions",
    "parse_predictions",
    "write_predictions",
]
