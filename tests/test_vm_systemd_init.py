"""tests/vm/vcan_vm.py --init systemd, without booting: what /init copies into the guest.

The boot itself runs in CI's vcan step (tests/vm/vcan_ci.py -> tests/vm/gateway_systemd_check.py)."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _vcan_vm():
    spec = importlib.util.spec_from_file_location("vcan_vm", ROOT / "tests" / "vm" / "vcan_vm.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["vcan_vm"] = module
    spec.loader.exec_module(module)
    return module


vcan_vm = _vcan_vm()


def _overlay(tmp_path: Path, monkeypatch, vcan: str = "vcan0") -> Path:
    modules = tmp_path / "kernel" / "lib"
    (modules / "modules").mkdir(parents=True)
    monkeypatch.setattr(vcan_vm, "can_module_tree", lambda kdir: modules)  # no kernel to depmod here
    out = tmp_path / "out"
    out.mkdir()
    vcan_vm.write_systemd_overlay(out, tmp_path / "kernel", vcan)
    return out


def test_the_guest_gets_the_projects_networkd_files_and_loads_the_can_modules(tmp_path, monkeypatch):
    out = _overlay(tmp_path, monkeypatch)
    network = out / "overlay" / "etc" / "systemd" / "network"
    for name in ("80-vcan0.netdev", "80-vcan0.network"):
        assert (network / name).read_text() == (ROOT / "deploy" / "systemd-networkd" / name).read_text()
    modules = (out / "overlay" / "etc" / "modules-load.d" / "rtforce-vcan.conf").read_text().split()
    assert modules == ["can", "can_raw", "vcan"]
    assert (out / "overlay" / "usr" / "lib" / "modules").is_dir()  # /lib is a link to usr/lib


def test_another_interface_name_is_renamed_in_the_networkd_files(tmp_path, monkeypatch):
    network = _overlay(tmp_path, monkeypatch, vcan="vcan7") / "overlay" / "etc" / "systemd" / "network"
    assert sorted(p.name for p in network.iterdir()) == ["80-vcan7.netdev", "80-vcan7.network"]
    assert "Name=vcan7" in (network / "80-vcan7.netdev").read_text()


def test_systemd_boots_the_job_target_and_the_job_powers_off(tmp_path, monkeypatch):
    args = vcan_vm.parse_args(["--init", "systemd", "--", "true"])
    assert f"systemd.unit={vcan_vm.SYSTEMD_TARGET}" in vcan_vm.kernel_args(args).split()
    assert "systemd.unit" not in vcan_vm.kernel_args(vcan_vm.parse_args(["--", "true"]))
    units = _overlay(tmp_path, monkeypatch) / "overlay" / "etc" / "systemd" / "system"
    job = (units / "rtforce-vm-job.service").read_text()
    assert "SuccessAction=poweroff-force" in job and "FailureAction=poweroff-force" in job
    assert "Wants=rtforce-vm-job.service" in (units / vcan_vm.SYSTEMD_TARGET).read_text()


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verify_accepts_the_vm_units(tmp_path, monkeypatch):
    units = _overlay(tmp_path, monkeypatch) / "overlay" / "etc" / "systemd" / "system"
    result = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", *(str(units / n) for n in vcan_vm.SYSTEMD_UNITS)],
        capture_output=True, text=True,
    )  # fmt: skip
    problems = [line for line in result.stderr.splitlines() if "rtforce-vm" in line]
    assert result.returncode == 0 and not problems, result.stderr
