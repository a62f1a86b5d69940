"""Policies for finite action sets with analytic scores.

Both policies are TorchRL actors (``TensorDictModuleBase``: reads ``observation``, writes
``action`` and ``action_log_prob``) and also give the tables the exact layer needs:
``pi[..., S, A]`` and ``score[..., S, A, n]`` = ∇θ ln π(a|s).

**Populations.** ``theta`` has shape ``[*population, n]``: each leading index is an independent
learner with its own θ. An actor input of batch shape ``[*population, *rest]`` (e.g. ``[N]`` for N
chains, ``[N, T]`` for a collected slice) is matched to the learners by its leading dims; with an
empty population (``population_shape=()``) any batch shape works and the policy is an ordinary
TorchRL actor. Tables (:meth:`table`) broadcast θ ``[*pop, 1, n]`` against features ``[..., S, n]``.

**Non-finite observations.** The TorchRL face (:meth:`~FinitePolicy.forward`,
:meth:`~FinitePolicy.log_prob`, :meth:`~FinitePolicy.probs`) refuses an observation with a NaN or
infinite entry (a ValueError naming the observation key; one host read per call). The per-step
face (:meth:`~FinitePolicy.sample`, :meth:`~FinitePolicy.sample_with_score`) and
:meth:`~FinitePolicy.score` (which the losses call on a collected slice) read nothing back: a
non-finite observation of one chain gives a non-finite score ψ for that chain only, and the
losses and :func:`torchrl_nsg.training.run_online` flag that learner ``diverged`` while the others
go on unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType
from tensordict.nn.probabilistic import interaction_type
from torch import nn

from torchrl_nsg._validation import (
    check_action_tensor,
    check_finite_tensor,
    check_int,
    check_shape,
    initial_tensor,
    tensordict_entry,
)
from torchrl_nsg.modules.score_policy import ScorePolicy

__all__ = ["FinitePolicy", "SigmoidPolicy", "SoftmaxPolicy"]


def _uniform_like(t: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Uniforms in [0, 1) of ``t``'s shape, dtype and device, the same numbers as
    ``torch.rand(t.shape, dtype=t.dtype, device=t.device, generator=generator)`` (which is an
    empty contiguous tensor filled by ``uniform_``) without parsing a shape."""
    return torch.empty_like(t, memory_format=torch.contiguous_format).uniform_(generator=generator)


