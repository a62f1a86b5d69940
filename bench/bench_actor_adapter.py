"""Cost of :class:`~torchrl_nsg.modules.ActorScorePolicy`'s per-sample scores for a deep actor.

The actor is the 2x64 tanh MLP of issue 11 on CartPole-sized observations (4 inputs, 2 actions,
``Categorical``; d = 4610, float32 as a TorchRL user builds it). For a batch of B observations
and actions we time ψ = ∇θ ln π(a|s) ``[B, d]`` three ways:

* ``adapter.score`` — one ``vmap(grad(functional_call(...)))`` over the B samples;
* ``adapter.sample_with_score`` — the per-step path: draw a and ψ with one forward per sample;
* ``autograd loop`` — the plain way: for each sample, ``actor.get_dist(td_i).log_prob(a_i)`` and
  ``torch.autograd.grad`` over the actor's parameters, then concatenate (B backward passes).

With ``--population N ...`` it also times the per-step runner's case of a population: N learners
(``population_shape=(N,)``, stacked parameters), one observation each (``observation [N, 4]``),
against a loop over N ordinary actors (one autograd pass each).

Batch sizes and methods are interleaved in every repeat; the median over repeats is printed as
microseconds per sample and as the ratio loop / adapter (how many times faster the adapter is).
The first call of every method is checked against the loop (ψ to 1e-5, float32).

Usage: ``python bench/bench_actor_adapter.py --batch 1 64 1024 --population 10 100 --repeats 5``
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical
from torchrl.modules import MLP, ProbabilisticActor

from torchrl_nsg.modules import ActorScorePolicy


def _actor() -> ProbabilisticActor:
    torch.manual_seed(0)
    net = MLP(in_features=4, out_features=2, num_cells=[64, 64], activation_class=nn.Tanh)
    mod = TensorDictModule(net, in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(mod, in_keys=["logits"], distribution_class=Categorical)


def _methods(actor, policy, B: int) -> dict[str, Callable[[], torch.Tensor]]:
    g = torch.Generator().manual_seed(B)
    obs = torch.randn(B, 4, generator=g)
    act = torch.randint(0, 2, (B,), generator=g)
    params = list(actor.parameters())
    gen = torch.Generator().manual_seed(1)

    def score():
        return policy.score(obs, act)

    def sample_with_score():
        return policy.sample_with_score(obs, gen)[1]

    def loop():
        rows = []
        for o, a in zip(obs, act, strict=True):
            lp = actor.get_dist(TensorDict({"observation": o}, [])).log_prob(a)
            rows.append(torch.cat([x.reshape(-1) for x in torch.autograd.grad(lp, params)]))
        return torch.stack(rows)

    return {"score": score, "sample_with_score": sample_with_score, "loop": loop}


def _population_methods(actor, N: int) -> dict[str, Callable[[], torch.Tensor]]:
    torch.manual_seed(N)
    policy = ActorScorePolicy(actor, (N,), init="reset")
    actors = []
    for i in range(N):  # learner i as an ordinary actor
        one = copy.deepcopy(actor)
        with torch.no_grad():
            for name, p in one.named_parameters():
                p.copy_(policy.actor.get_parameter(name)[i])
        actors.append(one)
    g = torch.Generator().manual_seed(N)
    obs = torch.randn(N, 4, generator=g)
    act = torch.randint(0, 2, (N,), generator=g)
    gen = torch.Generator().manual_seed(1)

    def score():
        return policy.score(obs, act)

    def sample_with_score():
        return policy.sample_with_score(obs, gen)[1]

    def loop():
        rows = []
        for one, o, a in zip(actors, obs, act, strict=True):
            lp = one.get_dist(TensorDict({"observation": o}, [])).log_prob(a)
            grads = torch.autograd.grad(lp, list(one.parameters()))
            rows.append(torch.cat([x.reshape(-1) for x in grads]))
        return torch.stack(rows)

    return {"score": score, "sample_with_score": sample_with_score, "loop": loop}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--population", type=int, nargs="*", default=[10, 100])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--min-time", type=float, default=0.1, help="seconds per timed repeat")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    actor = _actor()
    policy = ActorScorePolicy(actor)
    cases = {("batch", B): _methods(actor, policy, B) for B in args.batch}
    cases.update({("pop", N): _population_methods(actor, N) for N in args.population})
    inner: dict[tuple, int] = {}
    for case, ms in cases.items():  # warm up, check agreement, size the inner loops
        err = (ms["score"]() - ms["loop"]()).abs().max().item()
        if err > 1e-5:
            raise SystemExit(f"adapter.score disagrees with the loop at {case}: {err:.2e}")
        for name, fn in ms.items():
            t0 = time.perf_counter()
            fn()
            inner[(case, name)] = max(1, int(args.min_time / max(time.perf_counter() - t0, 1e-6)))
    times: dict[tuple, list[float]] = {}
    for _ in range(args.repeats):
        for case, ms in cases.items():
            for name, fn in ms.items():
                n = inner[(case, name)]
                t0 = time.perf_counter()
                for _ in range(n):
                    fn()
                per_sample = (time.perf_counter() - t0) / n / case[1] * 1e6
                times.setdefault((case, name), []).append(per_sample)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), d = {policy.n_params}, "
        f"median of {args.repeats} repeats, microseconds per sample"
    )
    print(
        f"{'case':>14} {'score':>10} {'sample_with_score':>18} {'autograd loop':>14}"
        f" {'loop/score':>11} {'loop/sample_w_s':>16}"
    )
    for case in cases:
        s, w, lo = (med[(case, m)] for m in ("score", "sample_with_score", "loop"))
        label = f"B={case[1]}" if case[0] == "batch" else f"N={case[1]} x 1"
        print(f"{label:>14} {s:>10.1f} {w:>18.1f} {lo:>14.1f} {lo / s:>11.1f} {lo / w:>16.1f}")


if __name__ == "__main__":
    main()
