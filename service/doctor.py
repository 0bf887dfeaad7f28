"""``fzascan doctor``: what a first install of the DFM 37UX178 gets wrong, one check each,
with the fix for each that fails.

Every check reads the machine through :class:`Host` (sysfs, /etc, /dev, imports, the clock,
the service's ``FZASCAN_*`` settings), so the tests lay out a machine of their own. A check
passes, warns (it passes, with something to act on soon: a certificate about to expire),
fails or is skipped because what it needs is missing (a camera); the exit status is 0 only
when every check passes.

Where the service serves TLS (``FZASCAN_TLS_CERT``) or is bound beyond loopback, the TLS
checks follow: plain HTTP beyond loopback, the certificate's expiry (a warning within
:data:`EXPIRY_WARN_DAYS`), its names against the bind address (against this machine's
names when bound to every interface) and its key.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import getpass
import grp
import ipaddress
import math
import os
import socket
import stat
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from fzascan.drivers.usb import SUPERSPEED_MBPS, TIS_VENDOR, UsbDevice, find_devices, speed_name

from . import tls
from .security import WILDCARD_BINDS
from .settings import is_loopback

RULE_NAME = "99-fzascan-camera.rules"
RULE_DIRS = ("etc/udev/rules.d", "lib/udev/rules.d", "usr/lib/udev/rules.d")
#: 8 stream buffers of a full 16-bit frame (3072 x 2048 x 2 bytes = 12 MiB) and Aravis's own
#: 8 USB transfers of 1 MiB, in MiB: the least usbfs must allow for one camera.
USBFS_NEED_MB = math.ceil(8 * 3072 * 2048 * 2 / 2**20 + 8)
USBFS_RECOMMENDED_MB = 1000
#: pixel formats that keep the sensor's 12 bits (USB3 Vision names and V4L2 FOURCCs)
DEEP_FORMATS = frozenset(
    {
        "Mono12",
        "Mono12p",
        "Mono12Packed",
        "Mono16",
        "BayerRG12",
        "BayerRG16",
        "BayerGR16",
        "BayerGB16",
        "BayerBG16",
    }
    | {"Y16 ", "Y12 ", "RG16", "GR16", "GB16", "BYR2"}
)
TIME_ERROR = 5  # adjtimex(2): the clock is not synchronised
#: a certificate that expires within this many days is warned about
EXPIRY_WARN_DAYS = 14


@dataclasses.dataclass(frozen=True)
class Result:
    name: str
    status: str  # "ok", "warn", "fail" or "skip"
    detail: str
    fix: str = ""

    @property
    def passed(self) -> bool:
        return self.status in ("ok", "warn")


def _adjtimex_state() -> int:
    """adjtimex(2) with no change: the kernel's clock state (TIME_ERROR when unsynchronised)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    buf = ctypes.create_string_buffer(512)  # struct timex is 208 bytes on x86-64; modes = 0
    return int(libc.adjtimex(buf))


def _import_pygobject() -> str:
    import gi

    return str(gi.__version__)


def _import_aravis() -> str:
    import gi

    gi.require_version("Aravis", "0.8")
    from gi.repository import Aravis

    Aravis.disable_interface("GigEVision")  # never broadcast from a diagnosis
    return "0.8"


def _aravis_formats(serial: str) -> list[str]:
    """The pixel formats of the USB3 Vision camera with this serial number."""
    from fzascan.drivers.aravis import AravisDriver

    driver = AravisDriver(serial=serial, link_policy="off")
    driver.open()
    try:
        return list(driver.cam.dup_available_pixel_formats_as_strings())
    finally:
        driver.close()


def _v4l2_formats(node: str) -> list[str]:
    from fzascan.drivers.v4l2 import describe_device

    info = describe_device(node)
    if "error" in info:
        raise OSError(info["error"])
    return [f["fourcc"] for f in info["formats"]]


def _v4l2_controls(node: str) -> list[str]:
    from fzascan.drivers.v4l2 import describe_device

    info = describe_device(node)
    if "error" in info:
        raise OSError(info["error"])
    return [c["name"] for c in info["controls"]]


