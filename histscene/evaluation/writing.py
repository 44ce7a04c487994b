"""Writing a ``histscene-predictions/1`` file (what baselines and converters call)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from histscene.errors import HistsceneError
from histscene.evaluation.predictions import CONVENTION, EXTRAS, FORMAT, parse_predictions
from histscene.geometry import Pose
from histscene.layout import atomic_path


def write_predictions(
    path: str | os.PathLike,
    method: str,
    poses: dict[str, Pose | None],
    *,
    metadata: dict | None = None,
    reasons: dict[str, str] | None = None,
    extras: dict[str, dict[str, float]] | None = None,
) -> Path:
    """Write a ``histscene-predictions/1`` file atomically and return its path.

    poses: ``"<scene>/<image id>"`` -> cam_from_world :class:`~histscene.geometry.Pose` (scene ENU, metres),
    or None for an explicit failure. reasons: optional failure reason per query id. extras: optional per
    query id ``{"focal_px": .., "confidence": .., "runtime_s": ..}``. The written file is validated on the
    way out, so a method cannot write something the evaluator would refuse.
    """
    entries: dict[str, dict] = {}
    for qid, pose in poses.items():
        if pose is None:
            e: dict = {"failed": True}
            if reasons and qid in reasons:
                e["reason"] = str(reasons[qid])
        else:
            e = {
                "qvec_wxyz": [float(v) for v in pose.qvec_wxyz],
                "tvec": [float(v) for v in np.asarray(pose.translation, float)],
            }
        for k, v in ((extras or {}).get(qid) or {}).items():
            if k not in EXTRAS:
                raise HistsceneError(f"{qid}: unknown extra {k!r}; allowed: {', '.join(EXTRAS)}")
            e[k] = float(v)
        entries[qid] = e
    doc = {
        "format": FORMAT,
        "method": method,
        "metadata": dict(metadata or {}),
        "convention": CONVENTION,
        "predictions": entries,
    }
    text = json.dumps(doc, indent=1, allow_nan=True) + "\n"
    parse_predictions(text, source=f"write_predictions({path})")
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path
