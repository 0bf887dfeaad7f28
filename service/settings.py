"""Service settings: ``FZASCAN_*`` environment variables, an optional env file, defaults.

Invalid settings are refused at start with a message naming the setting. Unsafe
combinations are refused too: bound to anything but loopback, the service needs a token (or
client certificates), and ``FZASCAN_REQUIRE_TLS`` refuses to start without a certificate.
"""

from __future__ import annotations

import ipaddress
import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BeforeValidator, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from fzascan.drivers.factory import DriverSpec
from fzascan.pipeline.admm import ADMMParams
from fzascan.pipeline.decode import DEFAULT_ORDER, check_decoders
from fzascan.pipeline.flicker import FlickerOptions
from fzascan.pipeline.live import LiveOptions
from fzascan.pipeline.metrics import metric_names
from fzascan.pipeline.scan import ScanOptions

from .exposure import (
    DEFAULT_EXPOSURE_MAX_US,
    EXPOSURE_MAX_US_MAX,
    EXPOSURE_MAX_US_MIN,
    ExposureConfig,
    ExposureMode,
    check_exposure_mode,
    parse_mains_hz,
)

# the exposure loop's settings, each type with its bounds once: the environment and a live
# change (``PUT /config``) validate the mode and the cap alike
ExposureModeSetting = Annotated[ExposureMode, BeforeValidator(check_exposure_mode)]
ExposureMaxUs = Annotated[float, Field(ge=EXPOSURE_MAX_US_MIN, le=EXPOSURE_MAX_US_MAX, allow_inf_nan=False)]
MainsHzSetting = Annotated[Literal[50, 60, "auto"], BeforeValidator(parse_mains_hz)]


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Everything ``fzascan serve`` can be told; each field is ``FZASCAN_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="FZASCAN_", env_file=None, extra="forbid")

    driver: Literal["replay", "sim", "aravis", "v4l2"] = Field(
        "replay", description="the frame source: a recording, the simulator, a GenICam camera, a V4L2 device"
    )
    source: Path | None = Field(None, description="recording directory (replay) or scene JSON (sim)")
    device: str | None = Field(None, description="camera id (aravis) or device node (v4l2)")
    # -- the real camera (drivers/aravis.py, drivers/v4l2.py; deploy/README.md) -------------
    camera_serial: str | None = Field(None, description="aravis: open the camera with this serial number")
    pixel_format: str | None = Field(
        None, description="aravis: Mono8, Mono12p, Mono16, ...; v4l2: Y16, Y12, ... (default: the driver's)"
    )
    # comma-separated in the environment: FZASCAN_ROI=x,y,width,height (sensor pixels)
    roi: Annotated[tuple[int, int, int, int] | None, NoDecode] = Field(
        None, description="aravis: region of interest x,y,width,height"
    )
    sensor_binning: int | None = Field(None, ge=1, le=8, description="aravis: the camera's own binning")
    frame_rate: float | None = Field(None, gt=0, le=1000, description="aravis: AcquisitionFrameRate")
    exposure_us: float | None = Field(None, gt=0, description="aravis: ExposureTime at start")
    gain_db: float | None = Field(None, ge=0, description="aravis: Gain at start")
    # -- exposure control (service/exposure.py); a replay or the simulator is always manual --
    exposure: ExposureModeSetting = Field(
        "auto",
        description="auto: the service meters each raw frame and sets exposure, gain and "
        "accumulation; manual: exposure is never touched; camera: the camera's own "
        "ExposureAuto/GainAuto, the service only reports",
    )
    exposure_max_us: ExposureMaxUs = Field(
        DEFAULT_EXPOSURE_MAX_US,
        description="longest exposure the loop sets (motion blur); beyond it gain, then accumulation",
    )
    mains_hz: MainsHzSetting = Field(
        "auto",
        description="mains frequency of the room's lamps (they flicker at twice it): exposures "
        "in whole flicker periods where the cap allows; auto: as detected in the frames",
    )
    throughput_limit_bps: int | None = Field(
        None, gt=0, description="aravis: DeviceLinkThroughputLimit, bytes per second"
    )
    link_policy: Literal["refuse", "warn", "off"] = Field(
        "refuse",
        description="aravis: a USB link slower than SuperSpeed is refused, warned about, or not checked",
    )
    stream_buffers: int = Field(8, ge=8, le=256, description="aravis: stream buffers (at least 8)")
    camera: str | None = Field(None, description="preset or camera JSON; replay defaults to the manifest's")
    replay_fps: float | None = Field(None, ge=0, description="replay rate; unset: the recording's timestamps")
    replay_loop: bool = Field(True, description="replay: start the recording again at its end")
    # every replayed frame is scanned: the replay waits for the worker instead of the worker
    # keeping only the newest frame (offline analysis of a recording; live cameras never wait)
    replay_lossless: bool = Field(
        False, description="replay: every frame is scanned, the replay waiting for the worker"
    )

    z_min_mm: float = Field(100.0, gt=0, description="nearest object distance the focus search considers")
    z_max_mm: float = Field(400.0, gt=0, description="farthest object distance the focus search considers")
    focus: Literal["fast", "sweep"] = Field(
        "fast",
        description="fast: coarse planes then a bounded refinement; sweep: every plane (the reference)",
    )
    metric: str = Field(
        "wtn",
        description="focus metric: wtn (0.3752 TOG + 0.6134 NoG; the paper's weighted metric) or any of pipeline.metrics",
    )
    admm_iterations: int = Field(20, ge=0, le=1000, description="TV-ADMM iterations of a full scan")
    admm_tau: float = Field(0.3, ge=0, description="TV weight on the normalised frame")
    # comma-separated in the environment (FZASCAN_DECODERS=zbar,wechat), not JSON
    decoders: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: list(DEFAULT_ORDER),
        description="decoders in the order tried, comma-separated: zbar, wechat, opencv, zxing",
    )
    binning: int | Literal["auto"] = Field(
        "auto",
        description="frame pixels averaged per scanned pixel along a side; auto: to the mask's finest zone",
    )

    host: str = Field(
        "127.0.0.1",
        description="address to bind; beyond loopback a token (or client certificates) is required",
    )
    port: int = Field(8000, ge=0, le=65535, description="TCP port of the API, websocket and kiosk page")
    token: SecretStr | None = Field(
        None,
        description="bearer token of the API (all but /health and the kiosk page); required beyond loopback unless "
        "client certificates (tls_client_ca) stand in for it",
    )
    web: bool = Field(True, description="serve the kiosk page at / (false: API only, the headless daemon)")
    # -- TLS on the service's own port (service/tls.py); plain HTTP and WS without it --------
    tls_cert: Path | None = Field(
        None,
        description="PEM certificate (its chain may follow) the service serves HTTPS and WSS with; "
        "read again on SIGHUP, so a renewed one needs no restart",
    )
    tls_key: Path | None = Field(
        None, description="the unencrypted PEM private key of tls_cert; read again with it on SIGHUP"
    )
    tls_client_ca: Path | None = Field(
        None,
        description="PEM CA bundle: every client must present a certificate it signed, which then "
        "stands in for the bearer token (no FZASCAN_TOKEN needed beyond loopback; read at start)",
    )
    require_tls: bool = Field(
        False,
        description="refuse to start without tls_cert and tls_key (unset: plain HTTP beyond "
        "loopback is warned about at start and listed as a /health problem)",
    )

    journal_path: Path = Field(
        Path("fzascan-journal.sqlite3"),
        description="SQLite journal of every result (WAL; clients resume from it)",
    )
    repeat_window_s: float = Field(10.0, ge=0, description="a payload seen again within this is a repeat")
    # comma-separated in the environment: FZASCAN_ZONE_MM=150,260 (off when unset)
    zone_mm: Annotated[tuple[float, float] | None, NoDecode] = Field(
        None,
        description="min,max object distance (mm) of codes the kiosk acts on: others are reported "
        "with in_zone false and never marked new (a poster behind the customer)",
    )
    log_payloads: bool = Field(False, description="log QR payloads in clear (default: a hash)")
    client_queue: int = Field(256, ge=1, le=100_000, description="results buffered per streaming client")
    max_upload_bytes: int = Field(
        64 * 1024 * 1024, ge=1024, description="largest POST /scan body (413 beyond)"
    )
    read_timeout_s: float = Field(2.0, gt=0, description="how long one driver read may wait for a frame")
    accumulate_frames: int = Field(
        4, ge=1, le=64, description="average up to this many frames of a still scene (1: off)"
    )
    motion_threshold: float = Field(
        1.5, gt=1.0, description="motion statistic above which the accumulation restarts (still: ~1)"
    )
    # -- live scanning (service/worker.py, pipeline/live.py) --------------------------------
    scan_workers: int = Field(2, ge=1, le=16, description="frames scanned at once (one per core)")
    live_tracked_iterations: int = Field(
        2,
        ge=1,
        le=100,
        description="ADMM iterations of a frame that re-reads a tracked code (continuing the previous frame's solve)",
    )
    live_early_iterations: int = Field(
        4,
        ge=0,
        le=100,
        description="ADMM iterations after which a new code's frame is first decoded (0: only after all of them)",
    )
    live_blank_snr_db: float = Field(
        -12.0, ge=-60.0, le=10.0, description="fringe SNR below which a frame is blank (not focused)"
    )
    live_backprop_first: bool = Field(
        True, description="try the fastest decoder on the back propagation before ADMM"
    )

    # -- limits (README "Service limits") --------------------------------------------------
    max_upload_pixels: int | None = Field(
        None, ge=64, le=8192 * 8192, description="pixels an upload may declare; unset: the camera's frame"
    )
    upload_workers: int = Field(2, ge=1, le=64, description="upload scans at a time, each in its own process")
    upload_queue: int = Field(2, ge=0, le=1000, description="uploads waiting for a worker; more get 503")
    upload_timeout_s: float = Field(20.0, gt=0, le=3600, description="time budget of one upload scan")
    upload_prestart: bool = Field(
        True, description="start and warm the upload processes with the service (/health: starting till then)"
    )
    max_connections: int = Field(
        128, ge=4, le=100_000, description="open connections uvicorn serves; more get 503"
    )
    max_stream_clients: int = Field(
        64, ge=1, le=100_000, description="websocket + SSE subscribers; more are refused"
    )
    stream_send_timeout_s: float = Field(
        5.0, gt=0, le=600, description="a streaming client that takes nothing for this long is dropped"
    )
    stream_close_timeout_s: float = Field(
        2.0, gt=0, le=600, description="a dropped client's close handshake; then the connection is aborted"
    )
    sse_heartbeat_s: float = Field(15.0, gt=0, le=3600, description="SSE comment sent after this long idle")
    journal_threads: int = Field(4, ge=1, le=64, description="threads reading the journal for clients")
    health_stale_s: float = Field(
        30.0, gt=0, le=86_400, description="frames without a result for this long: /health degraded"
    )
    health_window_s: float = Field(60.0, gt=0, le=86_400, description="window of the scan-error check")
    health_error_burst: int = Field(
        5, ge=1, le=1_000_000, description="scan errors within health_window_s that make /health degraded"
    )
    shutdown_timeout_s: float = Field(
        3.0, gt=0, le=600, description="how long shutdown waits for the worker's threads"
    )
    retention_days: float | None = Field(
        30.0, gt=0, description="results older than this many days are deleted from the journal"
    )
    retention_max_mb: float | None = Field(
        1024.0, ge=1, description="the journal's data is trimmed, oldest first, to this many MiB"
    )
    retention_interval_s: float = Field(
        600.0, ge=0.05, le=86_400, description="time between retention passes"
    )
    # comma-separated in the environment; empty: the bind address and the loopback names
    # ("*" when bound to every interface, where the token is required)
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Host header values accepted beside the bound address, comma-separated",
    )
    # origins (scheme://host:port) allowed beside the service's own page; empty: none
    allowed_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="browser origins (scheme://host:port) allowed beside the service's own page, comma-separated",
    )

    # -- fleet: every journaled result to NATS JetStream (service/fleet.py); off without a URL --
    nats_url: str | None = Field(
        None, description="NATS server URL(s), comma-separated; unset: no publishing"
    )
    nats_stream: str = Field(
        "FZASCAN", description="JetStream stream; created (subjects fzascan.>) if missing"
    )
    nats_retention: Literal["limits", "interest", "workqueue"] = Field(
        "limits", description="retention policy of a stream the service creates"
    )
    nats_max_age_s: float | None = Field(None, gt=0, description="age limit of a stream the service creates")
    nats_duplicate_window_s: float = Field(
        120.0, ge=0.1, description="de-duplication window of a created stream"
    )
    site: str | None = Field(None, description="subject token for the site; default: the host name")
    camera_name: str | None = Field(None, description="subject token for the camera; default: from its id")
    nats_user: str | None = Field(None, description="broker user (with nats_password)")
    nats_password: SecretStr | None = Field(None, description="broker password")
    nats_token: SecretStr | None = Field(None, description="broker token")
    nats_nkey_seed: Path | None = Field(None, description="NKey seed file")
    nats_creds: Path | None = Field(None, description="user credentials (.creds) file")
    nats_tls_ca: Path | None = Field(None, description="CA bundle for a TLS broker")
    nats_tls_cert: Path | None = Field(None, description="client certificate (mutual TLS)")
    nats_tls_key: Path | None = Field(None, description="client key (mutual TLS)")
    nats_reconnect_wait_s: float = Field(2.0, gt=0, le=60, description="pause between reconnection attempts")
    nats_ack_timeout_s: float = Field(
        5.0, gt=0, le=120, description="how long a publish waits for JetStream's ack"
    )

    @model_validator(mode="after")
    def _nats_consistent(self) -> Settings:
        if self.nats_url is None:
            return self
        if any(c in self.nats_stream for c in " .*>/\\\t") or not self.nats_stream:
            raise ValueError(f"nats_stream {self.nats_stream!r} is not a valid stream name")
        if (self.nats_user is None) != (self.nats_password is None):
            raise ValueError("nats_user and nats_password go together")
        if (self.nats_tls_cert is None) != (self.nats_tls_key is None):
            raise ValueError("nats_tls_cert and nats_tls_key go together")
        for name in ("nats_nkey_seed", "nats_creds", "nats_tls_ca", "nats_tls_cert", "nats_tls_key"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{name}: {path} is not a file")
        return self

    @field_validator("metric")
    @classmethod
    def _metric(cls, v: str) -> str:
        if v not in metric_names():
            raise ValueError(f"unknown focus metric {v!r}; known: {', '.join(metric_names())}")
        return v

    @field_validator("zone_mm", mode="before")
    @classmethod
    def _zone_from_text(cls, v: object) -> object:
        if isinstance(v, str):
            parts = [p.strip() for p in v.split(",") if p.strip()]
            if len(parts) != 2:
                raise ValueError("zone_mm is min,max in mm")
            return (float(parts[0]), float(parts[1]))
        return v

    @field_validator("zone_mm")
    @classmethod
    def _zone(cls, v: tuple[float, float] | None) -> tuple[float, float] | None:
        if v is not None and not (math.isfinite(v[0]) and math.isfinite(v[1]) and 0 <= v[0] < v[1]):
            raise ValueError("zone_mm needs 0 <= min < max")
        return v

    @field_validator("roi", mode="before")
    @classmethod
    def _roi_from_text(cls, v: object) -> object:
        if isinstance(v, str):
            parts = [p.strip() for p in v.split(",") if p.strip()]
            if len(parts) != 4:
                raise ValueError("roi is x,y,width,height")
            return tuple(int(p) for p in parts)
        return v

    @field_validator("roi")
    @classmethod
    def _roi(cls, v: tuple[int, int, int, int] | None) -> tuple[int, int, int, int] | None:
        if v is not None and (min(v[:2]) < 0 or min(v[2:]) < 1):
            raise ValueError("roi needs x, y >= 0 and width, height >= 1")
        return v

    @field_validator("decoders", mode="before")
    @classmethod
    def _decoders_from_text(cls, v: object) -> object:
        return [s.strip() for s in v.split(",") if s.strip()] if isinstance(v, str) else v

    @field_validator("allowed_hosts", "allowed_origins", mode="before")
    @classmethod
    def _list_from_text(cls, v: object) -> object:
        return [s.strip() for s in v.split(",") if s.strip()] if isinstance(v, str) else v

    @field_validator("decoders")
    @classmethod
    def _decoders(cls, v: list[str]) -> list[str]:
        return list(check_decoders(v))

    @field_validator("binning", mode="before")
    @classmethod
    def _binning(cls, v: object) -> object:
        if isinstance(v, str) and v != "auto":
            v = int(v)
        if isinstance(v, int) and v < 1:
            raise ValueError("binning must be 'auto' or an integer >= 1")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> Settings:
        if not (math.isfinite(self.z_min_mm) and self.z_min_mm < self.z_max_mm):
            raise ValueError("z_min_mm must be smaller than z_max_mm")
        if (
            not is_loopback(self.host)
            and self.tls_client_ca is None  # a verified client certificate stands in for it
            and (self.token is None or len(self.token.get_secret_value()) < 16)
        ):
            raise ValueError(
                f"host {self.host!r} is not loopback: set FZASCAN_TOKEN (16 characters or more) "
                "or require client certificates (FZASCAN_TLS_CLIENT_CA)"
            )
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("FZASCAN_TLS_CERT and FZASCAN_TLS_KEY go together")
        if self.tls_client_ca is not None and self.tls_cert is None:
            raise ValueError("FZASCAN_TLS_CLIENT_CA needs FZASCAN_TLS_CERT and FZASCAN_TLS_KEY")
        if self.require_tls and self.tls_cert is None:
            raise ValueError("FZASCAN_REQUIRE_TLS is set: give FZASCAN_TLS_CERT and FZASCAN_TLS_KEY")
        if self.driver in ("replay", "sim") and self.source is None:
            raise ValueError(f"driver {self.driver!r} needs FZASCAN_SOURCE")
        if self.device and self.camera_serial:
            raise ValueError("give FZASCAN_DEVICE or FZASCAN_CAMERA_SERIAL, not both")
        return self

    def driver_spec(self) -> DriverSpec:
        """What :func:`drivers.factory.make_driver` builds for these settings."""
        return DriverSpec(
            kind=self.driver,
            source=self.source,
            device=self.device,
            fps=self.replay_fps,
            loop=self.replay_loop,
            serial=self.camera_serial,
            pixel_format=self.pixel_format,
            roi=self.roi,
            sensor_binning=self.sensor_binning,
            frame_rate=self.frame_rate,
            exposure_us=self.exposure_us,
            gain_db=self.gain_db,
            throughput_limit_bps=self.throughput_limit_bps,
            link_policy=self.link_policy,
            buffers=self.stream_buffers,
            # the service's loop drives exposure and gain, or the camera's own does
            auto_exposure="off"
            if self.exposure == "auto"
            else "continuous"
            if self.exposure == "camera"
            else None,
        )

    def exposure_config(self) -> ExposureConfig:
        """The exposure loop's configuration (:class:`service.exposure.ExposureConfig`)."""
        return ExposureConfig(
            mode=self.exposure,
            max_exposure_us=self.exposure_max_us,
            mains_hz=None if self.mains_hz == "auto" else self.mains_hz,
        )

    def live_options(self) -> LiveOptions:
        return LiveOptions(
            blank_snr_db=self.live_blank_snr_db,
            tracked_iterations=self.live_tracked_iterations,
            backprop_first=self.live_backprop_first,
            early_iterations=self.live_early_iterations,
        )

    def scan_options(self) -> ScanOptions:
        return ScanOptions(
            z_range_mm=(self.z_min_mm, self.z_max_mm),
            focus=self.focus,
            metric=self.metric,
            admm=ADMMParams(tau=self.admm_tau, iterations=self.admm_iterations),
            decoders=tuple(self.decoders),
            binning=self.binning,
            keep_images=True,
            # the lamps' mains: with the camera's line time it fixes the bands' period
            flicker=FlickerOptions(mains_hz=None if self.mains_hz == "auto" else float(self.mains_hz)),
        )


#: Settings that ``PUT /config`` may change while the service runs.
LIVE_SETTINGS = (
    "z_min_mm",
    "z_max_mm",
    "focus",
    "metric",
    "admm_iterations",
    "admm_tau",
    "decoders",
    "binning",
    "repeat_window_s",
    "accumulate_frames",
    "motion_threshold",
    "exposure",
    "exposure_max_us",
)


def format_errors(exc: Exception) -> str:
    """One line naming each invalid setting (pydantic's ValidationError or a ValueError)."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        parts = []
        for e in errors():
            loc = ".".join(str(x) for x in e.get("loc", ())) or "settings"
            parts.append(f"{loc}: {e.get('msg')}")
        return "; ".join(parts)
    return str(exc)
