#!/usr/bin/env python3
"""The gateway's unit under a real systemd: run inside ``tests/vm/vcan_vm.py --init systemd``.

systemd is PID 1 there and systemd-networkd has brought vcan0 up from deploy/systemd-networkd.
This script installs deploy/ as docs/deployment.md tells an installer to (the user from
sysusers.d, the unit with can0 replaced by vcan0, /opt/rtforce/{src,venv}, /etc/rtforce), runs the
plant emulator on vcan0 as the drive, and checks, through systemctl:

1. vcan0 is up and networkd configured it;
2. ``systemctl start``: the status file says running, as user rtforce, SCHED_FIFO granted, its
   processes running the laws compiled ahead of time from the unit's CacheDirectory
   (/var/cache/rtforce, filled as the install step does), none of them with numba loaded;
3. ``systemctl stop``: exit 0, the status file says stopped (user_stop), the last VoltageCommand
   on the bus (the gateway's bus log and an independent candump) is 0 V in mode safe, sent three
   times, the journal has the start-up checks' lines and the SIGTERM's, the heartbeat came every
   10 cycles (what tests/test_gateway_service.py checks over the hub, here on SocketCAN);
4. ``systemctl kill --kill-whom=main -s SIGKILL`` while its loop runs: systemd restarts it
   (Restart=on-failure): NRestarts 1, a new MainPID, nothing of the killed service left in its
   cgroup (whether the new one controls depends on the drive: its watchdog latches 0 V when the
   restart outlasts its limit, and then waits for a re-arm);
5. ``systemd-analyze security``: printed, and its exposure no higher than EXPOSURE_MAX.

Prints one line per check and ``systemd checks: N passed, F failed``; exits 1 when any failed.
VM-only departures from the shipped unit, in one drop-in: ``--allow-unsafe`` (the emulated CPU
stalls longer than a deployment's trip thresholds allow: tests/test_gateway_service.py's
VM_TOLERANT), ``TimeoutStopSec=`` VM_STOP_TIMEOUT_S instead of 30 s (a guest starved by the CI's
slow tier once took longer than 30 s to act on the SIGTERM, and systemd killed it) and the
guest's numpy/PYTHONPATH environment. As the compiled code, the certificate store of the unit's
CacheDirectory comes from the host (``--prepare-host``, run there before the VM: the gate's solve
for the check's gains), so each start proves stored matrices instead of importing cvxpy emulated.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from rtforce.core.aot import MODULE_NAME as AOT_MODULE  # noqa: E402
from tests.test_gateway_service import VM_TOLERANT, _certify, _logged, check_stop_frames  # noqa: E402

UNIT = "rtforce-gateway.service"
CHANNEL = "vcan0"
RATE_HZ = 100.0
GAINS = "0.01,0.1,50"  # the committed 100 Hz certificate's gains (tests/data/gateway_gains_100hz.json)
RUN_S = 3.0
PROP_ATTEMPTS = 5  # systemctl show, when its call to systemd fails
VM_STOP_TIMEOUT_S = 180  # the unit's 30 s is a deployment's; the emulated guest is starved at times
START_TIMEOUT_S = 900.0  # Python and the gate re-check (cvxpy), emulated
ETC = Path("/etc/rtforce")
STATUS = Path("/run/rtforce/status.json")
LOGS = Path("/var/log/rtforce")
CACHE = Path("/var/cache/rtforce")  # the unit's CacheDirectory: NUMBA_CACHE_DIR
# systemd 252's `systemd-analyze security` exposure of deploy/systemd/rtforce-gateway.service (1.9 before
# PrivateMounts=, IPAddressDeny=, ProcSubset=, SystemCallFilter=~@privileged)
EXPOSURE_MAX = 1.5
ENV_FOR_SERVICE = ("NPY_DISABLE_CPU_FEATURES",)
# the drive's watchdog and the force timeout, in periods (5 s): a vCPU of the emulated guest on a
# loaded host stalled past VM_TOLERANT's 1 s once, and the drive's watchdog stopped the controller
STALL_PERIODS = 500


class Checks:
    def __init__(self) -> None:
        self.passed = self.failed = 0

    def check(self, name: str, ok: bool, detail: str = "") -> bool:
        print(
            f"systemd check: {'PASS' if ok else 'FAIL'} {name}{': ' + detail if detail else ''}", flush=True
        )
        self.passed += ok
        self.failed += not ok
        return ok


def run(*argv: str) -> str:
    """A command's stdout (stderr folded in); never raises on its exit status."""
    return subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True).stdout


