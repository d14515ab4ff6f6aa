"""Greedy and the two variants that make it a fair yardstick for a learned policy.

- `greedy`: the dispatcher of `policies.greedy`, its `GreedyConfig` fields as options.
- `greedy-fast`: the same allocation rule reasoning at maximum airspeed (arrival
  times and leg energy at fast, so it takes the tasks only a fast leg reaches),
  task legs flown fast, station legs at the eco speed for the wind.
- `greedy+micro:CKPT`: greedy's allocation with the micro level of a trained
  checkpoint (`pretrained` or a checkpoint path). The policy exposes the
  checkpoint's `micro` hook, so the simulators fly its legs checkpoint by
  checkpoint exactly as they do the AH-SMDP policy's; the daemon gets the micro
  level's choice at the start of each leg as the Serve's speed. Compared with the
  full AH-SMDP policy it isolates what the learned allocation adds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields, replace

from mock_vehicle.scenarios.model import VehicleSpec
from policies.greedy import GreedyConfig, GreedyPolicy
from policies.interface import Charge, FleetSnapshot, MacroAction, Serve, SpeedLevel
from policies.micro import MicroHook, with_micro_speed
from policies.options import check_known, get_float


def greedy_config(options: Mapping[str, str], policy: str) -> GreedyConfig:
    """A `GreedyConfig` with the float fields the options name (e.g. `reserve_soc=0.1`)."""
    names = [f.name for f in fields(GreedyConfig)]
    check_known(options, names, policy)
    base = GreedyConfig()
    values = {k: get_float(options, k, getattr(base, k), min_value=0.0) for k in names}
    return replace(base, **values)


def make_greedy(options: Mapping[str, str]) -> GreedyPolicy:
    return GreedyPolicy(greedy_config(options, "greedy"))


class GreedyFastPolicy:
    """Greedy reasoning and flying at maximum airspeed toward tasks, eco toward stations."""

    name = "greedy-fast"

    def __init__(self, config: GreedyConfig | None = None) -> None:
        self.greedy = GreedyPolicy(config)
        self._fast_specs: dict[int, tuple[VehicleSpec, VehicleSpec]] = {}

    def reset(self, seed: int) -> None:
        self.greedy.reset(seed)

    def _fast(self, spec: VehicleSpec) -> VehicleSpec:
        # Greedy's estimates use the spec's cruise airspeed: give it one whose cruise is the
        # maximum, kept per spec so its memoised costs are computed once.
        hit = self._fast_specs.get(id(spec))
        if hit is None or hit[0] is not spec:
            hit = (spec, spec.model_copy(update={"cruise_airspeed_m_s": spec.max_airspeed_m_s}))
            self._fast_specs[id(spec)] = hit
        return hit[1]

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        seen = replace(snapshot, spec=self._fast(snapshot.spec))
        out: dict[str, MacroAction] = {}
        for vid, action in self.greedy.decide(seen).items():
            if isinstance(action, Serve):
                action = Serve(action.task_id, SpeedLevel.FAST)
            elif isinstance(action, Charge):
                action = Charge(action.station_id, action.target_soc, SpeedLevel.ECO)
            out[vid] = action
        return out


def make_greedy_fast(options: Mapping[str, str]) -> GreedyFastPolicy:
    return GreedyFastPolicy(greedy_config(options, "greedy-fast"))


class GreedyMicroPolicy:
    """Greedy's allocation; the legs' speeds (and diverts) from a checkpoint's micro level."""

    def __init__(self, micro: MicroHook, checkpoint: str) -> None:
        self.name = "greedy+micro"
        self.checkpoint = checkpoint
        self.greedy = GreedyPolicy()
        # The simulators look for `micro` on the policy and fly legs with it.
        self.micro = micro

    def reset(self, seed: int) -> None:
        self.greedy.reset(seed)

    def decide(self, snapshot: FleetSnapshot) -> Mapping[str, MacroAction]:
        actions = self.greedy.decide(snapshot)
        # The speed at the start of each leg, as the AH-SMDP policy gives the daemon.
        return {vid: with_micro_speed(self.micro, snapshot, vid, a) for vid, a in actions.items()}


def make_greedy_micro(options: Mapping[str, str]) -> GreedyMicroPolicy:
    # Imported here: the checkpoint reader is not on plain greedy's path.
    from policies.ahsmdp.micro_level import load_micro_level

    check_known(options, ["checkpoint"], "greedy+micro")
    ckpt = options.get("checkpoint", "pretrained")
    return GreedyMicroPolicy(load_micro_level(ckpt, f"checkpoint={ckpt!r}"), ckpt)
