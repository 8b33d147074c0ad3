#!/usr/bin/env python3
"""Boot a tiny VM with real SocketCAN (vcan0) and run one command inside it.

Usage::

    python tests/vm/vcan_vm.py [--timeout S] [--cwd DIR] [--share DIR] -- CMD...

The guest is Debian's own kernel (downloaded, never installed on the host)
plus a busybox initramfs.  The host's root filesystem is mounted read-only
over 9p with a tmpfs overlay on top, so the command sees this very checkout
and its ``.venv`` while its writes stay inside the VM.  ``--share DIR`` makes
a host folder writable at the same path (for junit files and the like).

The command's output is streamed to stdout; the script exits with the
command's exit code (124 on timeout, 125 when the VM broke before the
command finished).  ``RTFORCE_REQUIRE_VCAN=1`` is exported in the guest, so
vcan tests fail rather than skip when their channel is missing there.

Everything downloaded or built is cached in ``$RTFORCE_VM_CACHE``
(default ``~/.cache/rtforce-vm``), one folder per kernel version.
See docs/vcan-vm.md.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import lzma
import os
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path

APT_PACKAGES = {  # Debian package -> a file that proves it is installed
    "qemu-system-x86": "/usr/bin/qemu-system-x86_64",
    "busybox-static": "/bin/busybox",
    "kmod": "/sbin/depmod",
    "can-utils": "/usr/bin/cansend",
}
SYSTEMD_APT_PACKAGES = {  # --init systemd: PID 1, and udev for the device units networkd waits on
    "systemd": "/lib/systemd/systemd",
    "udev": "/lib/systemd/systemd-udevd",
}
# Loaded in this order (dependencies from modules.dep are put first).
GUEST_MODULES = (
    "virtio_ring", "virtio", "virtio_pci_modern_dev", "virtio_pci_legacy_dev",
    "virtio_pci", "9pnet", "9pnet_virtio", "netfs", "fscache", "9p", "overlay",
    "can", "can-raw", "can-bcm", "can-dev", "vcan",
)  # fmt: skip
KERNEL_ARGS = "console=ttyS0 quiet panic=-1 tsc=reliable"
FORWARDED_ENV = ("PATH", "HOME", "LANG", "LC_ALL", "TZ", "CI")
FORWARDED_PREFIXES = ("RTFORCE_", "PYTHON")
# QEMU 7.2's TCG crashes numpy's AVX2 (x86-64-v3) kernels: measured segfaults in np.unique (inside
# cvxpy's canonicalization) and elsewhere, none with these disabled; numpy's baseline kernels remain
GUEST_NUMPY = {"NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"}
# Each guest process would compile the laws for ~20 s under TCG. The guest runs the module that
# `rtforce compile` builds ahead of time (generic x86-64 code, rtforce/core/aot.py) from a folder it
# reads through its root (its writes go to the tmpfs overlay): it compiles nothing and imports no
# numba (~9 s a process under TCG). That module is the host's own when the host ran `rtforce
# compile` (as .ci/run does): copied, with the stored data beside it, not built twice (20-27 s of a
# loaded CI host). Else the host builds it for the guest (WARM_UP_COMMANDS); the guest's numba, for
# whatever the module lacks, compiles for a generic x86-64 CPU instead of its own.
GUEST_NUMBA_CPU = "generic"
WARM_UP_COMMANDS = (("compile",),)  # rtforce compile: every njit function of JITTED_MODULES
# what the guest takes from the host's compile cache folder: the module, the stored data and the
# certificate store (each entry is proved again where it is read), not numba's code, which is for
# the host's CPU
HOST_BUILT = ("aot", "discretizations", "dbc-facts-*.json", "certificates")
IN_PROGRESS = shutil.ignore_patterns(".*")  # the temporary files of a write (.NAME.tmp)
NINEP = "trans=virtio,version=9p2000.L,msize=512000"
XZ_MAGIC = b"\xfd7zXZ\x00"
GZIP_MAGIC = b"\x1f\x8b\x08"
RC_TIMEOUT = 124
# A boot reaches the guest's command in 5-40 s here, 140 s when starved beside the CI tiers; once a
# systemd guest had not reached it after 12 minutes, its emulated CPUs busy: killed and booted again.
BOOT_TIMEOUT_S = 300.0
BOOT_ATTEMPTS = 2
RC_VM_BROKEN = 125
ROOT = Path(__file__).resolve().parents[2]

# --init systemd: /init switches to the overlay and execs systemd with this target; the job unit runs
# CMD and powers off. networkd brings the vcan interface up from the project's deploy/ files, and
# systemd-modules-load loads the CAN modules (the initramfs loads only what mounting the root needs).
GUEST_OUT = "/.vcan-vm-out"  # the results share in the guest, under systemd
SYSTEMD_TARGET = "rtforce-vm.target"
SYSTEMD_ARGS = f"vcan_vm_init=systemd systemd.unit={SYSTEMD_TARGET} systemd.show_status=error"
CAN_MODULES = ("can.ko", "can-raw.ko", "can-bcm.ko", "can-dev.ko", "vcan.ko")
NETWORKD_FILES = ("80-vcan0.netdev", "80-vcan0.network")
SYSTEMD_UNITS = {
    SYSTEMD_TARGET: """[Unit]
