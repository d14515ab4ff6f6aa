"""50 mock vehicles in one process: achieved telemetry rates against the configured ones, and CPU.

The fleet runs as `uavsched mock` in a child process (so its CPU is its own);
this process is the ground station: it listens on one UDP port, counts the
frames of each vehicle by message id from their MAVLink 2 headers, and reads
the child's CPU time from /proc over the same window. Reported: for each
stream, the median over vehicles of achieved/configured rate, the worst
vehicle, and the child's CPU as a share of one core.

Run:  .venv/bin/python benchmarks/bench_mock_fleet.py [--count 50] [--speedup 10] [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from collections import defaultdict

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec import MavlinkCodec
from mock_vehicle.px4.streams import StreamMode, allocate_wall_hz, default_rates_hz

DEFAULT_RATES_HZ = default_rates_hz(StreamMode.NORMAL)  # what `uavsched mock` streams on a GCS link
NAMES = {getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"): name for name in (
    "HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "GPS_RAW_INT", "ATTITUDE", "ATTITUDE_QUATERNION",
    "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "MISSION_CURRENT", "VFR_HUD", "BATTERY_STATUS",
    "EXTENDED_SYS_STATE", "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "SCALED_PRESSURE", "ALTITUDE", "WIND_COV",
)}  # fmt: skip


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime + stime


def header(frame: bytes) -> tuple[int, int] | None:
    """(system id, message id) of a MAVLink 2 frame, or None."""
    if len(frame) < 12 or frame[0] != 0xFD:
        return None
    return frame[5], frame[7] | (frame[8] << 8) | (frame[9] << 16)


def take_off_all(sock: socket.socket, addresses: dict[int, tuple[str, int]], count: int) -> None:
    """Arm every vehicle and send it up to MIS_TAKEOFF_ALT, so the window measures flying vehicles."""
    codec = MavlinkCodec(255, 190)
    nan = float("nan")
    for sysid, addr in sorted(addresses.items()):
        for cmd, p1 in ((400, 1.0), (22, nan)):  # ARM_DISARM, NAV_TAKEOFF
            msg = codec.mav.command_long_encode(sysid, 1, cmd, 0, p1, nan, nan, nan, nan, nan, nan)
            sock.sendto(codec.encode(msg), addr)
    time.sleep(0.5)


def _start_mock(args: argparse.Namespace, port: int) -> subprocess.Popen[bytes]:
    command = [sys.executable, "-m", "scheduler.cli", "mock", "--count", str(args.count)]
    command += ["--gcs", f"udp://127.0.0.1:{port}", "--scenario", "multi_constraint"]
    command += ["--n", str(min(args.count, 100)), "--speedup", str(args.speedup)]
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _listen(
    sock: socket.socket, child: subprocess.Popen[bytes], args: argparse.Namespace
) -> tuple[dict[tuple[int, int], int], float, float]:
    """Frames heard per (system id, message id) in the window, the window's wall seconds and
    the mock process's CPU seconds in it."""
    sock.settimeout(0.2)
    deadline = time.monotonic() + args.warmup
    addresses: dict[int, tuple[str, int]] = {}
    while time.monotonic() < deadline:  # drain while the fleet starts; learn where each vehicle is
        try:
            frame, addr = sock.recvfrom(4096)
        except TimeoutError:
            continue
        h = header(frame)
        if h is not None:
            addresses[h[0]] = addr
    if not args.on_ground:
        take_off_all(sock, addresses, args.count)
    counts: dict[tuple[int, int], int] = defaultdict(int)
    cpu0, t0 = cpu_seconds(child.pid), time.monotonic()
    end = t0 + args.seconds
    while time.monotonic() < end:
        try:
            frame = sock.recv(4096)
        except TimeoutError:
            continue
        h = header(frame)
        if h is not None:
            counts[h] += 1
    return counts, time.monotonic() - t0, cpu_seconds(child.pid) - cpu0


def _report(counts: dict[tuple[int, int], int], wall: float, cpu: float, args: argparse.Namespace) -> None:
    sysids = sorted({s for s, _ in counts})
    state = "on the ground" if args.on_ground else "flying (armed, took off)"
    print(
        f"{args.count} vehicles {state}, speedup {args.speedup:g}, {wall:.1f} s window; heard: {len(sysids)}"
    )
    print(f"mock process CPU: {cpu / wall:.1%} of one core ({cpu:.2f} s CPU in {wall:.1f} s)")
    total = sum(counts.values())
    per_vehicle_s = total / wall / max(len(sysids), 1)
    print(f"frames heard: {total / wall:.0f}/s for the fleet, {per_vehicle_s:.1f}/s a vehicle")
    # What each link is configured to send at this speedup (mission-time rates, the link budget).
    wall_hz = allocate_wall_hz(DEFAULT_RATES_HZ, args.speedup)
    print("stream                 mission Hz  wall Hz  achieved (median)  worst vehicle  mission Hz heard")
    ratios_all: list[float] = []
    for msg_id, hz in sorted(wall_hz.items()):
        per_vehicle = [counts.get((s, msg_id), 0) / wall / hz for s in range(1, args.count + 1)]
        ratios_all.extend(per_vehicle)
        heard_mission_hz = statistics.median(per_vehicle) * hz / args.speedup
        print(
            f"{NAMES.get(msg_id, str(msg_id)):<22} {DEFAULT_RATES_HZ[msg_id]:>10.1f} {hz:>8.1f}"
            f"  {statistics.median(per_vehicle):>17.1%}  {min(per_vehicle):>13.1%}  {heard_mission_hz:>16.2f}"
        )
    print(
        f"all streams, all vehicles: median {statistics.median(ratios_all):.1%}, worst {min(ratios_all):.1%}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--count", type=int, default=50)
    parser.add_argument("--speedup", type=float, default=10.0)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument(
        "--on-ground", action="store_true", help="leave the vehicles landed (default: all fly)"
    )
    args = parser.parse_args()

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", 0))
    child = _start_mock(args, sock.getsockname()[1])
    try:
        counts, wall, cpu = _listen(sock, child, args)
    finally:
        child.send_signal(signal.SIGINT)
        try:
            child.wait(timeout=10)
        except subprocess.TimeoutExpired:
            child.kill()
    _report(counts, wall, cpu, args)


if __name__ == "__main__":
    main()