def _default_journal() -> Path:
    try:
        from .settings import Settings

        return Path(Settings().journal_path)
    except Exception:
        return Path("fzascan-journal.sqlite3")


def _hostnames() -> list[str]:
    """This machine's names other machines may reach it by: its host name and its fully
    qualified one (not localhost, which getfqdn answers where the name does not resolve)."""
    found = (n.lower() for n in (socket.gethostname(), socket.getfqdn()) if n)
    return list(dict.fromkeys(n for n in found if n != "localhost" and not n.startswith("localhost.")))


def _default_numba_cache() -> Path:
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        return Path(env)
    from fzascan import pipeline

    return Path(pipeline.__file__).parent / "__pycache__"  # numba's in-tree cache


@dataclasses.dataclass
class Host:
    """The machine as the checks see it; every field is a seam."""

    root: Path = Path("/")
    access: Callable[[Path, int], bool] = os.access
    groups: Callable[[], list[str]] = lambda: [grp.getgrgid(g).gr_name for g in os.getgroups()]
    group_name: Callable[[int], str] = lambda gid: grp.getgrgid(gid).gr_name
    import_pygobject: Callable[[], str] = _import_pygobject
    import_aravis: Callable[[], str] = _import_aravis
    aravis_formats: Callable[[str], list[str]] = _aravis_formats
    v4l2_formats: Callable[[str], list[str]] = _v4l2_formats
    v4l2_controls: Callable[[str], list[str]] = _v4l2_controls
    clock_state: Callable[[], int] = _adjtimex_state
    wall_time: Callable[[], float] = time.time
    numba_cache: Callable[[], Path] = _default_numba_cache
    journal_path: Callable[[], Path] = _default_journal
    user: Callable[[], str] = getpass.getuser
    environ: Callable[[], Mapping[str, str]] = lambda: os.environ  # the service's FZASCAN_* settings
    hostnames: Callable[[], list[str]] = _hostnames

    def path(self, absolute: str) -> Path:
        return self.root / absolute.lstrip("/")

    def cameras(self) -> list[UsbDevice]:
        return find_devices(TIS_VENDOR, sys_root=self.path("/sys"))

    def video_nodes(self, cam: UsbDevice) -> list[str]:
        """The /dev/video* nodes of this USB device (its interfaces' video4linux children)."""
        nodes = []
        for v in sorted(cam.sysfs.glob("*:*/video4linux/video*")):
            nodes.append(f"/dev/{v.name}")
        return nodes

    def all_video_nodes(self) -> list[Path]:
        """Every ``/dev/video*`` node (character devices; plain files where a test lays out /dev)."""
        dev = self.path("/dev")
        return sorted(dev.glob("video*")) if dev.is_dir() else []

    def group_members(self, group: str) -> list[str]:
        """The users ``/etc/group`` lists in ``group`` (membership as the next login sees it)."""
        try:
            lines = self.path("/etc/group").read_text().splitlines()
        except OSError:
            return []
        for line in lines:
            fields = line.split(":")
            if len(fields) == 4 and fields[0] == group:
                return [m for m in fields[3].split(",") if m]
        return []


def _writeable_dir(directory: Path) -> str | None:
    """None when a file can be created in ``directory`` (made if missing), else why not."""
    target = directory.resolve()
    try:
        target.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=target, prefix=".fzascan-doctor-"):
            pass
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


# -- the checks ----------------------------------------------------------------------------
def check_udev_installed(host: Host) -> Result:
    name = "udev rule installed"
    for d in RULE_DIRS:
        for rule in sorted(host.path(d).glob("*.rules")) if host.path(d).is_dir() else []:
            try:
                text = rule.read_text()
            except OSError:
                continue
            if f'ATTR{{idVendor}}=="{TIS_VENDOR}"' in text or f'ATTRS{{idVendor}}=="{TIS_VENDOR}"' in text:
                return Result(name, "ok", f"/{d}/{rule.name}")
    return Result(
        name,
        "fail",
        f"no udev rule for USB vendor {TIS_VENDOR} in /etc/udev/rules.d",
        f"sudo install -m 644 deploy/{RULE_NAME} /etc/udev/rules.d/ && sudo udevadm control --reload "
        "&& sudo udevadm trigger",
    )