Description=rtforce vcan VM: run the job, then power off
Wants=rtforce-vm-job.service
AllowIsolate=yes
""",
    "rtforce-vm-job.service": f"""[Unit]
Description=rtforce vcan VM job (tests/vm/vcan_vm.py)
Wants=systemd-networkd.service
After=basic.target systemd-networkd.service systemd-modules-load.service
SuccessAction=poweroff-force
FailureAction=poweroff-force

[Service]
Type=oneshot
TimeoutStartSec=infinity
ExecStart=/bin/sh {GUEST_OUT}/systemd-job.sh
""",
}
# CMD's exit status goes to the results share, as /init's finish() writes it in the chroot mode
SYSTEMD_JOB = f""": > {GUEST_OUT}/started
/bin/sh {GUEST_OUT}/job.sh < /dev/null > {GUEST_OUT}/output 2>&1
echo $? > {GUEST_OUT}/rc
"""

INIT_SCRIPT = r"""#!/bin/sh
# /init of the rtforce vcan VM (generated by tests/vm/vcan_vm.py)
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
finish() {  # $1 = exit code: to /out/rc and, via isa-debug-exit, qemu's rc
    echo "$1" > /out/rc
    sync
    printf "\\$(printf %03o "$(( $1 & 127 ))")" | dd of=/dev/port bs=1 seek=244 count=1 2>/dev/null
    poweroff -f
}
die() { echo "vcan-vm: $*" >&2; finish 125; }
while read -r m; do
    case "$vcan_vm_init:$m" in systemd:can*.ko | systemd:vcan.ko) continue ;; esac  # modules-load.d
    insmod "/modules/$m" || echo "vcan-vm: insmod $m failed" >&2
done < /modules/order
mkdir -p /host /rw /out /newroot
mount -t 9p -o @NINEP@ out /out || die "cannot mount the results share"
mount -t 9p -o @NINEP@,cache=loose,ro root /host || die "cannot mount the host root"
. /out/vm.env
mount -t tmpfs -o mode=0755 tmpfs /rw
mkdir -p /rw/upper /rw/work
mount -t overlay -o lowerdir=/host,upperdir=/rw/upper,workdir=/rw/work overlay /newroot \
    || die "cannot mount the overlay"
