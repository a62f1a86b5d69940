"""The per-step LSTD-Q(λ) recursion of NAC as ``NACLoss`` ran it before its statistics were
folded in deferred blocks (and before its recursion became ``NACLoss.step``): the reference of
``tests/test_nac_deferred.py`` and the "old" column of ``bench/bench_nac.py`` (one copy for
both). It replaces ``NACLoss.consume`` by the old whole-slice loop and leaves the slice's
Σ_updates ŵ and update count where ``NACLoss.direction`` and the outputs read them."""

from __future__ import annotations

import torch

from torchrl_nsg.modules.value_critic import step_flag
from torchrl_nsg.objectives.nac import NACLoss

__all__ = ["PerStepNAC"]


class PerStepNAC(NACLoss):
    """Reference: the per-step recursion (steps 1-4 of the module docstring), verbatim the
    statistics update ``NACLoss`` had before the deferral."""

    def _chains(self, x: torch.Tensor) -> torch.Tensor:
        npop = len(self.actor_network.population_shape)
        return x.reshape(*x.shape[:npop], -1, x.shape[-1])

    @torch.no_grad()
    def consume(self, td):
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
        self._ensure_trace("z", psi.shape[:-2], self.n_score + self.n_value, self._buffers["A"])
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
        self._buffers["_dir"].copy_(total[..., : self.n_score])
        self._buffers["_n_upd"].copy_(count)
        return []
