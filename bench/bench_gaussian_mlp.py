"""Cost of the Gaussian MLP policy's analytic score against autograd references.

For a population of N learners (pendulum policy, fig 3.6b: 3 inputs, 10 hidden units, d = 62)
and a slice of T observations per learner (``observation [N, T, 3]``, ``action [N, T, 1]``) we
time the score ψ = ∇θ ln π(u|s) ``[N, T, d]`` three ways:

* ``analytic`` — :meth:`GaussianMLPPolicy.score` (one batched forward/backward by hand);
* ``vmap(grad)`` — ``torch.func.vmap(torch.func.grad(...))`` of ``log_prob`` over the N·T
  samples, each with its learner's θ (the generic per-sample-gradient way);
* ``autograd`` — ``torch.autograd.grad(log_prob(obs[:, t], act[:, t]).sum(), theta)`` for each
  t: one backward pass per time step (valid because the learners are independent: the gradient of
  the population's sum is each learner's own gradient), T backward passes in all.

Sizes and methods are interleaved in every repeat and the median over repeats is reported, as
milliseconds and as the ratio reference / analytic (how many times faster the analytic score is).

Usage: ``python bench/bench_gaussian_mlp.py --sizes 1 30 1000 --T 1 100 --repeats 7 --threads 2``
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from torch import nn

from torchrl_nsg.modules.gaussian_mlp import GaussianMLPPolicy


class _LogProb(nn.Module):
    """``forward(obs, act) = pol.log_prob(obs, act)``, so ``functional_call`` can swap θ."""

    def __init__(self, pol: GaussianMLPPolicy) -> None:
        super().__init__()
        self.pol = pol

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.pol.log_prob(obs, act)


def _case(n: int, T: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    pol = GaussianMLPPolicy(population_shape=(n,), generator=g)
    single = GaussianMLPPolicy(generator=torch.Generator().manual_seed(seed))
    x = (2 * torch.rand(n, T, generator=g, dtype=torch.float64) - 1) * torch.pi
    v = 15 * (2 * torch.rand(n, T, generator=g, dtype=torch.float64) - 1)
    obs = torch.stack([v, x.sin(), x.cos()], -1)
    act = 3 * torch.randn(n, T, 1, generator=g, dtype=torch.float64)
    return pol, single, obs, act


def _methods(pol, single, obs, act) -> dict[str, Callable[[], torch.Tensor]]:
    n, T, d = obs.shape[0], obs.shape[1], pol.n_params
    wrapper = _LogProb(single)

    def lp_one(theta, o, a):
        return torch.func.functional_call(wrapper, {"pol.theta": theta}, (o, a))

    per_sample = torch.func.vmap(torch.func.grad(lp_one))
    theta_s = pol.theta.detach().unsqueeze(1).expand(n, T, d).reshape(-1, d)
    obs_s, act_s = obs.reshape(-1, 3), act.reshape(-1, 1)

    def analytic():
        with torch.no_grad():
            return pol.score(obs, act)

    def vmap_grad():
        return per_sample(theta_s, obs_s, act_s).reshape(n, T, d)

    def autograd():
        out = [
            torch.autograd.grad(pol.log_prob(obs[:, t], act[:, t]).sum(), pol.theta)[0]
            for t in range(T)
        ]
        return torch.stack(out, 1)

    return {"analytic": analytic, "vmap(grad)": vmap_grad, "autograd": autograd}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 30, 1000])
    ap.add_argument("--T", type=int, nargs="+", default=[1, 100])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--inner", type=int, default=5, help="calls per timed repeat")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    cases = {(n, T): _case(n, T) for n in args.sizes for T in args.T}
    methods = {key: _methods(*c) for key, c in cases.items()}
    for key, ms in methods.items():  # warm up, and check the references agree
        ref = ms["analytic"]()
        for name, fn in ms.items():
            err = (fn() - ref).abs().max().item()
            if err > 1e-10:
                raise SystemExit(f"{name} disagrees with the analytic score at {key}: {err:.2e}")
    times: dict[tuple[int, int, str], list[float]] = {}
    for _ in range(args.repeats):
        for key, ms in methods.items():
            for name, fn in ms.items():
                t0 = time.perf_counter()
                for _ in range(args.inner):
                    fn()
                times.setdefault((*key, name), []).append(
                    (time.perf_counter() - t0) / args.inner * 1e3
                )
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"torch {torch.__version__}, {args.threads} threads, median of {args.repeats} repeats")
    print(
        f"{'N':>6} {'T':>5} {'analytic ms':>12} {'vmap(grad) ms':>14} {'autograd ms':>12}"
        f" {'vmap/analytic':>14} {'autograd/analytic':>18}"
    )
    for n, T in cases:
        a, v, g = (med[(n, T, m)] for m in ("analytic", "vmap(grad)", "autograd"))
        print(f"{n:>6} {T:>5} {a:>12.3f} {v:>14.3f} {g:>12.3f} {v / a:>14.1f} {g / a:>18.1f}")


if __name__ == "__main__":
    main()