def check_camera_present(host: Host) -> Result:
    cams = host.cameras()
    if not cams:
        return Result(
            "camera connected",
            "fail",
            f"no The Imaging Source camera on USB (vendor 0x{TIS_VENDOR})",
            f"plug the camera in (USB 3 port); `lsusb -d {TIS_VENDOR}:` should list it",
        )
    names = ", ".join(f"{c.product}{' (37U)' if c.is_37u else ''} serial {c.serial or '?'}" for c in cams)
    return Result("camera connected", "ok", names)


def check_udev_applied(host: Host) -> Result:
    name = "udev rule applied"
    cams = host.cameras()
    if not cams:
        return Result(name, "skip", "no camera to check")
    problems = []
    for c in cams:
        if c.power_control != "on":
            problems.append(f"{c.sysfs.name}: USB autosuspend is {c.power_control!r} (the rule sets 'on')")
        node = host.path(str(c.node))
        try:
            st = node.stat()
        except OSError as exc:
            problems.append(f"{c.node}: {exc.strerror}")
            continue
        group = host.group_name(st.st_gid)
        if group != "video" or (st.st_mode & 0o060) != 0o060:
            problems.append(
                f"{c.node}: group {group}, mode {stat.filemode(st.st_mode)} (the rule sets video, rw)"
            )
    if problems:
        return Result(
            name,
            "fail",
            "; ".join(problems),
            "sudo udevadm control --reload && sudo udevadm trigger --subsystem-match=usb, or unplug and replug",
        )
    return Result(name, "ok", "autosuspend off, device nodes group video rw")


def check_permissions(host: Host) -> Result:
    """The camera's USB device node, which Aravis (USB3 Vision) opens; the V4L2 nodes are
    :func:`check_video_access`'s."""
    name = "device permissions"
    cams = host.cameras()
    if not cams:
        return Result(name, "skip", "no camera to check")
    denied = []
    for c in cams:
        if not host.access(host.path(str(c.node)), os.R_OK | os.W_OK):
            denied.append(str(c.node))
    if denied:
        member = "video" in host.groups()
        fix = (
            "the nodes are not group video rw: apply the udev rule (see 'udev rule applied')"
            if member
            else "sudo usermod -aG video $USER, then log out and in again (the service runs as Group=video)"
        )
        return Result(name, "fail", f"cannot read and write {', '.join(denied)}", fix)
    return Result(name, "ok", "the camera's USB node is readable and writeable")


def check_video_access(host: Host) -> Result:
    """Whether this user can open every ``/dev/video*`` node (V4L2, the 37U's default UVC
    mode): the node's group must have read and write, and the user must be in that group now,
    not only in ``/etc/group`` (a group added after login takes effect at the next login)."""
    name = "video device access"
    nodes = host.all_video_nodes()
    if not nodes:
        return Result(name, "skip", "no /dev/video* node (no UVC camera attached)")
    user = host.user()
    current = set(host.groups())
    problems: list[str] = []
    fixes: list[str] = []
    granted: list[str] = []
    for node in nodes:
        shown = f"/dev/{node.name}"
        try:
            st = node.stat()
        except OSError as exc:
            problems.append(f"{shown}: {exc.strerror}")
            continue
        group = host.group_name(st.st_gid)
        if host.access(node, os.R_OK | os.W_OK):
            how = f"group {group}" if group in current else "not through its group (root or an ACL)"
            granted.append(f"{shown} ({how})")
            continue
        if (st.st_mode & 0o060) != 0o060:
            problems.append(
                f"{shown}: group {group}, mode {stat.filemode(st.st_mode)}: the group cannot read and write"
            )
            fixes.append(
                f'install and apply the udev rule (deploy/{RULE_NAME}: GROUP="video", MODE="0660"), '
                "then sudo udevadm trigger"
            )
        elif group not in current and user in host.group_members(group):
            problems.append(f"{shown}: group {group}; {user} was added to {group} after logging in")
            fixes.append(f"log out and in again (or run `newgrp {group}`) so the group takes effect")
        elif group not in current:
            problems.append(f"{shown}: group {group}; {user} is not in {group}")
            fixes.append(f"sudo usermod -aG {group} {user}, then log out and in again")
        else:
            problems.append(f"{shown}: group {group}, {user} is in it, yet it cannot be opened (an ACL?)")
            fixes.append(f"check `getfacl {shown}` and the udev rule (deploy/{RULE_NAME})")
    if problems:
        return Result(name, "fail", "; ".join(problems), "; ".join(dict.fromkeys(fixes)))
    return Result(name, "ok", f"{user} can open " + ", ".join(granted))