R=/newroot
mount_shares() {
    while read -r tag dir; do
        mkdir -p "$R$dir" && mount -t 9p -o @NINEP@ "$tag" "$R$dir" || die "cannot mount share $dir"
    done < /out/shares
}
if [ "$vcan_vm_init" = systemd ]; then  # systemd as PID 1 on the overlay; its job unit runs CMD
    # fresh temporary folders: tmpfiles.d's "D /tmp" would otherwise empty the host's /tmp in the
    # overlay at boot (a whiteout per file over 9p: minutes)
    mount -t tmpfs -o mode=1777 tmpfs $R/tmp && mount -t tmpfs -o mode=1777 tmpfs $R/var/tmp \
        || die "cannot mount /tmp and /var/tmp"
    case "$CWD" in  # a checkout under them (a CI clone in /tmp) stays visible, writable as the rest
        /tmp/* | /var/tmp/*)
            mkdir -p "$R$CWD" /rw/cwd/upper /rw/cwd/work && mount -t overlay \
                -o "lowerdir=/host$CWD,upperdir=/rw/cwd/upper,workdir=/rw/cwd/work" overlay "$R$CWD" \
                || die "cannot mount the checkout $CWD" ;;
    esac
    mount_shares
    cp -a /out/overlay/. $R/ || die "cannot copy the systemd files into the overlay"
    # a host that is a container: systemd would believe it runs in one (no kernel command line,
    # no ProtectKernel*, ...)
    rm -f $R/.dockerenv $R/run/.containerenv
    mkdir -p $R@OUT@ && mount --move /out $R@OUT@ || die "cannot move the results share"
    for d in dev proc sys; do mount --move /$d $R/$d || die "cannot move /$d"; done
    exec switch_root $R /lib/systemd/systemd
fi
mount -t proc proc $R/proc && mount -t sysfs sysfs $R/sys && mount -t devtmpfs devtmpfs $R/dev \
    || die "cannot mount proc/sys/dev in the chroot"
mkdir -p $R/dev/pts $R/dev/shm $R/tmp $R/run
mount -t devpts devpts $R/dev/pts
mount -t tmpfs tmpfs $R/dev/shm
mount -t tmpfs -o mode=0755 tmpfs $R/run
mount_shares
ip link set lo up
{ ip link add dev "$VCAN" type vcan && ip link set up "$VCAN"; } 2>/dev/null \
    || { chroot $R ip link add dev "$VCAN" type vcan && chroot $R ip link set up "$VCAN"; } \
    || die "cannot create $VCAN"
cp /out/job.sh $R/run/.vcan-vm-job.sh
: > /out/started
chroot $R /bin/sh /run/.vcan-vm-job.sh < /dev/null > /out/output 2>&1
finish $?
""".replace("@NINEP@", NINEP).replace("@OUT@", "/.vcan-vm-out")


def log(msg: str) -> None:
    print(f"[vcan-vm] {msg}", file=sys.stderr, flush=True)


def sh(*args: str | Path, **kw: object) -> subprocess.CompletedProcess[str]:
    """Run a host command, failing loudly (its output goes to our stderr)."""
    return subprocess.run([str(a) for a in args], check=True, text=True, **kw)  # type: ignore[call-overload]


# --- host set-up ----------------------------------------------------------------------------


@contextlib.contextmanager
def timed(what: str) -> Iterator[None]:
    t0 = time.monotonic()
    yield
    log(f"{what}: {time.monotonic() - t0:.1f} s")


def apt_update() -> None:
    with timed("apt-get update"):
        sh("apt-get", "update", "-qq", stdout=subprocess.DEVNULL)


def ensure_host_tools(init: str = "chroot") -> None:
    """apt-get install what the VM needs (a fresh CI machine has none of it)."""
    wanted = {**APT_PACKAGES, **(SYSTEMD_APT_PACKAGES if init == "systemd" else {})}
    missing = [pkg for pkg, probe in wanted.items() if not Path(probe).exists()]
    if "busybox-static" not in missing and not is_static_elf(Path(APT_PACKAGES["busybox-static"])):
        missing.append("busybox-static")  # the dynamic busybox package: useless in an initramfs
    if not missing:
        return
    if os.geteuid() != 0:
        sys.exit(f"vcan-vm: missing {' '.join(missing)}; install them as root (apt-get install)")
    apt_update()
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    with timed(f"apt-get install {' '.join(missing)}"):
        sh("apt-get", "install", "-y", "-qq", "--no-install-recommends", *missing,
           env=env, stdout=subprocess.DEVNULL)  # fmt: skip


def is_static_elf(path: Path) -> bool:
    """True when the ELF64 at path has no program interpreter (PT_INTERP)."""
    with path.open("rb") as f:
        head = f.read(64)
        (phoff,) = struct.unpack_from("<Q", head, 0x20)
        phentsize, phnum = struct.unpack_from("<HH", head, 0x36)
        f.seek(phoff)
        table = f.read(phentsize * phnum)
    return all(struct.unpack_from("<I", table, i * phentsize)[0] != 3 for i in range(phnum))


def apt_kernel_version() -> str | None:
    """'6.1.0-37' style version that linux-image-amd64 depends on, or None."""
    out = subprocess.run(["apt-cache", "depends", "linux-image-amd64"],
                         capture_output=True, text=True).stdout  # fmt: skip
    for line in out.splitlines():
        name = line.split(":", 1)[-1].strip()
        if line.strip().startswith("Depends:") and name.startswith("linux-image-"):
            return name.removeprefix("linux-image-").removesuffix("-unsigned")
    return None


def resolve_kernel_version(cache: Path) -> str:
    """RTFORCE_VM_KERNEL, else the current Debian kernel, else the newest one cached."""
    if pinned := os.environ.get("RTFORCE_VM_KERNEL"):
        return pinned
    version = apt_kernel_version()
    if version is None:
        cached = sorted(p.parent.name for p in cache.glob("*/ready"))
        if cached:
            return cached[-1]
        apt_update()
        version = apt_kernel_version()
    if version is None:
        sys.exit("vcan-vm: cannot resolve linux-image-amd64 (apt-cache depends)")
    return version


