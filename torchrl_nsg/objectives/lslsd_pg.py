"""LSLSD(λ)-PG: the γ-free policy gradient estimate with the LSD critic (ch. 4.3).

With the LSD estimate ∇̂θ ln d(s) = Ωᵀφ(s) of an :class:`~torchrl_nsg.modules.lsd_critic.LSDCritic`
the average-reward policy gradient (eq 4.1) is estimated without a discount rate as the time
average (eq 4.15, with a baseline eq 4.20)

    ∇̂R = (1/n) Σ_t β^{T-1-t} (ψ_t + Ωᵀφ(s_t)) (r_{t+1} − ρ(s_t, s_{t+1})),   n = Σ_t β^{T-1-t},

ψ_t = ∇θ ln π(a_t|s_t) the policy's score, r_{t+1} = r(s_t, a_t, s_{t+1}). Forgetting β (the
critic's) discounts old samples as in Algorithms 2/3; β = 1 is the plain average of eq 4.20.

**Baselines** (Proposition 8: any ρ(s, s') = c + g(s) − g(s') leaves the limit unchanged). Both
are linear, ρ(s, s'; υ) = υᵀx(s, s') with the pair feature x(s, s') = [φ(s) − φ(s'); 1] ∈ R^{e+1}
(the thesis's ψ(s, s'); called x here to keep ψ for the score), φ the LSD critic's basis, and are
fitted by weighted least squares with forgetting (Algorithm 3):

    X := βX + w_t x_t x_tᵀ,   y := βy + w_t x_t r_{t+1},   υ = (X + ϱI)⁻¹ y,

* ``"none"``: ρ = 0 (eq 4.15, Algorithm 2);
* ``"b"``: w_t = 1, the least-squares fit of b(s, s') = E[r | s, s'] (eq 4.24);
* ``"b_star"``: w_t = ‖ψ_t + Ω_tᵀφ(s_t)‖², the fit of the variance-optimal
  b*(s, s') = E[‖ψ + ∇ln d‖² r | s, s'] / E[‖ψ + ∇ln d‖² | s, s'] (eq 4.23), with Ω_t the critic's
  estimate right after its update with transition t (Algorithm 3's order).

The pair features never span the direction [1_e-constant part; 0] when φ is one-hot (and span at
most rank e of e + 1 for any |S| = e states), so X is singular in general: the absolute ridge ϱ
(default 1e-8, relative weight ϱ/n at β = 1) gives the minimum-norm-like υ, and ρ on every
observed pair is unaffected.

**Reading taken: plug-in estimate.** Algorithms 2/3 print an online actor update in which the
term of step t uses the Ω and υ of that step. Since the estimate is linear in Ω and in υ, we keep
the (forgotten) sufficient statistics

    a = Σ ψ_t r_{t+1} [d],  C = Σ ψ_t x_tᵀ [d, e+1],  f = Σ φ(s_t) r_{t+1} [e],
    H = Σ φ(s_t) x_tᵀ [e, e+1],  n = Σ 1,

each ``Σ`` with weights β^{T-1-t}, and evaluate the time average with the *current* Ω and υ:
∇̂R = (a − Cυ + Ωᵀ(f − Hυ))/n. This is eq 4.20 exactly (every sample weighted by its own ψ_t, φ(s_t),
r_{t+1}, x_t), but without the transient of the early, poorly conditioned Ω and υ in the average.
The weights w_t of b* do depend on Ω_t (quadratically), so they use Ω_t as Algorithm 3 does.

**Shapes and chains.** θ is ``[*pop, d]``; a slice is ``[*pop, *rest, T]``. Every chain (the
``*rest`` dims) is fed to its own LSD-critic learner (the critic's ``population_shape`` is
``(*pop, *rest)``, set by ``chain_shape``) and has its own gradient statistics; the baseline
statistics X, y are pooled over the chains of one learner (their increments averaged), and the
per-learner estimate is the mean of its chains' estimates. Steps are consumed in time order, so a
slice of T steps gives the same state as T slices of one step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_nsg._validation import check_in_range, check_positive
from torchrl_nsg.modules.finite_policies import FinitePolicy
from torchrl_nsg.modules.lsd_critic import LSDCritic, resolve_lsd_critic
from torchrl_nsg.modules.value_critic import LinearValueCritic, mean_over_chains
from torchrl_nsg.objectives._exact_reference import ExactReference

__all__ = ["BASELINES", "LSLSDPGLoss", "estimate_epsilon"]

BASELINES = ("none", "b", "b_star")


def _pair_features(phi: torch.Tensor, phin: torch.Tensor) -> torch.Tensor:
    """x(s, s') = [φ(s) − φ(s'); 1] ``[..., e + 1]``."""
    return torch.cat([phi - phin, torch.ones_like(phi[..., :1])], -1)


def _get(td: TensorDictBase, key: NestedKey, name: str) -> torch.Tensor:
    x = td.get(key, None)
    if x is None:
        raise ValueError(f"{name}: key {key!r} not found in the tensordict")
    return x


class LSLSDPGLoss(LossModule):
    """LSLSD(λ)-PG (ch. 4.3, eq 4.15/4.20, Algorithms 2/3) as a TorchRL loss.

    ``forward(td)`` computes ψ_t from the policy (written into ``td`` under the critic's
    ``score_key``), updates the LSD critic, the baseline and the gradient statistics with the
    slice (unless ``update=False``) and returns ``loss_actor = −Σ θ·∇̂R`` (∇̂R detached), so
    ``torch.optim.SGD(policy.parameters(), lr=α)`` performs θ := θ + α∇̂R.

    Args:
        actor_network: a :class:`~torchrl_nsg.modules.FinitePolicy` with 1-D features,
            ``theta [*pop, d]``.
        lsd_critic: an :class:`~torchrl_nsg.modules.lsd_critic.LSDCritic` with ``n_params = d``
            and population shape ``(*pop, *chain_shape)``; default one on the observation
            (``n_features`` = the policy's), with ``lam``, ``beta``, ``sign``.
        baseline: ``"none"``, ``"b"`` (eq 4.24) or ``"b_star"`` (eq 4.23).
        lam: λ ∈ [0, 1) of the default critic.
        beta: forgetting β ∈ [0, 1] of all statistics; ``None`` takes the given critic's (1.0
            for the default critic); a value differing from the given critic's is refused.
        sign: ``"plus"`` or ``"printed"`` of the default critic (see its module docstring).
        ridge: ϱ ≥ 0 of the baseline solve υ = (X + ϱI)⁻¹y.
        chain_shape: the ``*rest`` dims of the slices (chains per learner) for the default
            critic; with a given critic they are its population shape after ``*pop``.
        P, R, features: optional exact reference (see :meth:`set_exact_reference`).
        update: default of ``forward``'s ``update``.

    Output keys: ``loss_actor`` (scalar); per learner ``pg_estimate`` ``[*pop, d]``, ``pg_norm``
    ``[*pop]``, ``baseline_param`` υ ``[*pop, e + 1]`` (zeros for ``"none"``), ``diverged``
    ``[*pop]`` (bool: the estimate is not finite; that learner's actor step is zero, the others
    are unaffected); with an exact reference also ``exact_gradient`` ``[*pop, d]`` and
    ``angle_to_exact`` ``[*pop]`` in degrees.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by ``forward``.

        Attributes:
            observation: φ(s_t), ``[*pop, *rest, T, e]``.
            action: a_t, ``[*pop, *rest, T]``.
            reward: r_{t+1}, ``[*pop, *rest, T, 1]`` or ``[*pop, *rest, T]``.
            next_observation: φ(s_{t+1}).
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        next_observation: NestedKey = ("next", "observation")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: FinitePolicy,
        lsd_critic: LSDCritic | None = None,
        *,
        baseline: str = "none",
        lam: float = 0.0,
        beta: float | None = None,
        sign: str = "plus",
        ridge: float = 1e-8,
        chain_shape: Sequence[int] = (),
        P: torch.Tensor | None = None,
        R: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        update: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(actor_network, FinitePolicy):
            raise ValueError(
                f"actor_network: expected a FinitePolicy, got {type(actor_network).__name__}"
            )
        if baseline not in BASELINES:
            raise ValueError(f"baseline: must be one of {list(BASELINES)}, got {baseline!r}")
        if beta is not None:
            beta = check_in_range("beta", beta, 0.0, 1.0)
        self.ridge = check_positive("ridge", ridge, allow_zero=True)
        pop = actor_network.population_shape
        d = actor_network.n_features
        lsd_critic = resolve_lsd_critic(
            actor_network,
            lsd_critic,
            chain_shape,
            lam=lam,
            beta=1.0 if beta is None else beta,
            sign=sign,
        )
        if beta is not None and beta != lsd_critic.beta:  # a given critic with another β
            raise ValueError(f"beta: {beta} differs from the critic's {lsd_critic.beta}")
        self.actor_network = actor_network
        self.lsd_critic = lsd_critic
        self.baseline = baseline
        self.beta = lsd_critic.beta
        self.update_default = bool(update)
        cpop = lsd_critic.population_shape  # (*pop, *rest)
        self.chain_shape = cpop[len(pop) :]
        e = lsd_critic.n_features
        kw = {"dtype": lsd_critic.omega.dtype, "device": lsd_critic.omega.device}
        self.register_buffer("n", torch.zeros(cpop, **kw))
        self.register_buffer("a", torch.zeros(*cpop, d, **kw))
        self.register_buffer("f", torch.zeros(*cpop, e, **kw))
        self.register_buffer("C", torch.zeros(*cpop, d, e + 1, **kw))
        self.register_buffer("H", torch.zeros(*cpop, e, e + 1, **kw))
        self.register_buffer("X", torch.zeros(*pop, e + 1, e + 1, **kw))
        self.register_buffer("y", torch.zeros(*pop, e + 1, **kw))
        self.register_buffer("upsilon", torch.zeros(*pop, e + 1, **kw))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long, device=kw["device"]))
        self._reference: ExactReference | None = None
        if P is not None or R is not None or features is not None:
            if P is None or R is None or features is None:
                raise ValueError("P: P, R and features must be given together (or none)")
            self.set_exact_reference(P, R, features)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: the keys are read directly from ``tensor_keys``."""

    # ------------------------------------------------------------------------------------------
    def set_exact_reference(
        self, P: torch.Tensor, R: torch.Tensor, features: torch.Tensor
    ) -> LSLSDPGLoss:
        """Attach a finite MDP (``P, R [*M, S, A, S]``, ``features [*M, S, n]``, ``*M`` empty or
        the population shape) so that ``forward`` reports the exact ∇R (eq 2.8, from
        :func:`torchrl_nsg.exact.analyze` with the current θ) and the angle to it (see
        :class:`~torchrl_nsg.objectives._exact_reference.ExactReference`). Returns ``self``."""
        self._reference = ExactReference(self.actor_network, P, R, features)
        return self

    def clear_exact_reference(self) -> None:
        """Detach the exact reference (no more ``exact_gradient``/``angle_to_exact``)."""
        self._reference = None

    def exact_gradient(self) -> torch.Tensor | None:
        """∇R ``[*pop, d]`` of the attached reference with the current θ (``None`` if none)."""
        return None if self._reference is None else self._reference.gradient()

    # ------------------------------------------------------------------------------------------
    def _mean(self, x: torch.Tensor, ntrail: int) -> torch.Tensor:
        return mean_over_chains(x, len(self.actor_network.population_shape), ntrail)

    def _omega_view(self) -> torch.Tensor:
        return self.lsd_critic.omega  # [*pop, *rest, e, d]

    @torch.no_grad()
    def _consume(self, tensordict: TensorDictBase) -> None:
        keys = self.tensor_keys
        critic = self.lsd_critic
        cpop = critic.population_shape
        bs = tensordict.batch_size
        if len(bs) != len(cpop) + 1 or bs[:-1] != cpop:
            want = [*map(str, cpop), "T"]
            raise ValueError(
                f"tensordict: batch size must be [*population, *chains, T] = [{', '.join(want)}],"
                f" got {list(bs)}"
            )
        dtype = self.a.dtype
        obs, nxt, rew, action = (
            _get(tensordict, getattr(keys, name), name)
            for name in ("observation", "next_observation", "reward", "action")
        )
        rew = rew.to(dtype)
        if rew.shape == (*bs, 1):
            rew = rew.squeeze(-1)
        if rew.shape != bs:
            raise ValueError(
                f"reward: expected shape {tuple(bs)} or {(*bs, 1)}, got {tuple(rew.shape)}"
            )
        psi = self.actor_network.score(obs, action).to(dtype)
        tensordict.set(critic.score_key, psi)
        ctd = TensorDict(
            {
                critic.observation_key: obs,
                critic.next_observation_key: nxt,
                critic.score_key: psi,
            },
            batch_size=bs,
        )
        T = bs[-1]
        if T == 0:
            return
        phi, phin = obs.to(dtype), nxt.to(dtype)
        x = _pair_features(phi, phin)  # [*cpop, T, e+1]
        use_b = self.baseline != "none"
        if self.baseline == "b_star":
            wb = []
            for t in range(T):
                om = critic.update(ctd[..., t : t + 1])  # Ω_t after transition t
                g = psi[..., t, :] + (phi[..., t, :].unsqueeze(-2) @ om).squeeze(-2)
                wb.append(g.pow(2).sum(-1))
            wb = torch.stack(wb, -1)  # [*cpop, T]
        else:
            critic.update(ctd)
            wb = torch.ones_like(rew)
        # per-step increments (elementwise products only, so that slices of any length give
        # the same numbers), then the forgetting recursion S := βS + inc_t in time order
        r1 = rew.unsqueeze(-1)
        incs = [(self.a, psi * r1, False), (self.f, phi * r1, False)]  # (stat, inc, pooled)
        if use_b:
            incs += [
                (self.C, psi.unsqueeze(-1) * x.unsqueeze(-2), False),
                (self.H, phi.unsqueeze(-1) * x.unsqueeze(-2), False),
                (self.X, (wb.unsqueeze(-1) * x).unsqueeze(-1) * x.unsqueeze(-2), True),
                (self.y, (wb * rew).unsqueeze(-1) * x, True),
            ]
        beta, tdim, npop = self.beta, len(cpop), len(self.actor_network.population_shape)
        for t in range(T):
            self.n.mul_(beta).add_(1.0)
            for stat, inc, pooled in incs:
                step = inc.select(tdim, t)
                if pooled:  # X, y: the increments of one learner's chains are averaged
                    step = self._mean(step, stat.ndim - npop)
                stat.mul_(beta).add_(step)
        if use_b:
            self._solve()
        self.steps += T

    def _solve(self) -> None:
        k = self.X.shape[-1]
        eye = torch.eye(k, dtype=self.X.dtype, device=self.X.device)
        u, info = torch.linalg.solve_ex(self.X + self.ridge * eye, self.y.unsqueeze(-1))
        u = u.squeeze(-1)
        ok = (info == 0) & torch.isfinite(u).all(-1)
        self.upsilon.copy_(torch.where(ok.unsqueeze(-1), u, torch.full_like(u, math.nan)))

    def estimate(self) -> torch.Tensor:
        """∇̂R ``[*pop, d]`` from the current statistics, Ω and υ (zeros before any data)."""
        npop = len(self.actor_network.population_shape)
        nrest = len(self.chain_shape)
        om = self._omega_view()
        if self.baseline == "none":
            num = self.a + (self.f.unsqueeze(-2) @ om).squeeze(-2)
        else:
            u = self.upsilon.reshape(*self.upsilon.shape[:npop], *([1] * nrest), -1, 1)
            fh = self.f - (self.H @ u).squeeze(-1)
            num = self.a - (self.C @ u).squeeze(-1) + (fh.unsqueeze(-2) @ om).squeeze(-2)
        n = self.n.unsqueeze(-1)
        per_chain = torch.where(n > 0, num / n.clamp_min(torch.finfo(n.dtype).tiny), 0.0)
        return self._mean(per_chain, 1)

    def forward(self, tensordict: TensorDictBase, update: bool | None = None) -> TensorDict:
        """Consume the slice (``[*pop, *rest, T]``, time order) and return the loss and the
        diagnostics of the class docstring."""
        if update is None:
            update = self.update_default
        if update:
            self._consume(tensordict)
        g = self.estimate()
        bad = ~torch.isfinite(g).all(-1)
        g_safe = torch.where(bad.unsqueeze(-1), torch.zeros_like(g), g)
        theta = self.actor_network.theta
        loss = -(theta * g_safe.to(theta.dtype).detach()).sum()
        out = TensorDict(
            {
                "loss_actor": loss,
                "pg_estimate": g,
                "pg_norm": g.norm(dim=-1),
                "baseline_param": self.upsilon.clone(),
                "diverged": bad,
            },
            batch_size=[],
        )
        if self._reference is not None:
            out.update(self._reference.report(g))
        return out

    def extra_repr(self) -> str:
        return f"baseline={self.baseline!r}, beta={self.beta}, ridge={self.ridge}"


@torch.no_grad()
def estimate_epsilon(
    tensordict: TensorDictBase,
    actor_network: FinitePolicy,
    lsd_critic: LSDCritic,
    value_critic: LinearValueCritic,
) -> torch.Tensor:
    """Sample estimate of Lemma 1's ε(γ) (eq 2.11) ``[*pop]`` from a slice ``[*pop, *rest, T]``.

    ε(γ) = ‖(1 − γ) Σ_s d(s) ∇ln d(s) V_γ(s)‖ / ‖Σ_{s,a} d π ψ Q_γ‖ (as
    :func:`torchrl_nsg.exact.discounted` defines it), with the time averages

        numerator:   (1 − γ) mean_t Ωᵀφ(s_t) V̂(s_t),
        denominator: mean_t ψ_t (r_{t+1} + γV̂(s_{t+1}) − V̂(s_t)),

    V̂ = ``value_critic`` (its γ), Ωᵀφ = ``lsd_critic`` (both as they stand: train them first).
    In the denominator Q_γ(s_t, a_t) is sampled as r_{t+1} + γV̂(s_{t+1}) and V̂(s_t) is
    subtracted as a baseline (Σ_a πψ = 0). The critic's and policy's population shape must be
    the leading dims; the LSD critic's population is ``(*pop, *rest)``.
    """
    obs = tensordict.get("observation")
    nxt = tensordict.get(("next", "observation"))
    rew = tensordict.get(("next", "reward"))
    bs = tensordict.batch_size
    if rew.shape == (*bs, 1):
        rew = rew.squeeze(-1)
    dtype = lsd_critic.omega.dtype
    gamma = value_critic.gamma
    psi = actor_network.score(obs, tensordict.get("action")).to(dtype)
    delta = value_critic.td_error(obs, nxt, rew).to(dtype)
    v = value_critic.value(obs).to(dtype)
    lsd = lsd_critic.lsd(obs.to(dtype))  # [*cpop, T, d]
    npop = len(actor_network.population_shape)
    lsd_term = (1.0 - gamma) * mean_over_chains(lsd * v.unsqueeze(-1), npop, 1)
    biased = mean_over_chains(psi * delta.unsqueeze(-1), npop, 1)
    return lsd_term.norm(dim=-1) / biased.norm(dim=-1)
