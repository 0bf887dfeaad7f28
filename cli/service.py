"""The commands of the live service: ``serve``, ``devices`` (the cameras each driver sees),
``doctor`` (the camera install) and ``tail`` (results from NATS JetStream)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from fzascan.drivers import aravis, v4l2
from fzascan.drivers.base import DriverError
from fzascan.drivers.factory import CameraError
from fzascan.drivers.recording import RecordingError
from fzascan.drivers.sim import SceneError
from fzascan.service import doctor, logs
from fzascan.service.results import JournalError
from fzascan.service.settings import Settings, format_errors

from .common import CliError, non_negative_int


def add_parsers(sub: Any) -> None:
    sv = sub.add_parser("serve", help="run the live scanning service")
    sv.add_argument("--driver", choices=("replay", "sim", "aravis", "v4l2"))
    sv.add_argument("--source", help="recording directory (replay) or scene JSON (sim)")
    sv.add_argument("--device", help="camera id (aravis) or device node (v4l2)")
    sv.add_argument("--camera", help="preset or camera JSON (replay: the manifest's by default)")
    sv.add_argument("--host")
    sv.add_argument("--port", type=int)
    sv.add_argument("--no-web", action="store_true", help="API only, no kiosk page (headless daemon)")
    sv.add_argument("--log-format", choices=("text", "json"), help="default: json with --no-web, else text")
    sv.add_argument("--env-file", type=Path, help="settings file of FZASCAN_* lines")
    sv.set_defaults(run=cmd_serve)

    sd = sub.add_parser("devices", help="list the cameras each driver can see")
    sd.add_argument(
        "--gige",
        action="store_true",
        help="also discover GigE Vision cameras (broadcasts on every interface)",
    )
    sd.add_argument("--fake", action="store_true", help="include Aravis's fake camera")
    sd.set_defaults(run=cmd_devices)

    sdr = sub.add_parser("doctor", help="check the camera install (udev, usbfs, link, formats, ...)")
    sdr.add_argument("--json", action="store_true", help="one JSON list of the checks")
    sdr.add_argument(
        "--env-file", type=Path, help="the service's settings file (FZASCAN_* lines): its TLS is checked too"
    )
    sdr.set_defaults(run=cmd_doctor)

    st = sub.add_parser("tail", help="follow results from NATS JetStream as JSON lines")
    st.add_argument("--nats", required=True, metavar="URL", help="server URL(s), comma-separated")
    st.add_argument("--stream", default="FZASCAN")
    st.add_argument("--subject", default="fzascan.*.*.results", help="subject, wildcards allowed")
    st.add_argument("--after", type=non_negative_int, default=0, help="skip results with this id or less")
    st.add_argument("--new", action="store_true", help="only results published from now on")
    st.add_argument("--count", type=non_negative_int, help="stop after this many results")
    st.add_argument("--creds", help="credentials file (user/password/token: FZASCAN_NATS_* variables)")
    st.add_argument("--nkey-seed", help="NKey seed file")
    st.add_argument("--tls-ca", help="CA bundle of a TLS broker")
    st.set_defaults(run=cmd_tail)


def cmd_devices(args: argparse.Namespace) -> int:
    try:
        for dev in aravis.list_devices(allow_gige=args.gige, fake=args.fake):
            print(json.dumps({"driver": "aravis", **dev}))
    except DriverError as exc:
        print(f"fzascan: aravis: {exc}", file=sys.stderr)
    for node in v4l2.list_devices():
        print(json.dumps({"driver": "v4l2", **v4l2.describe_device(node)}))
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    host = doctor.Host()
    if args.env_file is not None:
        from dotenv import dotenv_values  # pydantic-settings reads env files with it

        if not args.env_file.is_file():
            raise CliError(f"{args.env_file}: no such settings file")
        # as the service reads them: the environment before the file
        values = {k: v for k, v in dotenv_values(args.env_file).items() if v is not None}
        host = doctor.Host(environ=lambda: {**values, **os.environ})
    results = doctor.run(host)
    print(json.dumps(doctor.to_json(results)) if args.json else doctor.render(results))
    return doctor.exit_status(results)


def _serve_settings(args: argparse.Namespace) -> Settings:
    overrides: dict[str, Any] = {
        k: v
        for k, v in {
            "driver": args.driver,
            "source": args.source,
            "device": args.device,
            "camera": args.camera,
            "host": args.host,
            "port": args.port,
        }.items()
        if v is not None
    }
    if args.no_web:
        overrides["web"] = False
    if args.env_file is not None and not args.env_file.is_file():
        raise CliError(f"{args.env_file}: no such settings file")
    try:
        return Settings(_env_file=args.env_file, **overrides)  # type: ignore[call-arg]
    except (ValidationError, ValueError) as exc:
        raise CliError(f"invalid settings: {format_errors(exc)}") from None


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn  # the web stack, only for serve

    from fzascan.service.app import create_app, server_options
    from fzascan.service.tls import ServerTls, TlsError

    settings = _serve_settings(args)
    logs.configure(args.log_format or ("json" if not settings.web else "text"))
    try:
        # HTTPS and WSS where a certificate is set: checked here, before anything opens
        tls = ServerTls.from_settings(settings)
    except TlsError as exc:
        raise CliError(f"invalid settings: {exc}") from None
    try:
        app = create_app(settings, tls=tls)
        if settings.web:
            scheme = "https" if tls is not None else "http"
            print(f"fzascan: kiosk page at {scheme}://{settings.host}:{settings.port}/", flush=True)
        uvicorn.run(
            app,
            host=settings.host,
            port=settings.port,
            log_config=None,
            **server_options(settings),  # connection limit, websocket implementation, shutdown bound
            **(tls.uvicorn_options() if tls is not None else {}),  # the context SIGHUP reloads
        )
    except (DriverError, RecordingError, JournalError, CameraError, SceneError) as exc:
        raise CliError(str(exc)) from None
    return 0


def cmd_tail(args: argparse.Namespace) -> int:
    import asyncio

    import nats.errors  # the fleet extra

    from fzascan.service.fleet import FleetConfig, follow

    config = FleetConfig(
        servers=tuple(s.strip() for s in args.nats.split(",") if s.strip()),
        stream=args.stream,
        subject=args.subject,
        user=os.environ.get("FZASCAN_NATS_USER"),
        password=os.environ.get("FZASCAN_NATS_PASSWORD"),
        token=os.environ.get("FZASCAN_NATS_TOKEN"),
        creds_file=args.creds,
        nkey_seed_file=args.nkey_seed,
        tls_ca_file=args.tls_ca,
    )
    shown = 0

    def show(record: dict[str, Any]) -> bool:
        nonlocal shown
        print(json.dumps(record), flush=True)
        shown += 1
        return args.count is None or shown < args.count

    if args.count == 0:
        return 0
    try:
        asyncio.run(follow(config, args.subject, show, after_id=args.after, new_only=args.new))
    except (OSError, TimeoutError, nats.errors.Error) as exc:
        raise CliError(f"tail: {config.scrub(f'{type(exc).__name__}: {exc}')}") from None
    return 0
