"""Cost of the exact layer's input checks and of its deterministic least-squares solve.

On N random MDPs of |S| states (thesis ch. 5.5.1, the sizes of bench/bench_exact.py), side by
side in one run (median over repeats):

* ``analyze`` with ``validate=True`` against ``validate=False`` (the learners' path), and the
  checks alone;
* the least-squares solve of the natural gradients: LAPACK ``gelsy`` (column-pivoted QR, not
  bitwise reproducible under MKL) against the Householder-QR solve that replaced it, on the
  column-scaled design matrices of the NSG and Kakade solves (logit coordinates), with the
  number of bitwise-different results over repeated identical calls;
* one :class:`~torchrl_nsg.objectives.ExactMetricLoss` learner step (forward, backward, SGD,
  ``after_step``) with the solve routed through ``gelsy`` against the current one.

Usage: ``python bench/bench_validation.py --sizes 40 --population 900 --threads 1``
"""

from __future__ import annotations

import argparse
import statistics
import time
from unittest import mock

import torch

from torchrl_nsg.envs.generators import random_mdp
from torchrl_nsg.exact import analysis, analyze
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import ExactMetricLoss


def _gelsy(X: torch.Tensor, y: torch.Tensor, rcond: float):
    sol = torch.linalg.lstsq(X, y.unsqueeze(-1), rcond=rcond, driver="gelsy")
    return sol.solution.squeeze(-1), sol.rank


def _median_pair(f_a, f_b, repeats: int) -> tuple[float, float]:
    ta, tb = [], []
    for _ in range(repeats):
        for f, ts in ((f_a, ta), (f_b, tb)):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
    return statistics.median(ta), statistics.median(tb)


def _row(S: int, what: str, t_a: float, t_b: float, extra: str = "") -> None:
    print(f"{S:>4} {what:>34} {t_a:>10.4f} {t_b:>10.4f} {t_b / t_a:>7.2f}x {extra}")


def _design(mdp, pol, lsd: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The column-scaled weighted design matrix and target of analyze's NSG (``lsd``) or Kakade
    solve in logit coordinates, as weighted_least_squares builds them."""
    with torch.no_grad():
        pi, _ = pol.table(mdp.features)
        S = pi.shape[-2]
        coef = torch.stack([pi[..., 1], -pi[..., 0]], -1)
        score = coef.unsqueeze(-1) * torch.eye(S, dtype=pi.dtype).unsqueeze(-2)
        out = analyze(mdp.P, mdp.R, pi, score, natural=(), lsd=lsd)
        d = out["stationary"]
        basis = score + out["lsd"].unsqueeze(-2) if lsd else score
        _, _, Q = analysis.differential_action_values(mdp.P, mdp.R, pi, d)
        adv = Q - (pi * Q).sum(-1, keepdim=True)
        sw = (d.unsqueeze(-1) * pi).flatten(-2).sqrt()
        X = sw.unsqueeze(-1) * basis.flatten(-3, -2)
        col = X.norm(dim=-2)
        return X / col.unsqueeze(-2), sw * adv.flatten(-2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[40])
    ap.add_argument("--population", type=int, default=900)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    N = args.population
    print(f"N={N}, threads={args.threads}; times in s (median of {args.repeats}), ratio = b / a")
    print(f"{'|S|':>4} {'a vs b':>34} {'a s':>10} {'b s':>10} {'ratio':>8}")
    for S in args.sizes:
        mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(S))
        pol = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
        with torch.no_grad():
            pi, score = pol.table(mdp.features)

        def run(validate: bool, pi=pi, score=score, mdp=mdp):
            return lambda: analyze(mdp.P, mdp.R, pi, score, validate=validate)

        def checks(pi=pi, score=score, mdp=mdp):
            return analyze.checker(mdp.P, mdp.R, pi, score, rcond=1e-12)

        t_off, t_on = _median_pair(run(False), run(True), args.repeats)
        _row(S, "analyze: validate=False vs True", t_off, t_on)
        checks()
        t_chk = statistics.median(_timed(checks) for _ in range(args.repeats))
        print(
            f"{S:>4} {'the checks alone':>34} {t_chk:>10.4f} {'':>10} {t_chk / t_off:>7.3f}x"
            " of analyze"
        )

        for name, lsd in (("NSG", True), ("Kakade", False)):
            X, y = _design(mdp, pol, lsd)
            ta, tb = _median_pair(
                lambda X=X, y=y: _gelsy(X, y, 1e-12),
                lambda X=X, y=y: analysis.min_norm_lstsq(X, y, 1e-12),
                args.repeats,
            )
            w_ref, _ = analysis.min_norm_lstsq(X, y, 1e-12)
            g_ref, _ = _gelsy(X, y, 1e-12)
            n_diff_new = sum(
                not torch.equal(analysis.min_norm_lstsq(X.clone(), y.clone(), 1e-12)[0], w_ref)
                for _ in range(5)
            )
            n_diff_old = sum(
                not torch.equal(_gelsy(X.clone(), y.clone(), 1e-12)[0], g_ref) for _ in range(5)
            )
            gap = ((w_ref - g_ref).norm(dim=-1) / g_ref.norm(dim=-1)).max().item()
            _row(
                S,
                f"{name} lstsq: gelsy vs QR",
                ta,
                tb,
                f"calls differing from the first (of 5): gelsy {n_diff_old}, QR {n_diff_new};"
                f" max rel |Δw| {gap:.1e}",
            )

        for metric in ("kakade", "nsg"):
            steps = {}
            for label, patch in (("gelsy", _gelsy), ("QR", None)):
                p = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
                loss = ExactMetricLoss(
                    p, mdp.P, mdp.R, mdp.features, metric=metric, step_rule="metric_length"
                )
                opt = torch.optim.SGD(p.parameters(), lr=0.1)

                def step(loss=loss, opt=opt):
                    opt.zero_grad()
                    loss(None)["loss_actor"].backward()
                    opt.step()
                    loss.after_step()

                steps[label] = (step, patch)

            def wrapped(label, steps=steps):
                step, patch = steps[label]
                if patch is None:
                    return step

                def f():
                    with mock.patch.object(analysis, "min_norm_lstsq", patch):
                        step()

                return f

            wrapped("gelsy")()
            wrapped("QR")()
            ta, tb = _median_pair(wrapped("gelsy"), wrapped("QR"), max(2, args.repeats // 2))
            _row(S, f"{metric} learner step: gelsy vs QR", ta, tb)


def _timed(f) -> float:
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