def prop(name: str) -> str:
    """A property of the unit, "" if systemctl cannot tell. Under the emulated CPU systemctl's call
    to systemd can time out ("Failed to get properties: Connection timed out", exit 1): it is asked
    again, and its error is never taken for the value (a CI run once waited 15 minutes for a MainPID
    named by that message)."""
    for _ in range(PROP_ATTEMPTS):
        argv = ["systemctl", "show", "-p", name, "--value", UNIT]
        done = subprocess.run(argv, capture_output=True, text=True)
        if done.returncode == 0:
            return done.stdout.strip()
        time.sleep(1.0)
    return ""


def wait_for(condition: Callable[[], bool], timeout: float, every: float = 0.5) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(every)
    return condition()


def read_status() -> dict:
    try:
        return json.loads(STATUS.read_text())
    except (OSError, ValueError):
        return {}


# --- install, as docs/deployment.md says -------------------------------------------------------


def install() -> None:
    deploy = ROOT / "deploy"
    Path("/etc/sysusers.d").mkdir(exist_ok=True)
    shutil.copy(deploy / "sysusers.d/rtforce.conf", "/etc/sysusers.d/rtforce.conf")
    subprocess.run(["systemd-sysusers"], check=True)
    install_venv(Path("/opt/rtforce"))
    unit = (deploy / "systemd" / UNIT).read_text()
    # "replace can0 by vcan0 in the unit's BindsTo= and After=" (docs/deployment.md)
    unit = re.sub(r"(?m)^((?:BindsTo|After)=.*)$", lambda m: m[1].replace("can0", CHANNEL), unit)
    Path("/etc/systemd/system", UNIT).write_text(unit)
    dropin = Path("/etc/systemd/system", f"{UNIT}.d")
    dropin.mkdir(exist_ok=True)
    env = "".join(f'Environment="{k}={os.environ[k]}"\n' for k in ENV_FOR_SERVICE if k in os.environ)
    env += "Environment=PYTHONPATH=/opt/rtforce/src\n"  # this checkout, whatever the venv's own install
    (dropin / "vm-check.conf").write_text(
        "[Service]\nExecStart=\n"
        "ExecStart=/opt/rtforce/venv/bin/rtforce gateway --config /etc/rtforce/gateway.toml --allow-unsafe\n"
        f"TimeoutStopSec={VM_STOP_TIMEOUT_S}\n" + env
    )
    ETC.mkdir(exist_ok=True)
    config = ETC / "gateway.toml"
    config.write_text(gateway_config_text())
    _certify(config, GAINS, ETC / "gains.json", f"socketcan:{CHANNEL}")
    install_compiled_code()
    subprocess.run(["systemctl", "daemon-reload"], check=True)


def gateway_config_text() -> str:
    """/etc/rtforce/gateway.toml of the check."""
    return (
        VM_TOLERANT.replace("[runtime]\n", "[runtime]\ncpus = [1]\npriority = 80\n").replace(
            "_periods = 100\n", f"_periods = {STALL_PERIODS}\n"
        )
        + f"[loop]\nrate_hz = {RATE_HZ}\n[gateway]\n"
        f'bus = "socketcan:{CHANNEL}"\nbitrate = 500000\nbus_wait = 30.0\ngains_file = "gains.json"\n'
        f'log_dir = "{LOGS}"\nstatus_file = "{STATUS}"\nstatus_interval = 0.2\nrequire_rt = true\n'
    )


def prepare_host() -> int:
    """On the host, before the VM: the gate's certificate for the check's gains and configuration,
    solved into the host's certificate store, which reaches the unit's CacheDirectory with the
    compiled code (tests/vm/vcan_vm.py's HOST_BUILT, :func:`install_compiled_code`). The service
    proves those matrices again at each start (docs/stability.md, the certificate store); without
    them its first start would import cvxpy under the emulated CPU to solve (66-165 s of a starved
    guest). The solve in the one-shot process is tests/test_gateway_service.py's, natively."""
    import tempfile

    from rtforce.certify import recheck
    from rtforce.core.config import load_config

    with tempfile.TemporaryDirectory(prefix="rtforce-systemd-prep-") as folder:
        config_file = Path(folder) / "gateway.toml"
        config_file.write_text(gateway_config_text())
        config = load_config(config_file)
    verdict = recheck(config, tuple(float(g) for g in GAINS.split(",")))
    said = "certified" if verdict["accepted"] else "REJECTED"
    print(f"systemd check: host certificate store: gains {GAINS} {said} ({verdict['certificate_source']})")
    return 0 if verdict["accepted"] else 1


