"""The pendulum agent on gymnasium's ``Pendulum-v1`` through ``torchrl.envs.GymEnv`` and a
Collector (the example ``examples/pendulum_v1_ntd.py``): a short smoke run."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch
from torchrl.collectors import Collector

EXAMPLE = Path(__file__).parents[1] / "examples" / "pendulum_v1_ntd.py"


def _example():
    spec = importlib.util.spec_from_file_location("pendulum_v1_ntd", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ntd_runs_on_gym_pendulum_v1():
    """Two 200-step episodes: the estimate is finite and non-zero, the episode end resets the
    traces (the last slice ends with done), and SGD moves θ by α_θ ŵ exactly."""
    env, policy, loss = _example().build(seed=0)
    opt = torch.optim.SGD(policy.parameters(), lr=0.01)
    collector = Collector(
        env, policy, frames_per_batch=200, total_frames=400, auto_register_policy_transforms=False
    )
    try:
        for td in collector:
            assert td.batch_size == (200,)
            assert bool(td["next", "done"][-1]) and not bool(td["next", "done"][:-1].any())
            before = policy.theta.detach().clone()
            out = loss(td)
            opt.zero_grad()
            out["loss_actor"].backward()
            opt.step()
            w = out["npg_estimate"]
            assert torch.isfinite(w).all() and w.norm() > 0
            torch.testing.assert_close(policy.theta.detach() - before, 0.01 * w)
            assert torch.isfinite(out["td_error"]).all()
            assert torch.count_nonzero(loss.z_w) == 0  # reset at the episode end
    finally:
        collector.shutdown()
    assert int(loss.steps) == 400
