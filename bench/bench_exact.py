"""Speed of the exact layer on chapter-5 populations: baseline against current, side by side.

One learner-step of :class:`torchrl_nsg.objectives.ExactMetricLoss` (forward, backward, SGD step,
``after_step`` with the monotone line search) on N random MDPs of |S| states (thesis ch. 5.5.1),
and the two kernels that dominated it, GTH (``stationary_distribution``) and the state-reduction
solve (``fundamental_solve``), for the baseline implementation and the current one, interleaved
in every repeat (median over repeats). The baseline is the committed source of
``torchrl_nsg/exact/{markov,analysis}.py`` and ``torchrl_nsg/objectives/exact_metric.py`` at
``--baseline-rev`` (read with ``git show`` and loaded as private modules), so the numbers are
comparable on one machine in one run. Both paths run from the same θ and are checked to give the
same direction and stationary distribution.

Usage: ``python bench/bench_exact.py --sizes 10 40 --population 900 --threads 1``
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

from torchrl_nsg.envs.generators import random_mdp
from torchrl_nsg.exact import markov as new_markov
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import ExactMetricLoss

ROOT = Path(__file__).resolve().parents[1]
#: the commit whose exact layer is the baseline (before the batch-innermost eliminations, the
#: per-step caches and the active-set line search)
BASELINE_REV = "984c17b7e54218127543c2802c39d814aee765ff"


def _load(name: str, source: str) -> types.ModuleType:
    module = types.ModuleType(name)
    sys.modules[name] = module
    exec(compile(source, f"<{name}>", "exec"), module.__dict__)
    return module


def load_baseline(rev: str) -> tuple[types.ModuleType, type]:
    """``(markov, ExactMetricLoss)`` of revision ``rev``, wired to each other."""

    def show(path: str) -> str:
        return subprocess.run(
            ["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True, capture_output=True, text=True
        ).stdout

    markov = _load("_baseline_markov", show("torchrl_nsg/exact/markov.py"))
    src = show("torchrl_nsg/exact/analysis.py").replace(
        "from torchrl_nsg.exact.markov import", "from _baseline_markov import"
    )
    analysis = _load("_baseline_analysis", src)
    exact = types.ModuleType("_baseline_exact")
    exact.__dict__.update({k: v for k, v in vars(markov).items() if not k.startswith("__")})
    exact.__dict__.update({k: v for k, v in vars(analysis).items() if not k.startswith("__")})
    from torchrl_nsg.exact import optimal

    exact.reward_range = optimal.reward_range
    sys.modules["_baseline_exact"] = exact
    src = show("torchrl_nsg/objectives/exact_metric.py").replace(
        "from torchrl_nsg.exact import (", "from _baseline_exact import ("
    )
    loss_mod = _load("_baseline_exact_metric", src)
    return markov, loss_mod.ExactMetricLoss


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _learner(loss_cls, mdp, metric: str, lr: float):
    N, S = mdp.P.shape[0], mdp.P.shape[-1]
    pol = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
    loss = loss_cls(pol, mdp.P, mdp.R, mdp.features, metric=metric, step_rule="metric_length")
    opt = torch.optim.SGD(pol.parameters(), lr=lr)

    def step():
        opt.zero_grad()
        out = loss(None)
        out["loss_actor"].backward()
        opt.step()
        loss.after_step()

    return pol, loss, step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 40])
    ap.add_argument("--population", type=int, default=900)
    ap.add_argument("--metrics", nargs="+", default=["identity", "kakade", "nsg", "newton"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--baseline-rev", default=BASELINE_REV)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    old_markov, OldLoss = load_baseline(args.baseline_rev)
    print(f"baseline {args.baseline_rev[:10]}, N={args.population}, threads={args.threads}")
    print(f"{'|S|':>4} {'what':>22} {'baseline s':>11} {'current s':>10} {'speed-up':>9}")
    for S in args.sizes:
        mdp = random_mdp(
            S, batch_shape=(args.population,), generator=torch.Generator().manual_seed(S)
        )
        pol = SigmoidPolicy(S, population_shape=(args.population,), theta0=mdp.theta0)
        with torch.no_grad():
            pi, _ = pol.table(mdp.features)
        P_pi = torch.einsum("...sa,...sat->...st", pi, mdp.P)
        d = new_markov.stationary_distribution(P_pi)
        rhs = torch.randn(args.population, S, S, dtype=torch.float64)
        rhs = rhs - (d.unsqueeze(-1) * rhs).sum(-2, keepdim=True)

        def gth(markov, P_pi=P_pi):
            return lambda: markov.stationary_distribution(P_pi, check=False)

        def solve(markov, P_pi=P_pi, d=d, rhs=rhs):
            return lambda: markov.fundamental_solve(P_pi, d, rhs)

        kernels = {
            "stationary (GTH)": (gth(old_markov), gth(new_markov)),
            f"fundamental_solve k={S}": (solve(old_markov), solve(new_markov)),
        }
        a, b = (f() for f in kernels["stationary (GTH)"])
        assert torch.equal(a, b) or (a - b).abs().max() <= 1e-15 * a.max()
        rows = {}
        for name, (f_old, f_new) in kernels.items():
            times = [(_timed(f_old), _timed(f_new)) for _ in range(args.repeats)]
            rows[name] = times
        for metric in args.metrics:
            lr = 0.1
            p_old, _, s_old = _learner(OldLoss, mdp, metric, lr)
            p_new, _, s_new = _learner(ExactMetricLoss, mdp, metric, lr)
            s_old()
            s_new()  # warm-up (and the first line search, which seeds the next step's cache)
            gap = (p_old.theta - p_new.theta).abs().max().item()
            reps = 1 if metric == "newton" else args.repeats
            rows[f"{metric} step"] = [(_timed(s_old), _timed(s_new)) for _ in range(reps)]
            rows[f"{metric} step"].append(gap)  # type: ignore[arg-type]
        for name, times in rows.items():
            gap = times.pop() if "step" in name else None
            t_old = statistics.median(t[0] for t in times)
            t_new = statistics.median(t[1] for t in times)
            extra = "" if gap is None else f"   max|Δθ| old vs new after 1 step: {gap:.1e}"
            print(f"{S:>4} {name:>22} {t_old:>11.4f} {t_new:>10.4f} {t_old / t_new:>8.1f}x{extra}")


if __name__ == "__main__":
    main()