def install_compiled_code() -> None:
    """/var/cache/rtforce as docs/deployment.md's install step (``rtforce compile`` as user
    rtforce) leaves it, and the certificate store :func:`prepare_host` filled. Under the emulated
    CPU that build takes minutes, so the code comes from the host, which built it for a generic
    x86-64 from the same sources and packages into the guest's NUMBA_CACHE_DIR
    (tests/vm/vcan_vm.py): the same digest folder (rtforce/core/jit.py)."""
    source = Path(os.environ.get("NUMBA_CACHE_DIR", "/nonexistent")) / "rtforce"
    if not source.is_dir():  # the service then compiles at its first start, slowly: check_start says so
        print(f"systemd check: no compiled code at {source} to install", flush=True)
        return
    shutil.copytree(source, CACHE / "rtforce", dirs_exist_ok=True)
    subprocess.run(["chown", "-R", "rtforce:rtforce", str(CACHE)], check=True)
    CACHE.chmod(0o750)


def install_venv(opt: Path) -> None:
    """/opt/rtforce/{src,venv} from this checkout and its venv, readable by the service's user.

    This venv's own interpreter may live where the service cannot look (pyenv under /root, hidden
    by ProtectHome= and mode 0700). So, as docs/deployment.md's `python3 -m venv` does, the
    service's venv is one of the system's python3 (same minor version), and the packages are this
    venv's, bind-mounted with the checkout under /opt/rtforce.
    """
    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    system_python = Path("/usr/bin", version)
    for name, source in (("src", ROOT), ("deps", Path(sys.prefix))):
        (opt / name).mkdir(parents=True, exist_ok=True)
        subprocess.run(["mount", "--bind", str(source), str(opt / name)], check=True)
    venv = opt / "venv"
    site = venv / "lib" / version / "site-packages"
    site.mkdir(parents=True)
    (venv / "pyvenv.cfg").write_text(f"home = {system_python.parent}\ninclude-system-site-packages = false\n")
    (venv / "bin").mkdir()
    (venv / "bin" / "python3").symlink_to(system_python)
    (venv / "bin" / "python").symlink_to("python3")
    deps = opt / "deps" / "lib" / version / "site-packages"
    (site / "rtforce-deps.pth").write_text(f"import site; site.addsitedir({str(deps)!r})\n")
    # the console script as pip writes it, from this checkout's [project.scripts]
    module, _, function = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"][
        "rtforce"
    ].partition(":")
    (venv / "bin" / "rtforce").write_text(
        f"#!{venv}/bin/python3\nimport sys\nfrom {module} import {function}\n"
        f"if __name__ == '__main__':\n    sys.exit({function}())\n"  # spawned children import it
    )
    (venv / "bin" / "rtforce").chmod(0o755)


# --- the checks ------------------------------------------------------------------------------


def check_network(c: Checks) -> None:
    net = Path("/sys/class/net", CHANNEL)
    up = wait_for(lambda: net.exists() and int((net / "flags").read_text(), 16) & 1 == 1, 120)
    kind = run("ip", "-details", "link", "show", CHANNEL)
    c.check("networkd brought vcan0 up", up and " vcan " in kind, kind.splitlines()[0] if kind else "absent")
    state = Path("/run/systemd/netif/links", (net / "ifindex").read_text().strip()) if net.exists() else None
    text = state.read_text() if state and state.exists() else ""
    states = " ".join(line for line in text.splitlines() if line.startswith(("ADMIN_STATE", "OPER_STATE")))
    c.check("networkd configured vcan0", "ADMIN_STATE=configured" in text, states)


def check_start(c: Checks) -> bool:
    started = subprocess.run(["systemctl", "start", UNIT], capture_output=True, text=True)
    c.check("systemctl start", started.returncode == 0, started.stderr.strip())
    t0 = time.monotonic()
    running = wait_for(
        lambda: (
            (read_status().get("state") == "running" and read_status().get("cycles", 0) > 0)
            or prop("ActiveState") == "failed"
            or prop("NRestarts") != "0"  # it failed and systemd restarts it
        ),
        START_TIMEOUT_S,
        every=2.0,  # each systemctl costs the emulated CPU
    )
    status = read_status()
    ok = c.check(
        "status file says running",
        running and status.get("state") == "running",
        f"after {time.monotonic() - t0:.0f} s: state {status.get('state')}, cycles {status.get('cycles')}",
    )
    if not ok:
        print(run("journalctl", "-b", "-u", UNIT, "--no-pager", "-n", "40"))
        return False
    time.sleep(RUN_S)
    pid = prop("MainPID")
    owner = run("ps", "-o", "user=", "-p", pid).strip()
    c.check("runs as user rtforce", owner == "rtforce", f"MainPID {pid}, user {owner!r}")
    c.check("status file pid is the MainPID", str(read_status().get("pid")) == pid)
    rt = json.dumps(read_status().get("rt_setup", {}))
    c.check("real time granted by the unit", "FIFO" in rt.upper(), rt[:200])
    maps = {pid: _mapped_files(pid) for pid in _unit_pids()}
    with_module = [pid for pid, files in maps.items() if any(AOT_MODULE in f for f in files)]
    with_numba = [pid for pid, files in maps.items() if any("/numba/" in f for f in files)]
    c.check("the laws compiled ahead of time, no numba", bool(with_module) and not with_numba,
            f"the module in {len(with_module)} of {len(maps)} processes, numba in {len(with_numba)}: "
            f"{sorted({f for pid in with_module for f in maps[pid] if AOT_MODULE in f})}")  # fmt: skip
    return True


