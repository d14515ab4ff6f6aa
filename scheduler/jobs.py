"""One flight job per busy vehicle: serve a task, or charge at a station.

    runner = JobRunner(host)            # host: the daemon (scheduler/host.py)
    host.spawn(runner.run(tv, job, speed, resume), f"job-{tv.id}")

A serve job uploads the task's waypoint (hold = the service time), arms and starts
the mission, and ends on what it has *seen* (docs/daemon.md, "Completion is seen, not
told"): the vehicle seen at the task — a position report within `NEAR_M`, or the flight
between two reports passing within it — then seen there for the service time on its own
clock, then the mission moving on. A mission claimed complete unseen, a service cut short,
or no progress toward the task within the leg's budget is no completion: the task goes
back to the pool and the vehicle is counted as at fault. A charge job flies to a pad and
waits there until the pack is full enough. The micro follower (scheduler/micro_exec.py)
runs beside each job, started by the host when the job is.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

import mavlink_bridge as mb
from policies.estimates import leg_durations_s
from policies.interface import SpeedLevel
from policies.micro import MAX_HOVERS_PER_LEG, MICRO_HOVER_S
from scheduler.host import DaemonHost
from scheduler.micro_exec import fleet_wind
from scheduler.records import (
    CRUISE_ALT_M,
    MISSION_STATE_ACTIVE,
    MISSION_STATE_COMPLETE,
    MISSION_STATE_NO_MISSION,
    MISSION_STATE_NOT_STARTED,
    NEAR_M,
    TERMINAL,
    Job,
    JobAborted,
    TrackedVehicle,
)
from scheduler.store import StoredTask, TaskState
from scheduler.supervisor import is_transient, retry_backoff_s

log = logging.getLogger(__name__)

# A mission that ended before the vehicle was reported at the task: wait this long (wall s) for
# reports at least POSITION_SETTLE_WALL_S newer than the last one (it may still be braking).
END_POSITION_WAIT_S = 2.0
POSITION_SETTLE_WALL_S = 0.3
# A service seen for its time less this (mission s) still counts (position reports come in steps).
SERVICE_TOLERANCE_S = 2.0


class JobRunner:
    """Runs the daemon's flight jobs; everything it changes goes through the host."""

    def __init__(self, host: DaemonHost) -> None:
        self.host = host

    def count_failure(self, tv: TrackedVehicle, err: mb.BridgeError) -> None:
        """A refusal counts toward out of service at once; an unanswered command pauses the
        vehicle (backing off) and counts toward a longer limit (supervisor.is_transient)."""
        if is_transient(err):
            tv.timeouts += 1
            pause_s = retry_backoff_s(tv.timeouts, self.host.config.thresholds.command_retry_backoff_s)
            tv.retry_after_s = time.monotonic() + pause_s
            asyncio.get_running_loop().call_later(pause_s, self.host.wake)
            log.warning(
                "vehicle %s: %s (unanswered %d in a row; retry in %g s)", tv.id, err, tv.timeouts, pause_s
            )
        else:
            tv.failures += 1
            log.warning("vehicle %s: %s (refused %d in a row)", tv.id, err, tv.failures)

    async def run(self, tv: TrackedVehicle, job: Job, speed: SpeedLevel, resume: bool) -> None:
        vehicle = tv.vehicle
        if vehicle is None:
            tv.job = None
            return
        try:
            if job.kind == "serve":
                await self._serve(tv, vehicle, job, speed, resume)
            else:
                await self._charge(tv, vehicle, job)
            tv.failures = tv.timeouts = 0
        except asyncio.CancelledError:
            raise
        except JobAborted as err:
            log.info("vehicle %s: job aborted: %s", tv.id, err.reason)
            if err.vehicle_fault:
                tv.failures += 1
                log.warning("vehicle %s: %s (faults %d in a row)", tv.id, err.reason, tv.failures)
            task = self.held_by(job.task_id, tv) if job.task_id is not None else None
            if task is not None and err.fail_task and task.state not in TERMINAL:
                self.host.set_state(task, TaskState.FAILED, tv.id, err.reason)
                self.host.spawn(self.hold(tv), f"hold-{tv.id}")
            elif task is not None:
                self.host.release(task, err.reason)
        except mb.BridgeError as err:
            self.count_failure(tv, err)
            task = self.held_by(job.task_id, tv) if job.task_id is not None else None
            if task is not None:
                self.host.release(task, f"vehicle {tv.id}: {err}")
        except Exception:  # a bug must not take the daemon down: log it, free the task
            log.exception("vehicle %s: job failed", tv.id)
            task = self.held_by(job.task_id, tv) if job.task_id is not None else None
            if task is not None:
                self.host.release(task, f"vehicle {tv.id}: internal error")
        finally:
            if job.kind == "charge":
                tv.last_event_s = time.monotonic()
            if tv.job is job:
                tv.job = None
            self.host.wake()

    def _task_target(self, task: StoredTask) -> tuple[float, float, float]:
        return task.lat_deg, task.lon_deg, task.alt_m

    async def _serve(
        self, tv: TrackedVehicle, v: mb.Vehicle, job: Job, speed: SpeedLevel, resume: bool
    ) -> None:
        task = self.host.get_task(job.task_id or "")
        if task is None:
            raise JobAborted("task vanished")
        lat, lon, alt = self._task_target(task)
        if not resume:
            items: list[mb.MissionItem] = []
            spec = self.host.config.vehicle_spec
            if speed is SpeedLevel.FAST:
                items.append(mb.ChangeSpeed(spec.max_airspeed_m_s))
            items.append(mb.Waypoint(lat, lon, alt, hold_s=task.service_s, acceptance_radius_m=2.0))
            self._upload_started(tv)
            await v.upload_mission(items)
            watch = MissionWatch(expected=len(items), boot_count=v.state.boot_count)
            self.check_take_off(v.state)
            if not v.state.armed:
                await v.arm()
            await v.start_mission()
            started_at_s = time.monotonic()
        else:
            watch = MissionWatch(boot_count=v.state.boot_count)
            started_at_s = -math.inf
        # A MISSION_CURRENT heard before our start may still say the last mission is complete.
        ended = _mission_ended_since(started_at_s)
        # After a restart, the time since the store last heard of the task counts as service
        # if the vehicle is over it when the service is watched (before this job writes anything).
        credit_s = self._served_before_restart(tv, task) if resume else 0.0
        await self._fly_to_task(tv, v, task, watch, ended)
        current = self.held_by(task.id, tv)
        if current is not None and current.state == TaskState.ASSIGNED:
            self.host.set_state(current, TaskState.IN_PROGRESS, tv.id, None)
        served_s = await self._watch_service(v, task, watch, ended, credit_s)
        current = self.held_by(task.id, tv)
        if current is not None and current.state == TaskState.IN_PROGRESS:
            if self.host.mission_now() <= task.deadline_s + 1e-6:
                note = f"seen over the task for {served_s:.0f} s of {task.service_s:.0f} s"
                self.host.set_state(current, TaskState.COMPLETED, tv.id, note)
            else:
                self.host.set_state(current, TaskState.FAILED, tv.id, "service ended after the deadline")

    def _over(self, task: StoredTask) -> Callable[[mb.VehicleState], bool]:
        """Whether a state shows the vehicle in the air within `NEAR_M` of the task."""
        east, north = task.east_m, task.north_m

        def over(s: mb.VehicleState) -> bool:
            if math.isnan(s.lat_deg) or not s.in_air:
                return False
            e, n = self.host.config.to_local(s.lat_deg, s.lon_deg)
            return math.hypot(e - east, n - north) <= NEAR_M

        return over

    def _reached(self, task: StoredTask) -> Callable[[mb.VehicleState], bool]:
        """Whether the vehicle has been seen at the task: a position report within `NEAR_M`, or
        the straight flight between two consecutive reports in the air passing within it (at
        a high time scale, or for a task with no service time, a vehicle flying through its
        waypoint may be reported on either side of it only)."""
        east, north = task.east_m, task.north_m
        last: tuple[float, float] | None = None
        seen = False  # once seen, seen

        def reached(s: mb.VehicleState) -> bool:
            nonlocal last, seen
            if seen:
                return True
            if math.isnan(s.lat_deg) or not s.in_air:
                last = None
                return False
            e, n = self.host.config.to_local(s.lat_deg, s.lon_deg)
            prev, last = last, (e, n)
            seen = math.hypot(e - east, n - north) <= NEAR_M or (
                prev is not None and _segment_distance_m(prev, (e, n), (east, north)) <= NEAR_M
            )
            return seen

        return reached

    def _leg_budget_s(self, v: mb.Vehicle, task: StoredTask) -> float:
        """Mission seconds the vehicle gets to be seen over its task before the task is taken
        from it (no progress): `progress_timeout_factor` × its expected leg (climb, the way at
        cruise in the mean wind, the micro level's hovers) + `progress_timeout_slack_s`."""
        th, c = self.host.config.thresholds, self.host.costs
        east, north = self.host.view.local(v.state)
        if math.isnan(east):
            return math.inf
        we, wn, _ = fleet_wind(tv.state for tv in self.host.vehicles.values())
        dur_s, _ = leg_durations_s(
            np.array([east]), np.array([north]), np.array([task.east_m]), np.array([task.north_m]),
            c.cruise_airspeed_m_s, we, wn,
        )  # fmt: skip
        expected_s = float(dur_s[0]) + c.cruise_alt_m / c.climb_rate_m_s + MAX_HOVERS_PER_LEG * MICRO_HOVER_S
        return th.progress_timeout_factor * expected_s + th.progress_timeout_slack_s

    async def _fly_to_task(
        self,
        tv: TrackedVehicle,
        v: mb.Vehicle,
        task: StoredTask,
        watch: MissionWatch,
        ended: Callable[[mb.VehicleState], bool],
    ) -> None:
        """Until the vehicle is seen over the task. A mission that ends (MISSION_CURRENT:
        complete) without the vehicle seen there is not a completion: the vehicle's word is not
        enough (the task goes back to the pool, counted against the vehicle)."""
        over = self._reached(task)
        came_down = _came_down()
        until_deadline_s = task.deadline_s - self.host.mission_now()
        budget_s = self._leg_budget_s(v, task)
        try:
            await v.wait_until(
                lambda s: watch.off_mission(s) is not None
                or over(s)
                or ended(s)
                or not s.link_up
                or came_down(s),
                max(self.host.wall_seconds(min(until_deadline_s, budget_s)), 0.1),
            )
        except TimeoutError:
            if budget_s < until_deadline_s:
                raise JobAborted(
                    f"no progress: not over the task {budget_s:.0f} s after the start "
                    f"(thresholds.progress_timeout_*)",
                    vehicle_fault=True,
                ) from None
            raise JobAborted("deadline passed on the way", fail_task=True) from None
        self._check_flying(v, watch, came_down)
        if not over(v.state) and ended(v.state):
            # MISSION_CURRENT may overtake the position report from the waypoint (no service
            # time): PX4 holds where the mission ended, so the next reports show where that is.
            heard_s = v.state.position_at_s
            with contextlib.suppress(TimeoutError):
                await v.wait_until(
                    lambda s: over(s) or s.position_at_s > heard_s + POSITION_SETTLE_WALL_S,
                    END_POSITION_WAIT_S,
                )
        if not over(v.state):  # the mission ended with the vehicle never seen at the task
            raise JobAborted(
                f"the vehicle reported its mission complete without being seen within {NEAR_M:g} m of "
                "the task",
                vehicle_fault=True,
            )

    def _served_before_restart(self, tv: TrackedVehicle, task: StoredTask) -> float:
        """The service a resumed job is credited with, if its vehicle is over the task when the
        daemon is back: the mission seconds since the store's last record of the task (its
        arrival, or its assignment when the vehicle arrived while the daemon was down). The one
        place the daemon takes on trust what it did not see: what the vehicle did in the dark."""
        history = self.host.store.history(task.id)
        mine = [e.mission_s for e in history if e.vehicle_id == tv.id and e.mission_s is not None]
        return max(0.0, self.host.mission_now() - mine[-1]) if mine else 0.0

    async def _watch_service(
        self,
        v: mb.Vehicle,
        task: StoredTask,
        watch: MissionWatch,
        ended: Callable[[mb.VehicleState], bool],
        credit_s: float = 0.0,
    ) -> float:
        """Until the mission moves on past the task; the mission seconds the vehicle was seen
        over it. Less than the service time (less one report's gap) is no completion."""
        seen = ServiceWatch(self._over(task))
        if credit_s > 0.0 and seen.over(v.state):
            seen.served_s = credit_s
        came_down = _came_down()
        deadline_wall = self.host.wall_seconds(task.deadline_s - self.host.mission_now())
        try:
            await v.wait_until(
                lambda s: seen.see(s)
                or watch.off_mission(s) is not None
                or ended(s)
                or not s.link_up
                or came_down(s),
                max(deadline_wall, 0.1),
            )
        except TimeoutError:
            raise JobAborted("deadline passed during the service", fail_task=True) from None
        self._check_flying(v, watch, came_down)
        if ended(v.state):
            # PX4 holds where the mission ended: the next report says whether it was still there.
            heard_ms = v.state.position_boot_ms
            with contextlib.suppress(TimeoutError):
                await v.wait_until(
                    lambda s: seen.see(s) or s.position_boot_ms != heard_ms, END_POSITION_WAIT_S
                )
            seen.see(v.state)
        if seen.served_s + seen.tolerance_s < task.service_s:
            raise JobAborted(
                f"the mission moved on after {seen.served_s:.0f} s seen over the task, of its "
                f"{task.service_s:.0f} s of service",
                vehicle_fault=True,
            )
        return seen.served_s

    @staticmethod
    def _check_flying(
        v: mb.Vehicle, watch: MissionWatch, came_down: Callable[[mb.VehicleState], bool] | None = None
    ) -> None:
        """Raise `JobAborted` (the task goes back to the pool) unless the vehicle is still on
        our mission with its link up, and (`came_down`) has not come down short of it."""
        if not v.state.link_up:
            raise JobAborted("link lost")
        why = watch.off_mission(v.state)
        if why is not None:
            raise JobAborted(why)
        if came_down is not None and came_down(v.state) and v.state.mission_state != MISSION_STATE_COMPLETE:
            raise JobAborted("the vehicle came down short of the task (a failsafe, or an operator's return)")

    async def _charge(self, tv: TrackedVehicle, v: mb.Vehicle, job: Job) -> None:
        st, east, north = self.host.stations[job.station_id or ""]
        if self.host.view.at_station(tv) != st.id:
            self._upload_started(tv)
            await v.upload_mission(
                [
                    mb.Waypoint(st.lat_deg, st.lon_deg, CRUISE_ALT_M, acceptance_radius_m=1.0),
                    mb.Land(st.lat_deg, st.lon_deg),
                ]
            )
            self.check_take_off(v.state)
            if not v.state.armed:
                await v.arm()
            await v.start_mission()
            flight_over = _flight_over()  # one predicate: it remembers that the vehicle flew
            await self._land_in_land_mode(v, time.monotonic(), flight_over)
            await v.wait_until(flight_over, 3600.0)
            if not v.state.link_up:
                raise JobAborted("link lost")
            if self.host.view.at_station(tv) != st.id:
                raise JobAborted(f"landed away from {st.id} (the vehicle's own failsafe?)")
        target_pct = job.target_soc * 100.0 - 1.0
        # Charging happens on the pad by itself; wait until it is enough, or the pad gives up.
        await v.wait_until(
            lambda s: s.battery_remaining_pct >= target_pct or s.in_air or not s.link_up or (
                s.battery_charge_state != 7 and s.battery_remaining_pct >= 98.0
            ),
            self.host.wall_seconds(6 * 3600.0),
        )  # fmt: skip

    async def _land_in_land_mode(
        self, v: mb.Vehicle, started_at_s: float, flight_over: Callable[[mb.VehicleState], bool]
    ) -> None:
        """Once over the pad (the mission's landing item current), land in PX4's Land mode
        (MAV_CMD_NAV_LAND): its battery failsafe does not turn a landing in Land mode into a
        return, as it does a mission's landing item — a pack crossing BAT_CRIT_THR on the way
        down would otherwise send the vehicle up again for its launch point, and strand it
        there. The mission's own landing item stays: should the command fail, it still lands."""
        await v.wait_until(
            lambda s: flight_over(s)
            or (s.mission_at_s >= started_at_s and s.mission_total == 2 and s.mission_seq >= 1),
            3600.0,
        )
        if v.state.in_air and not flight_over(v.state):
            with contextlib.suppress(mb.BridgeError):
                await v.land()

    def check_take_off(self, s: mb.VehicleState) -> None:
        """Refuse to start a mission from the ground on a pack at or below the critical level.
        PX4's own failsafe may have landed the vehicle while its job's upload was under way (a
        loaded machine: seconds), still armed for a moment after touchdown; starting the
        mission then takes it up again on a pack it cannot land with. The supervisor then
        rules on it (charge where it sits, or out of service)."""
        pct, critical = s.battery_remaining_pct, self.host.config.thresholds.battery_critical_pct
        if not s.in_air and not math.isnan(pct) and pct <= critical:  # on the ground: the report holds
            raise JobAborted(f"battery critical ({pct:.0f} %) on the ground: not taking off")

    def held_by(self, task_id: str, tv: TrackedVehicle) -> StoredTask | None:
        """The task if this vehicle still holds it (it may have been released and handed on)."""
        task = self.host.get_task(task_id)
        if task is None or task.vehicle_id != tv.id or task.state in TERMINAL or tv.job is None:
            return None
        return task

    def _upload_started(self, tv: TrackedVehicle) -> None:
        """Record how long after the vehicle's last event its next mission went up (benchmarks)."""
        if tv.last_event_s is not None:
            self.host.reaction_s.append(time.monotonic() - tv.last_event_s)
            tv.last_event_s = None

    async def hold(self, tv: TrackedVehicle) -> None:
        if tv.vehicle is None:
            return
        with contextlib.suppress(mb.BridgeError):
            await tv.vehicle.hold()


