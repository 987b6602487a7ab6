"""gamead.config: every preset round-trips through JSON and a config file; unknown keys and bad files are refused
naming their dotted path; a module that is off is null; the flat layout saved before the nesting migrates."""

from __future__ import annotations

import dataclasses
import json

import pytest

from gamead import geometry as g
from gamead.config import (
    PRESETS,
    BackboneConfig,
    CameraConfig,
    DecoderConfig,
    DetectionConfig,
    DetectionLossConfig,
    ExperimentConfig,
    InstanceBankConfig,
    MapConfig,
    MapLossConfig,
    ModulesConfig,
    MRSAConfig,
    RCESConfig,
    RiskConfig,
    RTAConfig,
    SPAConfig,
    get_config,
    migrate_config,
)
from gamead.types import KEYFRAME_DT
from tests.flat_configs import BEFORE_SEEING, OLD_DEFAULTS, saved


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_round_trips_through_json_and_a_file(name, tmp_path) -> None:
    cfg = get_config(name)
    assert cfg.name == name
    assert ExperimentConfig.from_json(cfg.to_json()) == cfg
    assert ExperimentConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    path = tmp_path / f"{name}.json"
    path.write_text(cfg.to_json())
    assert get_config(str(path)) == cfg


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_are_fresh_objects_and_frozen(name) -> None:
    cfg = get_config(name)
    assert get_config(name) == cfg and get_config(name) is not cfg
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.train.steps = 1  # type: ignore[misc]


def test_replace_sets_nested_fields_and_keeps_the_rest() -> None:
    cfg = get_config("tiny-object")
    new = cfg.replace(train__steps=7, modules__spa=None, anchors="a.npz")
    assert (new.train.steps, new.modules.spa, new.anchors) == (7, None, "a.npz")
    assert new.train.lr == cfg.train.lr and new.modules.mrsa == cfg.modules.mrsa and cfg.train.steps != 7


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        ({"trian": {}}, r"config: unknown field\(s\) \['trian'\]"),
        ({"train": {"stpes": 3}}, r"config\.train: unknown field\(s\) \['stpes'\]"),
        ({"camera": {"embed_dims": 3}}, r"config\.camera: unknown field\(s\) \['embed_dims'\]"),
        ({"train": 5}, r"config\.train: expected a JSON object, got int"),
    ],
)
def test_unknown_keys_and_wrong_shapes_are_refused_with_their_path(data, fragment) -> None:
    with pytest.raises(ValueError, match=fragment):
        ExperimentConfig.from_dict(data)


def test_a_partial_file_fills_the_defaults(tmp_path) -> None:
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"train": {"steps": 3}}))
    cfg = get_config(str(path))
    assert cfg.train.steps == 3 and cfg.planner == ExperimentConfig().planner


@pytest.mark.parametrize(
    ("text", "fragment"),
    [("{oops", "not valid JSON"), ("[1, 2]", "expected a JSON object of config sections, got list")],
)
def test_bad_config_files_name_the_file(tmp_path, text, fragment) -> None:
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"bad\.json: .*{fragment}"):
        get_config(str(path))


def test_unknown_preset_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown preset 'nope'; expected one of \['paper-camera'"):
        get_config("nope")


# --- the nested layout: None = off, partial sections, dotted paths ---------------------------------------------


def test_a_module_that_is_off_round_trips_as_null(tmp_path) -> None:
    cfg = get_config("tiny-camera").replace(modules__spa=None, modules__rta=None)
    data = json.loads(cfg.to_json())
    assert data["modules"]["spa"] is None and data["modules"]["rta"] is None and data["modules"]["mrsa"] is not None
    assert ExperimentConfig.from_dict(data) == cfg
    baseline = get_config("tiny-object").replace(modules=ModulesConfig().baseline())
    assert ExperimentConfig.from_json(baseline.to_json()) == baseline
    path = tmp_path / "off.json"
    path.write_text(json.dumps({"modules": {"mrsa": None, "rces": {}}}))
    got = get_config(str(path)).modules
    assert got.mrsa is None and got.rces == RCESConfig() and got.spa == SPAConfig()


def test_tuples_and_nested_sections_round_trip() -> None:
    cfg = get_config("paper-camera").replace(
        camera__map__x_range=(-40.0, 40.0), camera__backbone__out_stages=(2, 3, 4), modules__mrsa__risk__tau=3.0
    )
    again = ExperimentConfig.from_dict(json.loads(cfg.to_json()))
    assert again == cfg and again.camera.map.x_range == (-40.0, 40.0) and again.modules.mrsa.risk.tau == 3.0
    assert isinstance(again.camera.detection.loss.code_weights, tuple)


def test_a_partial_section_keeps_the_defaults_of_where_it_sits() -> None:
    """The map's and the detection's banks default to other sizes than InstanceBankConfig() itself."""
    cfg = ExperimentConfig.from_dict({"camera": {"map": {"bank": {"num_temporal": 4}}}, "modules": {"mrsa": {}}})
    assert (cfg.camera.map.bank.num_queries, cfg.camera.map.bank.num_temporal) == (20, 4)
    assert cfg.camera.detection.bank.num_queries == 100 != InstanceBankConfig().num_queries
    assert cfg.modules.mrsa.risk.max_agents == 64 != RiskConfig().max_agents


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        ({"modules": {"spa": {"top_k": 3}}}, r"config\.modules\.spa: unknown field\(s\) \['top_k'\]"),
        ({"modules": {"mrsa": {"risk": {"tua": 1}}}}, r"config\.modules\.mrsa\.risk: unknown field\(s\) \['tua'\]"),
        ({"camera": {"detection": {"bank": {"num_anchors": 9}}}}, r"config\.camera\.detection\.bank: unknown"),
        ({"camera": {"detection": {"denoise": {"group": 3}}}}, r"config\.camera\.detection\.denoise: unknown"),
        ({"modules": {"spa": 3}}, r"config\.modules\.spa: expected a JSON object or null \(off\), got int"),
        ({"camera": {"map": None}}, r"config\.camera\.map: expected a JSON object, got NoneType"),
    ],
)
def test_nested_unknown_keys_and_wrong_shapes_name_their_dotted_path(data, fragment) -> None:
    with pytest.raises(ValueError, match=fragment):
        ExperimentConfig.from_dict(data)


