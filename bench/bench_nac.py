"""Per-step cost of NAC's LSTD-Q statistics: the per-step rank-one recursion against the deferred
fold of :class:`torchrl_nsg.objectives.nac.NACLoss`, side by side.

Two settings, each fed as T = 1 slices (the thesis's per-step loop) from pre-generated data:

* ``pendulum`` (issue 6, fig 3.7 / Table 3.4): 30 learners, d = 62 policy parameters and
  e = 225 value features (D = 287), one chain each, ``--steps`` steps (default 1000) ending an
  episode (``done`` at the last step, ``update_every=None``): one solve per episode, at the end.
  The policy here is a sigmoid on 62 random features and φ a fixed normalized-exponential map
  to 225 features, which has the pendulum's shapes (the statistics' cost depends only on them).
* ``fig34`` (figs 3.4/3.5, Table 3.3): Kakade's two-state MDP with n = 100 random features
  (sigmoid policy, d = e = 100, D = 200), ``update_every=1`` with Peters' angle criterion
  ε = π/180: a solve (SVD of A) at every step, so the deferral has nothing to defer and must not
  cost anything.

* ``online`` (issue 10, fig 3.4's acceptance line): the thesis's per-run unit — one learner on
  the two-state MDP with n = 100 redundant normalized features, fig 3.4's meta-parameters
  (Table 3.3) — NAC with the full SVD solve at every step (the thesis algorithm's cost) against
  NTD, both through :func:`torchrl_nsg.training.run_online`, and both through the TensorDict
  loop of :func:`torchrl_nsg.experiments.fig3_4.simulate` (env.step + ``loss(td)`` + SGD, with
  its per-step success check), side by side in one run. Prints the per-step times and the ratios
  NAC/NTD (target >= 50x through the runner) and old/runner.

``old`` (in ``pendulum`` and ``fig34``) is a copy of the per-step recursion NAC used before the
deferral (A := βA + zdᵀ/C, b := βb + mean zr at every step); ``new(K)`` is
``NACLoss(max_pending=K)``. Each variant runs the same data; the final statistics are checked to
agree (relative 1e-12) before timing is reported. Times are wall-clock per step (median of
``--repeats`` runs), the solve step separately for ``pendulum``.

Usage: ``python bench/bench_nac.py --steps 1000 --threads 2``;
``python bench/bench_nac.py --only online --threads 1 --repeats 5`` (``--compile`` adds NTD's
compiled chunks, ``run_online(compile=True)``, against NAC's eager runner)
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives.nac import DEFAULT_NAC_MAX_PENDING, NACLoss

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from nac_reference import PerStepNAC

DTYPE = torch.float64


def _slices(obs, act, rew, nxt, done=None) -> list[TensorDict]:
    """Per-step ``[L, 1, 1]`` TensorDicts from ``[L, steps, ...]`` tensors."""
    L, steps = act.shape
    out = []
    for t in range(steps):
        td = TensorDict(
            {
                "observation": obs[:, t, None, None],
                "action": act[:, t, None, None],
                ("next", "reward"): rew[:, t, None, None, None],
                ("next", "observation"): nxt[:, t, None, None],
            },
            batch_size=[L, 1, 1],
        )
        if done is not None:
            td["next", "done"] = done[:, t, None, None, None]
            td["next", "terminated"] = torch.zeros_like(done[:, t, None, None, None])
        out.append(td)
    return out


def pendulum_setting(steps: int, learners: int, seed: int):
    """(policy, feature map, slices) with the pendulum's shapes: d = 62, e = 225."""
    g = torch.Generator().manual_seed(seed)
    d, e = 62, 225
    policy = SigmoidPolicy(
        d, population_shape=(learners,), theta0=0.1 * torch.randn(learners, d, generator=g)
    )
    centers = torch.randn(d, e, generator=g, dtype=DTYPE)

    def feature_map(obs: torch.Tensor) -> torch.Tensor:
        act = torch.exp(obs.to(DTYPE) @ centers)
        return act / act.sum(-1, keepdim=True)

    obs = torch.rand(learners, steps + 1, d, generator=g, dtype=DTYPE)
    act = torch.randint(0, 2, (learners, steps), generator=g)
    rew = torch.randn(learners, steps, generator=g, dtype=DTYPE)
    done = torch.zeros(learners, steps, dtype=torch.bool)
    done[:, -1] = True
    return policy, feature_map, _slices(obs[:, :-1], act, rew, obs[:, 1:], done)


