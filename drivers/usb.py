"""USB devices as the kernel's sysfs shows them: which cameras are plugged in, at what link
speed, with which power policy and device node.

Read from ``/sys/bus/usb/devices/*`` (each USB device there has ``idVendor``, ``idProduct``,
``serial``, ``speed`` in Mbit/s, ``busnum``, ``devnum`` and ``power/control``). The root is
a parameter, so tests (and ``fzascan doctor``'s) lay out a tree of their own.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

#: The Imaging Source's USB vendor id (the 37U series, DFM/DMK 37UX178 among them).
TIS_VENDOR = "199e"
#: The slowest link a full-rate 3072 x 2048 stream fits in: USB 3 SuperSpeed.
SUPERSPEED_MBPS = 5000.0

SPEED_NAMES = {
    1.5: "Low Speed (USB 1)",
    12.0: "Full Speed (USB 1)",
    480.0: "High Speed (USB 2)",
    5000.0: "SuperSpeed (USB 3 Gen 1)",
    10000.0: "SuperSpeed+ (USB 3 Gen 2)",
    20000.0: "SuperSpeed+ (USB 3 Gen 2x2)",
}


def speed_name(mbps: float) -> str:
    return SPEED_NAMES.get(float(mbps), f"{mbps:g} Mbit/s")


@dataclasses.dataclass(frozen=True)
class UsbDevice:
    sysfs: Path
    vendor: str
    product: str
    serial: str
    speed_mbps: float | None
    busnum: int
    devnum: int
    power_control: str | None

    @property
    def node(self) -> Path:
        """The usbfs node libusb (and so Aravis) opens."""
        return Path("/dev/bus/usb") / f"{self.busnum:03d}" / f"{self.devnum:03d}"

    @property
    def is_37u(self) -> bool:
        """tiscamera's udev rule takes product ids 0x94xx for the 37U series."""
        return self.vendor == TIS_VENDOR and self.product.lower().startswith("94")


def _read(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except OSError:
        return None


def find_devices(vendor: str = TIS_VENDOR, sys_root: Path = Path("/sys")) -> list[UsbDevice]:
    """Every USB device of ``vendor`` (interfaces such as ``2-1:1.0`` are skipped)."""
    out: list[UsbDevice] = []
    base = sys_root / "bus" / "usb" / "devices"
    if not base.is_dir():
        return out
    for dev in sorted(base.iterdir()):
        if ":" in dev.name or _read(dev / "idVendor") != vendor:
            continue
        speed = _read(dev / "speed")
        try:
            speed_mbps = float(speed) if speed else None
        except ValueError:
            speed_mbps = None
        out.append(
            UsbDevice(
                sysfs=dev,
                vendor=vendor,
                product=_read(dev / "idProduct") or "",
                serial=_read(dev / "serial") or "",
                speed_mbps=speed_mbps,
                busnum=int(_read(dev / "busnum") or 0),
                devnum=int(_read(dev / "devnum") or 0),
                power_control=_read(dev / "power" / "control"),
            )
        )
    return out


def link_speed_mbps(protocol: str, serial: str, sys_root: Path = Path("/sys")) -> float | None:
    """The link speed of the USB3 Vision camera with this serial number, or ``None`` when the
    camera is not on USB (GigE Vision, Aravis's fake camera) or sysfs does not show it."""
    if protocol != "USB3Vision":
        return None
    for dev in find_devices(sys_root=sys_root):
        if dev.serial and serial and (dev.serial == serial or dev.serial.endswith(serial)):
            return dev.speed_mbps
    return None
