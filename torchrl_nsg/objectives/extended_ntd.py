r"""Extended NTD: NTD with a baseline-adjusting auxiliary function B̂ (ch. 3.3, Fig. 3.9).

NTD (Table 3.1, :class:`~torchrl_nsg.objectives.NTDLoss`) regresses the TD error δ_v on the score
ψ = ∇θ ln π(a|s), i.e. it uses V̂ as the baseline of the NPG estimate. The variance-optimal baseline
is b*(s, ŵ) of eq 3.15; the extended algorithm learns the difference (eq 3.17)

    B(s, ŵ) = E{‖ψ‖² (Q̂(s, a) − V̂(s) − ŵᵀψ) | s} / E{‖ψ‖² | s},     (‖ψ‖² = ψᵀψ, the thesis's ψ²)

with a linear auxiliary function B̂(s) = bᵀφ(s) and subtracts it from the regressand (eq 3.18):
the NPG estimate ŵ is fitted to δ_v − B̂(s_t) instead of δ_v.

**Reading of Fig. 3.9 taken here.** Per time step t, with ψ_t = ∇θ ln π(a_t|s_t):

1. w := βw,
2. δ_v = r_{t+1} + γV̂(s_{t+1}) − V̂(s_t),
3. δ_b = (δ_v − wᵀψ_t) − B̂(s_t) + γλ_b B̂(s_{t+1}),
4. δ_w = δ_v − B̂(s_t) − wᵀψ_t                       (eq 3.18: B̂ subtracted from the regressand),
5. z_w := γλ_w z_w + ψ_t,   z_b := γλ_b z_b + ‖ψ_t‖² φ(s_t)   (∇_b B̂(s_t) = φ(s_t)),
6. critic update of v (TD(λ_v)),  b := b + α_b δ_b z_b,
7. w := w + α_w δ_w z_w,

where B̂(s_t), B̂(s_{t+1}) use b before step 6 and w is the forgotten one of step 1. The figure
prints a single ``δω := δv − fω(st, at)`` for both algorithms and ``δb := δω − B̂(st) + γλbB̂(st+1)``;
if its δ_ω already contained −B̂(s_t) (as eq 3.18 requires for the ŵ update), δ_b would subtract
B̂(s_t) twice and b would converge to half of B. So δ_b uses the unadjusted residual
δ_v − wᵀψ_t (then at λ_b = 0 step 6 is the ‖ψ‖²-weighted least-mean-squares fit of δ_v − wᵀψ_t on
φ(s), whose fixed point with tabular features is eq 3.17 exactly, because E{δ_v | s, a} =
Q̂(s, a) − V̂(s)), and the ŵ update uses δ_v − B̂(s_t) − wᵀψ_t. Fig. 3.9 has no ι term: this loss
requires ``iota = 0``; it implements the gradient estimator of Fig. 3.9 only (``estimator`` is
``"gradient"``). With ``alpha_b = 0`` and ``b0 = 0``, B̂ ≡ 0 and the loss is NTD bit for bit.

**Criterion** (ch. 3.4, Algorithm 3): ĉ(π) = the running mean of |B̂(s_t)| over the steps consumed
since :meth:`ExtendedNTDLoss.reset_criterion` (all chains of a learner averaged per step), with
B̂ evaluated after step t's update, as Algorithm 3 adds |B̂(s_t, ŵ)| after the extended-NTD step.
It estimates c(π) = Σ_s dπ(s)|B(s, ŵ*)| once b has converged.

**Extended NTD\* (§3.3.3, pendulum).** B decomposes as B(s, ŵ) = b₁(s) − b₂(s, ŵ) with
b₁(s) = E{‖ψ‖²(Q̂ − V̂) | s}/E{‖ψ‖² | s} and b₂(s, ŵ) = E{‖ψ‖² ŵᵀψ | s}/E{‖ψ‖² | s}. For a
Gaussian policy N(µθ(s), σθ(s)²), with b_µ = ∇θµ, b_σ = ∇θσ and ε = (u − µ)/σ ~ N(0, 1),
ψ = (ε b_µ + (ε² − 1) b_σ)/σ; the Gaussian moments E ε² = 1, E ε⁴ = 3, E ε⁶ = 15 give
E‖ψ‖² = (b_µᵀb_µ + 2b_σᵀb_σ)/σ² and E{‖ψ‖²ψ} = (4 b_µᵀb_σ b_µ + (2b_µᵀb_µ + 8b_σᵀb_σ) b_σ)/σ³, so

    b₂(s, ŵ) = (2 b_µᵀb_µ b_σᵀ + 4 b_µᵀb_σ b_µᵀ + 8 b_σᵀb_σ b_σᵀ) ŵ / (σ b_µᵀb_µ + 2σ b_σᵀb_σ),

which is the thesis's printed formula (re-derived here). ``b2="analytic"`` (NTD\*) learns only
b̂₁(s) = bᵀφ(s) (its regressand is δ_v: δ_b = δ_v − b̂₁(s_t) + γλ_b b̂₁(s_{t+1})) and uses
B̂ = b̂₁ − b₂(s, ŵ) with the analytic b₂ (ŵ before the step's forgetting: the two differ by a
factor β, 1 − 1e-5 in Table 3.4); the policy must provide ``mean_std_gradients(observation)
-> (µ, σ, ∇θµ, ∇θσ)`` (:class:`~torchrl_nsg.modules.GaussianMLPPolicy`). Fig. 3.11's caption
says "computing b1 analytically" while the text derives b₂ analytically (b₁ contains the
unknown Q̂ and cannot be computed): the text's reading is taken.

**Features of B̂.** ``feature_map`` maps the observation to φ(s) (default: the value critic's
feature map, i.e. the same features as V̂; without one, the observation itself).

**Episodes.** As for NTD, a ``done`` entry resets the chain's traces, z_b included.

**Shapes.** θ, ŵ ``[*pop, d]``; b ``[*pop, e]`` with e the length of φ(s); z_b
``[*pop, *rest, e]``; a slice is ``[*pop, *rest, T]`` as for
:class:`~torchrl_nsg.objectives.NTDLoss`.

**Construction on NTDLoss.** The per-step recursion of ŵ (forgetting, trace, step-size
normalization, containment) is :class:`NTDLoss`'s; this subclass only changes the regressand
handed to ``NTDLoss._gradient_step`` (which receives the step's features and returns δ_w) and
runs the b recursion beside it.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from torchrl_nsg._lms import GainMonitor
from torchrl_nsg._tracing import host_any
from torchrl_nsg._validation import check_in_range, check_positive
from torchrl_nsg.modules.actor_adapter import as_score_policy
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import LinearValueCritic
from torchrl_nsg.objectives.common import basis_size
from torchrl_nsg.objectives.ntd import NTDLoss

__all__ = ["ExtendedNTDLoss"]


class ExtendedNTDLoss(NTDLoss):
    """Extended NTD (Fig. 3.9) as a TorchRL loss: NTD with B̂(s) = bᵀφ(s) subtracted from δ_v.

    Args:
        actor_network, value_critic, gamma, lam_w, beta, alpha_w, lam_v, alpha_v,
            normalize_step, norm_forgetting, max_fisher_norm, fisher_forgetting, update: as for
            :class:`NTDLoss`.
        max_gain: as for :class:`NTDLoss`, and it bounds B̂'s recursion too: the gain
            α_b·φ(s_t)ᵀz_b (= α_b‖ψ_t‖²‖φ(s_t)‖² at λ_b = 0) of each step is capped at it.
        feature_map: φ(s) of B̂ from the observation (default: the value critic's
            ``feature_map``; with neither, the observation, which must then be 1-D).
        b2: ``"learned"`` (Fig. 3.9: B̂ learns all of B) or ``"analytic"`` (extended NTD*:
            b̂ learns b₁, b₂ is computed from the Gaussian policy, see the module docstring).
        alpha_b: learning rate α_b ≥ 0 of b (0: B̂ stays at ``b0``; with ``b0 = 0`` this is NTD).
        lam_b: eligibility decay λ_b ∈ [0, 1] of z_b.
        b0: initial b, broadcastable to ``[*population, e]`` (default zeros).
        iota: must be 0 (Fig. 3.9 has no ι term).
        estimator: must be ``"gradient"``.

    Output keys: those of :class:`NTDLoss`, plus ``baseline_criterion`` ĉ(π) ``[*pop]`` (NaN
    before any step) and ``baseline_parameter`` b ``[*pop, e]``.

    Examples:
        Three learners on Kakade's two-state MDP, a 2-step slice ``[3, 2]``:

        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.objectives import ExtendedNTDLoss
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> policy = SigmoidPolicy(2, population_shape=(3,), theta0=kakade_two_state().theta0)
        >>> loss = ExtendedNTDLoss(policy, gamma=0.9, alpha_w=0.1, alpha_b=0.1)
        >>> _ = torch.manual_seed(0)
        >>> env = FiniteMDPEnv.from_mdp(kakade_two_state(), batch_size=(3,), seed=0)
        >>> out = loss(env.rollout(2, policy))
        >>> out["baseline_parameter"].shape, round(out["loss_actor"].item(), 4)
        (torch.Size([3, 2]), -0.1101)
    """

    def __init__(
        self,
        actor_network: ScorePolicy,
        value_critic: LinearValueCritic | None = None,
        *,
        alpha_b: float = 0.01,
        lam_b: float = 0.0,
        b0: torch.Tensor | None = None,
        feature_map: Callable[[torch.Tensor], torch.Tensor] | None = None,
        b2: str = "learned",
        iota: float = 0.0,
        estimator: str = "gradient",
        **kwargs,
    ) -> None:
        actor_network = as_score_policy(actor_network)
        if estimator != "gradient":
            raise ValueError(
                f"estimator: extended NTD (Fig. 3.9) is the gradient estimator, got {estimator!r}"
            )
        try:
            iota_f = float(iota)
        except (TypeError, ValueError):
            raise ValueError(f"iota: must be 0 for extended NTD (Fig. 3.9), got {iota!r}") from None
        if iota_f != 0.0:
            raise ValueError(f"iota: must be 0 for extended NTD (Fig. 3.9), got {iota!r}")
        alpha_b = check_positive("alpha_b", alpha_b, allow_zero=True)
        lam_b = check_in_range("lam_b", lam_b, 0.0, 1.0)
        if b2 not in ("learned", "analytic"):
            raise ValueError(f"b2: must be 'learned' or 'analytic', got {b2!r}")
        if b2 == "analytic" and not callable(getattr(actor_network, "mean_std_gradients", None)):
            raise ValueError(
                "b2: 'analytic' needs a Gaussian policy with mean_std_gradients(observation), "
                f"got {type(actor_network).__name__}"
            )
        if feature_map is not None and not callable(feature_map):
            raise ValueError(
                f"feature_map: expected a callable or None, got {type(feature_map).__name__}"
            )
        if feature_map is None and value_critic is not None:
            feature_map = value_critic.feature_map
        if feature_map is None and len(getattr(actor_network, "feature_shape", ())) != 1:
            raise ValueError(
                "feature_map: extended NTD needs state features for B̂(s) = bᵀφ(s); the "
                f"policy's feature shape is {getattr(actor_network, 'feature_shape', None)}"
            )
        super().__init__(actor_network, value_critic, iota=0.0, estimator="gradient", **kwargs)
        self.alpha_b = alpha_b
        self.lam_b = lam_b
        self.b2_mode = b2
        self.feature_map = feature_map
        pop = actor_network.population_shape
        dtype = self.w.dtype
        e = basis_size(actor_network, feature_map, dtype)
        shape = (*pop, e)
        if b0 is None:
            b = torch.zeros(shape, dtype=dtype)
        else:
            try:
                b = torch.as_tensor(b0, dtype=dtype).expand(shape).clone()
            except (TypeError, ValueError, RuntimeError):
                raise ValueError(f"b0: expected a tensor broadcastable to {tuple(shape)}") from None
            if not torch.isfinite(b).all():
                raise ValueError("b0: contains NaN or infinite entries")
        self.register_buffer("b", b)
        #: baseline-adjuster traces ``[*pop, *rest, e]`` (chain dims fixed by the first slice).
        self.register_buffer("z_b", torch.zeros(shape, dtype=dtype))
        self.register_buffer("criterion_sum", torch.zeros(pop, dtype=dtype))
        # an integer count: torch 2.13's compiled graphs drop in-place writes to 0-d float64
        # inputs (torchrl_nsg._compiled, *0-d float64 state*)
        self.register_buffer("criterion_count", torch.zeros((), dtype=torch.long))
        if self.max_gain is not None:
            #: the bounded gain α_b·φ(s_t)ᵀz_b of the B̂ recursion (NTDLoss's ``max_gain``)
            self.baseline_gain_monitor = GainMonitor(self.max_gain, pop, dtype)

    def reset_criterion(self) -> None:
        """Restart the running mean ĉ(π) (Algorithm 3 restarts it every k steps)."""
        self.criterion_sum.zero_()
        self.criterion_count.zero_()

    def featurize(self, observation: torch.Tensor) -> torch.Tensor:
        """φ(s) ``[*pop, *rest, e]`` of B̂ from the observation."""
        if self.feature_map is not None:
            observation = self.feature_map(observation)
        return observation.to(self.b.dtype)

    def baseline(self, features: torch.Tensor) -> torch.Tensor:
        """b̂(s) = bᵀφ(s) ``[*pop, *rest]`` for ``features[*pop, *rest, e]`` (φ(s), already
        mapped; B̂ itself for ``b2="learned"``, b̂₁ for ``"analytic"``)."""
        npop = len(self.actor_network.population_shape)
        b = self.b.reshape(*self.b.shape[:-1], *([1] * (features.ndim - 1 - npop)), -1)
        return (features.to(self.b.dtype) * b).sum(-1)

    def analytic_b2(self, observation: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """b₂(s, ŵ) ``[*pop, *rest]`` of a Gaussian policy (module docstring) for
        ``observation [*pop, *rest, *feature_shape]`` and ``w [*pop, d]``."""
        _, sigma, g_mu, g_sigma = self.actor_network.mean_std_gradients(observation)
        dtype = self.w.dtype
        g_mu, g_sigma, sigma = g_mu.to(dtype), g_sigma.to(dtype), sigma.to(dtype)
        if sigma.shape == (*g_mu.shape[:-1], 1):
            sigma = sigma.squeeze(-1)
        npop = len(self.actor_network.population_shape)
        w = w.reshape(*w.shape[:-1], *([1] * (g_mu.ndim - 1 - npop)), -1)
        a = (g_mu * g_mu).sum(-1)
        c = (g_mu * g_sigma).sum(-1)
        e = (g_sigma * g_sigma).sum(-1)
        num = 4.0 * c * (g_mu * w).sum(-1) + (2.0 * a + 8.0 * e) * (g_sigma * w).sum(-1)
        den = sigma * (a + 2.0 * e)
        return torch.where(den > 0, num / torch.where(den > 0, den, 1.0), 0.0)

    def criterion(self) -> torch.Tensor:
        """ĉ(π) ``[*pop]``: mean |B̂(s_t)| over the steps since :meth:`reset_criterion` (NaN
        before any; no host read)."""
        count = self.criterion_count
        return torch.where(count > 0, self.criterion_sum / count, math.nan)

    #: the trace buffers a checkpoint may resize (the chain dims of the slice that saved it)
    _traces = ("z_w", "z_b")

    # ----- recursion ---------------------------------------------------------------------------
    def prepare(self, chains: torch.Size) -> None:
        """NTDLoss's, plus the baseline trace z_b ``[*pop, *rest, e]`` and the constants of
        :meth:`_gradient_step` (once per slice, not per step)."""
        want = (*chains, self.b.shape[-1])
        if self.z_b.shape != want:
            if int(self.steps) != 0:
                raise ValueError(
                    f"{self.tensor_keys.observation}: the chain shape changed from "
                    f"{tuple(self.z_b.shape[:-1])} to {tuple(want[:-1])} after "
                    f"{int(self.steps)} steps"
                )
            self.z_b = torch.zeros(want, dtype=self.w.dtype, device=self.w.device)
        super().prepare(chains)
        dd = self.__dict__  # plain attributes: LossModule's __getattr__ is slow per step
        dd["_nrest_b"] = len(chains) - len(self.actor_network.population_shape)
        dd["_gl_b"] = self.gamma * self.lam_b
        dd["_b_gain"] = self._modules.get("baseline_gain_monitor")

    def _b_view(self, b: torch.Tensor) -> torch.Tensor:
        """b ``[*pop, e]`` broadcast against ``[*pop, *rest, e]``."""
        nrest = self.__dict__["_nrest_b"]
        return b if nrest == 0 else b.reshape(*b.shape[:-1], *([1] * nrest), -1)

    def _gradient_step(
        self,
        psi_t: torch.Tensor,
        delta_v: torch.Tensor,
        gl: float,
        obs_t: torch.Tensor | None = None,
        next_obs_t: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Steps 3–7 of the module docstring; ŵ's own recursion is NTDLoss's, run on the
        regressand δ_v − B̂(s_t). B̂ is evaluated with b before its update, so
        δ_b = δ_w + γλ_b B̂(s_{t+1})."""
        bufs, dd = self._buffers, self.__dict__
        b, z_b = bufs["b"], bufs["z_b"]
        fmap = self.feature_map
        phi, phi_next = obs_t, next_obs_t
        if fmap is not None:
            phi, phi_next = fmap(phi), fmap(phi_next)
        if phi.dtype != b.dtype:
            phi, phi_next = phi.to(b.dtype), phi_next.to(b.dtype)
        bv = self._b_view(b)
        b_now, b_next = (phi * bv).sum(-1), (phi_next * bv).sum(-1)
        glb = dd["_gl_b"]
        if self.b2_mode == "analytic":
            b2 = self.analytic_b2(obs_t, bufs["w"])
            delta_w = super()._gradient_step(psi_t, delta_v - (b_now - b2), gl)
            delta_b = delta_v - b_now
        else:
            b2 = None
            delta_w = super()._gradient_step(psi_t, delta_v - b_now, gl)
            delta_b = delta_w
        if glb != 0.0:
            delta_b = delta_b + glb * b_next
            z_b.mul_(glb).addcmul_((psi_t * psi_t).sum(-1, keepdim=True), phi)
        else:
            torch.mul((psi_t * psi_t).sum(-1, keepdim=True), phi, out=z_b)
        if self.alpha_b != 0.0:
            mon = dd["_b_gain"]
            if mon is not None:  # max_gain: α_b·|φ(s_t)ᵀz_b| ≤ max_gain (torchrl_nsg._lms)
                rate = mon.rate(self.alpha_b, phi, z_b, self._npop).unsqueeze(-1)
                b.add_(self._mean(delta_b.unsqueeze(-1) * z_b, 1).mul_(rate))
            elif dd["_nrest_b"] == 0:
                b.addcmul_(delta_b.unsqueeze(-1), z_b, value=self.alpha_b)
            else:
                b.add_(self.alpha_b * self._mean(delta_b.unsqueeze(-1) * z_b, 1))
            bv = self._b_view(b)
        B = (phi * bv).sum(-1)
        if b2 is not None:
            B = B - b2
        B = B.abs()
        bufs["criterion_sum"].add_(B if dd["_nrest_b"] == 0 else self._mean(B, 0))
        bufs["criterion_count"].add_(1)
        return delta_w

    def _reset_chains(self, mask: torch.Tensor) -> None:
        super()._reset_chains(mask)
        if host_any(mask):
            self.z_b.mul_((~mask).unsqueeze(-1).to(self.z_b.dtype))

    def _outputs(self, step_outputs: list, updated: bool) -> dict:
        """NTDLoss's outputs, plus ``baseline_criterion`` and ``baseline_parameter``."""
        out = super()._outputs(step_outputs, updated)
        out["baseline_criterion"] = self.criterion()
        out["baseline_parameter"] = self.b.detach().clone()
        return out
