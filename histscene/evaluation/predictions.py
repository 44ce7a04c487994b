"""The predictions format ``histscene-predictions/1``: validation and loading (writing: ``writing.py``).

A predictions file is one JSON object (the shipped JSON Schema ``predictions.schema.json`` is the
definition; docs/EVALUATION.md has an example)::

    {"format": "histscene-predictions/1", "method": "my-method", "metadata": {...},
     "predictions": {"demo/demo-h003": {"qvec_wxyz": [w, x, y, z], "tvec": [x, y, z]},
                     "demo/demo-h004": {"rotation_matrix": [[...], [...], [...]], "tvec": [...]},
                     "demo/demo-h005": {"failed": true, "reason": "too few inliers"}}}

Poses are ``cam_from_world`` (OpenCV axes) in the scene's ENU frame, metres. The validator trusts nothing:
every problem is reported as a :class:`PredictionsError` naming the entry and field.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import stat
from collections import Counter
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from histscene.errors import HistsceneError
from histscene.evaluation.thresholds import (
    MAX_ABS_TRANSLATION,
    MAX_PREDICTIONS_BYTES,
    QUAT_NORM_TOL,
    ROTATION_ORTHO_TOL,
)
from histscene.geometry import quat_wxyz_to_matrix

FORMAT = "histscene-predictions/1"
CONVENTION = "cam_from_world, OpenCV axes (x right, y down, z forward), quaternion (w, x, y, z), scene ENU, m"
EXTRAS = ("focal_px", "confidence", "runtime_s")  # optional per-query numbers a method may report
MAX_LISTED_PROBLEMS = 25  # the error message lists this many problems, then a count
# jsonschema costs ~0.5 ms per entry (2.5 s per 5000 on 2 shared cores): it checks the top level and the
# first entries only. The hand-written checks enforce everything the schema says on every entry (and more);
# tests/test_evaluation_validation.py proves it on every bad-input class and on fuzzed documents.
SCHEMA_CHECK_MAX_ENTRIES = 50
# a scene name / image id, and a query id "<scene>/<image id>" (also the schema's propertyNames pattern)
_PART = r"(?!\.\.?(?:/|\Z))[A-Za-z0-9._-]+"
NAME = re.compile(_PART + r"\Z")
QUERY_ID = re.compile(_PART + "/" + _PART + r"\Z")
FAST_KEYS = frozenset({"qvec_wxyz", "tvec", *EXTRAS})  # the keys of an entry the fast path takes
# what a path that is not a regular file is (stat test -> words), for the error message
FILE_KINDS = (
    ("S_ISDIR", "a directory"),
    ("S_ISFIFO", "a FIFO (named pipe)"),
    ("S_ISCHR", "a character device (such as /dev/null)"),
    ("S_ISBLK", "a block device"),
    ("S_ISSOCK", "a socket"),
)


class PredictionsError(HistsceneError):
    """A predictions file that cannot be scored. ``problems`` lists every problem found (entry: field: what)."""

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        shown = "\n".join(f"  - {p}" for p in self.problems[:MAX_LISTED_PROBLEMS])
        more = len(self.problems) - MAX_LISTED_PROBLEMS
        tail = f"\n  … and {more} more" if more > 0 else ""
        n = len(self.problems)
        super().__init__(f"{source}: {n} problem{'s' if n != 1 else ''}:\n{shown}{tail}")


_NUMBER_TYPES = frozenset({int, float})  # JSON numbers as parsed (bool is neither)


@dataclass(frozen=True)
class Predictions:
    """A validated submission. Arrays are aligned with ``ids``; rows of failed queries are NaN."""

    method: str
    metadata: dict
    ids: list[str]  # "<scene>/<image id>", file order
    failed: np.ndarray  # (N,) bool: explicit failure
    reasons: list[str | None]  # failure reason per row (None for a pose)
    rotations: np.ndarray  # (N, 3, 3) cam_from_world
    translations: np.ndarray  # (N, 3) cam_from_world
    raw_qvec: np.ndarray  # (N, 4) quaternion as submitted (NaN if a matrix or a failure was given)
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (N,) float, NaN where absent

    @property
    def scenes(self) -> list[str]:
        return sorted({i.split("/", 1)[0] for i in self.ids})


@cache
def schema() -> dict:
    """The shipped JSON Schema of the predictions format."""
    return json.loads(resources.files("histscene.evaluation").joinpath("predictions.schema.json").read_text())


# --------------------------------------------------------------------------- parsing


def load_predictions(path: str | os.PathLike, *, max_bytes: int = MAX_PREDICTIONS_BYTES) -> Predictions:
    """Read and validate a predictions file. Raises FileNotFoundError or PredictionsError."""
    path = Path(path)
    _regular_file(path)
    size = path.stat().st_size
    if size > max_bytes:
        raise PredictionsError(
            str(path),
            [
                f"file is {size / 2**20:.1f} MiB, above the {max_bytes / 2**20:.0f} MiB limit "
                "(histscene.evaluation.thresholds.MAX_PREDICTIONS_BYTES); split it per scene"
            ],
        )
    return parse_predictions(path.read_bytes(), source=str(path), max_bytes=max_bytes)


def _regular_file(path: Path) -> None:
    """FileNotFoundError if ``path`` does not exist; PredictionsError if it is not a regular file."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such predictions file")
    if path.is_file():
        return
    mode = path.stat().st_mode
    kind = next(
        (name for test, name in FILE_KINDS if getattr(stat, test)(mode)),
        "not a regular file",
    )
    raise PredictionsError(str(path), [f"is {kind}, not a predictions file (a JSON file is expected)"])


