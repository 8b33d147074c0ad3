"""rtforce certify and the gateway's parts: certified gains, start-up checks and refusals (exit 2),
rotating bus log, status file, bus monitor, and the deploy/ files (systemd-analyze verify)."""

from __future__ import annotations

import configparser
import contextlib
import io
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bus.codec import FrameCodec
from rtforce.certify import (
    conditions_mismatch,
    gains_from_file,
    load_certified,
)
from rtforce.cli.main import main
from rtforce.core.config import Config, load_config, parse_config
from rtforce.core.errors import UsageError
from rtforce.gateway.buslog import RotatingBusLog, log_files
from rtforce.gateway.checks import check_bitrate, check_socketcan_up, parse_ip_details
from rtforce.gateway.monitor import BusMonitor
from rtforce.gateway.status import write_status

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
PAPER = (0.01, 0.1, 9.263)


def _gateway_toml(folder: Path, bus: str = "socketcan:vcan7", extra: str = "") -> Path:
    path = folder / "gateway.toml"
    path.write_text(
        f'{extra}\n[gateway]\nbus = "{bus}"\nbitrate = 0\ngains_file = "gains.json"\n'
        'log_dir = "logs"\nstatus_file = "run/status.json"\n'
    )
    return path


@pytest.fixture(scope="module")
def certified(tmp_path_factory) -> Path:
    """One real `rtforce certify`, in this process (the gate runs once for the module)."""
    folder = tmp_path_factory.mktemp("certified")
    config = _gateway_toml(folder)
    out = folder / "gains.json"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["certify", "--gains", "0.01,0.1,9.263", "--config", str(config), "--out", str(out)])
    assert code == 0 and "certified" in printed.getvalue(), printed.getvalue()
    return out


def _copy_certified(certified: Path, folder: Path) -> Path:
    target = folder / "gains.json"
    shutil.copy(certified, target)
    return target


