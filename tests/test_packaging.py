"""The install a user gets (issue #24): the core runs without the extras, a missing extra is
named, the wheel's package data holds every shipped file, and the numpy inference of every
shipped checkpoint computes what torch computes with the same weights.

The wheel itself is built, installed outside the checkout and run by `.ci/wheel-check`
(`make wheel-check`, part of `make test`)."""

from __future__ import annotations

import fnmatch
import os
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from policies.agents.rnn_agent import RnnAgent
from policies.ahsmdp.checkpoint import load_policy
from policies.ahsmdp.policy import AhSmdpPolicy
from policies.distill.model import load as load_distilled
from policies.distill.model import torch_mlp
from policies.extras import EXTRA_OF_MODULE, MissingExtraError, as_missing_extra, import_extra
from policies.learners.micro import MicroQNet
from policies.ppo.policy import PpoPolicy
from policies.registry import PRETRAINED_DIR, PolicyUnavailableError, load
from policies.smdp_flat.policy import FlatSmdpPolicy

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mavlink_bridge", "mock_vehicle", "policies", "scheduler", "uavsched_testing")


# ------------------------------------------------------------------ the core without the extras

# Run in a fresh interpreter with every extra's module made unimportable, as in a core install.
CORE_SCRIPT = """
import importlib.abc
import sys

BLOCKED = set(sys.argv[1].split(","))


class Absent(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, Absent())

from typer.testing import CliRunner

import scheduler.daemon  # noqa: F401
from mock_vehicle.px4.fleet import MockFleet  # noqa: F401
from scheduler.cli import app, main
from policies.registry import DEFAULT_POLICY

runner = CliRunner()
for args in (["run", "--help"], ["mock", "--help"],
             ["simulate", "--scenario", "baseline", "--n", "2", "--policy", DEFAULT_POLICY, "--json"]):
    result = runner.invoke(app, args)
    assert result.exit_code == 0, (args, result.output, result.exception)
print("simulate:", result.output.strip().splitlines()[-1])
print("loaded:", sorted(m for m in BLOCKED if m in sys.modules))
sys.argv = ["uavsched", "demo", "--n", "1", "--out", sys.argv[2]]
main()
"""


def test_the_core_runs_the_daemon_the_mock_and_the_default_policy_without_any_extra(tmp_path: Path) -> None:
    blocked = ",".join(EXTRA_OF_MODULE)
    proc = subprocess.run(
        [sys.executable, "-c", CORE_SCRIPT, blocked, str(tmp_path / "demo-out")],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    lines = proc.stdout.splitlines()
    assert "loaded: []" in lines, proc.stdout + proc.stderr  # nothing of an extra was imported
    simulate = next(line for line in lines if line.startswith("simulate:"))
    assert '"policy": "distilled"' in simulate
    # ... and the demo, which needs one, names it and stops in one line.
    assert proc.returncode == 1, proc.stderr
    assert "pip install 'uavsched[demo]'" in " ".join(proc.stderr.split())
    assert "Traceback" not in proc.stderr


def test_import_extra_names_the_extra_of_a_missing_module(monkeypatch: pytest.MonkeyPatch) -> None:
    def absent(name: str) -> Any:
        raise ModuleNotFoundError(f"No module named {name!r}", name=name)

    monkeypatch.setattr("policies.extras.importlib.import_module", absent)
    with pytest.raises(MissingExtraError) as info:
        import_extra("pyvrp.solve", "the PyVRP baseline")
    assert info.value.extra == "baselines"
    assert isinstance(info.value, ModuleNotFoundError)
    assert str(info.value) == (
        "the PyVRP baseline needs the package 'pyvrp', which is not installed: "
        "install it with `pip install 'uavsched[baselines]'`"
    )


def test_a_module_no_extra_provides_is_not_blamed_on_one(monkeypatch: pytest.MonkeyPatch) -> None:
    def absent(name: str) -> Any:
        raise ModuleNotFoundError(f"No module named {name!r}", name="policies.not_there")

    monkeypatch.setattr("policies.extras.importlib.import_module", absent)
    with pytest.raises(ModuleNotFoundError) as info:
        import_extra("policies.not_there")
    assert not isinstance(info.value, MissingExtraError)
    assert as_missing_extra(ModuleNotFoundError("x", name="torch.nn")) is not None  # a submodule counts


@pytest.mark.parametrize(("policy", "module", "extra"), [("ortools", "ortools", "baselines"),
                                                         ("ga", "deap", "baselines")])  # fmt: skip
def test_a_policy_whose_extra_is_missing_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch, policy: str, module: str, extra: str
) -> None:
    def absent(name: str) -> Any:
        raise ModuleNotFoundError(f"No module named {module!r}", name=module)

    monkeypatch.setattr("policies.registry.importlib.import_module", absent)
    with pytest.raises(PolicyUnavailableError, match=rf"pip install 'uavsched\[{extra}\]'"):
        load(policy)