def parse_predictions(
    data: bytes | str, *, source: str = "<predictions>", max_bytes: int = MAX_PREDICTIONS_BYTES
) -> Predictions:
    """Validate predictions given as JSON text. Raises only :class:`PredictionsError` on bad input."""
    if isinstance(data, str):
        data = data.encode("utf-8", errors="surrogatepass")
    if len(data) > max_bytes:
        raise PredictionsError(source, [f"input is {len(data)} bytes, above the {max_bytes}-byte limit"])
    if not data.strip():
        raise PredictionsError(source, ["the file is empty (expected a JSON object)"])
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise PredictionsError(source, [f"not UTF-8 text ({err.reason} at byte {err.start})"]) from None
    duplicates: list[str] = []

    def pairs_hook(pairs):
        d = dict(pairs)
        if len(d) != len(pairs):  # rare: only then count (Counter per object would double the parse time)
            counts = Counter(k for k, _ in pairs)
            duplicates.extend(f"duplicate key {k!r} (appears {c} times)" for k, c in counts.items() if c > 1)
        return d

    try:
        doc = json.loads(text, object_pairs_hook=pairs_hook)
    except json.JSONDecodeError as err:
        raise PredictionsError(source, [f"not valid JSON: {err.msg} at line {err.lineno} column {err.colno}"]) from None
    except RecursionError:
        raise PredictionsError(source, ["not valid input: JSON nested too deeply"]) from None
    except ValueError as err:  # Python refuses integers of more than 4300 digits (int_max_str_digits)
        raise PredictionsError(source, [f"not valid input: a number is too long to read ({err})"]) from None
    problems = list(duplicates)
    pred = _validate_document(doc, problems)
    if problems:
        raise PredictionsError(source, problems)
    assert pred is not None
    return pred


@dataclass
class _Rows:
    """The arrays being filled while the entries are checked (one row per entry, file order)."""

    n: int
    failed: np.ndarray = field(init=False)
    reasons: list[str | None] = field(init=False)
    rot: np.ndarray = field(init=False)
    tvec: np.ndarray = field(init=False)
    qraw: np.ndarray = field(init=False)
    extras: dict[str, np.ndarray] = field(init=False)

    def __post_init__(self):
        self.failed = np.zeros(self.n, bool)
        self.reasons = [None] * self.n
        self.rot = np.full((self.n, 3, 3), np.nan)
        self.tvec = np.full((self.n, 3), np.nan)
        self.qraw = np.full((self.n, 4), np.nan)
        self.extras = {k: np.full(self.n, np.nan) for k in EXTRAS}