def _refusal(argv: list[str], capsys) -> str:
    """main(argv) must exit 2 with exactly one line on stderr; returns it."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("rtforce gateway: error: ")
    return err[0]


# --- certified gains -------------------------------------------------------------------------------


def test_certified_file_holds_gains_verdict_conditions_and_hashes(certified):
    data = json.loads(certified.read_text())
    assert data["gains"] == dict(zip(("mass", "spring", "damper"), PAPER, strict=True))
    assert data["verdict"]["accepted"] is True and data["verdict"]["reason"] == "certified"
    conditions = data["certified_for"]
    assert (conditions["rate_hz"], conditions["k_env"], conditions["plant_model"]) == (1000.0, 1000.0, "eq8")
    assert conditions["gate"]["min_modulus_margin"] == Config().gate.min_modulus_margin
    assert re.fullmatch(r"sha256:[0-9a-f]{64}", data["hash"])
    cert = load_certified(certified)
    assert cert.gains == PAPER
    cert.check_for(Config())  # same gate-relevant configuration: no exception


def test_an_edited_certificate_is_refused(certified, tmp_path):
    data = json.loads(certified.read_text())
    data["gains"]["damper"] = 50.0
    data["verdict"]["damper"] = 50.0
    edited = tmp_path / "gains.json"
    edited.write_text(json.dumps(data))
    with pytest.raises(UsageError, match="edited or is damaged"):
        load_certified(edited)


def test_certificates_for_another_k_env_or_rate_name_the_fields(certified):
    cert = load_certified(certified)
    other = parse_config({"model": {"k_env": 1500.0}, "loop": {"rate_hz": 500.0}})
    problems = conditions_mismatch(cert.certified_for, other)
    assert problems == [
        "[loop] rate_hz: certified 1000.0, here 500.0",
        "[model] k_env: certified 1000.0, here 1500.0",
    ]
    with pytest.raises(UsageError, match=r"certified for another configuration: \[loop\] rate_hz"):
        cert.check_for(other)
    # what the gate does not model does not void a certificate
    cert.check_for(parse_config({"hybrid": {"band": 3.0}, "gateway": {"bus": "socketcan:can1"}}))


def test_gains_are_read_from_tune_hil_and_certified_files(tmp_path, certified):
    tune = tmp_path / "tune.json"
    tune.write_text(json.dumps({"best": {"mass": 0.02, "spring": 0.2, "damper": 9.0}, "best_fitness": 1.0}))
    assert gains_from_file(tune) == ((0.02, 0.2, 9.0), "tune")
    hil = tmp_path / "report.json"
    hil.write_text(json.dumps({"faults": [], "tune": {"best": {"mass": 0.03, "spring": 0.3, "damper": 8.0}}}))
    assert gains_from_file(hil) == ((0.03, 0.3, 8.0), "hil")
    assert gains_from_file(certified) == (PAPER, "certified")
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"faults": [], "cycles": 10}))
    with pytest.raises(UsageError, match="only after `rtforce hil --tune`"):
        gains_from_file(plain)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"best": {"mass": -1, "spring": 0.2, "damper": 9.0}}))
    with pytest.raises(UsageError, match="finite and > 0"):
        gains_from_file(bad)


def test_certify_cli_rejects_unstable_gains_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "gains.json"
    assert main(["certify", "--gains", "0.01,0.01,1", "--out", str(out)]) == 1
    assert "REJECTED" in capsys.readouterr().err and not out.exists()
    assert main(["certify", "--from", str(tmp_path / "missing.json"), "--out", str(out)]) == 2
    assert "no such file" in capsys.readouterr().err


# --- refusals: one clear line, exit 2 ------------------------------------------------------------


def test_gateway_refuses_a_missing_bus(certified, tmp_path, capsys):
    config = _gateway_toml(tmp_path, bus="socketcan:vcan7")
    _copy_certified(certified, tmp_path)
    line = _refusal(["gateway", "--config", str(config)], capsys)
    assert "no network interface vcan7" in line and "ip link add dev vcan7 type vcan" in line


@pytest.mark.slow
def test_gateway_waits_bus_wait_for_the_bus_then_refuses(certified, tmp_path, capsys):
    config = _gateway_toml(tmp_path, bus="socketcan:vcan7")
    config.write_text(config.read_text() + "bus_wait = 0.6\n")
    _copy_certified(certified, tmp_path)
    started = time.monotonic()
    line = _refusal(["gateway", "--config", str(config)], capsys)
    assert "no network interface vcan7" in line and line.endswith("(after waiting 0.6 s)")
    assert time.monotonic() - started >= 0.6


def test_gateway_refuses_uncertified_gains(tmp_path, capsys):
    config = _gateway_toml(tmp_path)
    (tmp_path / "gains.json").write_text(json.dumps({"best": {"mass": 0.01, "spring": 0.1, "damper": 9.263}}))
    line = _refusal(["gateway", "--config", str(config)], capsys)
    assert "not a certified gains file" in line and "rtforce certify --from" in line
    (tmp_path / "gains.json").unlink()
    assert "no such file" in _refusal(["gateway", "--config", str(config)], capsys)


def test_gateway_refuses_a_certificate_the_gate_rejected(certified, tmp_path, capsys):
    """A hand-made file whose hashes are right but whose verdict is a rejection."""
    from rtforce.certify import _sha256

    data = json.loads(certified.read_text())
    data["verdict"]["accepted"] = False
    data["verdict"]["reason"] = "unstable: test"
    body = {k: v for k, v in data.items() if k != "hash"}
    data["hash"] = _sha256(body)
    (tmp_path / "gains.json").write_text(json.dumps(data))
    line = _refusal(["gateway", "--config", str(_gateway_toml(tmp_path))], capsys)
    assert "the stability gate rejected them (unstable: test)" in line


@pytest.mark.parametrize(
    "extra, field",
    [
        ("[model]\nk_env = 1500.0\n", r"\[model\] k_env: certified 1000.0, here 1500.0"),
        ("[loop]\nrate_hz = 500.0\n", r"\[loop\] rate_hz: certified 1000.0, here 500.0"),
    ],
    ids=["k_env", "rate"],
)
def test_gateway_refuses_gains_certified_for_another_configuration(certified, tmp_path, capsys, extra, field):
    config = _gateway_toml(tmp_path, extra=extra)
    _copy_certified(certified, tmp_path)
    line = _refusal(["gateway", "--config", str(config)], capsys)
    assert re.search("certified for another configuration: " + field, line), line


@pytest.mark.parametrize(
    "toml, message",
    [
        ('[gateway]\nbus = "udp_multicast:x"\n', "udp_multicast interface is refused"),
        ('[gateway]\nbus = "virtual:x"\n', "in-process only"),
        ('[gateway]\nlog_name = "bus.pcap"\n', r"\[gateway\] log_name: must end in one of"),
        ("[gateway]\nbitrate = -1\n", r"\[gateway\] bitrate: must be >= 0"),
        ("[gateway]\nbogus = 1\n", r"\[gateway\] unknown key 'bogus'"),
        ("[gateway\n", "invalid TOML"),
    ],
    ids=["udp-multicast", "virtual", "log-suffix", "bitrate", "unknown-key", "toml"],
)
def test_gateway_refuses_an_invalid_configuration(tmp_path, capsys, toml, message):
    config = tmp_path / "bad.toml"
    config.write_text(toml)
    assert re.search(message, _refusal(["gateway", "--config", str(config)], capsys))


@pytest.mark.slow
def test_refusal_end_to_end_is_one_line_and_exit_2(certified, tmp_path):
    config = _gateway_toml(tmp_path, extra="[model]\nk_env = 1500.0\n")
    _copy_certified(certified, tmp_path)
    result = subprocess.run(
        [sys.executable, "-m", "rtforce.cli.main", "gateway", "--config", str(config)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "rtforce gateway: error: gains" in result.stderr
    assert not (tmp_path / "run" / "status.json").exists()  # refused before it started


# --- bus checks -----------------------------------------------------------------------------------


def _fake_link(
    root: Path, name: str, *, kind: int = 280, operstate: str = "unknown", up: bool = True
) -> None:
    folder = root / name
    folder.mkdir(parents=True)
    (folder / "type").write_text(f"{kind}\n")
    (folder / "operstate").write_text(f"{operstate}\n")
    (folder / "flags").write_text("0x1\n" if up else "0x0\n")


def test_socketcan_presence_checks_read_sysfs(tmp_path):
    _fake_link(tmp_path, "vcan0")
    _fake_link(tmp_path, "can0", operstate="down", up=False)
    _fake_link(tmp_path, "eth0", kind=1, operstate="up")
    assert check_socketcan_up("vcan0", 0, root=tmp_path) == "vcan0 present, up (operstate unknown)"
    with pytest.raises(
        UsageError, match=r"can0 is down \(operstate down\); bring it up: ip link set can0 up"
    ):
        check_socketcan_up("can0", 250000, root=tmp_path)
    with pytest.raises(UsageError, match="eth0 is not a CAN interface"):
        check_socketcan_up("eth0", 0, root=tmp_path)
    with pytest.raises(UsageError, match="no network interface can1; is the CAN adapter connected"):
        check_socketcan_up("can1", 0, root=tmp_path)
    with pytest.raises(UsageError, match=r"after waiting 0\.3 s"):
        check_socketcan_up("can1", 0, 0.3, root=tmp_path, poll_s=0.1)


IP_CAN0 = """[{"ifindex":5,"ifname":"can0","flags":["NOARP","UP","LOWER_UP","ECHO"],"mtu":16,
"operstate":"UP","linkinfo":{"info_kind":"can","info_data":{"ctrlmode":[],"state":"ERROR-ACTIVE",
"restart_ms":100,"bittiming":{"bitrate":500000,"sample_point":"0.875","tq":125,"prop_seg":6,
"phase_seg1":7,"phase_seg2":2,"sjw":1,"brp":1}}}}]"""
IP_VCAN0 = """[{"ifindex":4,"ifname":"vcan0","flags":["NOARP","UP","LOWER_UP"],"mtu":72,
"operstate":"UNKNOWN","linkinfo":{"info_kind":"vcan"}}]"""


def test_bit_rate_as_iproute2_and_sysfs_report_it(tmp_path):
    can0, vcan0 = parse_ip_details(IP_CAN0), parse_ip_details(IP_VCAN0)
    assert can0 == {"kind": "can", "bitrate": 500000, "state": "ERROR-ACTIVE"}
    assert vcan0 == {"kind": "vcan", "bitrate": None, "state": None}
    assert check_bitrate("vcan0", 500000, root=tmp_path, details=vcan0) == (
        "not reported (vcan has no bit rate)"
    )
    assert "500000 bit/s (ip -details; as configured), CAN state ERROR-ACTIVE" in check_bitrate(
        "can0", 500000, root=tmp_path, details=can0
    )
    with pytest.raises(UsageError, match=r"runs at 500000 bit/s, \[gateway\] bitrate is 250000"):
        check_bitrate("can0", 250000, root=tmp_path, details=can0)
    with pytest.raises(UsageError, match="the CAN controller is BUS-OFF"):
        check_bitrate("can0", 500000, root=tmp_path, details={**can0, "state": "BUS-OFF"})
    (tmp_path / "can1" / "can_bittiming").mkdir(parents=True)
    (tmp_path / "can1" / "can_bittiming" / "bitrate").write_text("1000000\n")
    assert "1000000 bit/s (sysfs; not checked" in check_bitrate("can1", 0, root=tmp_path, details={})


def test_bit_rate_of_a_real_non_can_interface_is_not_reported():
    """Through the real `ip` command: lo exists everywhere and has no CAN bit timing."""
    if shutil.which("ip") is None and not Path("/usr/sbin/ip").exists():
        pytest.skip("no ip command (iproute2) here")
    assert check_bitrate("lo", 500000).startswith("not reported (the interface says none)")


# --- bus log, status file, monitor ---------------------------------------------------------------


def _frames(codec: FrameCodec, n: int) -> list[can.Message]:
    out = []
    for i in range(n):
        msg = codec.encode("VoltageCommand", {"voltage_cmd": (i % 100) * 0.01, "controller_mode": "adaptive"})
        msg.timestamp = 1000.0 + i * 1e-3
        out.append(msg)
    return out


@pytest.mark.parametrize("name", ["bus.log", "bus.asc", "bus.blf", "bus.csv"])
def test_bus_log_rotates_by_size_keeps_count_files_and_each_parses(tmp_path, name):
    codec = FrameCodec()
    log = RotatingBusLog(tmp_path, name, max_bytes=2048, count=3, channel="vcan0")
    frames = _frames(codec, 1000)
    for msg in frames:
        log.on_message_received(msg)
    log.stop()
    files = log_files(tmp_path, name)
    assert log.rotations >= 5 and log.deleted == log.rotations - 2
    assert len(files) == 3 == log.kept and files[-1] == tmp_path / name
    kept = [msg for path in files for msg in can.LogReader(path)]
    # the newest frames, in order, none lost inside the kept files
    assert [bytes(m.data) for m in kept] == [bytes(m.data) for m in frames[-len(kept) :]]
    if name == "bus.log":  # candump -L names the interface
        assert all(m.channel == "vcan0" for m in kept)
        assert all(path.stat().st_size <= 2048 + 64 for path in files)


def test_listing_the_logs_survives_a_file_deleted_meanwhile(tmp_path, monkeypatch):
    """The status loop lists the logs while the notifier thread rotates and deletes them."""
    for name in ("bus_2026-01-01T000000_#000.log", "bus_2026-01-01T000001_#001.log", "bus.log"):
        (tmp_path / name).write_text("")
    real_stat = Path.stat

    def vanishing(self, *args, **kwargs):
        if self.name.endswith("#000.log"):
            raise FileNotFoundError(self)
        return real_stat(self, *args, **kwargs)

    monkeypatch.setattr(Path, "stat", vanishing)
    assert [p.name for p in log_files(tmp_path, "bus.log")] == ["bus_2026-01-01T000001_#001.log", "bus.log"]


def test_status_file_is_replaced_atomically(tmp_path):
    path = tmp_path / "status.json"
    write_status(path, {"state": "running", "cycles": 1})
    write_status(path, {"state": "stopped", "cycles": 2})
    assert json.loads(path.read_text()) == {"state": "stopped", "cycles": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["status.json"]


def test_monitor_counts_frames_and_keeps_the_last_heartbeat():
    codec = FrameCodec()
    monitor = BusMonitor(codec)
    for i in range(3):
        status = {"state": "running", "fault_code": "none", "cycle_count": 100 * i, "voltage_ceiling": 12.0}
        monitor.on_message_received(codec.encode("ControllerStatus", status))
    monitor.on_message_received(
        codec.encode("VoltageCommand", {"voltage_cmd": 0.0, "controller_mode": "safe"})
    )
    bad = codec.encode("VoltageCommand", {"voltage_cmd": 1.0, "controller_mode": "adaptive"})
    bad.data[0] ^= 0xFF
    monitor.on_message_received(bad)
    seen = monitor.snapshot()
    assert seen["heartbeats"] == 3 and seen["controller"]["cycle_count"] == 200
    assert seen["controller"]["state"] == "running"
    assert seen["last_command"]["voltage_cmd"] == 0.0 and seen["last_command"]["controller_mode"] == "safe"
    assert seen["frames"]["seen"] == 5 and seen["frames"]["rejected"]["crc"] == 1
    json.dumps(seen, allow_nan=False)


# --- deploy/ ---------------------------------------------------------------------------------------

UNIT = DEPLOY / "systemd" / "rtforce-gateway.service"


def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    """With ExecStart pointed at this venv's rtforce (verify checks the binary exists). Any output
    (a warning such as an unknown key) fails too. systemd 252's verify does not check User=; the
    next test checks that deploy/sysusers.d creates that user."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed (Debian: apt-get install systemd)")
    rtforce = Path(sys.executable).with_name("rtforce")
    assert rtforce.exists(), "the venv has no rtforce script: pip install -e ."
    text = UNIT.read_text()
    assert "ExecStart=/opt/rtforce/venv/bin/rtforce gateway --config /etc/rtforce/gateway.toml" in text
    unit = tmp_path / UNIT.name
    unit.write_text(text.replace("/opt/rtforce/venv/bin/rtforce", str(rtforce)))
    result = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stdout == "" and result.stderr == "", result.stderr
    # and a broken copy is caught, so the check above means something
    broken = tmp_path / "broken.service"
    broken.write_text(unit.read_text().replace("Type=exec", "Type=exec\nCPUSchedulingPriority=x"))
    result = subprocess.run([analyze, "verify", str(broken)], capture_output=True, text=True, timeout=60)
    assert "Failed to parse CPU scheduling priority" in result.stderr