def test_replace_reaches_any_depth_and_refuses_what_is_not_there() -> None:
    cfg = get_config("tiny-camera")
    new = cfg.replace(camera__detection__bank__num_queries=16, camera__detection__bank__num_temporal=8)
    assert new.camera.detection.bank == InstanceBankConfig(num_queries=16, num_temporal=8, memory_threshold=0.2)
    assert new.camera.map == cfg.camera.map and cfg.camera.detection.bank.num_queries == 100
    both = cfg.replace(modules=ModulesConfig().baseline(), modules__spa=SPAConfig(num_layers=2))
    assert both.modules == ModulesConfig(spa=SPAConfig(num_layers=2), mrsa=None, rces=None, rta=None)
    with pytest.raises(ValueError, match=r"config\.modules\.spa: is None"):
        cfg.replace(modules__spa=None).replace(modules__spa__num_layers=2)
    with pytest.raises(ValueError, match=r"config\.camera\.decoder: unknown field\(s\) \['ffn_dims'\]"):
        cfg.replace(camera__decoder__ffn_dims=64)


def test_a_module_switch_must_be_a_config_or_none() -> None:
    with pytest.raises(ValueError, match=r"config\.modules\.spa: expected a SPAConfig or None \(off\), got False"):
        ModulesConfig(spa=False)  # type: ignore[arg-type]


def test_the_risk_defaults_have_one_home() -> None:
    """RiskConfig's kernel constants are geometry's (the PRE metric's too), not a second copy."""
    risk = ModulesConfig().mrsa.risk
    assert (risk.tau, risk.sigma, risk.eps, risk.ttc_max) == (g.RISK_TAU, g.RISK_SIGMA, g.TTC_EPS, g.TTC_MAX)
    assert risk.dt == KEYFRAME_DT and RCESConfig().dt == KEYFRAME_DT


# --- configs saved in the flat layout of before the nesting (tests/flat_configs.py) -----------------------------------


def test_the_saved_flat_presets_migrate_to_todays() -> None:
    old = OLD_DEFAULTS
    assert ExperimentConfig.from_dict(migrate_config(saved("tiny_object"))) == ExperimentConfig().replace(**old)
    before = get_config("tiny-camera").replace(**BEFORE_SEEING)
    assert ExperimentConfig.from_dict(migrate_config(saved("tiny_camera"))) == before.replace(**old)


def test_every_flat_field_lands_in_its_nested_home() -> None:
    """The fixture sets every modules / camera field of the flat layout off its default."""
    cfg = ExperimentConfig.from_dict(migrate_config(saved("every_field")))
    cam = CameraConfig(
        embed_dim=96, image_height=160, image_width=320, front_camera=1, planner_agents=30, stage=1,
        backbone=BackboneConfig(depth=34, frozen_bn=True, frozen_stages=1, grad_checkpoint=True, weights="w.pth",
                                lr_scale=0.5),
        decoder=DecoderConfig(num_heads=6, num_layers=3, ffn_dim=192, dropout=0.05, num_groups=3),
        detection=DetectionConfig(bank=InstanceBankConfig(num_queries=90, num_temporal=40), num_learned_points=3,
                                  loss=DetectionLossConfig(weight=0.7)),
        map=MapConfig(bank=InstanceBankConfig(num_queries=24, num_temporal=6), num_learned_points=2, num_heights=3,
                      height_span=1.5, loss=MapLossConfig(weight=0.8)),
    )  # fmt: skip
    modules = ModulesConfig(
        spa=SPAConfig(top_k_agents=12, top_k_map=6, num_layers=2), mrsa=None,
        rces=RCESConfig(history=4, distance="euclidean", consistency_weight=0.5, temperature=2.0), rta=None,
    )  # fmt: skip
    assert cfg.camera == cam and cfg.modules == modules
    assert cfg.replace(camera=cam, modules=modules) == cfg  # nothing else moved
    assert cfg.planner.embed_dim == 96 and cfg.name == "every-field"


