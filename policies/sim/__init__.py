"""Fleet simulators over mock_vehicle's physics: event-driven (fast) and fixed-tick (reference)."""

from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import EpisodeMetrics, MeanStd, aggregate
from policies.sim.tick_sim import TickSimulator
from policies.sim.world import FleetWorld

__all__ = [
    "EpisodeMetrics",
    "EventSimulator",
    "FleetWorld",
    "MeanStd",
    "TickSimulator",
    "aggregate",
]
