import pytest

from navcmpo.config import PRESETS, load_config, parse_override
from navcmpo.errors import ConfigError, NavcmpoError


@pytest.mark.parametrize("name", PRESETS)
def test_presets_validate(name):
    cfg = load_config(name)
    assert cfg.preset == name
    assert cfg.to_dict()["preset"] == name


def test_layers_apply_in_order(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("preset: tiny\nstage1:\n  lr: 0.01\n  iters: 7\n")
    cfg = load_config(config_file=f, overrides=["stage1.lr=0.02"], values={"stage1": {"batch_size": 3}})
    assert cfg.preset == "tiny" and cfg.stage1.iters == 7
    assert cfg.stage1.lr == 0.02 and cfg.stage1.batch_size == 3


def test_override_parsing():
    assert parse_override("a.b=3") == {"a": {"b": 3}}
    with pytest.raises(ConfigError):
        parse_override("nokey")


@pytest.mark.parametrize(
    "override, fragment",
    [("stage1.lrr=1", "stage1.lrr"), ("generator.method=foo", "unknown method"), ("data.robot=spot", "unknown robot"),
     ("generator.method_steps.foo=2", "unknown method"), ("generator.method_steps.navcmp=0", "method_steps"),
     ("generator.method_steps.navcmp=true", "method_steps")],
)
def test_bad_values_are_named(override, fragment):
    with pytest.raises(ConfigError, match=fragment):
        load_config("tiny", overrides=[override])


def test_unknown_preset_lists_valid():
    with pytest.raises(ConfigError, match="tiny, default, paper"):
        load_config("huge")


def test_check_families_is_the_one_family_check():
    from navcmpo.config import FAMILIES, check_families

    assert check_families(["home", " all", "home"]) == ["home", *[f for f in FAMILIES if f != "home"]]
    with pytest.raises(NavcmpoError, match="unknown scene family 'mars'; valid: cluttered-easy, .*, all"):
        check_families(["home", "mars"])
    with pytest.raises(NavcmpoError, match="valid: cluttered-easy, cluttered-hard, home, commercial$"):
        check_families(["all"], allow_all=False)
    with pytest.raises(NavcmpoError, match="no scene family given"):
        check_families(["", " "])
    with pytest.raises(ConfigError, match="at data: .*unknown scene family 'mars'"):
        load_config("tiny", overrides=["data.families=[mars]"])


def test_method_steps_are_per_method_and_steps_overrides_them():
    cfg = load_config("default")
    assert cfg.generator.method_steps == {"navcmp": 2}
    assert cfg.generator.sample_steps == 2  # navcmp, the preset's method
    for method, steps in (("navdp", 10), ("mp1", 1)):  # the method table's where the preset says nothing
        assert load_config("default", overrides=[f"generator.method={method}"]).generator.sample_steps == steps
    assert load_config("default", overrides=["generator.steps=4"]).generator.sample_steps == 4
    assert load_config("paper").generator.sample_steps == 5
