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


@pytest.mark.parametrize(
    ("section", "old", "new"),
    [
        (
            "reconstruct",
            "known_pose_rounds",
            r"build\.reconstruct\.known_poses\.rounds.*\[build\.reconstruct\.known_poses\]",
        ),
        ("reconstruct", "learned_min_pair_inliers", r"build\.reconstruct\.learned\.min_pair_inliers"),
        ("register", "learned_top_k", r"build\.register\.learned\.top_k.*\[build\.register\.learned\]"),
        ("register", "guided_rounds", r"build\.register\.guided\.rounds"),
        ("register", "propagate", r"build\.register\.propagation\.enabled"),
        ("register", "min_inliers", r"build\.register\.acceptance\.min_inliers"),
        ("reconstruct", "pano_rigs", r"build\.reconstruct\.pano\.rigs: set rigs in \[build\.reconstruct\.pano\]"),
        ("reconstruct", "sibling_min_inliers", r"build\.reconstruct\.pano\.sibling_min_inliers"),
        (
            "reconstruct",
            "pose_priors",
            r"build\.reconstruct\.priors\.enabled: set enabled in \[build\.reconstruct\.priors\]",
        ),
        ("reconstruct", "prior_sigma_up_m", r"build\.reconstruct\.priors\.sigma_up_m"),
        ("reconstruct", "spatial_max_distance_m", r"build\.reconstruct\.spatial\.max_distance_m"),
    ],
)
def test_a_flat_key_of_the_old_layout_names_its_new_table_and_key(section, old, new):
    d = base()
    d["build"] = {section: {old: 3}}
    with pytest.raises(ConfigError, match=rf"^scene\.toml: build\.{section}\.{old} has moved to {new}"):
        parse_scene_config(d, "scene.toml")


@pytest.mark.parametrize(
    ("section", "key"),
    [("reconstruct", "pairing"), ("reconstruct", "mapper"), ("reconstruct", "mapper_preset"),
     ("reconstruct", "features"), ("register", "features"), ("register", "preprocess"), ("register", "matching")],
)  # fmt: skip
def test_every_mode_string_is_checked_when_the_config_loads(section, key):
    d = base()
    d["build"] = {section: {key: "bogus"}}
    with pytest.raises(ConfigError, match=rf"scene\.toml\.build\.{section}\.{key} 'bogus' must be one of"):
        parse_scene_config(d, "scene.toml")
    d["build"] = {"register": {"learned": {"device": "gpu"}}}
    with pytest.raises(ConfigError, match=r"build\.register\.learned\.device 'gpu' must be one of auto, cpu, cuda"):
        parse_scene_config(d, "scene.toml")


def test_the_neural_preset_is_checked_when_the_config_loads():
    d = base()
    d["build"] = {"neural": {"preset": "huge"}}
    with pytest.raises(ConfigError, match=r"scene\.toml\.build\.neural\.preset 'huge' must be one of tiny, cpu, full"):
        parse_scene_config(d, "scene.toml")
    d["build"] = {"neural": {"preset": "tiny"}}
    assert parse_scene_config(d, "scene.toml").build.neural.preset == "tiny"


def test_the_validation_renderer_is_checked_when_the_config_loads():
    from histscene.config import RENDERER_CHOICES, ValidateConfig
    from histscene.render import RENDERERS

    assert tuple(RENDERER_CHOICES) == ("auto", *RENDERERS)  # the config's list is the renderer registry's
    d = base()
    d["build"] = {"validate": {"renderer": "nerf"}}
    with pytest.raises(
        ConfigError, match=r"scene\.toml\.build\.validate\.renderer 'nerf' must be one of auto, sparse, neural"
    ):
        parse_scene_config(d, "scene.toml")
    with pytest.raises(ConfigError, match=r"build\.validate\.renderer 'nerf'"):  # as `validate-poses --renderer`
        ValidateConfig(renderer="nerf")
    d["build"] = {"validate": {"renderer": "sparse"}}
    assert parse_scene_config(d, "scene.toml").build.validate.renderer == "sparse"


def test_the_choices_a_config_accepts_are_the_ones_the_build_knows():
    from histscene import config as C
    from histscene.build import pairing, reconstruct, register, sift

    assert set(C.PAIRINGS) == {"auto", *pairing.PAIRINGS}
    assert set(C.MAPPERS) == {"auto", *reconstruct.MAPPERS}
    assert set(C.MAPPER_PRESETS) == {"auto", *reconstruct.MAPPER_PRESETS}
    assert set(C.PREPROCESS_MODES) == set(sift.PREPROCESS)
    assert set(C.REGISTER_FEATURES) == {"auto", *register.FEATURES}  # auto: histscene.build.learned.choice
    assert set(C.RECONSTRUCT_FEATURES) == {"auto", "sift", "aliked-lightglue"}


def test_the_reconstruct_tables_are_read_from_toml_and_every_old_flat_key_is_renamed():
    from histscene.config import ReconstructConfig

    d = base()
    d["build"] = {"reconstruct": {"pano": {"neighbours": 3, "rigs": False}, "priors": {"enabled": True, "sigma_m": 1.0},
                                  "spatial": {"max_distance_m": 50.0}}}  # fmt: skip
    rc = parse_scene_config(d, "scene.toml").build.reconstruct
    assert (rc.pano.neighbours, rc.pano.rigs, rc.pano.sibling_min_inliers) == (3, False, 100)
    assert (rc.priors.enabled, rc.priors.sigma_m, rc.priors.sigma_up_m) == (True, 1.0, 10.0)
    assert (rc.spatial.max_distance_m, rc.spatial.neighbours) == (50.0, 20)
    # every renamed key points at a field that exists, and no renamed key is still a field of its own
    for old, new in ReconstructConfig.RENAMED.items():
        table, key = new.split(".")
        assert key in type(getattr(rc, table)).__dataclass_fields__, new
        assert old not in ReconstructConfig.__dataclass_fields__, old


def test_nested_tables_validation_and_prescreen_are_set_from_toml():
    d = base()
    d["build"] = {
        "reconstruct": {"known_poses": {"rounds": 4}, "learned": {"pair_max_distance_m": 25.0}},
        "register": {"acceptance": {"max_elevation_deg": 75.0, "min_focal_ratio": 0.2}, "learned": {"top_k": 4}},
        "validate": {"modern_sample": 5, "prescreen": {"min_edge_f1": 0.3}, "diagnostics": {"work_long_side": 320}},
    }
    cfg = parse_scene_config(d, "scene.toml")
    assert cfg.build.reconstruct.known_poses.rounds == 4 and cfg.build.reconstruct.learned.pair_max_distance_m == 25.0
    assert (
        cfg.build.register.acceptance.max_elevation_deg == 75.0 and cfg.build.register.acceptance.min_focal_ratio == 0.2
    )
    assert cfg.build.register.learned.top_k == 4
    assert cfg.build.validate.modern_sample == 5 and cfg.build.validate.prescreen.min_edge_f1 == 0.3
    assert cfg.build.validate.diagnostics.work_long_side == 320
    assert parse_scene_config(tomllib.loads(dump_toml(cfg)), "round trip") == cfg
