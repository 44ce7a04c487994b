"""Atomic writes: a failed write leaves the previous file whole and no temporary file behind."""

import json
import os

import pytest

from histscene.layout import SceneLayout, atomic_path, resolve_root, write_json


def test_failed_write_keeps_previous_file(tmp_path):
    target = tmp_path / "sub" / "a.json"
    write_json(target, {"v": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text('{"v": 2, "half')
        raise RuntimeError("interrupted mid-write")
    assert json.loads(target.read_text()) == {"v": 1}
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.json"]
    assert oct(target.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m


def test_root_resolution(monkeypatch, tmp_path):
    monkeypatch.delenv("HISTSCENE_ROOT", raising=False)
    assert str(resolve_root()) == "histscene-data"
    monkeypatch.setenv("HISTSCENE_ROOT", str(tmp_path))
    assert SceneLayout.of("demo").dir == tmp_path / "demo"
    assert SceneLayout.of("demo", "/x").dir.as_posix() == "/x/demo"