def _validate_document(doc: Any, problems: list[str]) -> Predictions | None:
    if not isinstance(doc, dict):
        problems.append(f"top level: expected a JSON object, got {_kind(doc)}")
        return None
    fmt = doc.get("format")
    if "format" not in doc:
        problems.append(f'top level: field "format" is missing (expected "{FORMAT}")')
    elif fmt != FORMAT:
        problems.append(f'top level: field "format" is {fmt!r}; this evaluator reads "{FORMAT}" only')
    for key in doc:
        if key not in ("format", "method", "metadata", "convention", "predictions"):
            problems.append(f"top level: unknown field {key!r}")
    method = doc.get("method")
    if not isinstance(method, str) or not method.strip():
        problems.append(f'top level: field "method" must be a non-empty string, got {_kind(method)}')
    metadata = doc.get("metadata", {})
    if not isinstance(metadata, dict):
        problems.append(f'top level: field "metadata" must be an object, got {_kind(metadata)}')
    else:
        _strict_json(metadata, "metadata", problems)
    if "convention" in doc and not isinstance(doc["convention"], str):
        problems.append(f'top level: field "convention" must be a string, got {_kind(doc["convention"])}')
    entries = doc.get("predictions")
    if not isinstance(entries, dict):
        problems.append(
            f'top level: field "predictions" must be an object keyed by "<scene>/<image id>", got {_kind(entries)}'
        )
        return None
    rows = _Rows(len(entries))
    ids = _check_entries(entries, rows, problems)
    if problems:
        return None
    _schema_check(doc, problems)  # the shipped schema is the definition: nothing it rejects gets through
    if problems:
        return None
    return Predictions(
        method=method.strip(),
        metadata=metadata,
        ids=ids,
        failed=rows.failed,
        reasons=rows.reasons,
        rotations=rows.rot,
        translations=rows.tvec,
        raw_qvec=rows.qraw,
        extras=rows.extras,
    )


def plain_numbers(v: Any, n: int) -> bool:
    """A list of ``n`` JSON numbers (not booleans): the fast path's only type check."""
    return type(v) is list and len(v) == n and _NUMBER_TYPES.issuperset(map(type, v))


def _check_entries(entries: dict, rows: _Rows, problems: list[str]) -> list[str]:
    """Check every entry and fill ``rows``; return the ids. Appends problems naming entry and field.

    Plain quaternion poses take a fast path (types checked per entry, numbers checked vectorised); an entry
    that fails any of those checks, and every other entry, takes :func:`_check_entry`, which names the problem.
    """
    ids = list(entries)
    fast_i, fast_q, fast_t = [], [], []
    fast_x: dict[str, list[tuple[int, Any]]] = {k: [] for k in EXTRAS}
    for i, (qid, entry) in enumerate(entries.items()):
        if not QUERY_ID.fullmatch(qid):
            problems.append(f"predictions[{qid!r}]: key must be \"<scene>/<image id>\" with [A-Za-z0-9._-] on "
                            'each side, neither "." nor ".."')  # fmt: skip
        if (
            type(entry) is dict
            and entry.keys() <= FAST_KEYS
            and plain_numbers(entry.get("qvec_wxyz"), 4)
            and plain_numbers(entry.get("tvec"), 3)
            and all(type(entry[k]) in (int, float) for k in EXTRAS if k in entry)
        ):
            fast_i.append(i)
            fast_q.append(entry["qvec_wxyz"])
            fast_t.append(entry["tvec"])
            for k in EXTRAS:
                if k in entry:
                    fast_x[k].append((i, entry[k]))
        else:
            _check_entry(i, qid, entry, rows, problems)
    slow = _fast_rows(np.array(fast_i, int), fast_q, fast_t, fast_x, rows)
    for i in slow:  # the vectorised checks refused these: name their problems
        _check_entry(i, ids[i], entries[ids[i]], rows, problems)
    return ids