def check_usbfs_memory(host: Host) -> Result:
    name = "usbfs memory"
    fix = (
        f"echo {USBFS_RECOMMENDED_MB} | sudo tee /sys/module/usbcore/parameters/usbfs_memory_mb; "
        f"permanently: usbcore.usbfs_memory_mb={USBFS_RECOMMENDED_MB} on the kernel command line (deploy/README.md)"
    )
    path = host.path("/sys/module/usbcore/parameters/usbfs_memory_mb")
    try:
        mb = int(path.read_text().strip())
    except FileNotFoundError:
        return Result(
            name, "fail", "no usbcore parameters here (no USB support in this kernel or container)", fix
        )
    except (OSError, ValueError) as exc:
        return Result(name, "fail", f"cannot read usbfs_memory_mb: {exc}", fix)
    if mb == 0:
        return Result(name, "ok", "unlimited (0)")
    if mb < USBFS_NEED_MB:
        return Result(name, "fail", f"{mb} MB, one camera's stream needs >= {USBFS_NEED_MB} MB", fix)
    return Result(name, "ok", f"{mb} MB")


def check_link_speed(host: Host) -> Result:
    name = "link speed"
    cams = host.cameras()
    if not cams:
        return Result(name, "skip", "no camera to check")
    slow = [c for c in cams if c.speed_mbps is None or c.speed_mbps < SUPERSPEED_MBPS]
    if slow:
        detail = "; ".join(
            f"{c.sysfs.name}: {speed_name(c.speed_mbps) if c.speed_mbps else 'unknown speed'}" for c in slow
        )
        return Result(
            name,
            "fail",
            detail,
            "plug the camera into a USB 3 port (blue) with a USB 3 cable and no USB 2 hub between",
        )
    return Result(name, "ok", ", ".join(f"{c.sysfs.name}: {speed_name(c.speed_mbps or 0)}" for c in cams))


def check_formats(host: Host) -> Result:
    name = "camera formats"
    cams = host.cameras()
    if not cams:
        return Result(name, "skip", "no camera to check")
    seen: dict[str, list[str]] = {}
    errors = []
    for c in cams:
        nodes = host.video_nodes(c)
        try:
            seen[f"{c.serial} (USB3 Vision)" if not nodes else nodes[0]] = (
                host.v4l2_formats(nodes[0]) if nodes else host.aravis_formats(c.serial)
            )
        except Exception as exc:
            errors.append(f"{c.serial}: {exc}")
    if errors:
        return Result(name, "fail", "; ".join(errors), "see the other checks (permissions, Aravis) first")
    shallow = {k: v for k, v in seen.items() if not DEEP_FORMATS & set(v)}
    detail = "; ".join(f"{k}: {', '.join(v) or 'none'}" for k, v in seen.items())
    if shallow:
        return Result(
            name,
            "fail",
            f"no 12- or 16-bit format: {detail}",
            "update the camera firmware or switch it to its 16-bit (Y16) mode; 8-bit data loses the fringes' low bits",
        )
    return Result(name, "ok", detail)


