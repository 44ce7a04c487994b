"""Scene configs: built-ins load, errors name the key, the resolved config round-trips."""

import tomllib

import pytest

from histscene.config import ConfigError, builtin_scenes, dump_toml, get_scene_config, parse_scene_config


def test_builtin_scenes_load_and_round_trip():
    scenes = builtin_scenes()
    assert {"demo", "demo-tiny"} <= set(scenes)
    for name in scenes:
        cfg = get_scene_config(name)
        assert cfg.name == name
        again = parse_scene_config(tomllib.loads(dump_toml(cfg)), "round trip")
        assert again == cfg


def base():
    return {"scene": {"name": "x", "origin": {"lat": 1.0, "lon": 2.0}}, "sources": [{"kind": "demo"}]}


def test_unknown_key_is_named():
    d = base()
    d["build"] = {"register": {"min_inlier": 3}}
    with pytest.raises(ConfigError, match=r"test\.build\.register.*min_inlier"):
        parse_scene_config(d, "test")


def test_wrong_type_is_named():
    d = base()
    d["build"] = {"reconstruct": {"max_num_features": "many"}}
    with pytest.raises(ConfigError, match=r"build\.reconstruct\.max_num_features: expected an integer"):
        parse_scene_config(d, "test")


def test_impossible_bbox():
    d = base()
    d["scene"]["area"] = {"bbox": [3.0, 1.0, 2.0, 3.0]}
    with pytest.raises(ConfigError, match="impossible"):
        parse_scene_config(d, "test")


def test_bad_name_and_missing_origin():
    d = base()
    d["scene"]["name"] = "Bad Name"
    with pytest.raises(ConfigError, match="lower-case"):
        parse_scene_config(d, "test")
    d = base()
    del d["scene"]["origin"]
    with pytest.raises(ConfigError, match="missing required key.*origin"):
        parse_scene_config(d, "test")


def test_unknown_scene_lists_builtins():
    with pytest.raises(ConfigError, match="demo"):
        get_scene_config("no-such-scene")
