"""Bad input everywhere answers with one clear line (exit 2), never a traceback or a crash:
every subcommand's arguments, every configuration field, fault specs."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import typing
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.faults import FaultSpecError, parse_fault_spec
from rtforce.cli.main import main
from rtforce.core.config import Config, ConfigError, parse_config


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("bad-input")
    (d / "file.txt").write_text("x")
    (d / "bad.toml").write_text("[pso\n")
    (d / "badval.toml").write_text("[pso]\nparticles = -3\n")
    (d / "binary.toml").write_bytes(b"\xff\xfe\x00")
    (d / "columns.csv").write_text("a,b\n1,2\n")
    (d / "number.csv").write_text("mass,spring,damper\n1,x,3\n")
    os.mkfifo(d / "fifo.toml")
    (d / "wide.toml").write_text("[drive]\nvoltage_limit = 100\n[hybrid]\nbang_bang_voltage = 50\n")
    return {
        "fifo": str(d / "fifo.toml"),
        "wide": str(d / "wide.toml"),
        "dir": str(d),
        "file": str(d / "file.txt"),
        "under_file": str(d / "file.txt" / "x.json"),
        "no_folder": str(d / "no-such-folder"),
        "bad_toml": str(d / "bad.toml"),
        "bad_value": str(d / "badval.toml"),
        "binary": str(d / "binary.toml"),
        "columns": str(d / "columns.csv"),
        "number": str(d / "number.csv"),
    }


G = ["--gains", "0.01,0.1,9.263"]
VB = ["--bus", "virtual:bad-input"]
# (arguments, fragment of the one error line); {name} -> files[name]
CASES = [
    ([], "required: COMMAND"),
    (["nosuch"], "invalid choice"),
    # simulate
    (["simulate"], "one of the arguments --gains --csv --adapt is required"),
    (["simulate", "--gains", "1,1,1", "--memory", "m.json"], "--memory: only with --adapt"),
    (["simulate", "--csv", "no-such.csv"], "--csv: no such file: no-such.csv"),
    (["simulate", "--adapt", "--no-hybrid"], "--no-hybrid: not with --adapt"),
    (["simulate", "--gains", "a,b,c"], "three numbers"),
    (["simulate", "--gains", "1,2"], "three finite numbers > 0"),
    (["simulate", "--gains", "0,1,1"], "three finite numbers > 0"),
    (["simulate", "--gains", "nan,1,1"], "three finite numbers > 0"),
    (["simulate", "--gains", "1e-300,1,1"], "M = 1e-300 is outside [0.01, 20]"),
    (["simulate", "--gains", "1e308,1e308,1e308"], "M = 1e+308 is outside [0.01, 20]"),
    (["simulate", "--gains", "0.01,0.1,701"], "B = 701 is outside [1, 700]"),
    (["check-gains", "--gains", "1e308,1e308,1e308"], "outside [0.01, 20]"),
    (["certify", "--gains", "1e308,1e308,1e308", "--out", "{dir}/g.json"], "outside [0.01, 20]"),
    (["simulate", *G, "--duration", "-1"], "finite number > 0"),
    (["simulate", *G, "--duration", "0"], "finite number > 0"),
    (["simulate", *G, "--duration", "nan"], "finite number > 0"),
    (["simulate", *G, "--duration", "x"], "expected a number"),
    (["simulate", *G, "--duration", "1e9"], "at most 3600"),
    (["simulate", *G, "--config", "/nonexistent.toml"], "no such configuration file"),
    (["simulate", *G, "--config", "{bad_toml}"], "invalid TOML"),
    (["simulate", *G, "--config", "{binary}"], "cannot read"),
    (["simulate", *G, "--config", "{dir}"], "cannot read"),
    (["simulate", *G, "--config", "{bad_value}"], "[pso] particles"),
    (["simulate", *G, "--config", "{fifo}"], "not a regular file"),
    (["simulate", *G, "--config", "/dev/zero"], "not a regular file"),
    (["simulate", *G, "--config", "{wide}"], "[drive] voltage_limit: must be <= 30.0"),
    (["hil", "--config", "{wide}"], "the VoltageCommand frame carries -30..30 V"),
    (["gateway", "--check", "--config", "{fifo}"], "not a regular file"),
    (["simulate", *G, "--json", "{under_file}"], "not a folder"),
    (["simulate", *G, "--json", "{dir}"], "is a folder"),
    (["simulate", *G, "--plot", "{under_file}.png"], "not a folder"),
    (["simulate", *G, "--plot", "{dir}/x.xyz"], "suffix picks the format"),
    (["simulate", *G, "--plot", "{no_folder}/x.png"], "no such folder"),
    (["simulate", *G, "--json", "{no_folder}/x.json"], "no such folder"),
    # tune
    (["tune"], "--offline"),
    (["tune", "--offline", "--seed", "-1"], "--seed must be >= 0"),
    (["tune", "--offline", "--seed", "x"], "invalid int value"),
    (["tune", "--offline", "--json", "{under_file}"], "not a folder"),
    (["tune", "--offline", "--plot", "{dir}/x.txt"], "suffix picks the format"),
    (["tune", "--offline", "--plot", "{no_folder}/x.png"], "no such folder"),
    (["tune", "--offline", "--json", "{no_folder}/x.json"], "no such folder"),
    (["tune", "--offline", "--config", "{bad_value}"], "[pso] particles"),
    # report
    (["report", "--out", "{file}"], "a file of that name exists"),
    (["report", "--out", "{under_file}"], "cannot create"),
    (["report", "--config", "/nonexistent.toml"], "no such configuration file"),
    # check-gains
    (["check-gains"], "one of the arguments --gains --csv is required"),
    (["check-gains", "--gains", "x"], "three numbers"),
    (["check-gains", "--csv", "/nonexistent.csv"], "no such file"),
    (["check-gains", "--csv", "{columns}"], "needs columns"),
    (["check-gains", "--csv", "{number}"], "not a number"),
    (["check-gains", "--csv", "{dir}"], "is a directory"),
    (["check-gains", *G, "--k-env-range", "300,300"], "LO must be < HI"),
    (["check-gains", *G, "--k-env-range", "500,300"], "LO must be < HI"),
    (["check-gains", *G, "--k-env-range", "100,1000"], "outside the envelope [200, 5000]"),
    (["check-gains", *G, "--k-env-range", "200,9000"], "outside the envelope [200, 5000]"),
    (["check-gains", *G, "--k-env-range", "nan,1000"], "must be finite"),
    (["check-gains", *G, "--k-env-range", "300,inf"], "must be finite"),
    (["check-gains", *G, "--k-env-range", "300"], "LO,HI as two numbers"),
    (["check-gains", *G, "--k-env-range", "a,b"], "LO,HI as two numbers"),
    (["check-gains", "--csv", "{number}", "--k-env-range", "300,200"], "LO must be < HI"),
    (["certify", *G, "--out", "{dir}/g.json", "--k-env-range", "5000,200"], "LO must be < HI"),
    (["certify", *G, "--out", "{dir}/g.json", "--k-env-range", "50,200"], "outside the envelope"),
    # plant
    (["plant"], "required: --bus"),
    (["plant", "--bus", "nosuch:x"], "unknown interface"),
    (["plant", "--bus", "udp_multicast:x"], "udp_multicast"),
    (["plant", "--bus", "socketcand:127.0.0.1"], "the socketcand interface refuses it"),
    (["plant", "--bus", "remote:ws://10.0.0.1:1/"], "not a loopback address"),
    (["plant", *VB, "--dbc", "/nonexistent.dbc"], "DBC file not found"),
    (["plant", *VB, "--faults", "drop=2"], "fault spec item 'drop=2'"),
    (["plant", *VB, "--report-json", "{under_file}"], "not a folder"),
    (["plant", *VB, "--report-json", "{dir}"], "is a folder"),
    (["plant", *VB, "--report-json", "{no_folder}/p.json"], "no such folder"),
    (["plant", *VB, "--mode", "fast"], "invalid choice"),
    (["plant", *VB, "--config", "{bad_toml}"], "invalid TOML"),
    # control
    (["control"], "required: --bus"),
    (["control", "--bus", "nosuch:x"], "unknown interface"),
    (["control", *VB, "--gains", "1,2"], "three finite numbers"),
    (["control", *VB, "--duration", "-1"], "finite number > 0"),
    (["control", *VB, "--duration", "1e9"], "at most 3600"),
    (["control", *VB, "--json", "{under_file}"], "not a folder"),
    (["control", *VB, "--json", "{no_folder}/c.json"], "no such folder"),
    (["control", *VB, "--dbc", "/nonexistent.dbc"], "DBC file not found"),
    (["control", *VB, "--faults", "x"], "not KEY=VALUE"),
    (["control", *VB, "--config", "{bad_value}"], "[pso] particles"),
    # hil (nothing starts: every check comes first)
    (["hil", "--duration", "-1"], "finite number > 0"),
    (["hil", "--duration", "1e9"], "at most 3600"),
    (["hil", "--adapt", "--tune"], "--adapt: not with --tune or --gains"),
    (["hil", "--memory", "m.json"], "--memory: only with --adapt"),
    (["hil", "--adapt", "--memory", "{file}"], "not JSON"),
    (["hil", "--adapt", "--memory", "{under_file}"], "--memory: cannot write"),
    (["hil", "--seed", "-1"], "--seed must be >= 0"),
    (["hil", "--seed", "x"], "invalid int value"),
    (["hil", "--gains", "0,0,0"], "three finite numbers"),
    (["hil", "--gains", "1e-300,1,1"], "outside [0.01, 20]"),
    (["hil", "--report", "{file}"], "a file of that name exists"),
    (["hil", "--report", "{under_file}"], "cannot create"),
    (["hil", "--faults", "drop=x"], "--faults: fault spec item 'drop=x'"),
    (["hil", "--plant-faults", "nosuch=1"], "--plant-faults: fault spec item"),
    (["hil", "--faults", "only=NoSuchFrame"], "no such message"),
    (["hil", "--mode", "x"], "invalid choice"),
    (["hil", "--bus", "socketcan:bad name!"], "not a network interface name"),
    (["hil", "--config", "{binary}"], "cannot read"),
    (["hil", "--dbc", "{file}"], "DBC"),
]


@pytest.mark.parametrize("args, fragment", CASES, ids=[" ".join(a) or "(none)" for a, _ in CASES])
def test_every_bad_argument_exits_2_with_one_clear_line(files, capsys, args, fragment):
    argv = [a.format(**files) for a in args]
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert fragment in err, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("rtforce"), last


def test_a_refused_output_path_creates_no_folder(files, capsys):
    for option, name in (("--plot", "x.png"), ("--json", "x.json")):
        assert main(["simulate", *G, option, f"{files['no_folder']}/deeper/{name}"]) == 2
    assert not Path(files["no_folder"]).exists()
    capsys.readouterr()


def test_bench_refuses_an_output_in_a_missing_folder_before_it_runs(files, capsys):
    assert main(["bench", "--bus", "virtual:x", "--json", f"{files['no_folder']}/b.json"]) == 2
    assert "no such folder" in capsys.readouterr().err


def test_hil_help_lists_the_hub_bus(capsys):
    with pytest.raises(SystemExit):
        main(["hil", "--help"])
    assert "auto|hub|SPEC" in capsys.readouterr().out


def test_report_writes_to_a_folder_of_its_own_not_docs():
    from rtforce.cli.main import _build_parser

    assert _build_parser().parse_args(["report"]).out == "report"
    assert _build_parser().parse_args(["report", "--out", "docs"]).out == "docs"


# ------------------------------------------------------------ configuration
SECTIONS = [(f.name, typing.get_type_hints(Config)[f.name]) for f in dataclasses.fields(Config)]
FIELDS = [
    (name, f.name, typing.get_type_hints(cls)[f.name])
    for name, cls in SECTIONS
    for f in dataclasses.fields(cls)
]
_EXTREMES: dict[object, list] = {
    int: [-(2**63), -1, 0, 1, 10**6, 2**63],
    float: [-math.inf, -1e300, -1.0, 0.0, 5e-324, 1e-12, 1e12, 1e300, math.inf, math.nan],
    str: ["", " ", "x", "a" * 500, "\x00"],
    bool: [True, False],
}


def _extremes(hint) -> list:
    if hint in _EXTREMES:
        return _EXTREMES[hint]
    origin = typing.get_origin(hint)
    if origin is tuple:
        args = typing.get_args(hint)
        inner = args[0]
        item = _EXTREMES.get(inner, [0.0])
        if typing.get_origin(inner) is tuple:
            item = [[v, v] for v in _EXTREMES[float]]
        return [
            [],
            [item[0]],
            item[:2],
            item[:3],
            [item[-1]] * (len(args) if args[-1] is not Ellipsis else 4),
        ]
    return [v for option in typing.get_args(hint) for v in _extremes(option)]  # unions


@pytest.mark.parametrize("section, key, hint", FIELDS, ids=[f"{s}.{k}" for s, k, _ in FIELDS])
def test_every_field_takes_extreme_values_safely(section, key, hint):
    """Right type, extreme value: rejected naming the field, or accepted and usable (the
    system, the control loop and the drive firmware build from it)."""
    from firmware_model.node import build_firmware
    from rtforce.control_loop import ControlLoop
    from rtforce.system import build_system

    for value in _extremes(hint):
        try:
            config = parse_config({section: {key: value}})
        except ConfigError as err:
            # the field itself, or the other field of a cross-check it broke
            assert re.search(r"\[\w+\] \w+", str(err)), str(err)
            continue
        system = build_system(config)
        ControlLoop(system, config.gains.initial)
        build_firmware(config)


# ------------------------------------------------------------- fault specs
@settings(max_examples=300, deadline=None)
@given(
    st.text(
        alphabet=st.sampled_from(list("=,.@~+|-0123456789xabcdefghijklmnopqrstuvwxyzTRXE ")),
        max_size=40,
    )
)
def test_any_fault_spec_text_parses_or_says_why(text):
    try:
        spec = parse_fault_spec(text)
    except FaultSpecError as err:
        assert str(err) and "\n" not in str(err)
    else:
        assert spec.text == text.strip()


def test_a_file_path_that_is_not_a_config_says_so(tmp_path: Path):
    from rtforce.core.config import load_config

    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path)