def _unit_values(key: str) -> list[str]:
    return [line.split("=", 1)[1] for line in UNIT.read_text().splitlines() if line.startswith(f"{key}=")]


def test_unit_runs_unprivileged_with_real_time_limits_and_keeps_can_sockets():
    assert _unit_values("User") == ["rtforce"] and _unit_values("Group") == ["rtforce"]
    assert _unit_values("CPUSchedulingPolicy") == ["fifo"] and _unit_values("LimitMEMLOCK") == ["infinity"]
    assert int(_unit_values("LimitRTPRIO")[0]) >= Config().runtime.priority
    assert set(_unit_values("AmbientCapabilities")[0].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert "AF_CAN" in _unit_values("RestrictAddressFamilies")[0].split()
    for forbidden in ("PrivateNetwork", "RestrictRealtime", "MemoryDenyWriteExecute"):
        assert not _unit_values(forbidden), f"{forbidden} would break CAN sockets, SCHED_FIFO or numba"
    assert _unit_values("RestartPreventExitStatus") == ["2"] and _unit_values("KillMode") == ["mixed"]
    gateway = load_config(DEPLOY / "etc" / "gateway.toml")
    assert set(gateway.runtime.cpus) <= {int(c) for c in _unit_values("CPUAffinity")[0].split()}


def test_sysusers_creates_the_units_user(tmp_path):
    sysusers = shutil.which("systemd-sysusers")
    if sysusers is None:
        pytest.skip("systemd-sysusers is not installed")
    (tmp_path / "etc").mkdir()
    conf = DEPLOY / "sysusers.d" / "rtforce.conf"
    result = subprocess.run([sysusers, f"--root={tmp_path}", str(conf)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    passwd = (tmp_path / "etc" / "passwd").read_text()
    assert re.search(r"^rtforce:x:\d+:\d+:.*:/nonexistent:/usr/sbin/nologin$", passwd, re.M)
    assert re.search(r"^rtforce:x:\d+:$", (tmp_path / "etc" / "group").read_text(), re.M)


def _ini(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=True, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string(path.read_text())
    return parser


def test_networkd_files_define_vcan0_and_can0_at_the_configured_bit_rate():
    """No offline validator exists for .netdev/.network (networkctl needs the daemon): the files
    are checked for the keys systemd.netdev(5) and systemd.network(5) name."""
    netdev = _ini(DEPLOY / "systemd-networkd" / "80-vcan0.netdev")
    assert dict(netdev["NetDev"]) == {"Name": "vcan0", "Kind": "vcan"}
    vcan = _ini(DEPLOY / "systemd-networkd" / "80-vcan0.network")
    assert vcan["Match"]["Name"] == "vcan0"
    can0 = _ini(DEPLOY / "systemd-networkd" / "80-can0.network")
    assert can0["Match"]["Name"] == "can0"
    rate = can0["CAN"]["BitRate"]
    bitrate = int(rate[:-1]) * 1000 if rate.endswith("K") else int(rate)
    assert bitrate == load_config(DEPLOY / "etc" / "gateway.toml").gateway.bitrate
    assert set(can0["CAN"]) <= {"BitRate", "SamplePoint", "RestartSec", "TripleSampling", "Termination"}
    assert load_config(DEPLOY / "etc" / "gateway.toml").gateway.bus == "socketcan:can0"


@pytest.mark.slow
def test_the_gateway_side_never_imports_cvxpy():
    """The service and its controller process load the gate only in the one-shot re-check process."""
    code = """
import sys
import rtforce.certify, rtforce.cli.cmd_gateway, rtforce.controller_process, rtforce.gateway.service
assert "cvxpy" not in sys.modules
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


# --- bounded gains, unsafe configurations ---------------------------------------------------------


def test_a_certificate_for_gains_beyond_their_bounds_is_refused(certified, tmp_path, capsys):
    """A hand-made file with intact hashes for gains 1e308 (the gate once certified them)."""
    from rtforce.certify import _sha256

    data = json.loads(certified.read_text())
    huge = {"mass": 1e308, "spring": 1e308, "damper": 1e308}
    data["gains"] = huge
    data["verdict"].update(huge)
    data["hash"] = _sha256({k: v for k, v in data.items() if k != "hash"})
    (tmp_path / "gains.json").write_text(json.dumps(data))
    with pytest.raises(UsageError, match=r"M = 1e\+308 is outside \[0.01, 20\]"):
        load_certified(tmp_path / "gains.json")
    line = _refusal(["gateway", "--check", "--config", str(_gateway_toml(tmp_path))], capsys)
    assert "outside [0.01, 20]" in line


UNSAFE = [
    ("[hybrid]\nenabled = false\n", "[hybrid] enabled = false"),
    ("[drive]\nvoltage_limit = 24.0\n", "voltage_limit = 24 V: beyond the drive's rating"),
    ("[safety]\nforce_limit = 838.8607\n", "[safety] force_limit = 838.861 N: no limit"),
    ("[safety]\nband_excursion = 0.0\n", "[safety] band_excursion = 0"),
    ("[safety]\ncomm_quality_min = 0.0\n", "[safety] comm_quality_min = 0"),
    ("[runtime]\nforce_timeout_periods = 1000\n", "[runtime] force_timeout_periods = 1000: 1000 ms"),
    ("[firmware]\nwatchdog_periods = 200\n", "[firmware] watchdog_periods = 200: 200 ms"),
]


@pytest.mark.parametrize("extra, named", UNSAFE, ids=[named.split(" =")[0] for _, named in UNSAFE])
def test_gateway_check_refuses_an_unsafe_configuration_naming_it(tmp_path, capsys, extra, named):
    config = _gateway_toml(tmp_path, extra=extra)
    line = _refusal(["gateway", "--check", "--config", str(config)], capsys)
    assert "unsafe configuration: " in line and named in line and "--allow-unsafe" in line


def test_allow_unsafe_goes_on_and_the_status_lists_what_is_unsafe(tmp_path, capsys):
    from rtforce.gateway.service import Gateway

    extra = "[hybrid]\nenabled = false\n[safety]\nband_excursion = 0.0\n"
    config_path = _gateway_toml(tmp_path, extra=extra)
    line = _refusal(["gateway", "--check", "--allow-unsafe", "--config", str(config_path)], capsys)
    assert "gains" in line  # past the safety check: the next one (no gains file here) refuses
    config = load_config(config_path)
    status = Gateway(config, config_path, allow_unsafe=True, progress=lambda _: None)._status()
    assert [item.split(":")[0] for item in status["unsafe"]] == [
        "[hybrid] enabled = false",
        "[safety] band_excursion = 0",
    ]
    assert Gateway(Config(), progress=lambda _: None)._status()["unsafe"] == []


def test_the_defaults_and_the_shipped_gateway_configuration_are_safe():
    from rtforce.gateway.unsafe import unsafe_settings

    assert unsafe_settings(Config()) == []
    assert unsafe_settings(load_config(DEPLOY / "etc" / "gateway.toml")) == []


# --- the gain memory ([gateway] gain_memory, docs/adaptation.md) --------------------------------


def test_gateway_refuses_a_gain_memory_with_an_uncertified_entry(certified, tmp_path, capsys):
    from rtforce.gain_memory import GainMemory, MemoryEntry, save_memory

    config = _gateway_toml(tmp_path)
    config.write_text(config.read_text() + 'gain_memory = "memory.json"\n')
    _copy_certified(certified, tmp_path)
    certificate = {"accepted": True, "k_lo": 800.0, "k_hi": 1250.0, "p_digest": "sha256:00"}
    entry = MemoryEntry(800.0, 1250.0, 1000.0, PAPER, 1150.0, certificate)
    save_memory(GainMemory([entry]), tmp_path / "memory.json")
    line = _refusal(["gateway", "--config", str(config)], capsys)
    assert "memory.json" not in line and "no network interface vcan7" in line  # the memory passed
    data = json.loads((tmp_path / "memory.json").read_text())
    data["entries"][0]["certificate"]["accepted"] = False
    (tmp_path / "memory.json").write_text(json.dumps(data))
    line = _refusal(["gateway", "--config", str(config)], capsys)
    assert "gain memory" in line and "entry 0" in line and "not accepted" in line
