"""Bad predictions: every class gets a clear error naming the entry and field; the validator never crashes."""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_evaluation import make_scene

from histscene.evaluation import PredictionsError, evaluate, load_predictions, parse_predictions
from histscene.evaluation.predictions import schema

Q = "demo/demo-h000"
GOOD = {"qvec_wxyz": [1.0, 0.0, 0.0, 0.0], "tvec": [0.0, 0.0, 1.0]}


def doc(entries=None, **top):
    d = {
        "format": "histscene-predictions/1",
        "method": "m",
        "predictions": entries if entries is not None else {Q: GOOD},
    }
    d.update(top)
    return d


def text(d) -> str:
    return json.dumps(d)


ROT_REFLECT = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
ROT_SKEW = [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]

# (class name, JSON text, substrings the message must contain)
CASES = [
    ("not json", "{'a': 1}", ["not valid JSON"]),
    ("empty file", "", ["empty"]),
    ("whitespace only", "  \n ", ["empty"]),
    ("top level list", "[1, 2]", ["expected a JSON object"]),
    ("missing format", text({"method": "m", "predictions": {}}), ['"format" is missing']),
    ("wrong format version", text(doc(format="histscene-predictions/2")), ["histscene-predictions/2"]),
    ("missing method", text({"format": "histscene-predictions/1", "predictions": {}}), ['"method"']),
    ("predictions not object", text(doc(entries=[1])), ['"predictions" must be an object']),
    ("unknown top field", text(doc(extra=1)), ["unknown field 'extra'"]),
    ("bad query key", text(doc({"demo-h000": GOOD})), ["predictions['demo-h000']", "<scene>/<image id>"]),
    (
        "duplicate query id",
        '{"format": "histscene-predictions/1", "method": "m", "predictions": {'
        f'"{Q}": {json.dumps(GOOD)}, "{Q}": {json.dumps(GOOD)}}}}}',
        ["duplicate key", Q],
    ),
    ("entry not object", text(doc({Q: [1, 0, 0, 0]})), [Q, "expected an object"]),
    ("NaN value", text(doc({Q: {"qvec_wxyz": [1, 0, 0, 0], "tvec": [float("nan"), 0, 0]}})), [Q, "tvec[0]", "NaN"]),
    (
        "infinite value",
        text(doc({Q: {"qvec_wxyz": [1, 0, 0, 0], "tvec": [0, float("inf"), 0]}})),
        ["tvec[1]", "infinite"],
    ),
    (
        "huge integer",
        '{"format": "histscene-predictions/1", "method": "m", "predictions": {"'
        + Q
        + '": {"qvec_wxyz": [1, 0, 0, 0], "tvec": ['
        + "9" * 400
        + ", 0, 0]}}}",
        ["tvec[0]", "too large"],
    ),
    (
        "quaternion wrong length",
        text(doc({Q: {"qvec_wxyz": [1, 0, 0], "tvec": [0, 0, 0]}})),
        ["qvec_wxyz", "4 numbers"],
    ),
    ("quaternion zero norm", text(doc({Q: {"qvec_wxyz": [0, 0, 0, 0], "tvec": [0, 0, 0]}})), ["qvec_wxyz", "zero"]),
    (
        "quaternion far from unit",
        text(doc({Q: {"qvec_wxyz": [2, 0, 0, 0], "tvec": [0, 0, 0]}})),
        ["qvec_wxyz", "norm 2"],
    ),
    (
        "string where number",
        text(doc({Q: {"qvec_wxyz": ["1", 0, 0, 0], "tvec": [0, 0, 0]}})),
        ["qvec_wxyz[0]", "string"],
    ),
    (
        "boolean where number",
        text(doc({Q: {"qvec_wxyz": [True, 0, 0, 0], "tvec": [0, 0, 0]}})),
        ["qvec_wxyz[0]", "boolean"],
    ),
    ("translation wrong length", text(doc({Q: {"qvec_wxyz": [1, 0, 0, 0], "tvec": [0, 0]}})), ["tvec", "3 numbers"]),
    ("translation missing", text(doc({Q: {"qvec_wxyz": [1, 0, 0, 0]}})), [Q, "tvec", "missing"]),
    ("no rotation", text(doc({Q: {"tvec": [0, 0, 0]}})), [Q, "no rotation"]),
    (
        "matrix not orthonormal",
        text(doc({Q: {"rotation_matrix": ROT_SKEW, "tvec": [0, 0, 0]}})),
        ["rotation_matrix", "orthonormal"],
    ),
    (
        "matrix reflection",
        text(doc({Q: {"rotation_matrix": ROT_REFLECT, "tvec": [0, 0, 0]}})),
        ["rotation_matrix", "determinant"],
    ),
    (
        "matrix wrong shape",
        text(doc({Q: {"rotation_matrix": [[1, 0, 0], [0, 1, 0]], "tvec": [0, 0, 0]}})),
        ["rotation_matrix", "3 rows"],
    ),
    ("both rotations", text(doc({Q: {**GOOD, "rotation_matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}})), [Q, "not both"]),
    ("failure with pose", text(doc({Q: {**GOOD, "failed": True}})), [Q, "must not carry a pose"]),
    ("failed false", text(doc({Q: {"failed": False}})), ["failed", "must be true"]),
    ("unknown entry field", text(doc({Q: {**GOOD, "score": 1}})), [Q, "unknown field 'score'"]),
    ("negative focal", text(doc({Q: {**GOOD, "focal_px": -3}})), ["focal_px", "> 0"]),
    ("non-UTF-8 bytes", b'{"format": "\xff"}', ["not UTF-8"]),
    ("nested too deeply", "[" * 100000 + "]" * 100000, ["not valid"]),
]


@pytest.mark.parametrize("name,data,needles", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gets_a_clear_error(name, data, needles):
    with pytest.raises(PredictionsError) as exc:
        parse_predictions(data)
    msg = str(exc.value)
    for needle in needles:
        assert needle in msg, f"{name}: {needle!r} not in {msg!r}"


def test_every_bad_case_is_also_rejected_by_the_schema_when_parsable():
    import jsonschema

    validator = jsonschema.Draft202012Validator(schema())
    for name, data, _ in CASES:
        try:
            d = json.loads(data)
        except (ValueError, TypeError, RecursionError):
            continue
        if name in {
            "NaN value",
            "infinite value",
            "huge integer",
            "quaternion zero norm",
            "quaternion far from unit",
            "matrix not orthonormal",
            "matrix reflection",
            "duplicate query id",
        }:
            continue  # numeric checks the schema cannot express (documented in it)
        assert not validator.is_valid(d), name


def test_good_file_passes_schema_and_validator():
    import jsonschema

    d = doc(
        {
            Q: GOOD,
            "demo/demo-h001": {"failed": True, "reason": "no inliers"},
            "demo/demo-h002": {
                "rotation_matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                "tvec": [1, 2, 3],
                "focal_px": 500,
                "confidence": 0.3,
                "runtime_s": 1.5,
            },
        },
        metadata={"v": "1"},
    )
    jsonschema.validate(d, schema())
    p = parse_predictions(text(d))
    assert p.failed.tolist() == [False, True, False] and p.reasons[1] == "no inliers"
    assert p.extras["focal_px"][2] == 500


def test_near_unit_quaternion_accepted():
    p = parse_predictions(text(doc({Q: {"qvec_wxyz": [0.7071, 0.7071, 0, 0], "tvec": [0, 0, 0]}})))
    assert abs(abs(p.rotations[0][1, 2]) - 1) < 1e-3


def test_many_problems_are_listed_and_capped():
    entries = {f"demo/x{i}": {"qvec_wxyz": [2, 0, 0, 0], "tvec": [0, 0, 0]} for i in range(40)}
    with pytest.raises(PredictionsError) as exc:
        parse_predictions(text(doc(entries)))
    assert len(exc.value.problems) == 40 and "and 15 more" in str(exc.value)


def test_file_size_limit(tmp_path):
    p = tmp_path / "big.json"
    p.write_text(text(doc()) + " " * 2000)
    with pytest.raises(PredictionsError, match="above the"):
        load_predictions(p, max_bytes=1000)


# --------------------------------------------------------------------------- checks that need the ground truth


@pytest.fixture()
def scene_root(tmp_path):
    make_scene(tmp_path / "root", n=3)
    return tmp_path


def _eval(tmp_path, d):
    (tmp_path / "p.json").write_text(text(d) if not isinstance(d, str) else d)
    return evaluate(tmp_path / "p.json", root=tmp_path / "root")


def test_unknown_scene(scene_root):
    with pytest.raises(PredictionsError, match="unknown scene 'nowhere'"):
        _eval(scene_root, doc({"nowhere/demo-h000": GOOD}))


def test_near_miss_id_suggests_closest(scene_root):
    with pytest.raises(PredictionsError, match=r"did you mean 'demo/demo-h001'"):
        _eval(scene_root, doc({"demo/demo-h01": GOOD}))


def test_unknown_id_without_close_match(scene_root):
    with pytest.raises(PredictionsError, match="not a query of scene 'demo'") as exc:
        _eval(scene_root, doc({"demo/zzzzzzzzzzzz": GOOD}))
    assert "did you mean" not in str(exc.value)


def test_matching_no_query_is_an_error_not_zero(scene_root):
    make_scene(scene_root / "root", name="other", n=2)
    with pytest.raises(PredictionsError, match="nothing to score"):
        (scene_root / "p.json").write_text(text(doc({"other/other-h000": GOOD})))
        evaluate(scene_root / "p.json", root=scene_root / "root", scene="demo")


def test_empty_predictions_object(scene_root):
    with pytest.raises(PredictionsError, match="empty"):
        _eval(scene_root, doc({}))


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        evaluate(tmp_path / "nope.json", root=tmp_path)


# --------------------------------------------------------------------------- fuzz

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=12), kids, max_size=5),
    max_leaves=25,
)
entry_like = st.fixed_dictionaries(
    {},
    optional={
        "qvec_wxyz": json_values | st.lists(st.floats(), min_size=4, max_size=4),
        "rotation_matrix": json_values,
        "tvec": json_values | st.lists(st.floats(), min_size=3, max_size=3),
        "failed": json_values,
        "reason": json_values,
        "focal_px": json_values,
        "confidence": json_values,
    },
)
doc_like = st.fixed_dictionaries(
    {},
    optional={
        "format": st.just("histscene-predictions/1") | json_values,
        "method": st.text(max_size=5) | json_values,
        "metadata": json_values,
        "predictions": st.dictionaries(st.text(max_size=16) | st.just(Q), entry_like | json_values, max_size=4),
    },
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc_like)
def test_fuzz_structured_documents(d):
    try:
        parse_predictions(json.dumps(d))
    except PredictionsError as err:
        assert err.problems


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200) | st.text(max_size=200))
def test_fuzz_raw_bytes(data):
    try:
        parse_predictions(data)
    except PredictionsError as err:
        assert err.problems


# --------------------------------------------------------------------------- the schema is the definition
# The evaluator runs jsonschema on the top level and the first SCHEMA_CHECK_MAX_ENTRIES entries only (it costs
# ~0.5 ms per entry); these properties show that the hand-written checks, which see every entry, accept
# nothing the schema refuses.

numbers = st.integers(-5, 5) | st.floats(-2, 2, allow_nan=False)
near_entry = st.fixed_dictionaries(
    {},
    optional={
        "qvec_wxyz": st.just([1.0, 0.0, 0.0, 0.0]) | st.lists(numbers, min_size=3, max_size=5),
        "rotation_matrix": st.just([[1, 0, 0], [0, 1, 0], [0, 0, 1]]) | st.lists(st.lists(numbers, max_size=3)),
        "tvec": st.lists(numbers, min_size=2, max_size=4),
        "failed": st.just(True) | st.booleans() | st.none(),
        "reason": st.text(max_size=3) | st.integers(),
        "focal_px": numbers | st.text(max_size=2),
        "confidence": numbers,
        "runtime_s": numbers,
        "extra": numbers,
    },
)
near_key = st.sampled_from(["demo/a", "demo/b.c", "../x", "demo/..", "x", "a/b/c", "dé/x", "demo/a\n", "./a"])
near_doc = st.fixed_dictionaries(
    {
        "format": st.just("histscene-predictions/1") | st.sampled_from(["histscene-predictions/2", 1]),
        "predictions": st.dictionaries(near_key, near_entry, max_size=3),
    },
    optional={
        "method": st.sampled_from(["m", "", " ", 3]),
        "metadata": st.just({}) | st.just([]) | st.dictionaries(st.text(max_size=3), numbers, max_size=2),
        "convention": st.text(max_size=3) | st.integers(),
        "other": st.integers(),
    },
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(near_doc | doc_like)
def test_hand_written_checks_accept_nothing_the_schema_refuses(d):
    import jsonschema

    try:
        parse_predictions(json.dumps(d))
    except PredictionsError:
        return
    jsonschema.validate(d, schema())  # accepted by the evaluator -> valid under the shipped schema
