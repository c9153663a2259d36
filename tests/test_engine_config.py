"""Training configs: defaults <- YAML file <- key=value overrides, with errors that name the key."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pytest

from stackgrasp.data.cornell import CornellDataConfig
from stackgrasp.data.transforms import GraspAugmentConfig
from stackgrasp.utils.config import apply_overrides, dump_yaml, from_dict, load_config
from stackgrasp.errors import FormatError, StackgraspError


@dataclass
class Aug:
    rotation: float = 0.0
    hflip: float = 0.5


@dataclass
class Model:
    backbone: str = "resnet50"
    anchor_sizes: list[list[float]] = field(default_factory=lambda: [[24.0, 12.0]])
    crop_size: int | None = None
    pretrained: str | None = None
    half: bool = False


@dataclass
class Cfg:
    name: str = "run"
    epochs: int = 10
    lr: float = 1e-3
    model: Model = field(default_factory=Model)
    aug: Aug = field(default_factory=Aug)
    extra: dict[str, Any] = field(default_factory=dict)


def test_defaults_file_and_overrides_in_that_order(tmp_path):
    assert load_config(Cfg) == Cfg()
    path = tmp_path / "run.yaml"
    path.write_text("epochs: 20\nlr: 0.01\nmodel:\n  backbone: resnet18\n  crop_size: 300\naug:\n  rotation: 15\n")
    cfg = load_config(Cfg, path, ["epochs=30", "model.crop_size=null", "aug.hflip=0"])
    assert cfg.epochs == 30  # override beats the file
    assert cfg.lr == 0.01  # the file beats the default
    assert cfg.model.backbone == "resnet18" and cfg.model.crop_size is None
    assert cfg.model.anchor_sizes == [[24.0, 12.0]] and cfg.model.half is False  # nested defaults survive a partial file
    assert cfg.aug == Aug(rotation=15.0, hflip=0.0)
    assert isinstance(cfg.aug.hflip, float) and isinstance(cfg.aug.rotation, float)
    base = Cfg(name="base", epochs=5)
    assert load_config(Cfg, None, ["lr=0.5"], base=base) == Cfg(name="base", epochs=5, lr=0.5)


def test_override_values_are_parsed_as_yaml():
    cfg = load_config(
        Cfg,
        None,
        [
            "model.anchor_sizes=[[16, 8], [32.5, 12]]",
            "model.half=true",
            "model.pretrained=/data/resnet50.pth",
            "model.crop_size=224",
            "extra.note=hello world",
            "name=",
            "epochs=7",
        ],
    )
    assert cfg.model.anchor_sizes == [[16.0, 8.0], [32.5, 12.0]]
    assert all(isinstance(v, float) for row in cfg.model.anchor_sizes for v in row)
    assert cfg.model.half is True and cfg.model.pretrained == "/data/resnet50.pth" and cfg.model.crop_size == 224
    assert cfg.extra == {"note": "hello world"} and cfg.name == "" and cfg.epochs == 7


def test_scientific_notation_numbers(tmp_path):
    # PyYAML reads 1e-4 (no dot) as a string; a learning rate written that way must still work
    assert load_config(Cfg, None, ["lr=1e-4"]).lr == pytest.approx(1e-4)
    assert load_config(Cfg, None, ["lr=-2.5E+3"]).lr == -2500.0
    path = tmp_path / "c.yaml"
    path.write_text("lr: 3e-5\n")
    assert load_config(Cfg, path).lr == pytest.approx(3e-5)
    with pytest.raises(StackgraspError, match=r"config\.lr: expected a number"):
        load_config(Cfg, None, ["lr=fast"])
    with pytest.raises(StackgraspError, match=r"epochs: expected an integer"):
        load_config(Cfg, None, ["epochs=1e3"])


def test_only_true_and_false_are_booleans(tmp_path):
    # YAML 1.1 reads off/on/yes/no as booleans, which would turn ``train.amp=off`` into False
    cfg = load_config(Cfg, None, ["name=off", "extra.mode=no", "model.half=True"])
    assert cfg.name == "off" and cfg.extra == {"mode": "no"} and cfg.model.half is True
    path = tmp_path / "c.yaml"
    path.write_text("name: yes\nmodel:\n  backbone: On\n  half: false\n")
    cfg = load_config(Cfg, path)
    assert cfg.name == "yes" and cfg.model.backbone == "On" and cfg.model.half is False
    with pytest.raises(StackgraspError, match=r"config\.model\.half: expected true/false, got 'on'"):
        load_config(Cfg, None, ["model.half=on"])


@pytest.mark.parametrize(
    "override, key",
    [
        ("epochs=ten", "config.epochs"),
        ("epochs=2.5", "config.epochs"),
        ("epochs=true", "config.epochs"),
        ("lr=[1, 2]", "config.lr"),
        ("model.half=maybe", "config.model.half"),
        ("model.anchor_sizes=3", "config.model.anchor_sizes"),
        ("model.anchor_sizes=[[1, x]]", "config.model.anchor_sizes[0][1]"),
        ("model.crop_size=big", "config.model.crop_size"),
        ("aug=3", "config.aug"),
        ("name=[a]", "config.name"),
    ],
)
def test_wrong_types_name_the_key(override, key):
    with pytest.raises(StackgraspError) as err:
        load_config(Cfg, None, [override])
    assert str(err.value).startswith(key + ":"), str(err.value)


def test_unknown_keys_name_the_key_and_the_file(tmp_path):
    with pytest.raises(StackgraspError, match=r"config\.model: unknown key\(s\) bakbone"):
        load_config(Cfg, None, ["model.bakbone=resnet18"])
    with pytest.raises(StackgraspError, match=r"config: unknown key\(s\) epoch;"):
        load_config(Cfg, None, ["epoch=3"])
    path = tmp_path / "typo.yaml"
    path.write_text("epochs: 3\naug:\n  rotaton: 10\n")
    with pytest.raises(StackgraspError) as err:
        load_config(Cfg, path)
    assert str(path) in str(err.value) and "rotaton" in str(err.value)
    path.write_text("lr: quick\n")
    with pytest.raises(StackgraspError, match=rf"{path.name}\.lr: expected a number"):
        load_config(Cfg, path)


def test_bad_files_and_overrides(tmp_path):
    with pytest.raises(FormatError, match="not found"):
        load_config(Cfg, tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("epochs: 3\nmodel: [unclosed\n")
    with pytest.raises(FormatError) as err:
        load_config(Cfg, bad)
    assert str(bad) in str(err.value) and err.value.line is not None
    top = tmp_path / "list.yaml"
    top.write_text("- 1\n- 2\n")
    with pytest.raises(FormatError, match="mapping"):
        load_config(Cfg, top)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_config(Cfg, empty) == Cfg()
    with pytest.raises(StackgraspError, match="key=value"):
        load_config(Cfg, None, ["epochs"])
    with pytest.raises(StackgraspError, match="cannot parse"):
        load_config(Cfg, None, ["model.anchor_sizes=[[1, 2"])


def test_apply_overrides_does_not_touch_its_input():
    data = {"model": {"backbone": "resnet50"}, "epochs": 1}
    out = apply_overrides(data, ["model.backbone=resnet18", "model.new.deep=1"])
    assert data == {"model": {"backbone": "resnet50"}, "epochs": 1}
    assert out == {"model": {"backbone": "resnet18", "new": {"deep": 1}}, "epochs": 1}


def test_dump_yaml_round_trips(tmp_path):
    cfg = load_config(Cfg, None, ["lr=1e-5", "model.crop_size=200", "model.anchor_sizes=[[10.5, 4]]", "extra.k=[1, 2]"])
    path = tmp_path / "dumped.yaml"
    path.write_text(dump_yaml(cfg))
    assert load_config(Cfg, path) == cfg


def test_real_data_config_with_nested_augmentation(tmp_path):
    path = tmp_path / "data.yaml"
    path.write_text("root: /data/cornell\nsplit: object\nobjects_file: objs.txt\naugment:\n  rotation: 30\n  hflip: 0.5\n")
    cfg = load_config(CornellDataConfig, path, ["augment.shift_min=20", "augment.shift_max=50", "folds=5", "fold=4"])
    assert isinstance(cfg.augment, GraspAugmentConfig)
    assert cfg.augment.rotation == 30.0 and cfg.augment.shift_min == 20.0 and cfg.augment.shift_max == 50.0
    assert cfg.augment.brightness == GraspAugmentConfig().brightness  # untouched defaults stay
    assert (cfg.root, cfg.split, cfg.objects_file, cfg.folds, cfg.fold) == ("/data/cornell", "object", "objs.txt", 5, 4)
    with pytest.raises(StackgraspError, match=r"augment: unknown key\(s\) rotate"):
        load_config(CornellDataConfig, None, ["augment.rotate=10"])
    assert from_dict(CornellDataConfig, {"augment": GraspAugmentConfig(rotation=5.0)}).augment.rotation == 5.0