def check_uvc_extension(host: Host) -> Result:
    """The 37U's own controls (exposure in us, gain in dB/100, trigger) exist on V4L2 only
    once tiscamera's extension-unit mapping is loaded into uvcvideo."""
    name = "UVC extension controls"
    cams = host.cameras()
    if not cams:
        return Result(name, "skip", "no camera to check")
    missing: list[str] = []
    found: list[str] = []
    for c in cams:
        nodes = host.video_nodes(c)
        if not nodes:
            found.append(f"{c.serial}: USB3 Vision mode (GenICam features, no mapping needed)")
            continue
        names = host.v4l2_controls(nodes[0])
        wanted = ("Exposure Time (us)", "Gain (dB/100)", "Trigger Mode")
        absent = [w for w in wanted if w not in names]
        (missing if absent else found).append(
            f"{nodes[0]}: " + (f"no {', '.join(absent)}" if absent else "mapped")
        )
    if missing:
        return Result(
            name,
            "fail",
            "; ".join(missing) + " (exposure falls back to 100 us steps, gain to device units, no trigger)",
            "install tiscamera's tcam-uvc-extension-loader and run it with usb37.json for this node "
            "(its udev rule does it on plug-in)",
        )
    return Result(name, "ok", "; ".join(found))


def check_pygobject(host: Host) -> Result:
    try:
        version = host.import_pygobject()
    except Exception as exc:
        return Result(
            "PyGObject importable",
            "fail",
            f"{type(exc).__name__}: {exc}",
            "pip install 'fzascan[aravis]' (PyGObject < 3.51 on Debian 12; building it needs "
            "libgirepository1.0-dev and libcairo2-dev)",
        )
    return Result("PyGObject importable", "ok", f"gi {version}")


def check_aravis(host: Host) -> Result:
    try:
        version = host.import_aravis()
    except Exception as exc:
        return Result(
            "Aravis importable",
            "fail",
            f"{type(exc).__name__}: {exc}",
            "sudo apt-get install gir1.2-aravis-0.8 libaravis-0.8-0 (and aravis-tools for arv-tool-0.8)",
        )
    return Result("Aravis importable", "ok", f"Aravis {version} typelib")


def check_numba_cache(host: Host) -> Result:
    where = host.numba_cache()
    why = _writeable_dir(where)
    if why:
        return Result(
            "numba cache writeable",
            "fail",
            f"{where}: {why} (every start would compile the ADMM loops again)",
            "set NUMBA_CACHE_DIR to a directory the service user can write (deploy/fzascan.env: "
            "/var/lib/fzascan/numba-cache)",
        )
    return Result("numba cache writeable", "ok", str(where))


def check_journal_dir(host: Host) -> Result:
    journal = host.journal_path()
    why = _writeable_dir(journal.parent)
    if why:
        return Result(
            "journal directory writeable",
            "fail",
            f"{journal.parent}: {why}",
            "sudo install -d -o fzascan -g video /var/lib/fzascan, or set FZASCAN_JOURNAL_PATH to a writeable place",
        )
    return Result("journal directory writeable", "ok", str(journal.parent.resolve()))


def check_clock(host: Host) -> Result:
    name = "clock"
    fix = "sudo timedatectl set-ntp true (systemd-timesyncd or chrony): results carry wall-clock times"
    now = host.wall_time()
    if now < 1_704_067_200:  # 2024-01-01: a clock that was never set
        return Result(
            name, "fail", f"the wall clock reads {time.strftime('%Y-%m-%d', time.gmtime(now))}", fix
        )
    try:
        state = host.clock_state()
    except OSError as exc:
        return Result(name, "fail", f"adjtimex: {exc}", fix)
    if state == TIME_ERROR or state < 0:
        return Result(name, "fail", "the kernel reports the clock unsynchronised", fix)
    return Result(name, "ok", f"synchronised, {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime(now))}")