# --- kernel ---------------------------------------------------------------------------------


def decompress_at(blob: bytes, offset: int) -> bytes | None:
    """Decompress an xz or gzip stream starting at offset, ignoring trailing bytes."""
    data = blob[offset:]
    try:
        if data.startswith(XZ_MAGIC):
            return lzma.LZMADecompressor(format=lzma.FORMAT_XZ).decompress(data)
        return zlib.decompressobj(16 + zlib.MAX_WBITS).decompress(data)
    except (lzma.LZMAError, zlib.error, EOFError):
        return None


def extract_vmlinux(bzimage: bytes) -> bytes | None:
    """The ELF vmlinux inside a bzImage (xz or gzip payload), or None."""
    for magic in (XZ_MAGIC, GZIP_MAGIC):
        offset = bzimage.find(magic)
        while offset >= 0:
            elf = decompress_at(bzimage, offset)
            if elf and elf.startswith(b"\x7fELF"):
                return elf
            offset = bzimage.find(magic, offset + 1)
    return None


def has_pvh_note(elf: bytes) -> bool:
    """True when the ELF64 has a Xen PHYS32_ENTRY note, which qemu needs to boot it (PVH)."""
    (phoff,) = struct.unpack_from("<Q", elf, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", elf, 0x36)
    for i in range(phnum):
        p_type, _, p_offset, _, _, p_filesz = struct.unpack_from("<IIQQQQ", elf, phoff + i * phentsize)
        if p_type != 4:  # PT_NOTE
            continue
        pos, end = p_offset, p_offset + p_filesz
        while pos + 12 <= end:
            namesz, descsz, ntype = struct.unpack_from("<III", elf, pos)
            name = elf[pos + 12 : pos + 12 + namesz].rstrip(b"\0")
            if name == b"Xen" and ntype == 18:
                return True
            pos += 12 + (namesz + 3) // 4 * 4 + (descsz + 3) // 4 * 4
    return False


def read_module(path: Path) -> bytes:
    """A kernel module's bytes, decompressed (busybox insmod loads plain .ko only)."""
    if path.suffix == ".xz":
        return lzma.decompress(path.read_bytes())
    if path.suffix == ".zst":
        return subprocess.run(["zstd", "-dc", path], check=True, capture_output=True).stdout
    return path.read_bytes()


def module_name(path: str) -> str:
    base = path.rsplit("/", 1)[-1].split(".ko", 1)[0]
    return base.replace("-", "_")


def module_load_order(moddir: Path) -> list[str]:
    """Paths (relative to moddir) of GUEST_MODULES and their deps, dependencies first."""
    deps: dict[str, list[str]] = {}
    paths: dict[str, str] = {}
    for line in (moddir / "modules.dep").read_text().splitlines():
        path, _, rest = line.partition(":")
        paths[module_name(path)] = path
        deps[module_name(path)] = [module_name(d) for d in rest.split()]
    builtin = {module_name(p) for p in (moddir / "modules.builtin").read_text().split()}
    order: list[str] = []

    def visit(name: str) -> None:
        if name in order:
            return
        for dep in reversed(deps.get(name, [])):  # modules.dep lists the deepest last
            visit(dep)
        order.append(name)

    for wanted in map(module_name, GUEST_MODULES):
        if wanted in paths:
            visit(wanted)
        elif wanted not in builtin:
            log(f"kernel has no module {wanted} (neither loadable nor built in): skipped")
    return [paths[name] for name in order]


def fetch_kernel(version: str, kdir: Path) -> None:
    """Download linux-image-VERSION, keep vmlinux/bzImage and the guest's modules."""
    with tempfile.TemporaryDirectory(dir=kdir) as tmp:
        with timed(f"apt-get download linux-image-{version}"):
            download_kernel(version, Path(tmp))
        with timed("unpack, depmod, vmlinux"):
            deb = next(Path(tmp).glob("*.deb"))
            root = Path(tmp) / "root"
            sh("dpkg-deb", "-x", deb, root)
            deb.unlink()
            moddir = next((root / "lib/modules").iterdir())  # the .deb ships no modules.dep
            sh("depmod", "-b", root, moddir.name)
            save_modules(moddir, kdir / "modules")
            save_kernel((root / "boot" / f"vmlinuz-{moddir.name}").read_bytes(), kdir)


def download_kernel(version: str, dest: Path) -> None:
    # as root, apt would warn that its _apt sandbox user cannot write to dest
    argv = ["apt-get", "download", "-qq", f"linux-image-{version}"]
    if os.geteuid() == 0:
        argv[1:1] = ["-o", "APT::Sandbox::User=root"]
    if subprocess.run(argv, cwd=dest).returncode:
        apt_update()  # stale package lists: the .deb is gone from the mirror
        sh(*argv, cwd=dest)


def save_modules(moddir: Path, dest: Path) -> None:
    dest.mkdir()
    names = []
    for rel in module_load_order(moddir):
        name = rel.rsplit("/", 1)[-1].split(".ko", 1)[0] + ".ko"
        (dest / name).write_bytes(read_module(moddir / rel))
        names.append(name)
    (dest / "order").write_text("".join(f"{n}\n" for n in names))


def save_kernel(bzimage: bytes, kdir: Path) -> None:
    elf = extract_vmlinux(bzimage)
    if elf is not None and has_pvh_note(elf):
        (kdir / "vmlinux").write_bytes(elf)
    else:
        log("no PVH-bootable vmlinux in the bzImage: booting the compressed kernel (slower)")
        (kdir / "vmlinuz").write_bytes(bzimage)


def kernel_image(kdir: Path) -> Path:
    vmlinux = kdir / "vmlinux"
    return vmlinux if vmlinux.exists() else kdir / "vmlinuz"


@contextlib.contextmanager
def locked(path: Path) -> Iterator[None]:
    """Serialize cache updates between concurrent runs."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as fd:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield


def prepare_kernel(cache: Path, version: str) -> Path:
    kdir = cache / version
    with locked(cache / f".{version}.lock"):
        if not (kdir / "ready").exists():
            shutil.rmtree(kdir, ignore_errors=True)
            kdir.mkdir(parents=True)
            fetch_kernel(version, kdir)
            (kdir / "ready").write_text(f"{time.ctime()}\n")
            prune_other_kernels(cache, version)
    return kdir


def prune_other_kernels(cache: Path, keep: str) -> None:
    """Drop the cache of older kernels once a new one is ready (each is ~70 MB)."""
    for ready in cache.glob("*/ready"):
        if ready.parent.name != keep:
            log(f"removing the cached kernel {ready.parent.name}")
            shutil.rmtree(ready.parent, ignore_errors=True)


# --- initramfs ------------------------------------------------------------------------------


def initramfs_key(kdir: Path) -> str:
    busybox = Path(APT_PACKAGES["busybox-static"]).stat()
    blob = f"{INIT_SCRIPT}{busybox.st_size}{busybox.st_mtime_ns}{(kdir / 'modules/order').read_text()}"
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_initramfs(kdir: Path) -> Path:
    """A newc cpio (uncompressed: faster to unpack under TCG) with busybox, /init, modules."""
    image = kdir / f"initramfs-{initramfs_key(kdir)}.cpio"
    with locked(kdir / ".initramfs.lock"):
        if image.exists():
            return image
        with tempfile.TemporaryDirectory(dir=kdir) as tmp:
            stage = Path(tmp)
            fill_initramfs(stage, kdir / "modules")
            files = sorted(str(p.relative_to(stage)) for p in stage.rglob("*"))
            with (stage.parent / f"{image.name}.tmp").open("wb") as out:
                sh(APT_PACKAGES["busybox-static"], "cpio", "-o", "-H", "newc", cwd=stage,
                   input="\n".join(files) + "\n", stdout=out, stderr=subprocess.DEVNULL)  # fmt: skip
            os.replace(out.name, image)
    for old in kdir.glob("initramfs-*.cpio"):
        if old != image:
            old.unlink(missing_ok=True)
    return image


def fill_initramfs(stage: Path, modules: Path) -> None:
    bindir = stage / "bin"
    bindir.mkdir()
    shutil.copy2(APT_PACKAGES["busybox-static"], bindir / "busybox")
    applets = sh(bindir / "busybox", "--list", capture_output=True).stdout.split()
    for applet in applets:
        if applet != "busybox":
            (bindir / applet).symlink_to("busybox")
    for d in ("proc", "sys", "dev"):
        (stage / d).mkdir()
    shutil.copytree(modules, stage / "modules")
    init = stage / "init"
    init.write_text(INIT_SCRIPT)
    init.chmod(0o755)


# --- the run --------------------------------------------------------------------------------


def prepare_guest_numba(cache: Path, cwd: Path) -> dict[str, str]:
    """The guest's numba settings: a folder of code compiled here for a generic CPU (made now,
    by :data:`WARM_UP_COMMANDS` run in ``cwd``), which the guest loads instead of compiling."""
    folder = cache / f"numba-{GUEST_NUMBA_CPU}"
    settings = {"NUMBA_CACHE_DIR": str(folder), "NUMBA_CPU_NAME": GUEST_NUMBA_CPU}
    env = {**os.environ, **settings, "RTFORCE_CERTIFICATE_STORE": "0"}
    t0 = time.monotonic()
    with locked(cache / f".numba-{GUEST_NUMBA_CPU}.lock"):
        if copy_host_module(cwd, dict(os.environ), env):
            log(f"the host's compiled module for the guest in {folder}: {time.monotonic() - t0:.1f} s")
            return settings
        for argv in WARM_UP_COMMANDS:
            done = subprocess.run([sys.executable, "-m", "rtforce.cli.main", *argv], cwd=cwd, env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
            if done.returncode != 0:  # the guest compiles what is missing, slowly: say so, go on
                log(f"warm-up 'rtforce {' '.join(argv)}' failed ({done.returncode}): {done.stderr[-300:]}")
    log(f"numba code for the guest ({GUEST_NUMBA_CPU} CPU) in {folder}: {time.monotonic() - t0:.1f} s")
    return settings


def _compile_cache_folder(cwd: Path, env: dict[str, str]) -> Path | None:
    code = "from rtforce.core import jit; f = jit.data_folder('aot'); print(f.parent if f else '')"
    done = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True)
    folder = done.stdout.strip()
    return Path(folder) if done.returncode == 0 and folder else None


def copy_host_module(cwd: Path, host_env: dict[str, str], guest_env: dict[str, str]) -> bool:
    """Copy the host's module compiled ahead of time (and :data:`HOST_BUILT`'s data) into the
    guest's compile cache folder, the same digest (sources, packages, ABI); False when the host
    has built none (or it is the one it would replace)."""
    host = _compile_cache_folder(cwd, host_env)
    guest = _compile_cache_folder(cwd, guest_env)
    if host is None or guest is None or host == guest or not (host / "aot").is_dir():
        return False
    guest.mkdir(parents=True, exist_ok=True)
    for pattern in HOST_BUILT:
        for item in host.glob(pattern):
            if item.is_dir():
                shutil.copytree(item, guest / item.name, dirs_exist_ok=True, ignore=IN_PROGRESS)
            else:
                shutil.copy2(item, guest / item.name)
    return True


def guest_env(extra: Sequence[str], numba: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k in FORWARDED_ENV or k.startswith(FORWARDED_PREFIXES)}  # fmt: skip
    env["RTFORCE_REQUIRE_VCAN"] = "1"
    env.update(GUEST_NUMPY)
    env.update(numba)
    for item in extra:
        key, sep, value = item.partition("=")
        if not sep:
            sys.exit(f"vcan-vm: --env wants KEY=VALUE, got {item!r}")
        env[key] = value
    return env


def can_module_tree(kdir: Path) -> Path:
    """lib/modules/VERSION with the CAN modules and their depmod index, for modprobe in the guest."""
    tree = kdir / "systemd-modules"
    with locked(kdir / ".systemd-modules.lock"):
        if not (tree / "ready").exists():
            shutil.rmtree(tree, ignore_errors=True)
            moddir = tree / "lib" / "modules" / kdir.name
            (moddir / "kernel").mkdir(parents=True)
            for name in CAN_MODULES:
                if (kdir / "modules" / name).exists():
                    shutil.copy2(kdir / "modules" / name, moddir / "kernel" / name)
            sh("depmod", "-b", tree, kdir.name)
            (tree / "ready").write_text(f"{time.ctime()}\n")
    return tree / "lib"


def write_systemd_overlay(out: Path, kdir: Path, vcan: str) -> None:
    """Files /init copies onto the guest's root before it execs systemd."""
    overlay = out / "overlay"
    shutil.copytree(can_module_tree(kdir), overlay / "usr" / "lib")  # /lib is a link to usr/lib
    network = overlay / "etc" / "systemd" / "network"
    network.mkdir(parents=True)
    for name in NETWORKD_FILES:
        text = (ROOT / "deploy" / "systemd-networkd" / name).read_text()
        (network / name.replace("vcan0", vcan)).write_text(text.replace("Name=vcan0", f"Name={vcan}"))
    modules_load = overlay / "etc" / "modules-load.d"
    modules_load.mkdir(parents=True)
    (modules_load / "rtforce-vcan.conf").write_text("can\ncan_raw\nvcan\n")
    units = overlay / "etc" / "systemd" / "system"
    units.mkdir(parents=True)
    for name, text in SYSTEMD_UNITS.items():
        (units / name).write_text(text)
    (out / "systemd-job.sh").write_text(SYSTEMD_JOB)