def _unit_pids() -> list[str]:
    cgroup = prop("ControlGroup")
    group = Path("/sys/fs/cgroup", cgroup.lstrip("/"), "cgroup.procs")
    return group.read_text().split() if cgroup and group.exists() else []


def _mapped_files(pid: str) -> set[str]:
    try:
        lines = Path("/proc", pid, "maps").read_text().splitlines()
    except OSError:  # gone meanwhile
        return set()
    return {line.split(maxsplit=5)[5] for line in lines if len(line.split(maxsplit=5)) == 6}


def last_command(frames: list[tuple[str, dict]]) -> dict:
    return [s for name, s in frames if name == "VoltageCommand"][-1]


def check_stop(c: Checks, candump_log: Path) -> None:
    status = read_status()
    c.check("still the first run before the stop", prop("NRestarts") == "0",
            f"NRestarts {prop('NRestarts')}; status {status.get('state')}, "
            f"fault {status.get('exit', {}).get('fault')}")  # fmt: skip
    stopped = subprocess.run(["systemctl", "stop", UNIT], capture_output=True, text=True)
    c.check("systemctl stop", stopped.returncode == 0, stopped.stderr.strip())
    result, code = prop("Result"), prop("ExecMainStatus")
    c.check("exit 0 on stop", result == "success" and code == "0", f"Result={result} ExecMainStatus={code}")
    status = read_status()
    fault = status.get("exit", {}).get("fault")
    c.check("status file says stopped (user_stop)", status.get("state") == "stopped" and fault == "user_stop",
            f"state {status.get('state')}, fault {fault}")  # fmt: skip
    frames = _logged(LOGS)
    logged = last_command(frames)
    c.check("bus log: last VoltageCommand 0 V, safe", is_safe_zero(logged), str(logged))
    check_stopped_run(c, status, frames)
    time.sleep(1.0)  # candump's own buffering
    witnessed = last_command(_logged_candump(candump_log))
    c.check("candump: last VoltageCommand 0 V, safe", is_safe_zero(witnessed), str(witnessed))


def check_stopped_run(c: Checks, status: dict, frames: list[tuple[str, dict]]) -> None:
    """What tests/test_gateway_service.py checks of a SIGTERM-stopped run over the hub, here on
    SocketCAN: the journal's start-up lines, the safe state sent three times, the heartbeat."""
    journal = run("journalctl", "-b", "-u", UNIT, "--no-pager", "-o", "cat")
    lines = ("bit rate: not reported (vcan has no bit rate)", "safety: UNSAFE, allowed by --allow-unsafe",
             "gate re-check: certified", "SIGTERM: stopping the controller into the safe state")  # fmt: skip
    missing = [line for line in lines if f"rtforce gateway: {line}" not in journal]
    c.check(
        "journal: the start-up checks and the SIGTERM", not missing, f"missing {missing}" if missing else ""
    )
    try:
        check_stop_frames(frames, RATE_HZ, exact_heartbeat=False)
        failure = ""
    except AssertionError as err:
        failure = f"not so: {err}"
    c.check("bus log: the safe state sent 3 times, a heartbeat every 10 cycles", not failure, failure)
    accepted = status.get("frames", {}).get("accepted", {}).get("ForceMeasurement", 0)
    cycles = status.get("cycles", 0)
    gains, rate = status.get("gains", {}), status.get("rate_hz")
    as_configured = gains.get("damper") == float(GAINS.split(",")[2]) and rate == RATE_HZ
    counted = (
        accepted > 0 and cycles == status.get("exit", {}).get("cycles") and cycles > RUN_S * RATE_HZ * 0.5
    )
    c.check("status: forces accepted, gains and rate as configured", counted and as_configured,
            f"accepted {accepted}, cycles {cycles}, gains {gains}, rate {rate}")  # fmt: skip


