"""``fzascan doctor``'s checks on a machine laid out in a temporary directory (sysfs, /etc,
/dev), with the imports, the clock and the camera's format list behind the Host seam."""

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from fzascan.service import doctor
from fzascan.service.doctor import Host

ROOT = Path(__file__).resolve().parents[2]


def machine(tmp_path: Path, **overrides) -> Host:
    """A machine where everything is right: a 37U camera at SuperSpeed, the rule installed and
    applied, usbfs raised, imports working, the clock synchronised."""
    root = tmp_path / "root"
    shutil.rmtree(root, ignore_errors=True)  # a fresh machine each call
    dev = root / "sys/bus/usb/devices/2-1"
    (dev / "power").mkdir(parents=True)
    values = {"idVendor": "199e", "idProduct": "9428", "serial": "49810524", "speed": "5000", "busnum": "2"}
    for name, value in {**values, "devnum": "5"}.items():
        (dev / name).write_text(value + "\n")
    (dev / "power/control").write_text("on\n")
    (dev / "2-1:1.0/video4linux/video0").mkdir(parents=True)
    usbcore = root / "sys/module/usbcore/parameters"
    usbcore.mkdir(parents=True)
    (usbcore / "usbfs_memory_mb").write_text("1000\n")
    (root / "etc/udev/rules.d").mkdir(parents=True)
    shutil.copy(ROOT / "deploy/99-fzascan-camera.rules", root / "etc/udev/rules.d")
    node = root / "dev/bus/usb/002/005"
    node.parent.mkdir(parents=True)
    node.touch(mode=0o660)
    node.chmod(0o660)
    video = root / "dev/video0"
    video.touch()
    video.chmod(0o660)
    (root / "etc/group").write_text("root:x:0:\nvideo:x:44:kiosk\nusers:x:100:\n")
    host = Host(
        root=root,
        access=lambda path, mode: True,
        groups=lambda: ["video"],
        group_name=lambda gid: "video",
        import_pygobject=lambda: "3.50.2",
        import_aravis=lambda: "0.8",
        aravis_formats=lambda serial: ["Mono8", "Mono16"],
        v4l2_formats=lambda node: ["GREY", "Y16 "],
        v4l2_controls=lambda node: ["Gain", "Exposure Time (us)", "Gain (dB/100)", "Trigger Mode"],
        clock_state=lambda: 0,
        wall_time=lambda: 1.8e9,
        numba_cache=lambda: tmp_path / "numba-cache",
        journal_path=lambda: tmp_path / "state/journal.sqlite3",
        user=lambda: "kiosk",
    )
    return dataclasses.replace(host, **overrides)


def by_name(results):
    return {r.name: r for r in results}


def test_a_machine_set_up_right_passes_every_check(tmp_path):
    results = doctor.run(machine(tmp_path))
    assert [r.status for r in results] == ["ok"] * len(doctor.CHECKS), doctor.render(results)
    assert doctor.exit_status(results) == 0
    text = doctor.render(results)
    assert "14 of 14 checks pass" in text and "fix:" not in text
    assert "/dev/video0: GREY, Y16" in by_name(results)["camera formats"].detail


