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

``old`` is a copy of the per-step recursion NAC used before the deferral (A := βA + zdᵀ/C,
b := βb + mean zr at every step); ``new(K)`` is ``NACLoss(max_pending=K)``. Each variant runs
the same data; the final statistics are checked to agree (relative 1e-12) before timing is
reported. Times are wall-clock per step (median of ``--repeats`` runs), the solve step
separately for ``pendulum``.

Usage: ``python bench/bench_nac.py --steps 1000 --threads 2``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch
from tensordict import TensorDict

from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.modules.value_critic import step_flag
from torchrl_nsg.objectives.nac import DEFAULT_NAC_MAX_PENDING, NACLoss

DTYPE = torch.float64


class PerStepNAC(NACLoss):
    """The per-step recursion (reference copy of ``NACLoss._consume`` before the deferral)."""

    def _chains(self, x: torch.Tensor) -> torch.Tensor:
        npop = len(self.actor_network.population_shape)
        return x.reshape(*x.shape[:npop], -1, x.shape[-1])

    @torch.no_grad()
    def _consume(self, td):
        keys = self.tensor_keys
        pop = self.actor_network.population_shape
        dtype = self.A.dtype
        obs_raw = td.get(keys.observation)
        obs = self._value_features(obs_raw)
        nxt = self._value_features(td.get(keys.next_observation))
        rew = td.get(keys.reward).to(dtype)
        if rew.shape == (*td.batch_size, 1):
            rew = rew.squeeze(-1)
        psi = self.actor_network.score(obs_raw, td.get(keys.action)).to(dtype)
        done = step_flag(td, keys.done, td.batch_size) if self.update_at_done else None
        term = step_flag(td, keys.terminated, td.batch_size)
        self._ensure_trace(psi.shape[:-2])
        gl = self.gamma * self.lam
        total = torch.zeros_like(self.x)
        count = torch.zeros(pop, dtype=torch.long)
        for t in range(psi.shape[-2]):
            x_t = torch.cat([psi[..., t, :], obs[..., t, :]], -1)
            boot = self.gamma * nxt[..., t, :]
            if term is not None:
                boot = torch.where(term[..., t, None], 0.0, boot)
            diff = x_t.clone()
            diff[..., self.n_score :] -= boot
            self.z.mul_(gl).add_(x_t)
            zc, dc = self._chains(self.z), self._chains(diff)
            C = zc.shape[-2]
            self.A.mul_(self.beta).add_(zc.transpose(-1, -2) @ dc / C)
            rc = rew[..., t].reshape(*pop, -1, 1)
            self.b.mul_(self.beta).add_((zc * rc).mean(-2))
            self.steps += 1
            upd = torch.zeros(pop, dtype=torch.bool)
            if self.update_every is not None and int(self.steps) % self.update_every == 0:
                upd = ~upd
            if done is not None:
                d_t = done[..., t]
                upd = upd | d_t.reshape(*pop, -1).any(-1)
                self.z.mul_((~d_t).unsqueeze(-1).to(dtype))
            if bool(upd.any()):
                x, rank = self._solve()
                cand = upd
                if self.angle is not None:
                    upd = cand & self._angle_test(x[..., : self.n_score])
                    self.w_ref.copy_(
                        torch.where(cand.unsqueeze(-1), x[..., : self.n_score], self.w_ref)
                    )
                total += torch.where(upd.unsqueeze(-1), x, 0.0)
                count += upd.long()
                self.x.copy_(torch.where(cand.unsqueeze(-1), x, self.x))
                self.rank.copy_(torch.where(cand, rank, self.rank))
        return total, count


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
    parser.add_argument("--only", choices=("pendulum", "fig34"), default=None)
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


if __name__ == "__main__":
    main()
