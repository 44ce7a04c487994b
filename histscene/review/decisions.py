"""The review decisions file (``layout.decisions``): accept / reject per historic image, with who decided.

Format (JSON, ``histscene-decisions/1``)::

    {"format": "histscene-decisions/1", "scene": "demo",
     "decisions": {"demo-h003": {"decision": "accept", "by": "person", "at": "2025-01-01T12:00:00Z",
                                 "reason": "points sit on the cornices"}}}

Rules: a person's decision always wins; the pre-screen only writes ids that have no person decision. A file that
does not parse or breaks the format is never overwritten: every writer stops with a message naming the file
and the entry, and the previous decisions stay on disk untouched.
"""

from __future__ import annotations

import datetime as _dt
import logging
from pathlib import Path

from histscene.errors import HistsceneError
from histscene.layout import SceneLayout, read_json, write_json

log = logging.getLogger(__name__)

FORMAT = "histscene-decisions/1"
DECISIONS = ("accept", "reject")
DECIDERS = ("person", "prescreen")


def now_utc() -> str:
    """ISO-8601 UTC timestamp, second resolution (``2025-01-01T12:00:00Z``)."""
    return _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def empty(scene: str) -> dict:
    return {"format": FORMAT, "scene": scene, "decisions": {}}


def check(data, where: str) -> dict:
    """Validate a decisions document; raise ValueError naming ``where``, the entry and the field."""
    if not isinstance(data, dict):
        raise HistsceneError(f"{where}: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise HistsceneError(f"{where}: field 'format' is {data.get('format')!r}, expected {FORMAT!r}")
    decisions = data.get("decisions")
    if not isinstance(decisions, dict):
        raise HistsceneError(f"{where}: field 'decisions' must be an object of image id -> decision")
    unknown_top = set(data) - {"format", "scene", "decisions"}
    if unknown_top:
        raise HistsceneError(f"{where}: unknown field(s) {sorted(unknown_top)}")
    for image_id, entry in decisions.items():
        at = f"{where}: decisions[{image_id!r}]"
        if not isinstance(entry, dict):
            raise HistsceneError(f"{at}: expected an object, got {type(entry).__name__}")
        if entry.get("decision") not in DECISIONS:
            raise HistsceneError(f"{at}.decision is {entry.get('decision')!r}; expected one of {DECISIONS}")
        if entry.get("by") not in DECIDERS:
            raise HistsceneError(f"{at}.by is {entry.get('by')!r}; expected one of {DECIDERS}")
        if not isinstance(entry.get("at"), str):
            raise HistsceneError(f"{at}.at must be an ISO timestamp string")
        try:
            _dt.datetime.fromisoformat(entry["at"].replace("Z", "+00:00"))
        except ValueError:
            raise HistsceneError(f"{at}.at {entry['at']!r} is not an ISO timestamp") from None
        extra = set(entry) - {"decision", "by", "at", "reason"}
        if extra:
            raise HistsceneError(f"{at}: unknown field(s) {sorted(extra)}")
    return data


def load(layout: SceneLayout, path: Path | None = None) -> dict:
    """The scene's decisions (an empty document when the file does not exist). Raises ValueError if invalid."""
    path = Path(path or layout.decisions)
    if not path.exists():
        return empty(layout.name)
    return check(read_json(path), str(path))


def check_ids(ids, known: set[str], where: str) -> None:
    """Raise ValueError listing ids that are not registered historic images of the scene."""
    unknown = sorted(set(ids) - known)
    if unknown:
        raise HistsceneError(
            f"{where}: unknown image id(s) {unknown} (not registered historic images of this scene); "
            "nothing was changed"
        )


def apply_person(doc: dict, updates: dict[str, str], reason: str | None = None, at: str | None = None) -> dict:
    """A copy of ``doc`` with person decisions ``updates`` (id -> accept|reject) applied; they always win."""
    out = {**doc, "decisions": dict(doc["decisions"])}
    at = at or now_utc()
    for image_id, decision in updates.items():
        if decision not in DECISIONS:
            raise HistsceneError(f"decision for {image_id!r} is {decision!r}; expected one of {DECISIONS}")
        entry = {"decision": decision, "by": "person", "at": at}
        if reason:
            entry["reason"] = reason
        out["decisions"][image_id] = entry
    return out


def apply_prescreen(doc: dict, proposals: dict[str, tuple[str, str]], at: str | None = None) -> dict:
    """A copy of ``doc`` with pre-screen proposals (id -> (decision, reason)) for ids no person decided."""
    out = {**doc, "decisions": dict(doc["decisions"])}
    at = at or now_utc()
    for image_id, (decision, reason) in proposals.items():
        current = out["decisions"].get(image_id)
        if current is not None and current["by"] == "person":
            continue
        out["decisions"][image_id] = {"decision": decision, "by": "prescreen", "at": at, "reason": reason}
    return out


def save(layout: SceneLayout, doc: dict) -> None:
    """Validate and write the decisions atomically. Refuses to replace an existing file that is invalid."""
    check(doc, "decisions to save")
    if layout.decisions.exists():
        load(layout)  # raises (and so keeps the file) when the file on disk was edited into an invalid state
    write_json(layout.decisions, doc)


def accepted_ids(layout: SceneLayout, *, require_person: bool = False) -> list[str] | None:
    """Sorted ids of accepted historic images, or None when the scene has no decisions file.

    ``require_person``: count only a person's accepts (else pre-screen proposals count too, so a build that
    nobody has reviewed yet still has a test split). Ids that are not registered any more are left out with a
    warning (they stay in the file). Raises ValueError when the file is invalid.
    """
    if not layout.decisions.exists():
        return None
    doc = load(layout)
    known = _registered_ids(layout)
    out = []
    for image_id, entry in doc["decisions"].items():
        if entry["decision"] != "accept" or (require_person and entry["by"] != "person"):
            continue
        if known is not None and image_id not in known:
            log.warning("%s: accepted id %r is not a registered historic image; left out", layout.decisions, image_id)
            continue
        out.append(image_id)
    return sorted(out)


def summary(layout: SceneLayout) -> dict:
    """Counts of decisions by (decision, decider), for the split's ``how`` and for messages."""
    doc = load(layout)
    counts: dict[str, int] = {}
    for entry in doc["decisions"].values():
        key = f"{entry['decision']}_by_{entry['by']}"
        counts[key] = counts.get(key, 0) + 1
    return counts


def _registered_ids(layout: SceneLayout) -> set[str] | None:
    if not layout.registration.exists():
        return None
    import pandas as pd

    reg = pd.read_parquet(layout.registration, columns=["image_id", "status"])
    return set(reg.loc[reg["status"] == "registered", "image_id"].astype(str))


def registered_ids(layout: SceneLayout) -> set[str]:
    """Ids of the scene's registered historic images (the ones a decision may name)."""
    ids = _registered_ids(layout)
    if ids is None:
        raise FileNotFoundError(f"{layout.registration}: no registration table (run the register stage first)")
    return ids
