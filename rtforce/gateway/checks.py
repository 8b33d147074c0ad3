"""Start-up checks of the gateway's bus: present, up, bit rate as configured.

Each check returns one line that says what it found, or raises :class:`UsageError` with one
line that says what is wrong and how to fix it. SocketCAN interfaces are read from
``/sys/class/net/IF`` and ``ip -details -json link show IF`` (iproute2); nothing here changes
the interface (that needs CAP_NET_ADMIN, which the service does not have: systemd-networkd
sets the bit rate, see deploy/systemd-networkd/).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtforce.core.errors import UsageError

__all__ = ["LinkState", "check_bitrate", "check_socketcan_up", "link_state", "parse_ip_details"]

SYS_CLASS_NET = Path("/sys/class/net")
_ARPHRD_CAN = 280
_IFF_UP = 0x1
_UP_STATES = ("up", "unknown")  # a vcan that is up says "unknown"
_REFUSED_CAN_STATES = ("BUS-OFF", "STOPPED")


@dataclass(frozen=True)
class LinkState:
    name: str
    exists: bool
    link_type: int | None = None
    operstate: str | None = None
    admin_up: bool = False


def _read(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except OSError:
        return None


def link_state(name: str, root: Path = SYS_CLASS_NET) -> LinkState:
    """What /sys/class/net says about interface ``name``."""
    folder = root / name
    if not folder.exists():
        return LinkState(name, False)
    kind, flags = _read(folder / "type"), _read(folder / "flags")
    return LinkState(
        name,
        True,
        int(kind) if kind and kind.isdigit() else None,
        _read(folder / "operstate"),
        bool(int(flags, 16) & _IFF_UP) if flags else False,
    )


def _setup_hint(name: str, bitrate: int) -> str:
    if name.startswith("vcan"):
        return (
            f"create it: ip link add dev {name} type vcan && ip link set up {name}, "
            "or install deploy/systemd-networkd/80-vcan0.netdev and .network"
        )
    rate = bitrate or 500000
    return (
        f"bring it up: ip link set {name} up type can bitrate {rate}, "
        "or install deploy/systemd-networkd/80-can0.network"
    )


def check_socketcan_up(
    name: str, bitrate: int, wait_s: float = 0.0, root: Path = SYS_CLASS_NET, poll_s: float = 0.25
) -> str:
    """The interface exists, is CAN and is up; waits up to ``wait_s`` for that."""
    deadline = time.monotonic() + wait_s
    while True:
        state = link_state(name, root)
        problem = _link_problem(state, bitrate)
        if problem is None:
            return f"{name} present, up (operstate {state.operstate})"
        if time.monotonic() >= deadline:
            waited = f" after waiting {wait_s:g} s" if wait_s > 0 else ""
            raise UsageError(problem + waited)
        time.sleep(poll_s)


def _link_problem(state: LinkState, bitrate: int) -> str | None:
    name = state.name
    if not state.exists:
        adapter = "" if name.startswith("vcan") else "is the CAN adapter connected and its driver loaded? "
        return f"bus socketcan:{name}: no network interface {name}; {adapter}{_setup_hint(name, bitrate)}"
    if state.link_type != _ARPHRD_CAN:
        return f"bus socketcan:{name}: {name} is not a CAN interface (type {state.link_type}, CAN is 280)"
    if not state.admin_up or state.operstate not in _UP_STATES:
        hint = _setup_hint(name, bitrate)
        return f"bus socketcan:{name}: {name} is down (operstate {state.operstate}); {hint}"
    return None


def parse_ip_details(text: str) -> dict[str, Any]:
    """``ip -details -json link show IF`` -> {kind, bitrate (int or None), state (CAN state or None)}."""
    data = json.loads(text)
    link = data[0] if isinstance(data, list) and data else {}
    info = link.get("linkinfo") or {}
    details = info.get("info_data") or {}
    timing = details.get("bittiming") or {}
    bitrate = timing.get("bitrate")
    return {
        "kind": info.get("info_kind"),
        "bitrate": int(bitrate) if isinstance(bitrate, int | float) else None,
        "state": details.get("state"),
    }


def _ip_details(name: str) -> dict[str, Any] | None:
    ip = shutil.which("ip") or next((p for p in ("/usr/sbin/ip", "/sbin/ip") if Path(p).exists()), None)
    if ip is None:
        return None
    try:
        out = subprocess.run(
            [ip, "-details", "-json", "link", "show", name], capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    try:
        return parse_ip_details(out.stdout)
    except (ValueError, AttributeError, IndexError):
        return None


def check_bitrate(
    name: str, expected: int, root: Path = SYS_CLASS_NET, details: dict[str, Any] | None = None
) -> str:
    """The bit rate as the interface reports it, checked against ``expected`` (0 = any).

    ``details`` (from :func:`parse_ip_details`) is read from ``ip`` when not given. A CAN
    controller in BUS-OFF or STOPPED is refused whatever its bit rate.
    """
    sysfs = _read(root / name / "can_bittiming" / "bitrate")
    if details is None:
        details = _ip_details(name) or {}
    state = details.get("state")
    if state in _REFUSED_CAN_STATES:
        raise UsageError(
            f"bus socketcan:{name}: the CAN controller is {state}; restart it: "
            f"ip link set {name} down && ip link set {name} up (or [CAN] RestartSec= in the .network)"
        )
    actual = int(sysfs) if sysfs and sysfs.isdigit() else details.get("bitrate")
    where = "sysfs" if sysfs and sysfs.isdigit() else "ip -details"
    suffix = f", CAN state {state}" if state else ""
    if actual is None:
        kind = details.get("kind")
        why = (
            "vcan has no bit rate" if kind == "vcan" or name.startswith("vcan") else "the interface says none"
        )
        return f"not reported ({why}){suffix}"
    if expected and actual != expected:
        raise UsageError(
            f"bus socketcan:{name}: runs at {actual} bit/s, [gateway] bitrate is {expected}; set it: "
            f"ip link set {name} down && ip link set {name} up type can bitrate {expected} "
            "(or [CAN] BitRate= in deploy/systemd-networkd/80-can0.network)"
        )
    checked = "as configured" if expected else "not checked: [gateway] bitrate = 0"
    return f"{actual} bit/s ({where}; {checked}){suffix}"
