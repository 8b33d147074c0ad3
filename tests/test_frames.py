"""bus.frames and the code that reads the wire's facts from it instead of restating them."""

from __future__ import annotations

import cantools
import pytest

from bus.codec import DEFAULT_DBC
from bus.errors import UnknownMessageError
from bus.frames import signal_facts, value_names
from rtforce.core.config import Config, parse_config
from rtforce.core.errors import ConfigError
from rtforce.laws import MODE_ADAPTIVE, MODE_BANG_DOWN, MODE_BANG_UP, MODE_NAMES, MODE_SAFE


@pytest.fixture(scope="module")
def database() -> cantools.database.can.Database:
    return cantools.database.load_file(DEFAULT_DBC)


def test_signal_facts_are_the_dbc_signal(database: cantools.database.can.Database) -> None:
    force = database.get_message_by_name("ForceMeasurement").get_signal_by_name("force")
    facts = signal_facts("ForceMeasurement", "force")
    assert (facts.scale, facts.minimum, facts.maximum, facts.unit) == (
        force.scale, force.minimum, force.maximum, "N",
    )  # fmt: skip


def test_value_names_are_the_value_table_in_raw_order() -> None:
    assert value_names("PlantStatus", "state") == (
        "init", "running", "watchdog_fault", "stopped", "disarmed", "force_fault",
    )  # fmt: skip


def test_unknown_names_are_refused() -> None:
    with pytest.raises(UnknownMessageError, match="NoSuchFrame"):
        signal_facts("NoSuchFrame", "force")
    with pytest.raises(UnknownMessageError, match="ForceMeasurement has no signal 'torque'"):
        signal_facts("ForceMeasurement", "torque")


def test_mode_numbers_name_the_dbc_modes() -> None:
    """The laws number the modes for numba; the DBC names them: both orders must agree."""
    numbered = {MODE_ADAPTIVE: "adaptive", MODE_BANG_UP: "bang_bang_up",
                MODE_BANG_DOWN: "bang_bang_down", MODE_SAFE: "safe"}  # fmt: skip
    assert {number: MODE_NAMES[number] for number in numbered} == numbered
    assert len(MODE_NAMES) == len(numbered)
    assert value_names("ControllerTelemetry", "controller_mode") == MODE_NAMES


def test_configuration_defaults_quantize_as_the_frames_do() -> None:
    config = Config()
    assert config.sensor.force_resolution == signal_facts("ForceMeasurement", "force").scale
    assert config.sensor.position_resolution == signal_facts("ForceMeasurement", "position").scale
    assert config.drive.command_resolution == signal_facts("VoltageCommand", "voltage_cmd").scale


def test_force_limit_cannot_exceed_what_the_frame_carries() -> None:
    carried = signal_facts("ForceMeasurement", "force").maximum
    assert parse_config({"safety": {"force_limit": carried}}).safety.force_limit == carried
    with pytest.raises(ConfigError, match="force_limit"):
        parse_config({"safety": {"force_limit": carried + 1.0}})