def write_job(out: Path, args: argparse.Namespace, numba: dict[str, str]) -> None:
    lines = [f"export {k}={shlex.quote(v)}" for k, v in guest_env(args.env, numba).items()]
    lines += [f"cd -- {shlex.quote(str(args.cwd))} || exit 126", f"exec {shlex.join(args.cmd)}"]
    (out / "job.sh").write_text("\n".join(lines) + "\n")
    (out / "vm.env").write_text(f"VCAN={shlex.quote(args.vcan)}\nCWD={shlex.quote(str(args.cwd))}\n")
    (out / "shares").write_text("".join(f"share{i} {d}\n" for i, d in enumerate(args.share)))


def kernel_args(args: argparse.Namespace) -> str:
    kargs = KERNEL_ARGS.replace(" quiet", "") if args.verbose else KERNEL_ARGS
    return f"{kargs} {SYSTEMD_ARGS}" if args.init == "systemd" else kargs


def qemu_argv(kdir: Path, initramfs: Path, out: Path, args: argparse.Namespace) -> list[str]:
    accel = ["-accel", "kvm", "-cpu", "host"] if args.accel == "kvm" else ["-accel", "tcg", "-cpu", "max"]
    argv = ["qemu-system-x86_64", *accel, "-smp", str(args.smp), "-m", str(args.memory),
            "-nodefaults", "-no-user-config", "-display", "none", "-no-reboot", "-monitor", "none",
            "-serial", f"file:{out / 'console.log'}",
            "-device", "isa-debug-exit,iobase=0xf4,iosize=0x04",
            "-kernel", str(kernel_image(kdir)), "-initrd", str(initramfs),
            "-append", kernel_args(args),
            "-fsdev", "local,id=root,path=/,security_model=none,readonly=on,multidevs=remap",
            "-device", "virtio-9p-pci,fsdev=root,mount_tag=root",
            "-fsdev", f"local,id=out,path={out},security_model=none",
            "-device", "virtio-9p-pci,fsdev=out,mount_tag=out"]  # fmt: skip
    for i, share in enumerate(args.share):
        argv += ["-fsdev", f"local,id=share{i},path={share},security_model=none",
                 "-device", f"virtio-9p-pci,fsdev=share{i},mount_tag=share{i}"]  # fmt: skip
    return argv