def _break(tmp_path, what):
    host = machine(tmp_path)
    root = host.root
    dev = root / "sys/bus/usb/devices/2-1"
    if what == "rule missing":
        (root / "etc/udev/rules.d/99-fzascan-camera.rules").unlink()
    elif what == "autosuspend":
        (dev / "power/control").write_text("auto\n")
    elif what == "node mode":
        (root / "dev/bus/usb/002/005").chmod(0o600)
    elif what == "not in video":
        (root / "etc/group").write_text("video:x:44:\nusers:x:100:kiosk\n")
        host = dataclasses.replace(host, access=lambda p, m: False, groups=lambda: ["users"])
    elif what == "video group not yet in force":  # added to video in /etc/group, not logged in again
        host = dataclasses.replace(host, access=_all_but_video, groups=lambda: ["users"])
    elif what == "video node mode":
        (root / "dev/video0").chmod(0o600)
        host = dataclasses.replace(host, access=_all_but_video)
    elif what == "usbfs default":
        (root / "sys/module/usbcore/parameters/usbfs_memory_mb").write_text("16\n")
    elif what == "usb2 link":
        (dev / "speed").write_text("480\n")
    elif what == "8-bit only":
        host = dataclasses.replace(host, v4l2_formats=lambda node: ["GREY", "YUYV"])
    elif what == "no extension":
        host = dataclasses.replace(host, v4l2_controls=lambda node: ["Gain", "Exposure Time, Absolute"])
    elif what == "no pygobject":
        host = dataclasses.replace(host, import_pygobject=_raise(ModuleNotFoundError("No module named 'gi'")))
    elif what == "no aravis":
        host = dataclasses.replace(host, import_aravis=_raise(ValueError("Namespace Aravis not available")))
    elif what == "numba cache":
        (tmp_path / "a-file").write_text("")  # a directory below a file cannot exist
        host = dataclasses.replace(host, numba_cache=lambda: tmp_path / "a-file/numba")
    elif what == "journal":
        (tmp_path / "a-file").write_text("")
        host = dataclasses.replace(host, journal_path=lambda: tmp_path / "a-file/journal.sqlite3")
    elif what == "unsynchronised":
        host = dataclasses.replace(host, clock_state=lambda: doctor.TIME_ERROR)
    elif what == "clock never set":
        host = dataclasses.replace(host, wall_time=lambda: 86400.0)
    return host


def _all_but_video(path, mode):
    return not path.name.startswith("video")


def _raise(exc):
    def f():
        raise exc

    return f


#: what is broken -> the check that fails (or the checks: one fault can break two), and its fix
BREAKAGES = {
    "rule missing": ("udev rule installed", "sudo install -m 644 deploy/99-fzascan-camera.rules"),
    "autosuspend": ("udev rule applied", "udevadm trigger"),
    "node mode": ("udev rule applied", "udevadm trigger"),
    "not in video": (("device permissions", "video device access"), "usermod -aG video"),
    "video group not yet in force": ("video device access", "newgrp video"),
    "video node mode": ("video device access", "udevadm trigger"),
    "usbfs default": ("usbfs memory", "usbcore.usbfs_memory_mb=1000"),
    "usb2 link": ("link speed", "USB 3 port"),
    "8-bit only": ("camera formats", "16-bit"),
    "no extension": ("UVC extension controls", "tcam-uvc-extension-loader"),
    "no pygobject": ("PyGObject importable", "fzascan[aravis]"),
    "no aravis": ("Aravis importable", "gir1.2-aravis-0.8"),
    "numba cache": ("numba cache writeable", "NUMBA_CACHE_DIR"),
    "journal": ("journal directory writeable", "FZASCAN_JOURNAL_PATH"),
    "unsynchronised": ("clock", "timedatectl set-ntp true"),
    "clock never set": ("clock", "timedatectl set-ntp true"),
}


@pytest.mark.parametrize("what", list(BREAKAGES))
def test_each_fault_fails_its_own_check_with_a_fix(tmp_path, what):
    checks, fix = BREAKAGES[what]
    checks = (checks,) if isinstance(checks, str) else checks
    results = doctor.run(_break(tmp_path, what))
    failed = {r.name for r in results if not r.passed}
    assert failed == set(checks), doctor.render(results)
    for check in checks:
        assert fix in by_name(results)[check].fix
        assert f"fix: {by_name(results)[check].fix}" in doctor.render(results)
    assert doctor.exit_status(results) == 1


def test_details_name_what_was_measured(tmp_path):
    assert "480 Mbit/s" not in by_name(doctor.run(machine(tmp_path)))["link speed"].detail
    r = by_name(doctor.run(_break(tmp_path, "usb2 link")))["link speed"]
    assert "High Speed (USB 2)" in r.detail
    r = by_name(doctor.run(_break(tmp_path, "usbfs default")))["usbfs memory"]
    assert r.detail.startswith("16 MB") and str(doctor.USBFS_NEED_MB) in r.detail
    r = by_name(doctor.run(_break(tmp_path, "node mode")))["udev rule applied"]
    assert "-rw-------" in r.detail


