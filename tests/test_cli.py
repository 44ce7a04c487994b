"""Every `histscene` verb answers --help, and user errors exit 2 with a message instead of a traceback."""

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest

from histscene.cli import build_parser, main
from histscene.errors import HistsceneError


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


def test_a_bug_keeps_its_traceback(monkeypatch, capsys):
    """Only histscene's own user errors become a one-line message; a bare ValueError is a bug."""
    import histscene.build.commands as commands

    def bug(args):
        raise ValueError("an internal inconsistency")

    monkeypatch.setattr(commands, "_scenes", bug)
    with pytest.raises(ValueError, match="internal inconsistency"):
        main(["scenes"])

    def user_error(args):
        raise HistsceneError("scene folder x: no such thing")

    monkeypatch.setattr(commands, "_scenes", user_error)
    assert main(["scenes"]) == 2
    err = capsys.readouterr().err
    assert "histscene scenes: error: scene folder x: no such thing" in err and "Traceback" not in err


@pytest.mark.parametrize("unbuffered", ["1", ""])
def test_a_closed_pipe_is_not_an_error(unbuffered):
    """`histscene scenes | head -1`: the reader is gone before the output is written."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).parents[1]), PYTHONUNBUFFERED=unbuffered)
    try:
        done = subprocess.run(
            [sys.executable, "-m", "histscene.cli", "scenes"], stdout=write_end, stderr=subprocess.PIPE, env=env
        )
    finally:
        os.close(write_end)
    assert done.returncode == 0
    assert b"BrokenPipeError" not in done.stderr and b"Traceback" not in done.stderr


def test_build_dry_run_and_status_write_nothing(tmp_path, capsys):
    for argv in (["build", "demo-tiny", "--dry-run"], ["status", "demo-tiny"]):
        assert main([*argv, "--root", str(tmp_path)]) == 0
        out = capsys.readouterr().out
        assert "(no scene folder yet)" in out and "ingest       runs: not run yet" in out and "audit" in out
    assert not list(tmp_path.iterdir())