class Tail(threading.Thread):
    """Copy the guest command's output file to our stdout while it grows."""

    def __init__(self, out: Path) -> None:
        super().__init__(daemon=True)
        self.out, self.started_at, self.done = out, 0.0, threading.Event()

    def run(self) -> None:
        pos = 0
        while True:
            finished = self.done.is_set()
            if not self.started_at and (self.out / "started").exists():
                self.started_at = time.monotonic()
            pos = self.copy_from(pos)
            if finished:
                return
            time.sleep(0.1)

    def copy_from(self, pos: int) -> int:
        with contextlib.suppress(FileNotFoundError), (self.out / "output").open("rb") as f:
            f.seek(pos)
            data = f.read()
            sys.stdout.buffer.write(data)
            sys.stdout.buffer.flush()
            pos += len(data)
        return pos


def run_vm(kdir: Path, initramfs: Path, args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="rtforce-vm-") as tmp:
        out = Path(tmp)
        write_job(out, args, prepare_guest_numba(args.cache, args.cwd))
        if args.init == "systemd":
            write_systemd_overlay(out, kdir, args.vcan)
        for attempt in range(1, BOOT_ATTEMPTS + 1):
            qemu_rc, booted = boot(kdir, initramfs, out, args)
            if booted or attempt == BOOT_ATTEMPTS:
                break
            log(f"the guest did not reach its command within {args.boot_timeout:g} s (a hung boot, "
                f"its console below): booting again, attempt {attempt + 1} of {BOOT_ATTEMPTS}")  # fmt: skip
            show_console(out)
        if args.console:
            shutil.copyfile(out / "console.log", args.console)
        return vm_result(out, qemu_rc, args.timeout)


