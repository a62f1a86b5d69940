"""The thesis's finite MDPs as tensors.

Every generator returns a :class:`FiniteMDP` with ``P[..., S, A, S]``, ``R[..., S, A, S]``, a
feature table ``features[..., S, n]`` for the two-action sigmoid policy π(a₀|s) = σ(θᵀφ(s)) and,
where the thesis gives one, the initial parameter ``theta0[..., n]``. Action 0 is always the action
whose probability is σ(θᵀφ(s)). Random generators take a ``torch.Generator`` and a ``batch_shape``
(many independent MDPs at once, e.g. one per learner of a population). All tensors are float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from torchrl_nsg._validation import check_in_range, check_int, check_positive, check_shape

__all__ = [
    "GENERATORS",
    "FiniteMDP",
    "gamma_trap_three_state",
    "kakade_two_state",
    "make_mdp",
    "random_mdp",
    "redundant_features",
    "redundant_theta0",
    "three_state",
    "torus",
]

DTYPE = torch.float64


@dataclass
class FiniteMDP:
    """A finite MDP (possibly a batch of them) with the features of its policy.

    Attributes:
        P: ``[..., S, A, S]`` transition probabilities.
        R: ``[..., S, A, S]`` rewards r(s, a, s').
        features: ``[..., S, n]`` state features φ(s).
        theta0: ``[..., n]`` initial policy parameter, or ``None``.
        name: generator name.
        info: extra generator outputs (e.g. ``c`` and ``q`` of the γ-trap MDP, reward range).
    """

    P: torch.Tensor
    R: torch.Tensor
    features: torch.Tensor
    theta0: torch.Tensor | None = None
    name: str = "finite_mdp"
    info: dict = field(default_factory=dict)

    @property
    def n_states(self) -> int:
        return self.P.shape[-1]

    @property
    def n_actions(self) -> int:
        return self.P.shape[-2]

    @property
    def n_features(self) -> int:
        return self.features.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        return self.P.shape[:-3]

    def repeat(self, k: int) -> FiniteMDP:
        """``k`` copies of a batch ``[M]`` of MDPs as one batch ``[k·M]``, copy-major (MDP ``m``
        of copy ``j`` is entry ``j·M + m``): the layout of a population that runs ``k``
        hyper-parameter values on the same MDPs.

        >>> from torchrl_nsg.envs.generators import random_mdp
        >>> random_mdp(3, batch_shape=4, normalize=False).repeat(5).P.shape
        torch.Size([20, 3, 2, 3])
        """
        if len(self.batch_shape) != 1:
            raise ValueError(f"repeat: expected a batch [M] of MDPs, got batch {self.batch_shape}")

        def rep(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.repeat(k, *([1] * (x.ndim - 1)))

        return FiniteMDP(
            rep(self.P), rep(self.R), rep(self.features), rep(self.theta0), self.name,
            dict(self.info),
        )  # fmt: skip


def _batch(batch_shape: Sequence[int] | int) -> tuple[int, ...]:
    return tuple(check_shape("batch_shape", batch_shape, allow_int=True))


def _check_states(n_states: int, minimum: int = 2) -> int:
    return check_int("n_states", n_states, minimum, strict=False)


def _check_q_range(q_range) -> tuple[float, float]:
    try:
        lo, hi = q_range
    except (TypeError, ValueError):
        raise ValueError(f"q_range: expected a pair (low, high), got {q_range!r}") from None
    lo = check_in_range("q_range[0]", lo, 0.0, 1.0)
    hi = check_in_range("q_range[1]", hi, lo, 1.0)
    return lo, hi


def _uniform(gen, shape, low, high):
    return torch.rand(shape, generator=gen, dtype=DTYPE) * (high - low) + low


def kakade_two_state() -> FiniteMDP:
    """Kakade's (2002) two-state MDP (thesis fig 3.2, fig 5.1).

    Action 0 = *self* (stay), action 1 = *cross* (switch), deterministic. Rewards (the reading
    of docs/design.md#kakade-two-state-mdp, the one that produces the plateau): self at s₁
    (index 0) pays 1, self at s₂ (index 1) pays 2, cross pays 0. One-hot features,
    θ0 = [1.4, −2.2], so π(self|s) = σ(θ_s) and d(θ0) ≈ (0.82, 0.18): the reward-2 self-loop
    sits on the rare state. The optimum R = 2 has θ₁ small and θ₂ large.
    """
    P = torch.zeros(2, 2, 2, dtype=DTYPE)
    P[0, 0, 0] = P[1, 0, 1] = 1.0  # self
    P[0, 1, 1] = P[1, 1, 0] = 1.0  # cross
    R = torch.zeros(2, 2, 2, dtype=DTYPE)
    R[0, 0, 0] = 1.0
    R[1, 0, 1] = 2.0
    return FiniteMDP(
        P=P,
        R=R,
        features=torch.eye(2, dtype=DTYPE),
        theta0=torch.tensor([1.4, -2.2], dtype=DTYPE),
        name="kakade_two_state",
        info={"reward_min": 0.0, "reward_max": 2.0},
    )


def redundant_features(n_runs: int, n: int, generator: torch.Generator) -> torch.Tensor:
    """Figs 3.4/3.5's redundant features of Kakade's two states, φ(s₁), φ(s₂) per run
    ``[n_runs, 2, n]``: elements U[0, 1], then each vector normalized to unit length (thesis
    ch. 3.2.5)."""
    phi = torch.rand(n_runs, 2, n, generator=generator, dtype=DTYPE)
    return phi / phi.norm(dim=-1, keepdim=True)


def redundant_theta0(features: torch.Tensor, logits: Sequence[float] = (1.4, -2.2)) -> torch.Tensor:
    """The minimum-norm θ0 ``[N, n]`` with θ0ᵀφ(sᵢ) = ``logits`` for ``features [N, 2, n]``:
    θ0 = Φᵀ(ΦΦᵀ)⁻¹u, so every run starts from fig 3.2's policy (docs/design.md, *Success
    criterion with redundant features*).

    Examples:
        >>> phi = redundant_features(3, 5, torch.Generator().manual_seed(0))
        >>> u = (phi @ redundant_theta0(phi).unsqueeze(-1)).squeeze(-1)
        >>> torch.allclose(u, torch.tensor([1.4, -2.2], dtype=u.dtype).expand(3, 2))
        True
    """
    u = torch.tensor(logits, dtype=features.dtype).expand(features.shape[0], 2)
    gram = features @ features.transpose(-1, -2)  # [N, 2, 2]
    return (features.transpose(-1, -2) @ torch.linalg.solve(gram, u).unsqueeze(-1)).squeeze(-1)


def three_state() -> FiniteMDP:
    """The three-state MDP with an inadequate policy (tables 3.5/3.6, fig 3.10).

    Transitions as table 3.5 (rows S1–S3, actions A1 = index 0, A2 = index 1). Rewards belong to
    states: r(S1) = 1, r(S2) = 0, r(S3) = 2, taken as the reward of the state the action is taken
    in, r(s, a, s') = r(s) (the stationary average is the same under the r(s') reading, so R(θ) and
    ∇R do not depend on the choice). Features φ(S1) = [1, .1], φ(S2) = [1, 1], φ(S3) = [1, 10];
    π(A1|s) = σ(θᵀφ(s)). At θ = 0: d = (16, 11, 8)/35 and R = 32/35. θ0 = 0 (the thesis's fig 3.10
    starts its trajectories from several points; pass your own).
    """
    P = torch.tensor(
        [
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            [[0.2, 0.2, 0.6], [0.6, 0.2, 0.2]],
            [[0.8, 0.1, 0.1], [0.1, 0.1, 0.8]],
        ],
        dtype=DTYPE,
    )
    r = torch.tensor([1.0, 0.0, 2.0], dtype=DTYPE)
    R = r[:, None, None].expand(3, 2, 3).clone()
    features = torch.tensor([[1.0, 0.1], [1.0, 1.0], [1.0, 10.0]], dtype=DTYPE)
    return FiniteMDP(P, R, features, torch.zeros(2, dtype=DTYPE), name="three_state")


def _torus_transitions(q: torch.Tensor) -> torch.Tensor:
    """One-dimensional torus (ch. 4.4): action 0 = R, action 1 = L. ``q[..., S]`` -> P."""
    S = q.shape[-1]
    idx = torch.arange(S)
    P = torch.zeros(*q.shape, 2, S, dtype=DTYPE)
    side = (1.0 - q) / 2.0
    right, left = (idx + 1) % S, (idx - 1) % S
    # action R: s+1 w.p. q, s and s-1 w.p. (1-q)/2 each; action L mirrored
    P[..., idx, 0, right] += q
    P[..., idx, 0, idx] += side
    P[..., idx, 0, left] += side
    P[..., idx, 1, left] += q
    P[..., idx, 1, idx] += side
    P[..., idx, 1, right] += side
    return P


def torus(
    n_states: int,
    *,
    n_features: int | None = None,
    batch_shape: Sequence[int] | int = (),
    q_range: tuple[float, float] = (0.7, 1.0),
    theta_std: float = 0.5,
    generator: torch.Generator | None = None,
) -> FiniteMDP:
    """The stochastic one-dimensional torus grid-world of ch. 4.4.

    Actions: 0 = R (s → s+1 w.p. q_s), 1 = L (s → s−1 w.p. q_s); the other two moves (stay and
    the opposite neighbour) get (1 − q_s)/2 each; q_s ~ U(q_range). The thesis writes
    π(L|s) = 1/(1 + exp(θᵀφ(s))), i.e. π(R|s) = σ(θᵀφ(s)) — action 0. Features φ(s) ~ N(0, 1) of
    dimension ``n_features`` (default |S|; fig 4.1C uses |S| − 1), θ0 ~ N(0, theta_std²).

    The thesis gives no reward for this task (fig 4.1 only estimates the LSD). We choose a goal
    reward: r(s, a, s') = 1 when s' is state 0 and 0 otherwise, so R(θ) = d(0) and the PG
    pushes probability mass towards state 0.

    Raises:
        ValueError: ``n_states < 3``, ``q_range`` not within [0, 1] or decreasing, or
            ``q_range = (1, 1)`` with an even number of states (every move is ±1: periodic).
    """
    S = _check_states(n_states, 3)
    n = S if n_features is None else check_int("n_features", n_features, 1, strict=False)
    lo, hi = _check_q_range(q_range)
    if lo == 1.0 and S % 2 == 0:
        # q_s = 1 everywhere: every move is ±1, so the chain alternates between even and odd states
        raise ValueError(
            f"q_range: q = 1 everywhere makes the {S}-state torus periodic (even |S|); "
            "use a low end below 1"
        )
    check_positive("theta_std", theta_std, allow_zero=True)
    batch = _batch(batch_shape)
    q = _uniform(generator, (*batch, S), lo, hi)
    P = _torus_transitions(q)
    R = torch.zeros_like(P)
    R[..., 0] = 1.0
    features = torch.randn((*batch, S, n), generator=generator, dtype=DTYPE)
    theta0 = theta_std * torch.randn((*batch, n), generator=generator, dtype=DTYPE)
    return FiniteMDP(P, R, features, theta0, name="torus", info={"q": q})


def random_mdp(
    n_states: int,
    *,
    batch_shape: Sequence[int] | int = (),
    generator: torch.Generator | None = None,
    normalize: bool = True,
) -> FiniteMDP:
    """Random ergodic MDPs with |A| = 2 (ch. 5.5.1).

    For each (i, a): q₁ = 1/(1 + exp(U(−10, 10))), q₂ = (1 − q₁)/(1 + exp(U(−10, 10))), a jump
    target j ~ U{1..|S|}; action 0 (l) moves to i+1 w.p. q₁, action 1 (m) to i−1 w.p. q₁, both
    stay w.p. q₂, and the remaining 1 − q₁ − q₂ goes to j (on a ring). Since q₁, q₂ > 0 the chain
    is ergodic under every stochastic policy. Rewards r(s, a, s') ~ N(0, 1), then (``normalize``)
    affinely rescaled so that min_θ R(θ) = 0 and max_θ R(θ) = 1, computed exactly by
    :func:`torchrl_nsg.exact.reward_range`. Features ψ(i) ∈ R^|S| ~ N(0, 1), θ0 ~ N(0, 1).
    """
    from torchrl_nsg.exact import reward_range

    S = _check_states(n_states, 2)
    batch = _batch(batch_shape)
    shape = (*batch, S, 2)
    q1 = torch.sigmoid(-_uniform(generator, shape, -10.0, 10.0))
    q2 = (1.0 - q1) * torch.sigmoid(-_uniform(generator, shape, -10.0, 10.0))
    j = torch.randint(0, S, shape, generator=generator)
    idx = torch.arange(S)
    P = torch.zeros(*shape, S, dtype=DTYPE)
    P[..., idx, 0, (idx + 1) % S] += q1[..., 0]
    P[..., idx, 1, (idx - 1) % S] += q1[..., 1]
    P[..., idx, 0, idx] += q2[..., 0]
    P[..., idx, 1, idx] += q2[..., 1]
    P.scatter_add_(-1, j.unsqueeze(-1), (1.0 - q1 - q2).unsqueeze(-1))
    R = torch.randn((*shape, S), generator=generator, dtype=DTYPE)
    info: dict = {}
    if normalize:
        lo, hi = reward_range(P, R)
        R = (R - lo[..., None, None, None]) / (hi - lo)[..., None, None, None]
        info.update(reward_min=0.0, reward_max=1.0)
    features = torch.randn((*batch, S, S), generator=generator, dtype=DTYPE)
    theta0 = torch.randn((*batch, S), generator=generator, dtype=DTYPE)
    return FiniteMDP(P, R, features, theta0, name="random_mdp", info=info)


def gamma_trap_three_state(
    c: float | torch.Tensor | None = None,
    *,
    batch_shape: Sequence[int] | int = (),
    q_range: tuple[float, float] = (0.95, 1.0),
    theta_std: float = 0.5,
    generator: torch.Generator | None = None,
) -> FiniteMDP:
    """The 3-state MDP of fig 4.2, where a discounted method needs γ² + γ > 2c/(2 − c).

    Reconstruction (see docs/design.md#gamma-trap-mdp): the 3-state torus of :func:`torus`
    (q_s ~ U(q_range)), with
    rewards on directed edges 0→1: −c, 1→2: +2, 2→0: −c, each reverse edge the negative
    (1→0: +c, 2→1: −2, 0→2: +c), self-loops 0, all divided by Z(c) so that max_θ R(θ) = 1. Moving
    R (action 0) everywhere earns (2 − 2c)/3 per step before normalization and is optimal, but its
    first step from state 0 costs c while L pays c at once: with γ² + γ < 2c/(2 − c) the
    discounted values prefer L at state 0 (shown with :func:`torchrl_nsg.exact.discounted`).
    c ~ U[0.95, 1) when not given; features ~ N(0, 1) (3 × 3), θ0 ~ N(0, theta_std²).
    """
    from torchrl_nsg.exact import reward_range

    batch = _batch(batch_shape)
    lo, hi = _check_q_range(q_range)
    check_positive("theta_std", theta_std, allow_zero=True)
    if c is None:
        c = _uniform(generator, batch, 0.95, 1.0)
    try:
        c = torch.as_tensor(c, dtype=DTYPE).expand(batch).clone()
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(
            f"c: expected a number or a tensor broadcastable to batch_shape {batch}, got {c!r}"
        ) from None
    if not ((c > 0) & (c < 1)).all():
        raise ValueError(f"c: must lie in (0, 1), got {c}")
    q = _uniform(generator, (*batch, 3), lo, hi)
    P = _torus_transitions(q)
    edge = torch.zeros(*batch, 3, 3, dtype=DTYPE)  # reward of moving s -> s'
    edge[..., 0, 1], edge[..., 1, 2], edge[..., 2, 0] = -c, 2.0, -c
    edge = edge - edge.transpose(-1, -2)
    R = edge.unsqueeze(-2).expand(*batch, 3, 2, 3).clone()
    _, Z = reward_range(P, R, method="enumerate")
    R = R / Z[..., None, None, None]
    features = torch.randn((*batch, 3, 3), generator=generator, dtype=DTYPE)
    theta0 = theta_std * torch.randn((*batch, 3), generator=generator, dtype=DTYPE)
    return FiniteMDP(
        P, R, features, theta0, name="gamma_trap_three_state", info={"c": c, "q": q, "Z": Z}
    )


#: the thesis MDPs by name: generator name -> the function that builds it (what :func:`make_mdp`
#: dispatches on; the gymnasium env reads a task's keywords from it).
GENERATORS = {
    "kakade_two_state": kakade_two_state,
    "three_state": three_state,
    "torus": torus,
    "random_mdp": random_mdp,
    "gamma_trap_three_state": gamma_trap_three_state,
}


def make_mdp(name: str, **kwargs) -> FiniteMDP:
    """Build a thesis MDP by generator name (``kakade_two_state``, ``three_state``, ``torus``,
    ``random_mdp``, ``gamma_trap_three_state``)."""
    if name not in GENERATORS:
        raise ValueError(f"name: unknown MDP {name!r}; choose one of {sorted(GENERATORS)}")
    return GENERATORS[name](**kwargs)
