"""What the mock's streams cost: CPU of a flying fleet under different stream tables or link budgets,
side by side in one process.

Each round starts the same fleet (in this process, sending to a closed UDP port on loopback), arms
and lifts every vehicle, and measures this process's CPU time and the frames sent over the window;
the variants alternate round by round. By default the variants are the stream set the mock had
before issue 15 against PX4's normal-mode set (both at the default link budget); with `--budgets`
they are PX4's normal-mode set under each per-link budget given (frames per wall second, see
`streams.allocate_wall_hz`). Reported: medians over rounds of the CPU share of one core and of
frames/s, and the mission-time rate of BATTERY_STATUS and GLOBAL_POSITION_INT per vehicle.

Run:  .venv/bin/python benchmarks/bench_mock_streams.py [--count 5] [--speedup 50] [--seconds 4] [--rounds 3]
      .venv/bin/python benchmarks/bench_mock_streams.py --count 50 --speedup 100 --budgets 100 200 300
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.px4.streams import LINK_WALL_BUDGET_HZ, StreamMode, default_rates_hz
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
WATCHED = {"battery": M.MAVLINK_MSG_ID_BATTERY_STATUS, "position": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}


@dataclass(frozen=True)
class Variant:
    name: str
    rates_hz: dict[int, float]
    budget_hz: float


@dataclass(frozen=True)
class Round:
    cpu_share: float
    frames_s: float
    mission_hz: dict[str, float]  # per vehicle, of the WATCHED streams


async def one_round(variant: Variant, count: int, speedup: float, seconds: float) -> Round:
    """CPU share of one core, frames/s and mission-time rates of a flying fleet with this variant."""
    async with MockFleet(generate("baseline", count, 7), ("127.0.0.1", 9), speedup=speedup) as fleet:
        for v in fleet.vehicles:
            v.streams.budget_hz = variant.budget_hz
            v.streams.set_rates(variant.rates_hz)
            v.run_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1])
            v.run_command(M.MAV_CMD_NAV_TAKEOFF)

        def sent(msg_id: int | None = None) -> int:
            return sum(
                sum(v.counters.telemetry_sent.values())
                if msg_id is None
                else v.counters.telemetry_sent.get(msg_id, 0)
                for v in fleet.vehicles
            )

        sent0 = sent()
        watched0 = {k: sent(m) for k, m in WATCHED.items()}
        mission0 = fleet.vehicles[0].sim_time_s
        cpu0, wall0 = time.process_time(), time.monotonic()
        await asyncio.sleep(seconds)
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        mission_s = fleet.vehicles[0].sim_time_s - mission0
        frames = sent() - sent0
        mission_hz = {k: (sent(m) - watched0[k]) / count / mission_s for k, m in WATCHED.items()}
    return Round(cpu / wall, frames / wall, mission_hz)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=5)
    parser.add_argument("--speedup", type=float, default=50.0)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--budgets", type=float, nargs="*", help="per-link budgets to compare (frames/s)")
    args = parser.parse_args()
    px4 = default_rates_hz(StreamMode.NORMAL)
    if args.budgets:
        variants = [Variant(f"budget {b:g}", px4, b) for b in args.budgets]
    else:
        variants = [
            Variant("before", BEFORE_HZ, LINK_WALL_BUDGET_HZ),
            Variant("px4 normal", px4, LINK_WALL_BUDGET_HZ),
        ]
    results: dict[str, list[Round]] = {v.name: [] for v in variants}
    for _ in range(args.rounds):
        for variant in variants:
            results[variant.name].append(
                asyncio.run(one_round(variant, args.count, args.speedup, args.seconds))
            )
    print(
        f"{args.count} vehicles flying, speedup {args.speedup:g}, {args.seconds:g} s × {args.rounds} rounds"
    )
    for name, rounds in results.items():
        cpu = statistics.median(r.cpu_share for r in rounds)
        frames = statistics.median(r.frames_s for r in rounds)
        rates = ", ".join(f"{k} {statistics.median(r.mission_hz[k] for r in rounds):.2f}" for k in WATCHED)
        print(
            f"{name:<12} CPU {cpu:6.1%} of one core   {frames:6.0f} frames/s"
            f"   mission-time Hz per vehicle: {rates}"
        )


if __name__ == "__main__":
    main()
