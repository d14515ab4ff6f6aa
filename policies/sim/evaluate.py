"""Evaluation on held-out seeds: one episode of the event simulator per seed."""

from __future__ import annotations

from collections.abc import Callable, Iterable

from mock_vehicle.scenarios import generate
from policies.interface import Policy
from policies.sim.event_sim import EventSimulator
from policies.sim.metrics import EpisodeMetrics


def evaluate(
    make_policy: Callable[[], Policy],
    scenario: str,
    n: int,
    seeds: Iterable[int],
    on_episode: Callable[[int, EpisodeMetrics], None] | None = None,
) -> list[EpisodeMetrics]:
    """Greedy decoding (policies decide deterministically) on `scenario` at fleet size `n`;
    the scenario and the simulator share each seed."""
    runs = []
    for seed in seeds:
        metrics = EventSimulator(generate(scenario, n, seed), make_policy(), seed).run()
        runs.append(metrics)
        if on_episode is not None:
            on_episode(seed, metrics)
    return runs


def parse_seeds(text: str) -> list[int]:
    """'100-104' -> [100, ..., 104]; '1,5,9' -> [1, 5, 9]; mixes allowed ('1,3-4')."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            if sep:
                a, b = int(lo), int(hi)
                if b < a:
                    raise ValueError(f"range {part!r} runs backwards")
                seeds.extend(range(a, b + 1))
            else:
                seeds.append(int(part))
        except ValueError as err:
            raise ValueError(f"bad seed list {text!r}: {err}") from err
    if not seeds:
        raise ValueError(f"bad seed list {text!r}: no seeds")
    return seeds
