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


# ------------------------------------------------------ against the wire
@pytest.mark.parametrize(
    "data, fragment",
    [
        ({"drive": {"voltage_limit": 100.0}}, "[drive] voltage_limit: must be <= 30.0 (the VoltageCommand"),
        ({"drive": {"voltage_limit": 1000}}, "carries -30..30 V"),
        ({"hybrid": {"bang_bang_voltage": 50.0}}, "[hybrid] bang_bang_voltage: must be <= 30.0"),
        (
            {"safety": {"force_limit": 900.0}},
            "force_limit: must be <= 838.8607 (the ForceMeasurement",
        ),
        ({"fitness": {"divergence_force": 1e4}}, "[fitness] divergence_force: must be <= 838.8607"),
        ({"pso": {"damper": [1.0, 900.0]}}, "[pso] damper: must lie within [1, 700]"),
        ({"pso": {"mass": [0.001, 1.0]}}, "[pso] mass: must lie within [0.01, 20]"),
        (
            {"gains": {"initial": [0.01, 0.1, 1e308]}},
            "[gains] initial: B = 1e+308 is outside [1, 700]",
        ),
    ],
)
def test_a_limit_its_frame_cannot_carry_is_refused_naming_the_key_and_the_range(data, fragment):
    with pytest.raises(ConfigError) as caught:
        parse_config(data)
    assert fragment in str(caught.value) and "\n" not in str(caught.value)


def test_the_issue_configuration_is_refused_on_the_voltage_limit():
    with pytest.raises(ConfigError, match=r"\[drive\] voltage_limit: .*-30\.\.30 V\), got 100"):
        parse_config({"drive": {"voltage_limit": 100}, "hybrid": {"bang_bang_voltage": 50}})


def test_every_limit_the_defaults_allow_fits_its_frame():
    from bus.frames import signal_facts

    c = Config()
    command = signal_facts("VoltageCommand", "voltage_cmd")
    force = signal_facts("ForceMeasurement", "force")
    assert c.drive.voltage_limit <= command.maximum and -c.drive.voltage_limit >= command.minimum
    assert c.safety.force_limit <= force.maximum and c.fitness.divergence_force <= force.maximum


# ------------------------------------------------------------ the file
def test_a_bom_is_accepted(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf[pso]\nparticles = 12\n")
    assert load_config(path).pso.particles == 12


def test_a_fifo_is_refused_at_once(tmp_path):
    import os

    fifo = tmp_path / "config.toml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config(fifo)  # with no writer, a plain open() would block here


def test_a_device_is_refused_without_reading_it():
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config("/dev/zero")


def test_a_file_over_the_size_cap_is_refused(tmp_path):
    from rtforce.core.config import MAX_CONFIG_BYTES

    path = tmp_path / "big.toml"
    path.write_text("#" * (MAX_CONFIG_BYTES + 1))
    with pytest.raises(ConfigError, match="larger than 1,048,576 bytes"):
        load_config(path)