class FinitePolicy(ScorePolicy):
    """Base class: a linear-in-θ policy over ``n_actions`` actions with analytic scores
    (a :class:`~torchrl_nsg.modules.ScorePolicy` with d = ``n_features`` parameters).

    Subclasses implement :meth:`log_probs` ``[*batch, A]`` and :meth:`scores` ``[*batch, A, n]``
    for features of shape ``[*batch, *feature_shape]``.
    """

    n_actions: int
    feature_shape: tuple[int, ...]

    def __init__(
        self,
        n_features: int,
        *,
        population_shape: Sequence[int] = (),
        theta0: torch.Tensor | None = None,
        dtype: torch.dtype = torch.float64,
        observation_key: str = "observation",
        action_key: str = "action",
        log_prob_key: str = "action_log_prob",
    ) -> None:
        super().__init__()
        self.n_features = check_int("n_features", n_features, 1, strict=False)
        self.population_shape = check_shape("population_shape", population_shape)
        shape = (*self.population_shape, self.n_features)
        if theta0 is None:
            theta = torch.zeros(shape, dtype=dtype)
        else:
            theta = initial_tensor("theta0", theta0, shape, dtype, match_last=True)
        self.theta = nn.Parameter(theta)
        #: ``[*population, *feature_shape]``: the observation shape of one chain per learner,
        #: whose θ needs no reshape (the per-step path's shape, checked by one comparison)
        self._chain_shape = torch.Size((*self.population_shape, *self.feature_shape))
        self.observation_key = observation_key
        self.action_key = action_key
        self.log_prob_key = log_prob_key
        self.in_keys = [observation_key]
        self.out_keys = [action_key, log_prob_key]

    # ----- to be implemented by subclasses -------------------------------------------------
    def log_probs(self, features: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        raise NotImplementedError

    def scores(self, features: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        raise NotImplementedError

    # ----- helpers ---------------------------------------------------------------------------
    def _theta_for(
        self, features: torch.Tensor, table: bool = False, theta: torch.Tensor | None = None
    ) -> torch.Tensor:
        """θ (or the given ``theta[*pop, n]``) reshaped to broadcast against
        ``features[*batch, *feature_shape]``."""
        theta = self._parameters["theta"] if theta is None else theta
        if not table and features.shape == self._chain_shape:
            return theta  # one chain per learner (the checks below would all pass)
        nb = features.ndim - len(self.feature_shape)  # number of batch dims of the input
        if features.shape[nb:] != torch.Size(self.feature_shape):
            raise ValueError(
                f"{self.observation_key}: expected trailing feature shape {self.feature_shape}, "
                f"got {tuple(features.shape)}"
            )
        npop = len(self.population_shape)
        if nb == npop and not table:
            if features.shape[:nb] != self.population_shape:
                raise ValueError(
                    f"{self.observation_key}: batch shape {tuple(features.shape[:nb])} must be "
                    f"the population shape {tuple(self.population_shape)}"
                )
            return theta
        if table:
            # features [..., S, *feature_shape]; θ [*pop, n] -> [*pop, 1, n]
            if nb < 1:
                raise ValueError(
                    f"features: expected a table [..., S, *{self.feature_shape}], "
                    f"got {tuple(features.shape)}"
                )
            try:
                torch.broadcast_shapes(features.shape[: nb - 1], self.population_shape)
            except RuntimeError:
                raise ValueError(
                    f"features: leading dims {tuple(features.shape[: nb - 1])} of the table do "
                    f"not broadcast with the population shape {tuple(self.population_shape)}"
                ) from None
            return theta.unsqueeze(-2)
        if npop == 0:
            return theta
        batch = features.shape[:nb]
        if batch[:npop] != self.population_shape:
            raise ValueError(
                f"{self.observation_key}: batch shape {tuple(batch)} must start with the "
                f"population shape {tuple(self.population_shape)}"
            )
        return theta.reshape(*self.population_shape, *([1] * (nb - npop)), self.n_features)

    def _check_finite(self, features: torch.Tensor) -> None:
        """Refuse a floating observation with a NaN or infinite entry, naming the observation
        key (the TorchRL face only: one host read; integer features are always finite)."""
        if torch.is_tensor(features) and features.is_floating_point():
            check_finite_tensor(str(self.observation_key), features)

    def probs(self, features: torch.Tensor) -> torch.Tensor:
        """π(·|s) ``[*batch, A]``.

        Actor-style input: ``features[*population, *rest, *feature_shape]``; a NaN or infinite
        entry is refused (a ValueError naming the observation key).
        """
        theta = self._theta_for(features)
        self._check_finite(features)
        return self.log_probs(features, theta).exp()

    def _action_index(self, action: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        """``action`` ``[*batch]`` as int64 indices: the shape is checked (free); a floating
        tensor must hold integers (one host sync; 1.7 is refused, not truncated); the range
        ``[0, A)`` is checked by the gather itself (see :meth:`_gather`)."""
        if not torch.is_tensor(action):
            raise ValueError(f"action: expected a tensor of indices, got {type(action).__name__}")
        if action.shape != batch:
            raise ValueError(
                f"action: expected shape {tuple(batch)} (the batch dims of the features), got "
                f"{tuple(action.shape)}"
            )
        if action.is_floating_point() or action.dtype == torch.bool or action.is_complex():
            return check_action_tensor("action", action, self.n_actions)
        return action.long()

    def _gather(self, t: torch.Tensor, dim: int, idx: torch.Tensor) -> torch.Tensor:
        """``torch.gather`` whose index-out-of-range error (CPU) is a ValueError naming
        ``action``; no extra work on the normal path."""
        try:
            return torch.gather(t, dim, idx)
        except RuntimeError as err:
            if "out of bounds" not in str(err):
                raise
            raise ValueError(f"action: entries must lie in [0, {self.n_actions}) ({err})") from None

    def log_prob(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """ln π(a|s) ``[*batch]`` (actor-style input; ``action`` ``[*batch]`` integer indices in
        ``[0, A)``, else a ValueError naming ``action``; an observation with a NaN or infinite
        entry is refused naming the observation key)."""
        theta = self._theta_for(features)
        self._check_finite(features)
        lp = self.log_probs(features, theta)
        a = self._action_index(action, lp.shape[:-1])
        return self._gather(lp, -1, a.unsqueeze(-1)).squeeze(-1)

    def score(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """ψ = ∇θ ln π(a|s) ``[*batch, n]`` for the taken actions (actor-style input; ``action``
        ``[*batch]`` integer indices in ``[0, A)``, else a ValueError naming ``action``). The
        observation's values are not read back: a non-finite entry gives a non-finite ψ for
        that chain only (contained per learner by the losses, see the module docstring)."""
        sc = self.scores(features, self._theta_for(features))
        a = self._action_index(action, sc.shape[:-2])
        idx = a[..., None, None].expand(*a.shape, 1, self.n_features)
        return self._gather(sc, -2, idx).squeeze(-2)

    def table(
        self, features: torch.Tensor, theta: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(pi[..., S, A], score[..., S, A, n])`` for a feature table ``[..., S, *feature_shape]``
        (for :func:`torchrl_nsg.exact.analyze`); differentiable in θ. ``theta`` (``[*pop, n]``)
        replaces the module's parameter when given."""
        theta = self._theta_for(features, table=True, theta=theta)
        return self.log_probs(features, theta).exp(), self.scores(features, theta)

    def sample(
        self,
        observation: torch.Tensor,
        generator: torch.Generator | None = None,
        uniform: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Draw a ~ π(·|s) ``[*batch]`` (long) for ``observation [*pop, *rest, *feature_shape]``
        by inverting the CDF with one uniform per chain from ``generator`` (``None``: torch's
        global RNG, the draw :meth:`forward` makes), or the given ``uniform [*batch]`` in
        [0, 1) (no draw at all). No TensorDict, no checks beyond the feature shape: the
        per-step path of :func:`torchrl_nsg.training.run_online` (a non-finite observation is
        not read back: it is contained per learner, see the module docstring)."""
        lp = self.log_probs(observation, self._theta_for(observation))
        return self._draw(lp, generator, uniform)

    def sample_with_score(
        self,
        observation: torch.Tensor,
        generator: torch.Generator | None = None,
        uniform: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(a, ψ)``: a ~ π(·|s) as :meth:`sample` draws it (``uniform``: as there) and
        ψ = ∇θ ln π(a|s) ``[*batch, n]`` (equal to :meth:`score` of the drawn action)."""
        a = self.sample(observation, generator, uniform)
        return a, self.score(observation, a)

    @staticmethod
    def _draw(
        lp: torch.Tensor, generator: torch.Generator | None, u: torch.Tensor | None = None
    ) -> torch.Tensor:
        if u is None:
            u = _uniform_like(lp[..., 0], generator)
        cdf = lp.exp().cumsum(-1)
        return (u.unsqueeze(-1) > cdf[..., :-1]).sum(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Sample ``action`` ~ π(·|observation) (long, ``[*batch]``) and write it with its
        ``action_log_prob``. Under ``tensordict.nn.set_interaction_type`` with ``MODE``,
        ``DETERMINISTIC``, ``MEDIAN`` or ``MEAN`` (no mean exists on a finite action set) the
        action is the most probable one; otherwise (``RANDOM`` or unset) it is sampled with the
        global torch RNG. A missing observation entry, or one with a NaN or infinite entry, is
        refused (a ValueError naming the observation key) rather than acted on."""
        features = tensordict_entry(tensordict, self.observation_key)
        theta = self._theta_for(features)
        self._check_finite(features)
        lp = self.log_probs(features, theta)
        itype = interaction_type()
        if itype in (
            InteractionType.MODE,
            InteractionType.DETERMINISTIC,
            InteractionType.MEDIAN,
            InteractionType.MEAN,
        ):
            action = lp.argmax(-1)
        else:
            action = self._draw(lp, None)
        tensordict.set(self.action_key, action)
        tensordict.set(self.log_prob_key, torch.gather(lp, -1, action.unsqueeze(-1)).squeeze(-1))
        return tensordict


class SigmoidPolicy(FinitePolicy):
    """Two-action sigmoid policy π(a₀|s) = σ(θᵀφ(s)), π(a₁|s) = 1 − σ(θᵀφ(s)).

    Features ``φ(s)`` have shape ``[n]``. Scores: ψ(s, a₀) = (1 − π(a₀|s)) φ(s) and
    ψ(s, a₁) = −π(a₀|s) φ(s). This is the thesis's policy for every finite MDP (ch. 3, 4, 5).

    Examples:
        >>> import torch
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> policy = SigmoidPolicy(2, theta0=torch.tensor([1.4, -2.2], dtype=torch.float64))
        >>> phi = torch.eye(2, dtype=torch.float64)  # one-hot features of 2 states
        >>> pi, psi = policy.table(phi)  # π [S, A], ψ [S, A, d] for the exact layer
        >>> pi.shape, psi.shape, [round(p, 4) for p in pi[:, 0].tolist()]  # π(a₀|s) = σ(θ_s)
        (torch.Size([2, 2]), torch.Size([2, 2, 2]), [0.8022, 0.0998])
        >>> a, psi = policy.sample_with_score(phi, torch.Generator().manual_seed(0))
        >>> a.tolist(), psi.shape
        ([1, 1], torch.Size([2, 2]))
    """

    n_actions = 2

    def __init__(self, n_features: int, **kwargs) -> None:
        self.feature_shape = (int(n_features),)
        super().__init__(n_features, **kwargs)

    def logits(self, features: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """θᵀφ(s) ``[*batch]`` — the log-odds ln(π(a₀|s)/π(a₁|s))."""
        if theta is None:
            theta = self._theta_for(features)
        return (features * theta).sum(-1)

    def log_probs(self, features: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        u = self.logits(features, theta)
        return torch.stack([nn.functional.logsigmoid(u), nn.functional.logsigmoid(-u)], -1)

    def sample_with_score(
        self,
        observation: torch.Tensor,
        generator: torch.Generator | None = None,
        uniform: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One logit evaluation for both: a = 1 iff U > π(a₀|s) (the draw of
        :meth:`FinitePolicy.sample`, bit for bit; U is ``uniform [*batch]`` when given) and
        ψ = (1[a=0] − π(a₀|s)) φ(s), written as σ(−u)φ or −σ(u)φ like :meth:`scores`."""
        u = self.logits(observation)
        p0 = nn.functional.logsigmoid(u).exp_()
        if uniform is None:  # the draw of torch.rand(u.shape, dtype=u.dtype, ...), parsed faster
            uniform = _uniform_like(u, generator)
        a = uniform > p0
        # −σ(u) and σ(−u), each computed in the tensor it allocates
        coef = torch.where(a, torch.sigmoid(u).neg_(), torch.neg(u).sigmoid_())
        return a.long(), coef.unsqueeze(-1) * observation

    def scores(self, features: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        u = self.logits(features, theta)
        f = features.expand(*u.shape, self.n_features).unsqueeze(-2)  # [*batch, 1, n]
        # 1 - π(a₀|s) as σ(-u): keeps its relative accuracy when the policy saturates
        coef = torch.stack([torch.sigmoid(-u), -torch.sigmoid(u)], -1).unsqueeze(
            -1
        )  # [*batch, 2, 1]
        return coef * f


class SoftmaxPolicy(FinitePolicy):
    """Softmax (Gibbs) policy on per-action features: π(a|s) ∝ exp(θᵀφ(s, a)).

    Features ``φ(s, ·)`` have shape ``[A, n]``; ψ(s, a) = φ(s, a) − Σ_b π(b|s) φ(s, b).

    Examples:
        >>> import torch
        >>> from torchrl_nsg.modules import SoftmaxPolicy
        >>> policy = SoftmaxPolicy(3, 2, population_shape=(4,))  # 4 learners, 3 actions, θ ∈ ℝ²
        >>> g = torch.Generator().manual_seed(0)
        >>> phi = torch.randn(4, 5, 3, 2, dtype=torch.float64, generator=g)  # 5 states per learner
        >>> a, psi = policy.sample_with_score(phi, g)
        >>> a.shape, psi.shape, round(policy.probs(phi)[0, 0, 0].item(), 4)  # θ0 = 0: uniform
        (torch.Size([4, 5]), torch.Size([4, 5, 2]), 0.3333)
    """

    def __init__(self, n_actions: int, n_features: int, **kwargs) -> None:
        self.n_actions = check_int("n_actions", n_actions, 2, strict=False)
        self.feature_shape = (self.n_actions, int(n_features))
        super().__init__(n_features, **kwargs)

    def _theta_for(
        self, features: torch.Tensor, table: bool = False, theta: torch.Tensor | None = None
    ) -> torch.Tensor:
        # one more feature dim (actions) than the sigmoid case: θ [.., n] -> [.., 1, n]
        return super()._theta_for(features, table, theta).unsqueeze(-2)

    def log_probs(self, features: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        if theta is None:
            theta = self._theta_for(features)
        return torch.log_softmax((features * theta).sum(-1), -1)

    def scores(self, features: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        p = self.log_probs(features, theta).exp()  # [*batch, A]
        mean = (p.unsqueeze(-1) * features).sum(-2, keepdim=True)
        return features - mean