def boot(kdir: Path, initramfs: Path, out: Path, args: argparse.Namespace) -> tuple[int | None, bool]:
    """One run of the VM: (qemu's exit code, None if it was killed; whether the guest reached its
    command). A guest that has not reached it within ``--boot-timeout`` is killed."""
    (out / "console.log").unlink(missing_ok=True)
    tail = Tail(out)
    tail.start()
    t0 = time.monotonic()
    qemu = subprocess.Popen(qemu_argv(kdir, initramfs, out, args), stdin=subprocess.DEVNULL)
    qemu_rc: int | None = None
    try:
        while qemu_rc is None:
            elapsed = time.monotonic() - t0
            if elapsed >= args.timeout or (not tail.started_at and elapsed >= args.boot_timeout):
                qemu.kill()
                qemu.wait()
                break
            with contextlib.suppress(subprocess.TimeoutExpired):
                qemu_rc = qemu.wait(timeout=1.0)
    finally:
        tail.done.set()
        tail.join()
    t1 = time.monotonic()
    boot = f"{tail.started_at - t0:.1f} s" if tail.started_at else "never"
    log(f"VM ran {t1 - t0:.1f} s (boot to command: {boot}, qemu rc {qemu_rc})")
    return qemu_rc, bool(tail.started_at)