def test_the_flat_mrsa_and_rta_settings_land_in_theirs() -> None:
    data = saved("every_field")
    data["modules"].update(mrsa=True, rta=True)
    modules = ExperimentConfig.from_dict(migrate_config(data)).modules
    assert modules.mrsa == MRSAConfig(top_m=5, beta=1.5, risk=RiskConfig(tau=2.5, sigma=4.0, max_agents=32))
    assert modules.rta == RTAConfig(bidirectional=True, stop_map_gradient=False)


@pytest.mark.parametrize(
    ("flat", "expected"),
    [
        ({"modules": {"spa": False, "spa_layers": 3}}, {"modules": {"spa": None}}),
        ({"modules": {"top_m": 4}}, {"modules": {"mrsa": {"top_m": 4}}}),
        ({"camera": {"rta_bidirectional": True}}, {"camera": {}, "modules": {"rta": {"bidirectional": True}}}),
        ({"modules": {"rta": False}, "camera": {"rta_stop_gradient": False}}, {"modules": {"rta": None}, "camera": {}}),
        (
            {"camera": {"det_queries": 50, "stage": 1}},
            {"camera": {"detection": {"bank": {"num_queries": 50}}, "stage": 1}},
        ),
        (
            {"modules": {"spa": None}, "camera": {"embed_dim": 8}},
            {"modules": {"spa": None}, "camera": {"embed_dim": 8}},
        ),
        ({"train": {"steps": 3}}, {"train": {"steps": 3}}),
    ],
)
def test_partial_flat_dicts_migrate_and_nested_ones_stay(flat: dict, expected: dict) -> None:
    assert migrate_config(flat) == expected


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_todays_layout_passes_the_migration_unchanged(name: str) -> None:
    data = get_config(name).to_dict()
    assert migrate_config(data) == data


def test_a_mixed_layout_is_refused_naming_the_section() -> None:
    with pytest.raises(ValueError, match=r"config\.modules: mixes the flat layout \(\['top_m'\]\) with the nested"):
        migrate_config({"modules": {"top_m": 4, "mrsa": {"beta": 1.0}}})
    with pytest.raises(ValueError, match=r"config\.camera: mixes the flat layout \(\['det_queries'\]\)"):
        migrate_config({"camera": {"det_queries": 4, "detection": {}}})


def test_the_flat_layout_is_read_only_through_the_migration(tmp_path) -> None:
    """from_dict reads today's layout only; get_config and checkpoint_config (the readers of saved dicts) migrate."""
    with pytest.raises(ValueError, match=r"config\.modules: unknown field\(s\) \['beta', "):
        ExperimentConfig.from_dict(saved("tiny_object"))
    path = tmp_path / "old.json"
    path.write_text(json.dumps(saved("tiny_camera")))
    old = OLD_DEFAULTS
    assert get_config(str(path)) == get_config("tiny-camera").replace(**BEFORE_SEEING).replace(**old)


@pytest.mark.parametrize(
    ("flags", "off"),
    [
        (["--off", "spa", "--off", "rta"], {"spa", "rta"}),
        (["--baseline"], {"spa", "mrsa", "rces", "rta"}),
        ([], set()),
    ],
)
def test_the_train_cli_switches_modules_off(monkeypatch, tmp_path, flags: list[str], off: set[str]) -> None:
    """`gamead train --baseline / --off NAME` set those modules to None; `--stage` sets the stage's backbone lr."""
    import gamead.train
    from gamead import cli

    seen: list[ExperimentConfig] = []

    def fake_train(cfg: ExperimentConfig, *args, **kwargs):
        seen.append(cfg)
        return dataclasses.make_dataclass("Result", ["step", "losses", "checkpoint"])(0, [], "x")

    monkeypatch.setattr(gamead.train, "train", fake_train)
    base = ["train", "--config", "tiny-camera", "--data", str(tmp_path), "--out", str(tmp_path / "run")]
    assert cli.main([*base, *flags, "--stage", "1"]) == 0
    modules = seen[0].modules
    assert {name for name in ("spa", "mrsa", "rces", "rta") if getattr(modules, name) is None} == off
    assert seen[0].camera.stage == 1 and seen[0].camera.backbone.lr_scale == 0.5


def test_small_object_preset_has_the_study_depth() -> None:
    cfg = get_config("small-object")
    assert cfg.planner.num_layers >= 3 and cfg.planner.embed_dim >= 128
    assert cfg.encoder.embed_dim == cfg.planner.embed_dim and cfg.mode == "object"
