"""Every `histscene` verb answers --help, and user errors exit 2 with a message instead of a traceback."""

import argparse

import pytest

from histscene.cli import build_parser, main


def _verbs(parser, prefix=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name)
                yield from _verbs(sub, (*prefix, name))


VERBS = sorted(set(_verbs(build_parser())))


def test_the_documented_verbs_exist():
    top = {v[0] for v in VERBS}
    assert {"build", "scenes", "eval", "leaderboard", "convert", "validate-poses", "review", "filter-targets",
            "manifests", "baseline"} <= top  # fmt: skip


@pytest.mark.parametrize("verb", VERBS, ids=" ".join)
def test_help(verb, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*verb, "--help"])
    assert exit_.value.code == 0
    assert "usage: histscene" in capsys.readouterr().out


def test_user_error_is_a_message(tmp_path, capsys):
    assert main(["build", "no-such-scene", "--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown scene 'no-such-scene'" in err and "Traceback" not in err


def test_scenes_lists_builtins(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    assert "demo" in out and "brandenburg-gate" in out