def vm_result(out: Path, qemu_rc: int | None, timeout: float) -> int:
    rc_file = out / "rc"
    if qemu_rc is None:
        when = f"after {timeout:g} s" if (out / "started").exists() else "before its command started"
        log(f"timed out {when}; console:")
        show_console(out)
        return RC_TIMEOUT
    if rc_file.exists() and rc_file.read_text().strip().isdigit():
        rc = int(rc_file.read_text())
        if rc == RC_VM_BROKEN and not (out / "started").exists():
            show_console(out)
        return rc
    log(f"the VM stopped (qemu rc {qemu_rc}) before the command finished; console:")
    show_console(out)
    return RC_VM_BROKEN


def show_console(out: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        text = (out / "console.log").read_text(errors="replace")
        sys.stderr.write("".join(text.splitlines(keepends=True)[-60:]))


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    p.add_argument("--timeout", type=float, default=900, help="seconds for the whole VM run")
    p.add_argument("--boot-timeout", type=float, default=BOOT_TIMEOUT_S,
                   help="seconds for the guest to reach its command, else it boots again")  # fmt: skip
    p.add_argument("--cwd", type=Path, default=Path.cwd(), help="working dir of CMD (host path)")
    p.add_argument(
        "--share",
        type=Path,
        action="append",
        default=[],
        help="host dir to make writable at the same path in the guest (repeatable)",
    )
    p.add_argument("--env", action="append", default=[], help="KEY=VALUE for CMD (repeatable)")
    p.add_argument("--vcan", default="vcan0", help="name of the vcan interface to create")
    p.add_argument(
        "--init",
        choices=("chroot", "systemd"),
        default="chroot",
        help="chroot: /init runs CMD in a chroot; systemd: systemd is PID 1, networkd brings up the "
        "vcan interface from deploy/systemd-networkd, a unit runs CMD and powers off",
    )
    p.add_argument("--smp", type=int, default=2)
    # 3 GiB: the guest's writes go to a tmpfs overlay and each node process holds numpy and numba;
    # with 1 GiB a realtime HIL run once lost its controller to SIGKILL (most likely the OOM killer)
    p.add_argument("--memory", type=int, default=3072, help="MiB")
    p.add_argument("--accel", choices=("tcg", "kvm"), default=os.environ.get("RTFORCE_VM_ACCEL", "tcg"))
    p.add_argument("--cache", type=Path, default=Path(os.environ.get(
        "RTFORCE_VM_CACHE", Path.home() / ".cache" / "rtforce-vm")))  # fmt: skip
    p.add_argument("--verbose", action="store_true", help="boot without 'quiet' (see the console)")
    p.add_argument("--console", type=Path, help="keep the guest's whole console log in this file")
    p.add_argument("--prepare-only", action="store_true", help="set up the cache, boot nothing")
    p.add_argument("cmd", nargs="*", help="command to run in the guest (after --)")
    args = p.parse_args(argv)
    if not args.cmd and not args.prepare_only:
        p.error("no command given (put it after --)")
    args.cwd, args.share = args.cwd.resolve(), [s.resolve() for s in args.share]
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    t0 = time.monotonic()
    ensure_host_tools(args.init)
    version = resolve_kernel_version(args.cache)
    kdir = prepare_kernel(args.cache, version)
    initramfs = build_initramfs(kdir)
    log(f"kernel {version}, cache {kdir}, set-up {time.monotonic() - t0:.1f} s")
    if args.prepare_only:
        return 0
    return run_vm(kdir, initramfs, args)


if __name__ == "__main__":
    sys.exit(main())
