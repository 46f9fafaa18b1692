"""Config: shipped YAMLs load; unknown keys and bad values are rejected with their dotted
key path; malformed YAML is an InputError naming the file."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from pydantic import ValidationError

from selfpose.config import (
    CONFIG_DIR,
    SelfposeConfig,
    config_from_dict,
    deep_merge,
    load_config,
    named_config,
)
from selfpose.errors import InputError


def write_yaml(tmp_path: Path, data: dict, name: str = "c.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def assert_rejected_at(tmp_path: Path, data: dict, key: str) -> None:
    """Loading ``data`` fails with one line naming the file and the dotted ``key``."""
    p = write_yaml(tmp_path, data)
    with pytest.raises(InputError) as err:
        load_config(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}: ")
    assert f"{key}:" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("name", ["default", "tiny", "paper"])
def test_shipped_configs_load(name: str) -> None:
    cfg = named_config(name)
    assert isinstance(cfg, SelfposeConfig)
    assert cfg.sim.camera.width > 0 and len(cfg.sim.stages) >= 1
    assert cfg == load_config(CONFIG_DIR / f"{name}.yaml")


def test_shipped_configs_hold_what_their_comments_say() -> None:
    tiny, default, paper = named_config("tiny"), named_config("default"), named_config("paper")
    assert [s.n_frames for s in paper.sim.stages] == [389, 415, 429]
    assert (default.sim.camera.width, default.sim.camera.height) == (320, 288)
    assert sum(s.n_frames for s in tiny.sim.stages) < sum(s.n_frames for s in default.sim.stages)
    assert len({s.name for s in default.sim.stages}) == len(default.sim.stages)


def test_field_defaults_are_the_shipped_defaults() -> None:
    """default.yaml sets nothing: the main job runs on the field defaults, and those are the
    tuned settings (not a model that fails to learn: a warm-up before the confidence term,
    several voting points, the dense re-crop, the weight average)."""
    import yaml

    assert yaml.safe_load((CONFIG_DIR / "default.yaml").read_text()) == {}
    cfg = SelfposeConfig()
    assert cfg == named_config("default")
    assert [s.n_frames for s in cfg.sim.stages] == [389, 415, 429]
    assert cfg.pose.train.confidence_warmup_epochs > 0 and cfg.pose.model.pose_top_k > 1
    assert cfg.pose.model.recrop_points is not None and cfg.round.finetune_ema_decay is not None


def test_load_config_default_path_is_default_yaml() -> None:
    assert load_config() == named_config("default")


def test_digest_is_stable_and_content_sensitive(tmp_path: Path) -> None:
    a = named_config("tiny")
    assert a.digest() == named_config("tiny").digest() and len(a.digest()) == 16
    b = load_config(CONFIG_DIR / "tiny.yaml", overrides={"seed": 7})
    assert b.seed == 7 and b.digest() != a.digest()


def test_run_seed_offsets_the_seeds_the_config_leaves_unset() -> None:
    """``seed`` moves the simulation, training and split seeds (so another seed is another run),
    keeps those the config sets itself and the captured stages' seeds, and a dumped config
    validates to the same seeds again (not offset twice)."""
    base = named_config("tiny")
    cfg = load_config(CONFIG_DIR / "tiny.yaml", overrides={"seed": 3, "pose": {"train": {"seed": 9}}})
    assert (cfg.sim.train.seed, cfg.pose.train.seed, cfg.round.split_seed) == (base.sim.train.seed + 3, 9,
                                                                              base.round.split_seed + 3)
    assert [s.seed for s in cfg.sim.stages] == [s.seed for s in base.sim.stages]
    assert SelfposeConfig.model_validate(cfg.model_dump(mode="json")) == cfg
    assert (base.sim.train.seed, base.pose.train.seed, base.round.split_seed) == (1000, 0, 0)  # seed 0: as given


def test_overrides_deep_merge(tmp_path: Path) -> None:
    cfg = load_config(CONFIG_DIR / "tiny.yaml", overrides={"sim": {"camera": {"fx": 99.0}}})
    tiny = named_config("tiny")
    assert cfg.sim.camera.fx == 99.0
    assert cfg.sim.camera.width == tiny.sim.camera.width  # siblings kept
    assert deep_merge({"a": {"b": 1, "c": 2}}, {"a": {"b": 3}}) == {"a": {"b": 3, "c": 2}}


def test_configs_are_frozen() -> None:
    cfg = named_config("tiny")
    with pytest.raises(ValidationError):
        cfg.seed = 3  # type: ignore[misc]


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"bogus": 1}, "bogus"),
        ({"sim": {"bogus": 1}}, "sim.bogus"),
        ({"sim": {"noise": {"foo": 0.1}}}, "sim.noise.foo"),
        ({"sim": {"camera": {"fxx": 1.0}}}, "sim.camera.fxx"),
        ({"sim": {"stages": [{"name": "s", "n_frames": 3, "colour": 1}]}}, "sim.stages.0.colour"),
        ({"sim": {"stages": [{"name": "s", "n_frames": 3, "appearance": {"hue": 1}}]}},
         "sim.stages.0.appearance.hue"),
    ],
)
def test_unknown_keys_are_rejected_with_their_path(tmp_path: Path, data: dict, key: str) -> None:
    assert_rejected_at(tmp_path, data, key)


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"sim": {"stages": [{"name": "a", "n_frames": 5}, {"name": "b", "n_frames": -3}]}},
         "sim.stages.1.n_frames"),
        ({"sim": {"stages": [{"name": "a"}]}}, "sim.stages.0.n_frames"),  # required
        ({"sim": {"camera": {"width": 100, "cx": 150.0}}}, "sim.camera"),
        ({"sim": {"camera": {"depth_scale_m": 0}}}, "sim.camera.depth_scale_m"),
        ({"sim": {"noise": {"edge_dropout": 1.5}}}, "sim.noise.edge_dropout"),
        ({"sim": {"train": {"n_scenes": "many"}}}, "sim.train.n_scenes"),
        ({"seed": "x"}, "seed"),
        ({"round": {"finetune_ema_decay": 1.0}}, "round.finetune_ema_decay"),
        ({"sim": {"stages": [{"name": "a", "n_frames": 2, "radius_m": [2.0, 1.0]}]}}, "sim.stages.0"),
    ],
)
def test_bad_values_name_their_key(tmp_path: Path, data: dict, key: str) -> None:
    assert_rejected_at(tmp_path, data, key)


def test_principal_point_outside_image_names_cx() -> None:
    with pytest.raises(InputError, match=r"sim\.camera: .*cx=400.0 lies outside the image of size 320"):
        config_from_dict({"sim": {"camera": {"cx": 400.0}}})
    with pytest.raises(InputError, match=r"cy=-1.0"):
        config_from_dict({"sim": {"camera": {"cy": -1.0}}})


def test_several_problems_are_all_reported(tmp_path: Path) -> None:
    p = write_yaml(tmp_path, {"seed": "x", "sim": {"noise": {"foo": 1}}})
    with pytest.raises(InputError) as err:
        load_config(p)
    assert "seed:" in str(err.value) and "sim.noise.foo:" in str(err.value)


def test_malformed_yaml_names_the_file(tmp_path: Path) -> None:
    p = tmp_path / "broken.yaml"
    p.write_text("sim:\n  camera: {width: 320\n  noise: [\n")
    with pytest.raises(InputError) as err:
        load_config(p)
    assert str(err.value).startswith(f"{p}: not valid YAML")
    assert "\n" not in str(err.value)


def test_missing_and_non_mapping_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(InputError, match="mapping at the top level"):
        load_config(p)


def test_empty_file_gives_defaults(tmp_path: Path) -> None:
    p = tmp_path / "empty.yaml"
    p.write_text("")
    assert load_config(p) == SelfposeConfig()
