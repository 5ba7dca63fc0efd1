from pathlib import Path

import pytest

from artiseg.config.fit import FitConfig, PoseOptimizer, config_from_dict, config_to_dict, load_config, replace_option
from artiseg.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_default_toml_is_the_library_default():
    assert load_config(ROOT / "configs" / "default.toml") == FitConfig()


def test_round_trip_and_override():
    cfg = replace_option(FitConfig(), "pose.optimizer", "adam")
    assert cfg.pose.optimizer is PoseOptimizer.ADAM
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_unknown_option_lists_valid_ones():
    with pytest.raises(ConfigError, match="unknown option em.iteratons.*iterations"):
        config_from_dict({"em": {"iteratons": 3}})
    with pytest.raises(ConfigError, match="unknown config section"):
        config_from_dict({"emm": {}})


def test_bad_enum_lists_choices():
    with pytest.raises(ConfigError, match="'gauss_newton', 'lbfgs', 'adam'"):
        config_from_dict({"pose": {"optimizer": "sgd"}})


def test_bad_values():
    with pytest.raises(ConfigError, match="em.iterations"):
        config_from_dict({"em": {"iterations": 0}})
    with pytest.raises(ConfigError, match="frame_outlier"):
        config_from_dict({"model": {"frame_outlier": 1.5}})


def test_invalid_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[em\niterations = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_for_hulls_turns_the_hull_term_on_once():
    from artiseg.config.fit import FitConfig, ModelOptions

    assert FitConfig().model.hull_penalty == 0.0
    assert FitConfig().for_hulls().model.hull_penalty == 1.0
    custom = FitConfig(model=ModelOptions(hull_penalty=3.0))
    assert custom.for_hulls() is custom


@pytest.mark.parametrize(
    "options, message",
    [
        ({"em": {"frame_stride": 2.0}}, "em.frame_stride must be an integer"),
        ({"model": {"mrf_sweeps": 1.5}}, "model.mrf_sweeps must be an integer"),
        ({"em": {"iterations": True}}, "em.iterations must be an integer"),
        ({"init": {"seed": "abc"}}, "init.seed must be an integer"),
        ({"model": {"beta_max": float("nan")}}, "model.beta_max must be a finite number"),
        ({"distance": {"band": "wide"}}, "distance.band must be a number"),
    ],
)
def test_option_types_are_checked(options, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(options)
    assert config_from_dict({"model": {"beta_max": 2}}).model.beta_max == 2  # an integer for a float is fine


def test_a_retired_option_is_read_with_a_warning_so_old_configs_still_load():
    with pytest.warns(UserWarning, match="option init.redundant is no longer used"):
        config = config_from_dict({"init": {"redundant": 1.5, "seed": 3}})
    assert config.init.seed == 3
