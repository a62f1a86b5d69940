"""Per-step cost of the LSLSD(λ) critic: low-rank updates vs re-solving, and the rank-deficient
regime on ``random_mdp(20)`` against the previous critic and a bare-torch loop.

**Part 1 — recursive vs re-solve** (``--sizes``, ``--population``). Both critics
(:class:`torchrl_nsg.modules.LSDCritic`, float64, d = e) see the same stream: a random dense MDP
with S = 2e states (p(·|s, a) ~ softmax of N(0, 1) logits), Gaussian e-dim state features used
both as the critic's basis and by the sigmoid policy (θ ~ N(0, 1/e)), scores ψ = ∇θ ln π(a|s). A
warm-up of ``--warmup`` × e steps is fed in one ``update`` to both critics (the recursive one
switches to rank-two updates there); then ``--steps`` further transitions are fed one at a time
through the step-function face (``step`` then ``estimate``: Ω read after every transition),
alternating between the two critics so that both are timed side by side under the same load:

* ``recursive``: ``LSDCritic(...)`` — O(e² + ed) Woodbury update of G⁻¹ and Ω;
* ``re-solve``: ``LSDCritic(..., recursive=False)`` — Ω from the statistics at every read
  (inverse with a condition check, O(e³), then Ω = G⁻¹B).

Reported: median time per step of each, their ratio, the recursive critic's time through the
TensorDict face (``update`` of a ``[*pop, 1]`` slice), and max |ΔΩ| between the two over all timed
steps (absolute, and relative to max |Ω|). Beside them, the floors in bare torch: the rank-two
step of M and Ω alone (``bare_rank_two`` below) and ``inv(G) @ B`` alone, timed in the same
loop. Their ratio is what the recursion can gain at best on the machine: its O(e² + ed) work is
a dozen skinny matrix products (BLAS-2 speed) where the O(e³) inverse runs at BLAS-3 speed, so
the flop ratio (≈ e) overstates the time ratio.

**Part 2 — rank-deficient regime** (``--mdp-population``). N learners, each on its own
``random_mdp(20)`` (features ψ(i) ∈ R²⁰ used as the critic basis, e = d = 20) under a sigmoid
policy at θ0, states from a :class:`~torchrl_nsg.envs.FiniteMDPEnv` rollout (near-deterministic
chains that visit few states, so ``G = A + ccᵀ/n`` stays singular). After a warm-up of
``--mdp-warmup`` transitions fed in one ``update``, per transition with Ω read every step:

* ``old``: the critic of revision ``--baseline-rev`` (read with ``git show``), one ``update`` of a
  ``[N, 1]`` slice per transition (its only face): it never leaves accumulate-and-solve here, so
  every step pays a batched ``pinv`` and the switch check;
* ``update``: the current critic through the same ``update`` call;
* ``step+est``: ``step`` then ``estimate`` (the fast runner's calls);
* ``step``: ``step`` alone (Ω read rarely);
* ``bare``: a bare-torch loop of the rank-two Woodbury update of M and Ω written here (no checks,
  no phases: the arithmetic floor of a step).

Also reported: the fraction of learners the current critic tracks by low-rank updates
(``recursive`` or ``subspace``), and max |ΔΩ|/max |Ω| between old and current after the timed
steps.

Usage: ``python bench/bench_lsd_update.py --sizes 10 50 100 --population 1 16 --steps 300``
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.envs.generators import random_mdp
from torchrl_nsg.modules import LSDCritic, SigmoidPolicy

DTYPE = torch.float64
ROOT = Path(__file__).resolve().parents[1]
#: the last commit of the critic before the step-function face, the visited span and the
#: backed-off switch check
BASELINE_REV = "cfe30c9f9c61afa3af5ec2d8f529f7651fa860aa"


def load_baseline(rev: str) -> type:
    """``LSDCritic`` of revision ``rev`` (its source read with ``git show``)."""
    src = subprocess.run(
        ["git", "show", f"{rev}:torchrl_nsg/modules/lsd_critic.py"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    module = types.ModuleType("_baseline_lsd_critic")
    sys.modules[module.__name__] = module
    exec(compile(src, f"<{module.__name__}>", "exec"), module.__dict__)
    return module.LSDCritic


# ----- part 1 ------------------------------------------------------------------------------------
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
    via_td = LSDCritic(e, e, lam=lam, population_shape=shape)
    for c in (rec, sol, via_td):
        c.update(td[..., :W])
    x, xn, psi = td["observation"], td["next", "observation"], td["score"]
    N = max(pop, 1)
    flat = [rec.M, rec.omega, rec.c, rec.n, rec.z, rec.g]
    bare = [t.detach().reshape(N, *t.shape[len(shape) :]).clone() for t in flat]
    G, Bs = sol.system_matrix().reshape(N, e, e), sol.B.reshape(N, e, e)
    t_rec, t_sol, t_td, t_br, t_bs, dmax, omax = [], [], [], [], [], 0.0, 0.0
    for t in range(W, W + steps):
        a, b, p = x[..., t, :], xn[..., t, :], psi[..., t, :]
        a1, b1, p1 = a.reshape(N, e), b.reshape(N, e), p.reshape(N, e)
        t0 = time.perf_counter()
        bare = list(bare_rank_two(*bare, a1, b1, p1, lam, 1.0))
        t1 = time.perf_counter()
        torch.linalg.inv(G) @ Bs
        t2 = time.perf_counter()
        t_br.append(t1 - t0)
        t_bs.append(t2 - t1)
        t0 = time.perf_counter()
        rec.step(a, b, p)
        om_rec = rec.estimate()
        t1 = time.perf_counter()
        sol.step(a, b, p)
        om_sol = sol.estimate()
        t2 = time.perf_counter()
        via_td.update(td[..., t : t + 1])
        t3 = time.perf_counter()
        t_rec.append(t1 - t0)
        t_sol.append(t2 - t1)
        t_td.append(t3 - t2)
        dmax = max(dmax, (om_rec - om_sol).abs().max().item())
        omax = max(omax, om_sol.abs().max().item())
    return {
        "switched": f"{int(rec.recursive.sum())}/{pop}",
        "rec_us": 1e6 * statistics.median(t_rec),
        "sol_us": 1e6 * statistics.median(t_sol),
        "td_us": 1e6 * statistics.median(t_td),
        "bare_r2_us": 1e6 * statistics.median(t_br),
        "bare_inv_us": 1e6 * statistics.median(t_bs),
        "dmax": dmax,
        "drel": dmax / omax,
    }


# ----- part 2 ------------------------------------------------------------------------------------
def mdp_stream(N: int, T: int, seed: int) -> TensorDict:
    """``[N, T]`` transitions of N ``random_mdp(20)`` chains (FiniteMDPEnv) under sigmoid
    policies at θ0, with the scores ψ_t under ``"score"``."""
    gen = torch.Generator().manual_seed(seed)
    mdp = random_mdp(20, batch_shape=(N,), generator=gen)
    env = FiniteMDPEnv.from_mdp(mdp)
    env.set_seed(seed)
    torch.manual_seed(seed)
    pol = SigmoidPolicy(20, population_shape=(N,), theta0=mdp.theta0)
    with torch.no_grad():
        td = env.rollout(T, pol)
        td["score"] = pol.score(td["observation"], td["action"]).detach().to(DTYPE)
    return td.select("observation", ("next", "observation"), "score")


def bare_rank_two(M, Om, c, n, z, g, x, xn, psi, lam, beta) -> tuple:
    """One rank-two Woodbury step of ``M = G⁻¹`` and Ω (plus sign) and the statistics it
    needs, in bare torch (no checks): ``M [N, e, e]``, ``Om [N, e, d]``, rest ``[N, ·]``."""
    z = lam * z + (1.0 - lam) * x
    m = c / n.unsqueeze(-1)
    w = (beta * n / (beta * n + 1.0)).unsqueeze(-1)
    c = beta * c + xn
    n = beta * n + 1.0
    g = lam * g + psi
    xm = xn - m
    U = torch.stack([xn, xm], -1)
    Vt = torch.stack([2.0 * xn - z, -w * xm], -2)
    MU = (M @ U) / beta
    VM = (Vt @ M) / beta
    K = Vt @ MU
    K.diagonal(dim1=-2, dim2=-1).add_(1.0)
    Kinv = torch.linalg.inv(K)
    M = torch.baddbmm(M, MU, Kinv @ VM, beta=1.0 / beta, alpha=-1.0)
    Om = torch.baddbmm(Om, MU, Kinv @ (Vt @ Om), alpha=-1.0)
    Om = torch.baddbmm(Om, M @ xn.unsqueeze(-1), g.unsqueeze(-2))
    return M, Om, c, n, z, g


def run_mdp(N: int, steps: int, old_steps: int, warmup: int, seed: int, Old: type) -> dict:
    td = mdp_stream(N, warmup + steps, seed)
    old, new = Old(20, 20, population_shape=(N,)), LSDCritic(20, 20, population_shape=(N,))
    fast, lone = LSDCritic(20, 20, population_shape=(N,)), LSDCritic(20, 20, population_shape=(N,))
    for c in (old, new, fast, lone):
        c.update(td[:, :warmup])
    x, xn, psi = (td[k] for k in ("observation", ("next", "observation"), "score"))
    # bare loop state: from the (regularised) statistics, only its cost is of interest
    G = new.system_matrix() + torch.eye(20, dtype=DTYPE)
    bare = [torch.linalg.inv(G), torch.zeros(N, 20, 20, dtype=DTYPE)]
    bare += [new.c.clone(), new.n.clone(), new.z.clone(), new.g.clone()]
    times: dict[str, list[float]] = {k: [] for k in ("old", "update", "step+est", "step", "bare")}
    for t in range(warmup, warmup + steps):
        a, b, p = x[:, t], xn[:, t], psi[:, t]
        t0 = time.perf_counter()
        if t < warmup + old_steps:
            old.update(td[:, t : t + 1])
        t1 = time.perf_counter()
        new.update(td[:, t : t + 1])
        t2 = time.perf_counter()
        fast.step(a, b, p)
        fast.estimate()
        t3 = time.perf_counter()
        lone.step(a, b, p)
        t4 = time.perf_counter()
        bare = list(bare_rank_two(*bare, a, b, p, 0.0, 1.0))
        t5 = time.perf_counter()
        if t < warmup + old_steps:
            times["old"].append(t1 - t0)
        for k, dt in (("update", t2 - t1), ("step+est", t3 - t2), ("step", t4 - t3)):
            times[k].append(dt)
        times["bare"].append(t5 - t4)
    # the old critic catches up with the untimed steps, then both are compared
    if old_steps < steps:
        old.update(td[:, warmup + old_steps :])
    om_old, om_new = old.omega, lone.estimate()
    drel = ((om_old - om_new).abs().amax((-1, -2)) / om_old.abs().amax((-1, -2))).max().item()
    out = {k: 1e6 * statistics.median(v) for k, v in times.items()}
    out["tracked"] = (new.recursive | new.subspace).double().mean().item()
    out["drel"] = drel
    out["old_n"] = len(times["old"])
    return out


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
    ap.add_argument("--mdp-population", type=int, nargs="+", default=[1, 10, 100, 1000])
    ap.add_argument("--mdp-steps", type=int, default=200, help="timed steps of part 2")
    ap.add_argument(
        "--mdp-old-steps",
        type=int,
        default=None,
        help="timed steps of the old critic in part 2 (default: all up to N = 100, 20 above)",
    )
    ap.add_argument("--mdp-warmup", type=int, default=100)
    ap.add_argument("--baseline-rev", default=BASELINE_REV)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"Part 1: LSLSD(λ={args.lam}) critic, float64, d = e, {args.steps} timed steps "
        f"(step + estimate) after {args.warmup}·e warm-up, {args.threads} thread(s)"
    )
    print(
        f"{'pop':>4} {'e':>5} {'switched':>9} {'recursive µs':>13} {'re-solve µs':>12} "
        f"{'ratio':>7} {'update() µs':>12} {'max|ΔΩ|':>10} {'max|ΔΩ|/max|Ω|':>15} "
        f"{'bare r2 µs':>11} {'bare inv µs':>12} {'bare ratio':>11}"
    )
    for pop in args.population:
        for e in args.sizes:
            r = run(e, args.steps, args.warmup, args.lam, args.seed, pop)
            print(
                f"{pop:>4} {e:>5} {r['switched']!s:>9} {r['rec_us']:>13.1f} "
                f"{r['sol_us']:>12.1f} {r['sol_us'] / r['rec_us']:>7.2f} {r['td_us']:>12.1f} "
                f"{r['dmax']:>10.2e} {r['drel']:>15.2e} {r['bare_r2_us']:>11.1f} "
                f"{r['bare_inv_us']:>12.1f} {r['bare_inv_us'] / r['bare_r2_us']:>11.2f}"
            )
    print(
        "bare r2: the rank-two Woodbury step of M and Ω alone in bare torch (bare_rank_two, no "
        "checks, no statistics); bare inv: inv(G) @ B alone; their ratio bounds what any "
        "implementation of the recursion can gain over re-solving on this machine"
    )
    Old = load_baseline(args.baseline_rev)
    print(
        f"\nPart 2: random_mdp(20), e = d = 20, λ = 0, β = 1, {args.mdp_steps} timed steps after "
        f"{args.mdp_warmup} warm-up, Ω read every step (µs per step of the whole population; "
        f"old = {args.baseline_rev[:10]})"
    )
    print(
        f"{'N':>5} {'old':>10} {'update':>9} {'step+est':>9} {'step':>8} {'bare':>8} "
        f"{'old/step+est':>13} {'step+est/bare':>14} {'tracked':>8} {'max|ΔΩ|/|Ω|':>12}"
    )
    for N in args.mdp_population:
        old_steps = args.mdp_old_steps
        if old_steps is None:
            old_steps = args.mdp_steps if N <= 100 else 20
        r = run_mdp(N, args.mdp_steps, min(old_steps, args.mdp_steps), args.mdp_warmup, 0, Old)
        print(
            f"{N:>5} {r['old']:>10.1f} {r['update']:>9.1f} {r['step+est']:>9.1f} "
            f"{r['step']:>8.1f} {r['bare']:>8.1f} {r['old'] / r['step+est']:>13.1f} "
            f"{r['step+est'] / r['bare']:>14.2f} {r['tracked']:>8.2f} {r['drel']:>12.2e}"
        )


if __name__ == "__main__":
    main()