@dataclass
class ServiceWatch:
    """The seconds a vehicle was seen over its task, on the vehicle's own clock (the
    time_boot_ms of its position reports, which also runs at the mock's time scale): the time
    between consecutive reports that both show it there. `tolerance_s` allows for the gap
    before the first report over it (the largest gap seen, at least `SERVICE_TOLERANCE_S`)."""

    over: Callable[[mb.VehicleState], bool]
    served_s: float = 0.0
    largest_gap_s: float = 0.0
    _last_ms: int = -1
    _last_over: bool = False

    def see(self, s: mb.VehicleState) -> bool:
        """Take in a state (always False: a `wait_until` predicate's side channel)."""
        at_ms = s.position_boot_ms
        if at_ms < 0 or at_ms == self._last_ms:
            return False
        now_over = self.over(s)
        if self._last_ms >= 0 and at_ms > self._last_ms:
            gap_s = (at_ms - self._last_ms) / 1000.0
            if now_over and self._last_over:
                self.served_s += gap_s
            if now_over or self._last_over:
                self.largest_gap_s = max(self.largest_gap_s, gap_s)
        self._last_ms, self._last_over = at_ms, now_over
        return False

    @property
    def tolerance_s(self) -> float:
        return max(SERVICE_TOLERANCE_S, self.largest_gap_s)