def fig34_setting(steps: int, learners: int, seed: int, n: int = 100):
    """(policy, slices) on Kakade's two-state MDP with random normalized n-dim features and the
    minimum-norm θ0 of logits (1.4, −2.2); actions drawn from the fixed θ0 policy."""
    from torchrl_nsg.envs.generators import kakade_two_state

    mdp = kakade_two_state()
    g = torch.Generator().manual_seed(seed)
    feats = torch.rand(learners, 2, n, generator=g, dtype=DTYPE)
    feats = feats / feats.norm(dim=-1, keepdim=True)
    logits = mdp.theta0.to(DTYPE).expand(learners, 2).unsqueeze(-1)
    theta0 = (torch.linalg.pinv(feats) @ logits).squeeze(-1)
    policy = SigmoidPolicy(n, population_shape=(learners,), theta0=theta0)
    rows = torch.arange(learners)
    state = torch.zeros(learners, dtype=torch.long)
    obs, act, rew, nxt = [], [], [], []
    with torch.no_grad():
        for _ in range(steps):
            f = feats[rows, state]
            p_self = policy.probs(f)[..., 0]
            a = (torch.rand(learners, generator=g, dtype=DTYPE) >= p_self).long()
            s2 = torch.where(a == 0, state, 1 - state)
            obs.append(f)
            act.append(a)
            rew.append(mdp.R[state, a, s2].to(DTYPE))
            nxt.append(feats[rows, s2])
            state = s2
    stack = lambda xs: torch.stack(xs, 1)  # noqa: E731
    return policy, _slices(stack(obs), stack(act), stack(rew), stack(nxt))


def time_run(make, slices) -> tuple[NACLoss, list[float]]:
    """Feed the slices to a fresh loss; per-step wall-clock seconds."""
    loss = make()
    times = []
    for td in slices:
        t0 = time.perf_counter()
        loss(td)
        times.append(time.perf_counter() - t0)
    loss.flush()
    return loss, times


