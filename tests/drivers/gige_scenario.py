"""Run inside its own network namespace (``unshare -n``): the GigE Vision simulator on
loopback, then a camera that vanishes mid-stream and returns. Prints one JSON line.

Used by tests/drivers/test_aravis.py; never run it outside a namespace of its own, since
it enables GigE Vision discovery.
"""

import json
import subprocess
import sys
import time

from fzascan.drivers.aravis import AravisDriver, list_devices
from fzascan.drivers.base import DriverError


def simulator(wait: bool = True) -> subprocess.Popen:
    """The GigE Vision simulator on loopback; with ``wait``, once discovery finds it."""
    proc = subprocess.Popen(
        ["arv-fake-gv-camera-0.8", "-i", "lo"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 20
    while wait and not list_devices(allow_gige=True):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError("the GigE Vision simulator did not appear")
        time.sleep(0.05)
    return proc


def main() -> int:
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    sim = simulator()
    out: dict = {}
    try:
        devices = [d["id"] for d in list_devices(allow_gige=True)]
        out["devices"] = devices
        driver = AravisDriver(devices[0], allow_gige=True)
        driver.open()
        driver.set_control("exposure_us", 2000.0)
        driver.start()
        out["before"] = sum(1 for _ in range(3) if driver.read(3.0))
        sim.kill()
        sim.wait()
        errors = []
        t_gone = time.monotonic()
        while time.monotonic() - t_gone < 8 and not driver.gone:
            try:
                driver.read(0.5)
            except DriverError as exc:
                errors.append(type(exc).__name__)
        out["errors"] = sorted(set(errors))
        out["gone"] = driver.gone
        sim = simulator(wait=False)  # the driver's own reconnects find it when it is up
        t_back = time.monotonic()
        frame = None
        while frame is None and time.monotonic() - t_back < 30:
            try:
                frame = driver.read(0.5)
            except DriverError:
                pass
        out["reconnected"] = frame is not None
        out["backoff_max_s"] = driver.backoff.max_s
        out["exposure_after"] = driver.get_control("exposure_us")
        out["stats"] = driver.stats.to_dict()
        driver.close()
    finally:
        sim.kill()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