# -- TLS on the service's port (service/tls.py) ----------------------------------------------
@dataclasses.dataclass(frozen=True)
class TlsSetup:
    """The settings the TLS checks read: the bind address and the three files."""

    host: str
    cert: Path | None
    key: Path | None
    client_ca: Path | None

    @classmethod
    def of(cls, environ: Mapping[str, str]) -> TlsSetup:
        def path(name: str) -> Path | None:
            value = environ.get(name, "").strip()
            return Path(value) if value else None

        host = environ.get("FZASCAN_HOST", "").strip() or "127.0.0.1"
        return cls(host, path(tls.CERT), path(tls.KEY), path(tls.CLIENT_CA))

    @property
    def wanted(self) -> bool:
        """Whether the TLS checks apply: a certificate or key is set, or the bind is not loopback."""
        return self.cert is not None or self.key is not None or not is_loopback(self.host)


_RENEW = (
    "renew it with its CA and replace the files, then `systemctl kill -s HUP fzascan` "
    "(the service reads them again on SIGHUP)"
)


def _utc(host: Host) -> Any:
    import datetime as dt

    return dt.datetime.fromtimestamp(host.wall_time(), dt.UTC)


def check_tls_served(host: Host) -> Result:
    name = "TLS on the service's port"
    setup = TlsSetup.of(host.environ())
    if setup.cert is None and setup.key is None:
        return Result(
            name,
            "fail",
            f"bound to {setup.host!r} without TLS: the token and every result cross the network in clear",
            f"set {tls.CERT} and {tls.KEY} (deploy/fzascan.env), or bind to 127.0.0.1",
        )
    if setup.cert is None or setup.key is None:
        return Result(
            name, "fail", f"{tls.CERT} and {tls.KEY} go together", f"set both {tls.CERT} and {tls.KEY}"
        )
    if setup.client_ca is None:
        return Result(name, "ok", f"HTTPS and WSS on {setup.host}")
    try:
        cas = tls.read_certificates(setup.client_ca, tls.CLIENT_CA)
    except tls.TlsError as exc:
        return Result(name, "fail", str(exc), f"give {tls.CLIENT_CA} the PEM certificate of the clients' CA")
    expired = [c for c in cas if tls.validity_problem(c, _utc(host)) is not None]
    if len(expired) == len(cas):
        return Result(
            name,
            "fail",
            f"{tls.CLIENT_CA}: {setup.client_ca}: {tls.validity_problem(cas[0], _utc(host))}: no client can connect",
            f"give {tls.CLIENT_CA} the clients' current CA certificate",
        )
    subjects = ", ".join(c.subject.rfc4514_string() for c in cas if c not in expired)
    return Result(name, "ok", f"HTTPS and WSS on {setup.host}; client certificates from {subjects} required")


def _served_certificate(host: Host, name: str) -> tuple[TlsSetup, Any] | Result:
    """The configured certificate, or the result of a check that cannot look at it."""
    setup = TlsSetup.of(host.environ())
    if setup.cert is None:
        return Result(name, "skip", f"no certificate ({tls.CERT} is not set)")
    try:
        return setup, tls.read_certificates(setup.cert)[0]
    except tls.TlsError as exc:
        return Result(name, "fail", str(exc), f"give {tls.CERT} the PEM certificate the service serves")


def check_tls_expiry(host: Host) -> Result:
    name = "TLS certificate expiry"
    got = _served_certificate(host, name)
    if isinstance(got, Result):
        return got
    _, cert = got
    now = _utc(host)
    problem = tls.validity_problem(cert, now)
    if problem is not None:
        fix = (
            _RENEW
            if now > cert.not_valid_after_utc
            else "check the clock (see 'clock') and the certificate's dates"
        )
        return Result(name, "fail", problem, fix)
    left = cert.not_valid_after_utc - now
    until = f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC"
    if left.days < EXPIRY_WARN_DAYS:
        return Result(name, "warn", f"expires on {until}, in {left.days} days", _RENEW)
    return Result(name, "ok", f"valid until {until} ({left.days} days)")