def is_safe_zero(command: dict) -> bool:
    return command["voltage_cmd"] == 0.0 and str(command["controller_mode"]) == "safe"


def _logged_candump(path: Path) -> list[tuple[str, dict]]:
    folder = path.parent / "candump"
    folder.mkdir(exist_ok=True)
    shutil.copy(path, folder / "bus.log")
    return _logged(folder)


def _running_as(pid: str) -> bool:
    """Whether the service with MainPID ``pid`` reaches its running loop (status file) in time."""
    return wait_for(
        lambda: (
            (status := read_status()).get("state") == "running"
            and str(status.get("pid")) == pid
            and status.get("cycles", 0) > 0
        ),
        START_TIMEOUT_S,
        every=2.0,
    )


def check_restart_after_sigkill(c: Checks) -> None:
    subprocess.run(["systemctl", "reset-failed", UNIT], capture_output=True)  # a failed start's limit
    started = subprocess.run(["systemctl", "start", UNIT], capture_output=True, text=True)
    if not c.check("systemctl start (again)", started.returncode == 0, started.stderr.strip()):
        return
    old = prop("MainPID")
    # killed while it controls (its loop running), not during its start-up checks
    c.check("running before the kill", _running_as(old), f"MainPID {old}: state {read_status().get('state')}")
    killed = subprocess.run(["systemctl", "kill", "--kill-whom=main", "--signal=SIGKILL", UNIT],
                            capture_output=True, text=True)  # fmt: skip
    c.check("systemctl kill -s SIGKILL (main)", killed.returncode == 0, killed.stderr.strip())
    restarted = wait_for(lambda: prop("NRestarts") == "1" and prop("MainPID") not in ("0", old), 60)
    new = prop("MainPID")
    c.check("restarted per Restart=on-failure", restarted and prop("ActiveState") == "active",
            f"NRestarts {prop('NRestarts')}, MainPID {old} -> {new}")  # fmt: skip
    cgroup = prop("ControlGroup")
    pids = _unit_pids()
    c.check("nothing of the killed service left", bool(pids) and old not in pids, f"{cgroup}: procs {pids}")
    subprocess.run(["systemctl", "stop", UNIT], check=False)
    c.check("stopped again", prop("ActiveState") == "inactive", prop("ActiveState"))


def check_security(c: Checks) -> None:
    report = run("systemd-analyze", "security", "--no-pager", UNIT)
    print(report)
    found = re.search(r"Overall exposure level for \S+: ([\d.]+)", report)
    score = float(found[1]) if found else float("inf")
    c.check("systemd-analyze security exposure", score <= EXPOSURE_MAX, f"{score} (at most {EXPOSURE_MAX})")


def print_start_up_times() -> None:
    """The gateway's own lines of every start, with their times: where the emulated CPU's time goes."""
    journal = run("journalctl", "-b", "-u", UNIT, "--no-pager", "-o", "short-monotonic")
    lines = [line for line in journal.splitlines() if "rtforce gateway: " in line]
    print("".join(line + "\n" for line in lines), end="", flush=True)


def main() -> int:
    c = Checks()
    t0 = time.monotonic()
    check_network(c)
    install()
    candump_log = Path("/tmp/rtforce-systemd-check/candump.log")
    candump_log.parent.mkdir(parents=True, exist_ok=True)
    with candump_log.open("w") as out:
        candump = subprocess.Popen(["candump", "-L", CHANNEL], stdout=out)
    plant = subprocess.Popen([sys.executable, "-m", "firmware_model", "--bus", f"socketcan:{CHANNEL}",
                              "--config", str(ETC / "gateway.toml")], stdin=subprocess.DEVNULL)  # fmt: skip
    try:
        if check_start(c):
            check_stop(c, candump_log)
        check_restart_after_sigkill(c)
    finally:
        subprocess.run(["systemctl", "stop", UNIT], check=False)
        for process in (plant, candump):
            process.send_signal(signal.SIGTERM)
            process.wait(30)
    check_security(c)
    print_start_up_times()
    print(f"systemd checks: {c.passed} passed, {c.failed} failed ({time.monotonic() - t0:.0f} s)", flush=True)
    return 1 if c.failed or not c.passed else 0


if __name__ == "__main__":
    sys.exit(prepare_host() if sys.argv[1:] == ["--prepare-host"] else main())
