"""What PX4's stream set costs the mock: CPU of a fleet with PX4's normal-mode streams against the
stream set the mock had before (issue 15), side by side in one process.

Each round starts the same fleet (in this process, sending to a closed UDP port on loopback), arms
and lifts every vehicle, and measures this process's CPU time and the frames sent over the window;
the two stream tables alternate round by round. Reported: medians over rounds of the CPU share of
one core and of frames/s, their ratio, and CPU per extra frame.

Run:  .venv/bin/python benchmarks/bench_mock_streams.py [--count 5] [--speedup 50] [--seconds 4] [--rounds 3]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time

from pymavlink.dialects.v20 import common as mavlink2

from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.px4.streams import StreamMode, default_rates_hz
from mock_vehicle.scenarios import generate

M = mavlink2

# The mock's streams before issue 15 (Hz): the baseline.
BEFORE_HZ = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 4.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 2.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
}


async def one_round(
    rates: dict[int, float], count: int, speedup: float, seconds: float
) -> tuple[float, float]:
    """(CPU share of one core, frames/s) of a flying fleet with these stream rates."""
    async with MockFleet(generate("baseline", count, 7), ("127.0.0.1", 9), speedup=speedup) as fleet:
        for v in fleet.vehicles:
            v.streams.rates_hz = dict(rates)
            v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1])
            v.run_command(M.MAV_CMD_NAV_TAKEOFF)
        sent0 = sum(sum(v.counters.telemetry_sent.values()) for v in fleet.vehicles)
        cpu0, wall0 = time.process_time(), time.monotonic()
        await asyncio.sleep(seconds)
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        sent = sum(sum(v.counters.telemetry_sent.values()) for v in fleet.vehicles) - sent0
    return cpu / wall, sent / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=5)
    parser.add_argument("--speedup", type=float, default=50.0)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    tables = {"before": BEFORE_HZ, "px4 normal": default_rates_hz(StreamMode.NORMAL)}
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in tables}
    for _ in range(args.rounds):
        for name, rates in tables.items():
            results[name].append(asyncio.run(one_round(rates, args.count, args.speedup, args.seconds)))
    med = {
        name: (statistics.median(c for c, _ in r), statistics.median(f for _, f in r))
        for name, r in results.items()
    }
    print(
        f"{args.count} vehicles flying, speedup {args.speedup:g}, {args.seconds:g} s × {args.rounds} rounds"
    )
    for name, (cpu, frames) in med.items():
        print(f"{name:<11} CPU {cpu:6.1%} of one core   {frames:6.0f} frames/s")
    (cpu_b, fr_b), (cpu_p, fr_p) = med["before"], med["px4 normal"]
    print(f"px4/before: CPU ×{cpu_p / cpu_b:.2f}, frames ×{fr_p / fr_b:.2f}")
    if fr_p > fr_b:
        print(f"CPU per extra frame: {(cpu_p - cpu_b) / (fr_p - fr_b) * 1e6:.0f} µs")


if __name__ == "__main__":
    main()
