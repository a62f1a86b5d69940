"""Per-step cost of the LSLSD(λ) critic: rank-two inverse updates vs re-solving every step.

Both critics (:class:`torchrl_nsg.modules.LSDCritic`, float64, d = e) see the same
stream: a random dense MDP with S = 2e states (p(·|s, a) ~ softmax of N(0, 1) logits), Gaussian
e-dim state features used both as the critic's basis and by the sigmoid policy (θ ~ N(0, 1/e)),
scores ψ = ∇θ ln π(a|s). A warm-up of ``--warmup`` × e steps is fed in one call to both critics
(the recursive one switches to rank-two updates there, see the module docstring of
``torchrl_nsg.modules.lsd_critic``); then ``--steps`` further transitions are fed one at a time,
alternating between the two critics so that both are timed side by side under the same load:

* ``recursive``: ``LSDCritic(...)`` — O(e²) Woodbury update of G⁻¹, then Ω = G⁻¹B (O(e²d));
* ``re-solve``: ``LSDCritic(..., recursive=False)`` — Ω from the statistics at every step
  (inverse with a condition check, O(e³), then Ω = G⁻¹B).

Reported: median time per step of each, their ratio, and max |ΔΩ| between the two over all timed
steps (absolute, and relative to max |Ω|).

``--population`` runs independent learners as one critic's leading batch dim (each its own
stream).

Usage: ``python bench/bench_lsd_update.py --sizes 10 50 100 --population 1 16 --steps 300``
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from torchrl_nsg.modules import LSDCritic

DTYPE = torch.float64


def make_stream(e: int, T: int, seed: int) -> TensorDict:
    """``T`` transitions ``[T]`` of a random dense 2e-state MDP under a sigmoid policy."""
    gen = torch.Generator().manual_seed(seed)
    S = 2 * e
    P = torch.softmax(torch.randn(S, 2, S, generator=gen, dtype=DTYPE), -1)
    phi = torch.randn(S, e, generator=gen, dtype=DTYPE)
    theta = torch.randn(e, generator=gen, dtype=DTYPE) / e**0.5
    p0 = torch.sigmoid(phi @ theta)  # π(a₀|s)
    u = torch.rand(2 * T + 1, generator=gen, dtype=DTYPE)
    cP = P.cumsum(-1)
    s = int(u[0] * S)
    states, actions = [s], []
    for t in range(T):
        a = 0 if u[1 + 2 * t] < p0[s] else 1
        s = int((u[2 + 2 * t] > cP[s, a, :-1]).sum())
        actions.append(a)
        states.append(s)
    st = torch.tensor(states)
    ac = torch.tensor(actions)
    coef = torch.where(ac == 0, 1.0 - p0[st[:-1]], -p0[st[:-1]])
    return TensorDict(
        {
            "observation": phi[st[:-1]],
            ("next", "observation"): phi[st[1:]],
            "score": coef.unsqueeze(-1) * phi[st[:-1]],
        },
        batch_size=[T],
    )


def run(e: int, steps: int, warmup: int, lam: float, seed: int, pop: int) -> dict[str, float]:
    W = warmup * e
    if pop == 1:
        td, shape = make_stream(e, W + steps, seed), ()
    else:
        td = torch.stack([make_stream(e, W + steps, seed + i) for i in range(pop)])
        shape = (pop,)
    rec = LSDCritic(e, e, lam=lam, population_shape=shape)
    sol = LSDCritic(e, e, lam=lam, population_shape=shape, recursive=False)
    rec.update(td[..., :W])
    sol.update(td[..., :W])
    t_rec, t_sol, dmax, omax = [], [], 0.0, 0.0
    for t in range(W, W + steps):
        step = td[..., t : t + 1]
        t0 = time.perf_counter()
        rec.update(step)
        t1 = time.perf_counter()
        sol.update(step)
        t2 = time.perf_counter()
        t_rec.append(t1 - t0)
        t_sol.append(t2 - t1)
        dmax = max(dmax, (rec.omega - sol.omega).abs().max().item())
        omax = max(omax, sol.omega.abs().max().item())
    return {
        "e": e,
        "switched": f"{int(rec.recursive.sum())}/{pop}",
        "rec_us": 1e6 * statistics.median(t_rec),
        "sol_us": 1e6 * statistics.median(t_sol),
        "dmax": dmax,
        "drel": dmax / omax,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 50, 100])
    ap.add_argument("--steps", type=int, default=300, help="timed steps per size")
    ap.add_argument("--warmup", type=int, default=10, help="warm-up steps, in multiples of e")
    ap.add_argument("--lam", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--population", type=int, nargs="+", default=[1, 16], help="learners per critic"
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"LSLSD(λ={args.lam}) critic, float64, d = e, {args.steps} timed steps "
        f"after {args.warmup}·e warm-up, {args.threads} thread(s)"
    )
    print(
        f"{'pop':>4} {'e':>5} {'switched':>9} {'recursive µs/step':>18} {'re-solve µs/step':>17} "
        f"{'ratio':>7} {'max|ΔΩ|':>10} {'max|ΔΩ|/max|Ω|':>15}"
    )
    for pop in args.population:
        for e in args.sizes:
            r = run(e, args.steps, args.warmup, args.lam, args.seed, pop)
            print(
                f"{pop:>4} {r['e']:>5} {r['switched']!s:>9} "
                f"{r['rec_us']:>18.1f} {r['sol_us']:>17.1f} "
                f"{r['sol_us'] / r['rec_us']:>7.2f} {r['dmax']:>10.2e} {r['drel']:>15.2e}"
            )


if __name__ == "__main__":
    main()