def test_the_command_line_reports_a_missing_extra_in_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from scheduler import cli

    def needs_matplotlib(*_: Any) -> Any:
        raise ModuleNotFoundError("No module named 'matplotlib'", name="matplotlib")

    monkeypatch.setattr("scheduler.demo.run_demo_blocking", needs_matplotlib)
    monkeypatch.setattr(sys, "argv", ["uavsched", "demo"])
    with pytest.raises(SystemExit) as info:
        cli.main()
    assert info.value.code == 1
    assert "pip install 'uavsched[demo]'" in " ".join(capsys.readouterr().err.split())


def test_the_command_line_lets_any_other_missing_module_through(monkeypatch: pytest.MonkeyPatch) -> None:
    from scheduler import cli

    def broken(*_: Any) -> Any:
        raise ModuleNotFoundError("No module named 'policies.gone'", name="policies.gone")

    monkeypatch.setattr("scheduler.demo.run_demo_blocking", broken)
    monkeypatch.setattr(sys, "argv", ["uavsched", "demo"])
    with pytest.raises(ModuleNotFoundError, match="policies.gone"):
        cli.main()


# ------------------------------------------------------------------ the wheel's package data


def _package_data() -> dict[str, list[str]]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    data: dict[str, list[str]] = config["tool"]["setuptools"]["package-data"]
    return data