@dataclass
class MissionWatch:
    """Whether a vehicle still flies the mission we gave it. Once its MISSION_CURRENT shows our
    mission (`expected` items, the count we uploaded; for a mission found after a restart, the
    first count seen), a different count (replaced from another ground station, cleared by a
    reboot) means it is not ours any more, and so does a mission back at not-started after we
    saw it under way (PX4 keeps the mission over a reboot but starts it over, disarmed); and
    any reboot the bridge saw (the autopilot's clock went back), also one that kept the same
    item count."""

    expected: int | None = None
    confirmed: bool = False
    under_way: bool = False
    boot_count: int | None = None  # the vehicle's boot count when the watch began

    def off_mission(self, s: mb.VehicleState) -> str | None:
        if self.boot_count is None:
            self.boot_count = s.boot_count
        elif s.boot_count != self.boot_count:
            return "the vehicle rebooted (its clock went back) while flying our mission"
        if not self.confirmed:
            # Telemetry from before our upload may still show the old mission: wait for ours.
            if s.mission_total > 0 and s.mission_total == (self.expected or s.mission_total):
                self.expected, self.confirmed = s.mission_total, True
            return None
        if s.mission_total != self.expected:
            return (
                f"the vehicle's mission changed under it ({s.mission_total} items, ours had "
                f"{self.expected}): replaced elsewhere, or the vehicle rebooted"
            )
        if s.mission_state == MISSION_STATE_ACTIVE:
            self.under_way = True
        elif self.under_way and s.mission_state in (MISSION_STATE_NO_MISSION, MISSION_STATE_NOT_STARTED):
            return "the vehicle's mission was reset (the vehicle rebooted?)"
        return None