def _fast_rows(idx: np.ndarray, qs: list, ts: list, xs: dict[str, list], rows: _Rows) -> list[int]:
    """Fill the rows of fast-path entries whose numbers pass every check; return the others' row numbers."""
    if len(idx) == 0:
        return []
    try:
        q = np.array(qs, float).reshape(-1, 4)
        t = np.array(ts, float).reshape(-1, 3)
    except OverflowError:  # an integer beyond a float somewhere: let the entry checks name it
        return idx.tolist()
    with np.errstate(over="ignore", invalid="ignore"):
        norm = np.linalg.norm(q, axis=1)
        ok = np.isfinite(q).all(axis=1) & np.isfinite(t).all(axis=1) & (np.abs(t).max(axis=1) <= MAX_ABS_TRANSLATION)
        ok &= (norm > 0) & (np.abs(norm - 1.0) <= QUAT_NORM_TOL)
    pos = {int(i): k for k, i in enumerate(idx)}
    extras = {}
    for key, pairs in xs.items():
        if not pairs:
            continue
        where = np.array([pos[i] for i, _ in pairs])
        try:
            v = np.array([x for _, x in pairs], float)
        except OverflowError:
            return idx.tolist()
        good = np.isfinite(v) & (v > 0 if key == "focal_px" else v >= 0 if key == "runtime_s" else True)
        ok[where[~good]] = False
        extras[key] = (where, v)
    good_rows = idx[ok]
    rows.tvec[good_rows] = t[ok]
    rows.qraw[good_rows] = q[ok]
    rows.rot[good_rows] = quat_wxyz_to_matrix(q[ok])
    for key, (where, v) in extras.items():
        keep = ok[where]
        rows.extras[key][idx[where[keep]]] = v[keep]
    return idx[~ok].tolist()


def _check_entry(i: int, qid: str, entry: Any, rows: _Rows, problems: list[str]) -> None:
    """Check one entry field by field, fill row ``i``, append every problem (entry and field named)."""
    where = f"predictions[{qid!r}]"
    if not isinstance(entry, dict):
        problems.append(f'{where}: expected an object (a pose or {{"failed": true}}), got {_kind(entry)}')
        return
    for key in entry:
        if key not in ("qvec_wxyz", "rotation_matrix", "tvec", "failed", "reason", *EXTRAS):
            problems.append(f"{where}: unknown field {key!r}")
    for key in EXTRAS:
        if key in entry:
            v = _number(entry[key], f"{where}.{key}", problems)
            if v is None:
                continue
            if key == "focal_px" and v <= 0:
                problems.append(f"{where}.focal_px: must be > 0 pixels, got {v}")
            elif key == "runtime_s" and v < 0:
                problems.append(f"{where}.runtime_s: must be >= 0 seconds, got {v}")
            else:
                rows.extras[key][i] = v
    has_q, has_m, has_t = "qvec_wxyz" in entry, "rotation_matrix" in entry, "tvec" in entry
    if "failed" in entry:
        if entry["failed"] is not True:
            problems.append(f"{where}.failed: must be true (omit it for a pose), got {entry['failed']!r}")
        if has_q or has_m or has_t:
            problems.append(f"{where}: a failure must not carry a pose (remove qvec_wxyz/rotation_matrix/tvec)")
        reason = entry.get("reason")
        if reason is not None and not isinstance(reason, str):
            problems.append(f"{where}.reason: must be a string, got {_kind(reason)}")
        rows.failed[i] = True
        rows.reasons[i] = reason if isinstance(reason, str) else None
        return
    if "reason" in entry:
        problems.append(f'{where}.reason: only allowed with "failed": true')
    if has_q and has_m:
        problems.append(f"{where}: give either qvec_wxyz or rotation_matrix, not both")
        return
    if not (has_q or has_m):
        problems.append(f'{where}: no rotation: give qvec_wxyz, rotation_matrix, or "failed": true')
    if not has_t:
        problems.append(f"{where}.tvec: missing (cam_from_world translation, 3 numbers)")
    else:
        t = _vector(entry["tvec"], 3, f"{where}.tvec", problems)
        if t is not None and np.abs(t).max() > MAX_ABS_TRANSLATION:
            problems.append(
                f"{where}.tvec: |component| {np.abs(t).max():.3g} is above {MAX_ABS_TRANSLATION:g} (scene "
                'units): no pose of a scene; submit {"failed": true} for a query the method could not place'
            )
        elif t is not None:
            rows.tvec[i] = t
    if has_q:
        q = _vector(entry["qvec_wxyz"], 4, f"{where}.qvec_wxyz", problems)
        if q is not None:
            with np.errstate(over="ignore"):
                norm = float(np.linalg.norm(q))
            if norm == 0.0:
                problems.append(f"{where}.qvec_wxyz: zero quaternion (norm 0)")
            elif not abs(norm - 1.0) <= QUAT_NORM_TOL:
                problems.append(
                    f"{where}.qvec_wxyz: norm {norm:.6g} is not 1 (tolerance {QUAT_NORM_TOL}); "
                    "submit a unit quaternion (w, x, y, z)"
                )
            else:
                rows.qraw[i] = q
                rows.rot[i] = quat_wxyz_to_matrix(q)
    elif has_m:
        r = _matrix(entry["rotation_matrix"], f"{where}.rotation_matrix", problems)
        if r is not None:
            rows.rot[i] = r