def check_same(a: NACLoss, b: NACLoss, what: str) -> None:
    for k in ("A", "b"):
        ref = getattr(b, k)
        torch.testing.assert_close(
            getattr(a, k), ref, rtol=1e-12, atol=1e-12 * ref.abs().max().item(), msg=what
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="pendulum episode length")
    parser.add_argument("--fig34-steps", type=int, default=40)
    parser.add_argument("--learners", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: leave)")
    parser.add_argument("--only", choices=("pendulum", "fig34", "online"), default=None)
    parser.add_argument("--online-n", type=int, default=100, help="online: feature dimension")
    parser.add_argument("--online-ntd-steps", type=int, default=3000)
    parser.add_argument("--online-nac-steps", type=int, default=300)
    parser.add_argument(
        "--compile",
        action="store_true",
        help="online: add NTD through run_online(compile=True) (tens of seconds to compile)",
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float64")

    if args.only in (None, "pendulum"):
        policy, fmap, slices = pendulum_setting(args.steps, args.learners, seed=0)
        kw = dict(feature_map=fmap, gamma=0.95, lam=0.0, beta=1.0, update_every=None)
        variants = {
            "old (per step)": lambda: PerStepNAC(policy, **kw),
            "new K=1 (default)": lambda: NACLoss(policy, max_pending=1, **kw),
            f"new K={DEFAULT_NAC_MAX_PENDING}": lambda: NACLoss(
                policy, max_pending=DEFAULT_NAC_MAX_PENDING, **kw
            ),
        }
        step_t, solve_t, losses = {}, {}, {}
        for _ in range(args.repeats):
            for name, make in variants.items():
                losses[name], ts = time_run(make, slices)
                step_t.setdefault(name, []).append(statistics.mean(ts[:-1]))
                solve_t.setdefault(name, []).append(ts[-1])
        old = "old (per step)"
        for name in variants:
            check_same(losses[name], losses[old], name)
        D = losses[old].A.shape[-1]
        print(
            f"\npendulum: {args.learners} learners, D = {D}, {args.steps}-step episode, "
            "one solve at the end"
        )
        print(f"{'variant':>20} {'ms/step':>9} {'solve ms':>9} {'episode s':>10} {'speed-up':>9}")
        base = statistics.median(step_t[old])
        for name in variants:
            st, so = statistics.median(step_t[name]), statistics.median(solve_t[name])
            ep = st * (args.steps - 1) + so
            print(f"{name:>20} {st * 1e3:9.3f} {so * 1e3:9.1f} {ep:10.2f} {base / st:8.1f}x")

    if args.only in (None, "fig34"):
        policy, slices = fig34_setting(args.fig34_steps, args.learners, seed=1)
        kw = dict(gamma=0.9, lam=0.0, beta=0.999, update_every=1, angle=math.pi / 180)
        variants = {
            "old (per step)": lambda: PerStepNAC(policy, **kw),
            "new K=1 (default)": lambda: NACLoss(policy, max_pending=1, **kw),
            f"new K={DEFAULT_NAC_MAX_PENDING}": lambda: NACLoss(
                policy, max_pending=DEFAULT_NAC_MAX_PENDING, **kw
            ),
        }
        step_t, losses = {}, {}
        for _ in range(args.repeats):
            for name, make in variants.items():
                losses[name], ts = time_run(make, slices)
                step_t.setdefault(name, []).append(statistics.mean(ts))
        old = "old (per step)"
        for name in variants:
            check_same(losses[name], losses[old], name)
            assert torch.equal(losses[name].rank, losses[old].rank), name
        D = losses[old].A.shape[-1]
        print(
            f"\nfig 3.4: {args.learners} learners, n = 100 (D = {D}), update_every = 1 + angle "
            f"(a solve every step), {args.fig34_steps} steps"
        )
        print(f"{'variant':>20} {'ms/step':>9} {'ratio old/new':>14}")
        base = statistics.median(step_t[old])
        for name in variants:
            st = statistics.median(step_t[name])
            print(f"{name:>20} {st * 1e3:9.2f} {base / st:13.2f}x")

    if args.only in (None, "online"):
        online(args)


def _fig34_one_learner(algo: str, n: int, seed: int):
    """(env, loss, lr, policy, features) of fig 3.4 for one learner (population ``(1,)``, the
    thesis's per-run unit) with NAC's full solve."""
    from torchrl_nsg.envs import FiniteMDPEnv
    from torchrl_nsg.envs.generators import kakade_two_state
    from torchrl_nsg.experiments import fig3_4

    cfg = fig3_4.Fig34Config(dims=[n], n_runs=1, nac_basis=False)
    features = fig3_4.random_features(1, n, torch.Generator().manual_seed(seed))
    policy = SigmoidPolicy(n, population_shape=(1,), theta0=fig3_4.initial_theta(features))
    loss, lr = fig3_4._loss(algo, policy, cfg, features)
    mdp = kakade_two_state()
    env = FiniteMDPEnv(mdp.P, mdp.R, features, batch_size=[1], seed=seed, validate=False)
    return env, loss, lr, cfg, features


def _online_step_time(
    algo: str, n: int, steps: int, seed: int, compile: bool = False
) -> tuple[float, float]:
    """(wall, CPU) seconds per step of ``run_online`` (sample, env step, loss.step, end_slice,
    θ update), with ``compile`` as compiled chunks (the graph compiled beforehand: see
    :func:`online`)."""
    from torchrl_nsg.training import run_online

    env, loss, lr, _, _ = _fig34_one_learner(algo, n, seed)
    torch.manual_seed(seed)
    t0, c0 = time.perf_counter(), time.process_time()
    out = run_online(env, loss, steps=steps, lr=lr, final_record=False, compile=compile)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    assert not out["diverged"].any(), algo
    return wall / steps, cpu / steps


def _tensordict_step_time(algo: str, n: int, steps: int, seed: int) -> tuple[float, float]:
    """(wall, CPU) seconds per step of fig 3.4's own TensorDict loop (``fig3_4.simulate``:
    policy draw, ``env.step``, ``loss(td)``, backward + SGD, success check), one learner."""
    import dataclasses

    from torchrl_nsg.experiments import fig3_4

    _, _, _, cfg, features = _fig34_one_learner(algo, n, seed)
    cfg = dataclasses.replace(cfg, max_steps=steps, plot=False)
    c0 = time.process_time()
    res = fig3_4.simulate(algo, features, cfg, seed)
    cpu = time.process_time() - c0
    return res["wall_s"] / res["steps_run"], cpu / res["steps_run"]


def online(args) -> None:
    """Fig 3.4's setting, one learner: NAC (full solve) / NTD per step, runner and old loop."""
    n, reps = args.online_n, max(args.repeats, 1)
    steps = {"NTD": args.online_ntd_steps, "NAC": args.online_nac_steps}
    times: dict[tuple[str, str], list[tuple[float, float]]] = {}
    if args.compile:  # trace and compile NTD's chunk graph once, outside the timings
        t0 = time.perf_counter()
        for _ in range(2):
            _online_step_time("NTD", n, steps["NTD"], 10, compile=True)
        took = time.perf_counter() - t0
        print(f"NTD compiled chunks: first two calls (trace + compile) {took:.1f} s")
    for r in range(reps):  # interleaved, so that machine noise hits every variant alike
        for algo in ("NTD", "NAC"):
            seed = 11 + r
            times.setdefault((algo, "runner"), []).append(
                _online_step_time(algo, n, steps[algo], seed)
            )
            times.setdefault((algo, "tensordict"), []).append(
                _tensordict_step_time(algo, n, steps[algo], seed)
            )
        if args.compile:
            times.setdefault(("NTD", "compiled"), []).append(
                _online_step_time("NTD", n, steps["NTD"], 11 + r, compile=True)
            )
    print(
        f"\nfig 3.4 setting, one learner, n = {n} (NAC: D = {2 * n}, full SVD solve + angle test "
        f"every step; NTD: TD(0) critic, gradient estimator); NTD {steps['NTD']} steps, "
        f"NAC {steps['NAC']} steps, median of {reps}"
    )
    # process CPU time beside the wall time: on a shared machine the wall clock also counts the
    # time other processes hold the cores (both agree on an idle machine with one thread)
    for i, clock in enumerate(("wall", "CPU")):
        med = {k: statistics.median(t[i] for t in v) for k, v in times.items()}
        print(f"{clock + ' clock':>34} {'NTD ms/step':>12} {'NAC ms/step':>12} {'NAC/NTD':>9}")
        for path, label in (("runner", "run_online"), ("tensordict", "TensorDict loop (fig3_4)")):
            a, b = med[("NTD", path)], med[("NAC", path)]
            print(f"{label:>34} {a * 1e3:12.4f} {b * 1e3:12.3f} {b / a:8.1f}x")
        if args.compile:  # NAC's SVD solve stays eager: its runner row is the reference
            a, b = med[("NTD", "compiled")], med[("NAC", "runner")]
            label = "NTD compile=True / NAC run_online"
            print(f"{label:>34} {a * 1e3:12.4f} {b * 1e3:12.3f} {b / a:8.1f}x")
        for algo in ("NTD", "NAC"):
            ratio = med[(algo, "tensordict")] / med[(algo, "runner")]
            print(f"{algo + ': TensorDict loop / run_online':>34} {ratio:12.2f}x")


if __name__ == "__main__":
    main()