def _flight_over() -> Callable[[mb.VehicleState], bool]:
    """A `wait_until` predicate for a flight to a pad: true once the vehicle, having been in
    the air, is down and disarmed, or its link is lost. It need not have completed our mission:
    PX4's battery failsafe (COM_LOW_BAT_ACT) pauses it and returns the vehicle home, and a
    charge job that waited for the mission's end would hold it there for good."""
    came_down = _came_down()

    def over(s: mb.VehicleState) -> bool:
        landed = not s.in_air and not s.armed
        return not s.link_up or came_down(s) or (landed and s.mission_state == MISSION_STATE_COMPLETE)

    return over


def _segment_distance_m(a: tuple[float, float], b: tuple[float, float], p: tuple[float, float]) -> float:
    """The distance from p to the segment a–b (local metres)."""
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / length2))
    return math.hypot(ax + t * dx - p[0], ay + t * dy - p[1])


def _mission_ended_since(started_at_s: float) -> Callable[[mb.VehicleState], bool]:
    """True once MISSION_CURRENT, received after `started_at_s` (monotonic), says complete."""

    def ended(s: mb.VehicleState) -> bool:
        return s.mission_state == MISSION_STATE_COMPLETE and s.mission_at_s >= started_at_s

    return ended


def _came_down() -> Callable[[mb.VehicleState], bool]:
    """A `wait_until` predicate for a serve job: true once the vehicle, having been in the air,
    is down and disarmed. PX4's battery failsafe or an operator's RTL or LAND pauses our
    mission and brings it down short of the task; a job that waited for the mission's end or
    the deadline would hold the vehicle, landed, and its task until then."""
    flown = False

    def down(s: mb.VehicleState) -> bool:
        nonlocal flown
        flown = flown or s.in_air
        return flown and not s.in_air and not s.armed

    return down


def mission_serves(items: list[mb.MissionItem], task: StoredTask) -> bool:
    for it in items:
        if (
            isinstance(it, mb.Waypoint)
            and abs(it.lat_deg - task.lat_deg) < 2e-6
            and abs(it.lon_deg - task.lon_deg) < 2e-6
        ):
            return True
    return False