def test_video_access_names_the_node_its_group_and_the_user(tmp_path):
    ok = by_name(doctor.run(machine(tmp_path)))["video device access"]
    assert ok.detail == "kiosk can open /dev/video0 (group video)"
    r = by_name(doctor.run(_break(tmp_path, "not in video")))["video device access"]
    assert r.detail == "/dev/video0: group video; kiosk is not in video"
    assert r.fix == "sudo usermod -aG video kiosk, then log out and in again"
    r = by_name(doctor.run(_break(tmp_path, "video group not yet in force")))["video device access"]
    assert "kiosk was added to video after logging in" in r.detail
    r = by_name(doctor.run(_break(tmp_path, "video node mode")))["video device access"]
    assert "-rw-------" in r.detail and 'MODE="0660"' in r.fix


def test_video_access_through_an_acl_passes_and_says_so(tmp_path):
    host = machine(tmp_path, groups=lambda: ["users"])  # logind's uaccess ACL, not the group
    assert "not through its group" in by_name(doctor.run(host))["video device access"].detail


def test_every_video_node_is_checked_and_none_is_a_skip(tmp_path):
    host = machine(tmp_path)
    (host.root / "dev/video1").touch(mode=0o600)
    (host.root / "dev/video1").chmod(0o600)
    host = dataclasses.replace(host, access=lambda p, m: p.name != "video1")
    r = by_name(doctor.run(host))["video device access"]
    assert r.status == "fail" and "/dev/video1" in r.detail and "/dev/video0" not in r.detail
    for node in (host.root / "dev").glob("video*"):
        node.unlink()
    r = by_name(doctor.run(host))["video device access"]
    assert r.status == "skip" and "/dev/video*" in r.detail


def test_usbfs_zero_means_unlimited(tmp_path):
    host = machine(tmp_path)
    (host.root / "sys/module/usbcore/parameters/usbfs_memory_mb").write_text("0\n")
    assert by_name(doctor.run(host))["usbfs memory"].status == "ok"


def test_without_a_camera_the_camera_checks_are_skipped_and_doctor_fails(tmp_path):
    host = machine(tmp_path)
    shutil.rmtree(host.root / "sys/bus/usb/devices/2-1")
    results = by_name(doctor.run(host))
    assert results["camera connected"].status == "fail"
    assert {
        results[n].status for n in ("udev rule applied", "device permissions", "link speed", "camera formats")
    } == {"skip"}
    assert doctor.exit_status(list(results.values())) == 1


def test_a_usb3_vision_camera_lists_its_formats_through_aravis(tmp_path):
    host = machine(
        tmp_path, aravis_formats=lambda serial: ["Mono8", "Mono12p"] if serial == "49810524" else []
    )
    shutil.rmtree(host.root / "sys/bus/usb/devices/2-1/2-1:1.0")  # no UVC interface: USB3 Vision mode
    results = by_name(doctor.run(host))
    assert results["camera formats"].status == "ok" and "Mono12p" in results["camera formats"].detail
    assert (
        results["UVC extension controls"].status == "ok"
        and "USB3 Vision" in results["UVC extension controls"].detail
    )


def test_the_cli_prints_every_check_and_exits_by_them(tmp_path, capsys, monkeypatch):
    from fzascan import cli

    monkeypatch.setattr(doctor, "Host", lambda: machine(tmp_path))
    assert cli.main(["doctor"]) == 0
    assert "14 of 14 checks pass" in capsys.readouterr().out
    monkeypatch.setattr(doctor, "Host", lambda: _break(tmp_path, "usb2 link"))
    assert cli.main(["doctor", "--json"]) == 1
    rows = json.loads(capsys.readouterr().out)
    assert {r["name"]: r["status"] for r in rows}["link speed"] == "fail"