@cache
def _validator():
    import jsonschema

    return jsonschema.Draft202012Validator(schema())


def _schema_check(doc: dict, problems: list[str]) -> None:
    entries = doc["predictions"]
    if len(entries) > SCHEMA_CHECK_MAX_ENTRIES:  # the hand-written checks above already cover every entry
        keep = dict(itertools.islice(entries.items(), SCHEMA_CHECK_MAX_ENTRIES))
        doc = {**doc, "predictions": keep}
    errors = sorted(_validator().iter_errors(doc), key=lambda e: [str(p) for p in e.absolute_path])
    for err in errors[:MAX_LISTED_PROBLEMS]:
        loc = "".join(f"[{p!r}]" for p in err.absolute_path) or "top level"
        problems.append(f"{loc}: does not match the schema: {err.message}")


def valid_scene_name(name: str) -> bool:
    """A scene name or image id: [A-Za-z0-9._-], non-empty, and not "." or ".." (which leave the root)."""
    return isinstance(name, str) and NAME.fullmatch(name) is not None


def _strict_json(value: Any, where: str, problems: list[str]) -> None:
    """Refuse what strict JSON cannot hold (NaN, Infinity, numbers beyond a float) anywhere inside ``value``."""
    stack = [(value, where)]
    while stack:  # iterative: a deeply nested metadata object must not exhaust the call stack
        v, at = stack.pop()
        if isinstance(v, float) and not math.isfinite(v):
            problems.append(f"{at}: {v!r} is not allowed (strict JSON has no NaN or Infinity)")
        elif isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 2**1023:
            problems.append(f"{at}: integer of {len(str(abs(v)))} digits is beyond a float (too large)")
        elif isinstance(v, dict):
            stack.extend((x, f"{at}[{k!r}]") for k, x in reversed(v.items()))
        elif isinstance(v, list):
            stack.extend((x, f"{at}[{k}]") for k, x in reversed(list(enumerate(v))))


def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"boolean {str(v).lower()}"
    if isinstance(v, str):
        return f"string {v[:40]!r}"
    return {dict: "an object", list: f"a list of {len(v) if isinstance(v, list) else 0}"}.get(type(v), type(v).__name__)


def _number(v: Any, where: str, problems: list[str]) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        problems.append(f"{where}: must be a number, got {_kind(v)}")
        return None
    try:
        f = float(v)
    except OverflowError:
        problems.append(f"{where}: number too large")
        return None
    if math.isnan(f):
        problems.append(f"{where}: NaN is not a number the evaluator accepts")
        return None
    if math.isinf(f):
        problems.append(f"{where}: infinite value")
        return None
    return f


def _vector(v: Any, n: int, where: str, problems: list[str]) -> np.ndarray | None:
    if not isinstance(v, list):
        problems.append(f"{where}: must be a list of {n} numbers, got {_kind(v)}")
        return None
    if len(v) != n:
        problems.append(f"{where}: must have {n} numbers, got {len(v)}")
        return None
    before = len(problems)
    vals = [_number(x, f"{where}[{k}]", problems) for k, x in enumerate(v)]
    if len(problems) > before:
        return None
    return np.array(vals, float)


def _matrix(v: Any, where: str, problems: list[str]) -> np.ndarray | None:
    if not isinstance(v, list) or len(v) != 3:
        problems.append(f"{where}: must be 3 rows of 3 numbers, got {_kind(v)}")
        return None
    rows = [_vector(row, 3, f"{where}[{k}]", problems) for k, row in enumerate(v)]
    if any(r is None for r in rows):
        return None
    r = np.stack(rows)
    with np.errstate(over="ignore", invalid="ignore"):
        dev = float(np.abs(r.T @ r - np.eye(3)).max())
    if not dev <= ROTATION_ORTHO_TOL:  # also catches overflow to inf/NaN
        problems.append(f"{where}: not orthonormal (max |R^T R - I| = {dev:.3g} > {ROTATION_ORTHO_TOL})")
        return None
    det = float(np.linalg.det(r))
    if det < 0:
        problems.append(f"{where}: determinant {det:.3f} (a reflection); a rotation has determinant +1")
        return None
    return r