def check_tls_names(host: Host) -> Result:
    from service_identity import CertificateError, VerificationError
    from service_identity.cryptography import verify_certificate_hostname, verify_certificate_ip_address

    name = "TLS certificate names"
    got = _served_certificate(host, name)
    if isinstance(got, Result):
        return got
    setup, cert = got
    listed = ", ".join(tls.names(cert)) or "none"
    fix = (
        "issue the certificate with a subjectAltName for every name and address clients use (DNS:..., IP:...)"
    )

    def covers(target: str) -> bool:
        try:
            ipaddress.ip_address(target)
            is_ip = True
        except ValueError:
            is_ip = False
        try:
            if is_ip:
                verify_certificate_ip_address(cert, target)
            else:
                verify_certificate_hostname(cert, target)
        except (VerificationError, CertificateError):
            return False
        return True

    bind = setup.host.strip("[]")
    if setup.host in WILDCARD_BINDS or bind in WILDCARD_BINDS:
        own = host.hostnames()
        if not own:
            return Result(
                name,
                "warn",
                f"bound to every interface, and this machine has no name beyond localhost to "
                f"compare the certificate's names ({listed}) with",
                "give the machine the name clients reach it by (hostnamectl) and the certificate that name",
            )
        matched = [n for n in own if covers(n)]
        if matched:
            return Result(
                name, "ok", f"bound to every interface; the certificate covers {', '.join(matched)}"
            )
        return Result(
            name,
            "warn",
            f"bound to every interface; the certificate names {listed}, not this machine's "
            f"{', '.join(own) or 'name'}: clients must reach it by a name it lists",
            fix,
        )
    if covers(bind):
        return Result(name, "ok", f"{bind} is among its names ({listed})")
    return Result(name, "fail", f"its names ({listed}) do not cover {bind}, the address it is served on", fix)


def check_tls_key(host: Host) -> Result:
    name = "TLS certificate key"
    got = _served_certificate(host, name)
    if isinstance(got, Result):
        return got
    setup, cert = got
    if setup.key is None:
        return Result(
            name, "fail", f"{tls.KEY} is not set", f"set {tls.KEY} to the certificate's private key"
        )
    try:
        key = tls.read_key(setup.key)
    except tls.TlsError as exc:
        return Result(name, "fail", str(exc), f"give {tls.KEY} the certificate's unencrypted PEM key")
    if not tls.key_matches(cert, key):
        return Result(
            name,
            "fail",
            f"{tls.KEY}: {setup.key} is not the key of the certificate in {tls.CERT} ({setup.cert})",
            "give the key the certificate was issued for (renewals often come with a new key)",
        )
    return Result(name, "ok", f"{setup.key} is the certificate's key")


TLS_CHECKS: Sequence[Callable[[Host], Result]] = (
    check_tls_served,
    check_tls_expiry,
    check_tls_names,
    check_tls_key,
)


CHECKS: Sequence[Callable[[Host], Result]] = (
    check_udev_installed,
    check_camera_present,
    check_udev_applied,
    check_permissions,
    check_video_access,
    check_usbfs_memory,
    check_link_speed,
    check_formats,
    check_uvc_extension,
    check_pygobject,
    check_aravis,
    check_numba_cache,
    check_journal_dir,
    check_clock,
)


def run(host: Host | None = None) -> list[Result]:
    """Every check of :data:`CHECKS`, and those of :data:`TLS_CHECKS` where they apply."""
    host = host or Host()
    checks = [*CHECKS, *(TLS_CHECKS if TlsSetup.of(host.environ()).wanted else ())]
    out = []
    for check in checks:
        try:
            out.append(check(host))
        except Exception as exc:
            out.append(
                Result(
                    check.__name__.removeprefix("check_").replace("_", " "), "fail", f"check crashed: {exc}"
                )
            )
    return out


def render(results: list[Result]) -> str:
    width = max(len(r.name) for r in results)
    lines = []
    for r in results:
        lines.append(f"{r.status.upper():4}  {r.name:<{width}}  {r.detail}")
        if r.fix and r.status != "ok":
            lines.append(f"{'':4}  {'':<{width}}  fix: {r.fix}")
    passed = sum(r.passed for r in results)
    lines.append(f"{passed} of {len(results)} checks pass")
    return "\n".join(lines)


def exit_status(results: list[Result]) -> int:
    return 0 if all(r.passed for r in results) else 1


def to_json(results: list[Result]) -> list[dict[str, Any]]:
    return [dataclasses.asdict(r) for r in results]