def test_every_data_file_of_the_packages_is_in_the_wheels_package_data() -> None:
    listed = subprocess.run(
        ["git", "ls-files", "--", *PACKAGES, "experiments/data"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    data = [Path(f) for f in listed if not f.endswith(".py")]
    assert any(f.name == "weights.npz" for f in data)  # the distilled allocator's weights are looked at
    patterns = _package_data()

    def shipped(file: Path) -> bool:
        for package, globs in patterns.items():
            base = Path(*package.split("."))
            if file.is_relative_to(base):
                rel = file.relative_to(base).as_posix()
                if any(fnmatch.fnmatch(rel, g) and rel.count("/") == g.count("/") for g in globs):
                    return True
        return False

    left_out = [str(f) for f in data if not shipped(f)]
    assert not left_out, f"not in [tool.setuptools.package-data]: {left_out}"


def test_the_dev_extra_carries_every_other_extra() -> None:
    extras: dict[str, list[str]] = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    carried = next(d for d in extras["dev"] if d.startswith("uavsched["))
    assert set(carried[len("uavsched[") : -1].split(",")) == set(extras) - {"dev"}
    assert set(EXTRA_OF_MODULE.values()) <= set(extras)


# ------------------------------------------------------------------ numpy inference = torch's


def _checkpoints() -> list[Path]:
    return sorted(p for p in PRETRAINED_DIR.iterdir() if (p / "model.safetensors").is_file())


def _sub(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + ".")}


def _rnn(weights: dict[str, torch.Tensor]) -> RnnAgent:
    hidden, obs_dim = weights["fc1.weight"].shape
    agent = RnnAgent(obs_dim, weights["fc2.weight"].shape[0], hidden)
    agent.load_state_dict(weights, strict=True)
    return agent


def _mlp(weights: dict[str, torch.Tensor]) -> MicroQNet:
    hidden, in_dim = weights["net.0.weight"].shape
    net = MicroQNet(in_dim, weights["net.4.weight"].shape[0], hidden)
    net.load_state_dict(weights, strict=True)
    return net


def _assert_rnn_equal(np_agent: Any, t_agent: RnnAgent, rng: np.random.Generator) -> None:
    batch, obs_dim = 9, np_agent.w1.shape[0]
    h_np = np.zeros((batch, np_agent.hidden_dim), dtype=np.float32)
    h_t = t_agent.init_hidden(batch)
    for _ in range(5):  # several steps: the recurrent state tracks too
        obs = rng.standard_normal((batch, obs_dim)).astype(np.float32)
        q_np, h_np = np_agent.forward(obs, h_np)
        with torch.no_grad():
            q_t, h_t = t_agent(torch.from_numpy(obs), h_t)
        np.testing.assert_allclose(q_np, q_t.numpy(), rtol=0, atol=1e-5)
        np.testing.assert_allclose(h_np, h_t.numpy(), rtol=0, atol=1e-5)


def _assert_mlp_equal(np_net: Any, t_net: MicroQNet, rng: np.random.Generator) -> None:
    x = rng.standard_normal((40, np_net.layers[0][0].shape[0])).astype(np.float32) * 2
    with torch.no_grad():
        expected = t_net(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(np_net.forward(x), expected, rtol=0, atol=1e-5)


@pytest.mark.parametrize("checkpoint", _checkpoints(), ids=lambda p: p.name)
def test_a_shipped_checkpoint_computes_in_numpy_what_it_computes_in_torch(checkpoint: Path) -> None:
    policy = load_policy(checkpoint)  # the numpy execution the daemon runs
    tensors = load_file(str(checkpoint / "model.safetensors"))
    rng = np.random.default_rng(len(checkpoint.name))
    if isinstance(policy, FlatSmdpPolicy):  # (an AhSmdpPolicy without a micro level)
        _assert_rnn_equal(policy.agent, _rnn(_sub(tensors, "agent")), rng)
    elif isinstance(policy, AhSmdpPolicy):
        _assert_rnn_equal(policy.agent, _rnn(_sub(tensors, "agent")), rng)
        assert policy.micro is not None  # the shipped checkpoint carries its micro level
        _assert_mlp_equal(policy.micro.net, _mlp(_sub(tensors, "micro")), rng)
    else:
        assert isinstance(policy, PpoPolicy)
        _assert_mlp_equal(policy.actor, _mlp(_sub(tensors, "actor")), rng)


def test_the_shipped_distilled_allocator_computes_in_numpy_what_its_torch_net_computes() -> None:
    net, _ = load_distilled(PRETRAINED_DIR / "distilled")
    rng = np.random.default_rng(7)
    x = net.normalise(rng.standard_normal((30, net.mean.shape[0])) * 3)
    for mlp in (net.score, net.fast):
        sizes = [mlp.weights[0].shape[0], *(w.shape[1] for w in mlp.weights)]
        t_net = torch_mlp(sizes).double()
        linears = [m for m in t_net if isinstance(m, torch.nn.Linear)]
        with torch.no_grad():
            for layer, w, b in zip(linears, mlp.weights, mlp.biases, strict=True):
                layer.weight.copy_(torch.from_numpy(w.T))
                layer.bias.copy_(torch.from_numpy(b))
            expected = t_net(torch.from_numpy(x)).numpy()[..., 0]
        np.testing.assert_allclose(mlp(x), expected, rtol=0, atol=1e-9)


# ------------------------------------------------------------------ the kernels without numba


def test_the_kernels_warm_up_within_their_arrays_when_run_uncompiled(tmp_path: Path) -> None:
    # Uncompiled (what docs/operations.md times as the no-numba fallback), numpy checks every
    # index that compiled code does not: the warm-up epoch must be as wide as a real one.
    script = (
        "from policies.distill.model import N_FEATURES\n"
        "from policies.distill.kernels import warm_up\n"
        "import numba\n"
        "assert numba.config.DISABLE_JIT\n"
        "warm_up()\n"
        "print(N_FEATURES)\n"
    )
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(1 + 16 + 8)]
