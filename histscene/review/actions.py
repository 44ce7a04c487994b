"""Person decisions from the terminal or an imported file (``histscene review SCENE --accept ID ...``)."""

from __future__ import annotations

from pathlib import Path

from histscene.errors import HistsceneError
from histscene.layout import SceneLayout, read_json
from histscene.review import decisions as dec


def record_decisions(
    layout: SceneLayout,
    *,
    accept: list[str] = (),
    reject: list[str] = (),
    import_path: str | Path | None = None,
    reason: str | None = None,
) -> dict:
    """Record a person's accepts / rejects (and/or the person decisions of a downloaded decisions file).

    Every id must be a registered historic image of the scene and no id may be both accepted and rejected;
    otherwise a ValueError names them and nothing is written. Returns the summary counts after saving.
    """
    both = sorted(set(accept) & set(reject))
    if both:
        raise HistsceneError(f"id(s) {both} are both accepted and rejected; nothing was changed")
    updates = {i: "accept" for i in accept} | {i: "reject" for i in reject}
    known = dec.registered_ids(layout)
    doc = dec.load(layout)  # raises on an invalid file before anything is changed
    if import_path is not None:
        imported = dec.check(read_json(import_path), str(import_path))
        if imported.get("scene") not in (None, layout.name):
            raise HistsceneError(f"{import_path}: decisions are for scene {imported['scene']!r}, not {layout.name!r}")
        person = {k: v for k, v in imported["decisions"].items() if v["by"] == "person"}
        dec.check_ids(person, known, str(import_path))
        for image_id, entry in person.items():
            doc = dec.apply_person(doc, {image_id: entry["decision"]}, entry.get("reason"), entry["at"])
    dec.check_ids(updates, known, "review")
    doc = dec.apply_person(doc, updates, reason)
    dec.save(layout, doc)
    return dec.summary(layout)
