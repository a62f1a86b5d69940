"""NTD on gymnasium's ``Pendulum-v1`` through ``torchrl.envs.GymEnv`` and a TorchRL Collector.

The thesis's pendulum (``torchrl_nsg.envs.PendulumSwingUpEnv``, trainers/fig3_*.py) is a batched
torch env; this example shows the same agent — the Gaussian MLP policy of fig 3.6b, a TD(λ)
critic on a normalized RBF network and :class:`~torchrl_nsg.objectives.NTDLoss` — on a stock
gymnasium task driven by ``torchrl.collectors.Collector``. ``Pendulum-v1`` observes
[cos x, sin x, ẋ] with |ẋ| ≤ 8, clips the torque at ±2 and ends episodes after 200 steps
(truncation: the loss resets its traces at ``done``).

    python examples/pendulum_v1_ntd.py --episodes 200

Collector slices are one episode long, so the actor moves once per episode with the slice's
ŵ (a per-step update needs slices of one step: ``--frames-per-batch 1``, slower).
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.collectors import Collector
from torchrl.envs import GymEnv

from torchrl_nsg.modules import GaussianMLPPolicy, NormalizedRBF, TDLambdaValueCritic
from torchrl_nsg.objectives import NTDLoss

__all__ = ["build", "main"]


class PendulumV1Features(torch.nn.Module):
    """φ(s) of ``Pendulum-v1``'s observation [cos x, sin x, ẋ]: a normalized RBF network over
    (x, ẋ) ∈ (−π, π] × [−8, 8]."""

    def __init__(self, grid: tuple[int, int] = (7, 7), dtype: torch.dtype = torch.float32):
        super().__init__()
        self.rbf = NormalizedRBF(grid, v_max=8.0, dtype=dtype)
        self.n_features = self.rbf.n_features

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        x = torch.atan2(observation[..., 1], observation[..., 0])
        return self.rbf(torch.stack([x, observation[..., 2]], -1))


def build(seed: int = 0, *, alpha_w: float = 0.005, lam_w: float = 0.95):
    """``(env, policy, loss)`` for ``Pendulum-v1`` (float32, one pendulum)."""
    torch.manual_seed(seed)
    env = GymEnv("Pendulum-v1")
    env.set_seed(seed)
    dtype = torch.float32
    policy = GaussianMLPPolicy(
        3, 10, generator=torch.Generator().manual_seed(seed), sigma_max=2.0, dtype=dtype
    )
    features = PendulumV1Features(dtype=dtype)
    critic = TDLambdaValueCritic(
        features.n_features, alpha_v=0.05, gamma=0.98, lam=0.95, feature_map=features, dtype=dtype
    )
    loss = NTDLoss(
        policy, critic, gamma=0.98, lam_w=lam_w, beta=0.9999, alpha_w=alpha_w, normalize_step=True
    )
    return env, policy, loss


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--frames-per-batch", type=int, default=200)
    parser.add_argument("--alpha-theta", type=float, default=0.01)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    env, policy, loss = build(args.seed)
    opt = torch.optim.SGD(policy.parameters(), lr=args.alpha_theta)
    collector = Collector(
        env,
        policy,
        frames_per_batch=args.frames_per_batch,
        total_frames=200 * args.episodes,
        auto_register_policy_transforms=False,
    )
    t0, returns, ep_return = time.perf_counter(), [], 0.0
    try:
        for i, td in enumerate(collector):
            out = loss(td)
            opt.zero_grad()
            out["loss_actor"].backward()
            opt.step()
            collector.update_policy_weights_()
            r, done = td["next", "reward"].squeeze(-1), td["next", "done"].squeeze(-1)
            for k in range(r.shape[0]):
                ep_return += float(r[k])
                if bool(done[k]):
                    returns.append(ep_return)
                    ep_return = 0.0
            if returns and (i + 1) % 10 == 0:
                recent = returns[-10:]
                print(
                    f"episode {len(returns):5d}  mean return (last {len(recent)}) "
                    f"{sum(recent) / len(recent):9.2f}  |w| {float(out['npg_norm']):.3g}"
                )
    finally:
        collector.shutdown()
    print(f"{len(returns)} episodes in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
