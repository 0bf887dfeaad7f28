"""The live benchmark's replay client: a recording served live by ``fzascan serve --driver
replay`` in a subprocess (:mod:`fzascan.bench.harness`), every result its websocket sends
received in this process with its arrival time, ``/health`` and the CPU counters of the
server and of the machine sampled beside it (:class:`Capture`).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import websockets

from fzascan.bench import harness
from fzascan.bench.harness import get_health

CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def _stat_fields(pid: int | str) -> list[str]:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2 :].split()  # the name may hold spaces


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads), with those of its live
    descendants (scan processes, if the service uses any) and of the children it reaped."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                parents[int(entry.name)] = int(_stat_fields(entry.name)[1])
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        for child, ppid in parents.items():
            if ppid == parent and child not in tree:
                tree.add(child)
                frontier.append(child)
    total = 0
    for p in tree:
        with contextlib.suppress(OSError, IndexError, ValueError):
            f = _stat_fields(p)
            total += int(f[11]) + int(f[12]) + (int(f[13]) + int(f[14]) if p == pid else 0)
    return total * CLOCK_TICK_S


def machine_busy_s() -> float:
    """CPU seconds the whole machine spent busy (all cores, /proc/stat's first line)."""
    with open("/proc/stat") as f:
        parts = [int(v) for v in f.readline().split()[1:]]
    idle = parts[3] + (parts[4] if len(parts) > 4 else 0)
    return (sum(parts[:8]) - idle) * CLOCK_TICK_S


@dataclasses.dataclass
class Capture:
    """What one replay gave: the messages as received, health and CPU samples."""

    messages: list[tuple[float, dict[str, Any]]] = dataclasses.field(default_factory=list)
    connected_s: float = math.nan
    spawned_s: float = math.nan
    statuses: dict[str, float] = dataclasses.field(default_factory=dict)
    health: dict[str, Any] | None = None
    samples: list[tuple[float, float, float]] = dataclasses.field(
        default_factory=list
    )  # wall, server, machine
    end_reason: str = ""
    loadavg_start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    loadavg_end: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _poll(port: int, pid: int) -> tuple[dict[str, Any] | None, float, float, float]:
    """``/health``, then the wall time and the CPU counters (in a thread: the /proc scan must
    not delay the event loop's receive timestamps)."""
    health = get_health(port)
    return health, time.time(), process_cpu_s(pid), machine_busy_s()


async def _session(port: int, proc: subprocess.Popen[bytes], duration_s: float) -> Capture:
    cap = Capture(loadavg_start=os.getloadavg())
    ws = await harness.connect_websocket(
        f"ws://{harness.LOOPBACK}:{port}/ws/results?after=0", proc=proc, timeout_s=120.0
    )
    cap.connected_s = time.time()
    last_message = [time.monotonic()]

    async def receive() -> None:
        with contextlib.suppress(websockets.exceptions.ConnectionClosed):
            async for text in ws:
                received = time.time()
                cap.messages.append((received, json.loads(text)))
                last_message[0] = time.monotonic()

    receiver = asyncio.create_task(receive())
    hard_deadline = time.monotonic() + duration_s + 120.0
    try:
        while True:
            health, now, server_cpu, machine_cpu = await asyncio.to_thread(_poll, port, proc.pid)
            cap.samples.append((now, server_cpu, machine_cpu))
            if health is not None:
                cap.health = health
                cap.statuses.setdefault(str(health.get("status")), now)
                w = health.get("worker", {})
                last_id = health.get("last_result_id") or 0
                got = max((m.get("id") or 0 for _, m in cap.messages), default=0)
                settled = w.get("frames_captured", 0) <= (
                    w.get("frames_scanned", 0) + w.get("frames_dropped", 0) + w.get("scan_errors", 0)
                )
                idle = time.monotonic() - last_message[0]
                if w.get("state") == "ended" and got >= last_id and ((settled and idle > 1.0) or idle > 5.0):
                    cap.end_reason = "replay ended, every result received"
                    break
            if proc.poll() is not None:
                cap.end_reason = f"server exited ({proc.returncode})"
                break
            if receiver.done():
                cap.end_reason = "websocket closed by the server"
                break
            if time.monotonic() > hard_deadline:
                cap.end_reason = "timed out waiting for the replay to end"
                break
            await asyncio.sleep(0.2)
    finally:
        await ws.close()
        receiver.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await receiver
    cap.loadavg_end = os.getloadavg()
    return cap


def replay(recording: Path, duration_s: float, work: Path) -> tuple[Capture, dict[str, Any]]:
    """Serve ``recording`` live in a subprocess and receive every result by websocket."""
    defaults = {k: v for k, v in os.environ.items() if not k.startswith("FZASCAN_")}  # defaults only
    env = harness.serve_env(
        work / "journal.sqlite3", defaults, FZASCAN_REPLAY_LOOP="false", FZASCAN_REPLAY_LOSSLESS="false"
    )
    log_path = work / "serve.log"
    with open(log_path, "wb") as log:
        spawned = time.time()
        # absolute: the server runs in the package's folder, not in this process's
        server = harness.start(recording.resolve(), env, "--no-web", driver="replay", log=log)
        cmd, port, proc = server.cmd, server.port, server.proc
        try:
            cap = asyncio.run(_session(port, proc, duration_s))
            cap.spawned_s = spawned
        except BaseException:
            tail = log_path.read_text(errors="replace")[-2000:]
            print(f"bench.live: the server's log ends:\n{tail}", file=sys.stderr)
            raise
        finally:
            harness.stop(proc)
    settings = {
        "command": " ".join(["fzascan", *cmd[3:]]).replace(str(recording.resolve()), str(recording)),
        "env": {k: v for k, v in env.items() if k.startswith("FZASCAN_") and k != "FZASCAN_JOURNAL_PATH"},
    }
    return cap, settings
