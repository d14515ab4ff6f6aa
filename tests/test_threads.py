"""One BLAS thread at inference (policies/threads.py), set by the command line for every
command but training."""

from __future__ import annotations

from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any, cast

import pytest
import typer
from threadpoolctl import threadpool_limits

from policies.threads import blas_threads, limit_blas_threads
from scheduler import cli


@pytest.fixture
def two_blas_threads() -> Iterator[None]:
    """Two BLAS threads to start from (whatever the machine's cores), restored afterwards."""
    if blas_threads() is None:
        pytest.fail("numpy has no BLAS library that threadpoolctl sees")
    with threadpool_limits(limits=2, user_api="blas"):
        assert blas_threads() == 2
        yield


@pytest.mark.usefixtures("two_blas_threads")
def test_limit_blas_threads_sets_one_thread_until_restored() -> None:
    limiter = limit_blas_threads()
    assert blas_threads() == 1
    limiter.restore_original_limits()
    assert blas_threads() == 2


def test_limit_blas_threads_refuses_no_thread() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        limit_blas_threads(0)


def _context(command: str) -> typer.Context:
    return cast(typer.Context, SimpleNamespace(invoked_subcommand=command))


@pytest.mark.usefixtures("two_blas_threads")
@pytest.mark.parametrize("command", ["simulate", "run", "demo", "evaluate", "experiments"])
def test_inference_commands_run_on_one_blas_thread(command: str) -> None:
    cli._limit_threads(_context(command))
    assert blas_threads() == 1


@pytest.mark.usefixtures("two_blas_threads")
def test_training_keeps_its_blas_threads() -> None:
    cli._limit_threads(_context("train"))
    assert blas_threads() == 2


@pytest.mark.usefixtures("two_blas_threads")
def test_a_spawned_worker_with_the_limiter_as_initializer_runs_on_one_blas_thread() -> None:
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    # As experiments/sweep.py and policies/sim/paired.py start theirs: spawned, so nothing is
    # inherited, with the limiter as the initializer.
    with ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=limit_blas_threads) as pool:
        threads: Any = pool.submit(blas_threads).result(timeout=120)
    assert threads == 1
