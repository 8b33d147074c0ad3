"""Strict configuration: every field validated, unknown keys rejected, errors name the field."""

import dataclasses
import typing

import pytest

from rtforce.core.config import Config, ConfigError, load_config, parse_config

SECTIONS = [(f.name, typing.get_type_hints(Config)[f.name]) for f in dataclasses.fields(Config)]
FIELDS = [(name, f.name) for name, cls in SECTIONS for f in dataclasses.fields(cls)]


def test_defaults_are_the_papers_settings():
    c = Config()
    assert (c.pso.particles, c.pso.iterations, c.pso.c1, c.pso.c2) == (24, 20, 2.1, 2.1)
    assert (c.pso.inertia_start, c.pso.inertia_end, c.pso.velocity_divisor) == (0.9, 0.6, 2.0)
    assert (c.pso.mass, c.pso.spring, c.pso.damper) == ((0.01, 20.0), (0.01, 20.0), (1.0, 700.0))
    assert (c.pi.kp, c.pi.ki, c.plant.k_env, c.hybrid.band) == (28.5, 7.0, 1000.0, 2.0)
    assert (c.model.k_env, c.model.k_env_range) == (1000.0, (200.0, 5000.0))


@pytest.mark.parametrize("section, key", FIELDS)
def test_every_field_rejects_a_wrong_type_naming_itself(section, key):
    with pytest.raises(ConfigError, match=rf"\[{section}\] {key}"):
        parse_config({section: {key: {"not": "valid"}}})


@pytest.mark.parametrize("section", [name for name, _ in SECTIONS])
def test_unknown_keys_are_rejected(section):
    with pytest.raises(ConfigError, match=rf"\[{section}\] unknown key 'bogus'"):
        parse_config({section: {"bogus": 1}})


@pytest.mark.parametrize(
    "data, fragment",
    [
        ({"nosuch": {}}, "unknown section"),
        ({"pso": {"particles": 1}}, "particles: must be >= 2"),
        ({"pso": {"particles": 2.5}}, "particles: expected int"),
        ({"pso": {"mass": [5, 1]}}, "mass"),
        ({"loop": {"rate_hz": float("nan")}}, "rate_hz: must be finite"),
        ({"hybrid": {"band": -1}}, "band"),
        ({"hybrid": {"margin": 3.0}}, "margin: must be < band"),
        ({"hybrid": {"enabled": 1}}, "enabled: expected bool"),
        ({"reference": {"steps": [[0.5, 1.0]]}}, "must start at 0"),
        ({"reference": {"steps": [[0.0, 1.0], [3.0, 2.0]]}}, "last step time must be < window"),
        ({"plant": {"k_env_schedule": [[1.0, 5.0], [0.5, 6.0]]}}, "increasing"),
        ({"plant": {"model": "eq9"}}, "model: must be one of"),
        ({"model": {"k_env_range": [5000.0, 200.0]}}, r"\[model\] k_env_range: must be \[low, high\]"),
        ({"model": {"k_env": 100.0}}, r"\[model\] k_env: must lie in k_env_range \[200, 5000\]"),
        ({"model": {"k_env_range": [200.0, float("inf")]}}, "k_env_range"),
        ({"model": {"estimator_memory": 0.0}}, "estimator_memory: must be > 0"),
        ({"gains": {"initial": [0.01, -1, 2]}}, "initial"),
        ({"pso": "not a table"}, "must be a table"),
    ],
)
def test_bad_values_give_one_clear_message(data, fragment):
    with pytest.raises(ConfigError, match=fragment):
        parse_config(data)


def test_files(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("[pso]\nparticles = 12\n[hybrid]\nbang_bang_voltage = 2\n")
    config = load_config(good)
    assert config.pso.particles == 12 and config.hybrid.bang_bang_voltage == 2.0
    bad = tmp_path / "bad.toml"
    bad.write_text("[pso\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "missing.toml")


def test_the_shipped_default_file_equals_the_defaults():
    from importlib.resources import files

    assert load_config(files("rtforce") / "default.toml") == Config()
