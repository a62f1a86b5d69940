"""NAC: the natural actor-critic of Peters, Vijayakumar & Schaal (2003), the thesis's comparator.

The thesis compares NTD with NAC on Kakade's two-state MDP with redundant n-dimensional state
features (ch. 3.2.5, figs 3.4/3.5, Table 3.3) and on the pendulum (fig 3.7, Table 3.4, where "the
computation of the matrix inversion and the policy update are executed only at the end of each
episode"). NAC is LSTD-Q(λ) on the joint features

    x(s, a) = [ψ(s, a); φ(s)] ∈ R^{d+e},     Q̂(s, a) = ψ(s, a)ᵀw + φ(s)ᵀv,

with ψ = ∇θ ln π(a|s) the score (d = policy parameters) and φ(s) the state features of the
value part (the observation, or ``feature_map(observation)`` — e.g. the pendulum's normalized
RBF network — e = their length), and the natural-gradient estimate ŵ is the
advantage block of the LSTD-Q solution.

**Reading taken** (Peters et al. 2003, Table 1, in the thesis's time convention: r_{t+1} is
earned on s_t → s_{t+1}; Table 3.1). Per time step t and chain, with
x_t = [ψ(s_t, a_t); φ(s_t)] and x̃_{t+1} = [0; φ(s_{t+1})]:

1. z := γλ z + x_t                               (trace, ``[*pop, *rest, d+e]``),
2. A := βA + z (x_t − γ x̃_{t+1})ᵀ             (``[*pop, d+e, d+e]``),
3. b := βb + z r_{t+1}                           (``[*pop, d+e]``),
4. on an update step: [ŵ; v̂] = A⁺b, and the actor moves θ := θ + α_θ ŵ.

Peters et al. write z := λz + x̂ (their λ includes γ) and forget the statistics by β only when the
policy is updated; following docs/design.md (*Streaming state*, "Forgetting β acts on statistics,
not traces", and *NAC forgetting*: as for every least-squares critic here) β is applied to A and b
at every step and never to the trace (at β = 1 the placements coincide; Table 3.3's β = .999 is
then a per-step forgetting). Increments of one learner are averaged over its chains. Update
*candidates* are every ``update_every``-th step and/or episode ends; with ``angle=ε`` (Peters'
criterion ∠(ŵ_t, ŵ_{t−τ}) ≤ ε, Table 3.3: ε = π/180) a candidate becomes an update only if the
angle between its ŵ and the ŵ of the learner's previous candidate (τ = the steps between them) is
at most ε.

**Exact limit for a fixed policy.** At β = 1 the statistics converge to
Ā = Σ_{s,a,s'} d(s)π(a|s)p(s'|s,a) x(s,a)(x(s,a) − γx̃(s'))ᵀ (λ = 0; likewise for λ > 0) and
b̄ = Σ dπ x r̄. If the joint features represent Q_γ (e.g. a sigmoid policy whose features span the
states, as in the thesis's two-state and one-hot settings), then Q_γ is the TD(λ) fixed point for
every λ: v̂ᵀφ = V_γ and ψᵀŵ = Q_γ − V_γ, i.e. F̄_a ŵ = Σ dπψ(Q_γ − V_γ) = ∇^γR (eq 2.10),
Kakade's NPG of the discounted (biased) gradient. With redundant features (n > |S|) Ā is singular
and the pseudo-inverse gives the minimum-norm solution, whose w-block is F̄_a⁺∇^γR (the row space
of Ā is span{ψ} × span{φ}).

**Pseudo-inverse cutoff.** Singular values of A below ``rcond`` · σ_max are dropped (default
1e-10, relative; computed by an SVD of A). With redundant features A is exactly singular in
exact arithmetic, but the accumulated statistics carry rounding noise in the directions where Ā
is zero, and it grows with the number of accumulated steps (on the two-state task at n = 100:
~5e-16·σ_max after 400 steps, ~5e-15·σ_max after 3000, one chain or a few). A machine-epsilon
cutoff — numpy's ``pinv`` default 1e-15 — keeps those directions (numerical rank ~100 instead
of 4) and inverts them: ŵ gains a random component of norm ~10 (‖ŵ‖ ≈ 1.6), mostly
orthogonal to the span of the features, so the policy itself is barely moved by it, but the
direction of ŵ now jumps from solve to solve and Peters' angle criterion almost never passes:
NAC stops learning (measured in ``tests/test_nac.py``). MATLAB's / torch's max(m, n)·eps·σ_max
(≈ 4e-14 relative for d + e = 200) held in our runs of a few thousand steps; extrapolating the
roughly linear growth at β = 1 (not measured), the noise would reach it within the thesis's
50 000-step runs. 1e-10 stays orders of magnitude above the noise and far below the genuine
singular values of the thesis's tasks.

**Updates and the optimizer.** ``forward(td)`` consumes a ``[*pop, *rest, T]`` slice in time order
(the actor is fixed during a slice, as under a collector). A learner's *update steps* are every
``update_every``-th consumed step (counted from construction, the same for all learners) and,
when the slice carries the ``done`` key, each step at which one of its chains ends an episode
(the chain's trace is then reset; a ``terminated`` step also drops the bootstrap term γx̃),
subject to the angle criterion when ``angle`` is set. At each candidate ŵ is solved;
``loss_actor = −Σ θ·(Σ_updates ŵ)`` sums the ŵ of the slice's update steps (T = 1 slices with
an optimizer step after each forward are exactly the per-step algorithm). Between updates
``loss_actor`` is 0·θ: its gradient is exactly zero, so plain SGD (no momentum, no weight decay)
leaves θ unchanged; optimizers with state (momentum, Adam) or weight decay would still move θ
on a zero gradient — step them only when ``updated.any()``.

**One recursion, two faces** (docs/design.md, *Streaming state*). The loss is a
:class:`~torchrl_nsg.objectives.common.StreamingLoss`: :meth:`NACLoss.step` is steps 1–3 for
one transition plus the update schedule (a candidate folds the pending steps, solves and applies
the angle test at once, so a slice of T steps is T calls of it); :meth:`NACLoss.end_slice`
closes the slice whose update steps :meth:`NACLoss.direction` sums (the next step starts a new
sum at 0). ``forward`` feeds a collected slice to it, and
:func:`torchrl_nsg.training.run_online` calls ``step``, ``end_slice`` and θ := θ + α_θ·direction
per transition, which is the T = 1 loop above without TensorDicts or autograd (same numbers,
``tests/test_run_online_nac.py``). The runner flags a learner ``diverged`` when its direction is
not finite; with ``angle`` set a non-finite solve never passes the test, so such a learner stops
moving without being flagged there (``forward``'s ``diverged`` also checks the last solve).

**Deferred rank-one updates.** Step 2 is a full pass over ``A`` (``[*pop, D, D]``) per step
(three in the direct form ``A.mul_(β).add_(z dᵀ)`` with its temporary), although ``A`` is only
read at a solve. With d_t = x_t − γx̃_{t+1} the recursion unrolls, over the k steps
j = 0 … k−1 consumed since ``A`` was last current, to

    A := β^k A + Σ_j β^{k−1−j} (1/C) Σ_c z_{j,c} d_{j,c}ᵀ = β^k A + Z_wᵀ Δ,
    b := β^k b + Z_wᵀ r,

where the k·C rows of Z_w are the traces z_{j,c} scaled by β^{k−1−j}/C (the chain mean folded
into the weights), those of Δ the d_{j,c} and r the rewards r_{j+1,c}. The loss keeps the
traces, d and r of the pending steps (``[P, K, C, D]``, ``P`` learners flattened, ``K`` =
``max_pending`` or ``update_every`` if smaller) and *folds* them with one batched
``baddbmm_`` — a single pass over ``A`` for the block plus a GEMM of the same flop count as the
k rank-one updates — (i) before every solve (an update candidate), (ii) when K steps are
pending, (iii) before ``state_dict()`` is taken (``_save_to_state_dict``) and before one is
loaded, and (iv) on reading the attributes ``loss.A`` or ``loss.b``, so the statistics a user or
a checkpoint sees are always those of the per-step recursion, and ``flush()`` does it
explicitly. (Raw access through ``_buffers`` / ``named_buffers()`` bypasses (iv) and can be up
to K−1 steps stale.) Variants considered: folding b per step (cheap, O(D), but three more
small kernels per step for no gain), weighting both factors by β^{(k−1−j)/2} (one more
multiply and worse rounding at small β), and keeping the block as a low-rank correction to be
applied inside the solve (the SVD needs the dense A anyway). The weights go on the z side; the
only difference to the per-step recursion is the order of the floating-point sums and β^k
computed as one power instead of k products (measured relative differences ~1e-15, asserted
≤ 1e-12 in ``tests/test_nac_deferred.py``). The trace recursion itself (step 1) and the
done/terminated handling stay per step (O(C·D)); a non-finite entry of one learner's z, d or r
reaches only that learner's block of the batched product, and β = 0 keeps IEEE's 0·∞ = NaN of
the recursion (``baddbmm`` would drop ``A`` at β = 0, so that case scales A explicitly). Memory
of the pending block: (2D + 1)·K·C numbers per learner (K = 256, C = 1, D = 287: 1.2 MB per
learner, 1.8x ``A``). With ``update_every = 1`` every step is a candidate and the block holds
one step: the fold is then the per-step update in one pass instead of three.

Folding in blocks also rounds ``A`` once per block instead of once per step, which shrinks
the rounding noise in the directions where Ā is exactly zero ("Pseudo-inverse cutoff" above):
on the two-state task at n = 100 after 3000 steps (4 chains) the 5th singular value is
~8e-16·σ_max with blocks of 8 to 256 steps against ~4e-15·σ_max folding every step, and
numpy's 1e-15 cutoff then keeps the exact rank 4. Because ``tests/test_nac.py`` reproduces
the machine-epsilon fault of the per-step algorithm (MATLAB's, Peters' and the thesis's), the
default is ``max_pending = 1``; pass ``max_pending=DEFAULT_NAC_MAX_PENDING`` (256) for speed
when solves are far apart.

**Subspace solve (``basis``, opt-in).** When the span of every joint feature the learner can
produce is known — on a finite MDP it is span{x(s, a), [0; φ(s)] : s, a}, and for the sigmoid
policy ψ(s, a) = (1{a = a₀} − π(a₀|s)) φ(s) ∈ span{φ(s)}, so with S states the span has
dimension k ≤ 2|S| whatever n is — pass an orthonormal ``basis`` Q ``[*pop, D, k]`` (or
``[D, k]``, shared) whose columns span it. Every trace z (a sum of x's) and every difference
d = x − γx̃' lies in span(Q), so in exact arithmetic A = Σ β^· z dᵀ = Q Ã Qᵀ and b = Q b̃ with
Ã = QᵀAQ ``[*pop, k, k]``, b̃ = Qᵀb ``[*pop, k]``, and (Q orthonormal)

    A⁺b = Q Ã⁺ b̃.

The loss then keeps only Ã, b̃ (the buffers ``A``, ``b`` have shapes ``[*pop, k, k]``,
``[*pop, k]``): per step z̃ = Qᵀz, d̃ = Qᵀd (O(Dk)) and the rank-one fold is O(k²); a solve
is an SVD of Ã (O(k³)) with the same relative cutoff ``rcond`` on Ã's singular values (which
are A's nonzero ones), mapped back as [ŵ; v̂] = Q x̃. The trace z itself stays in R^D
(O(D) per step). The result is the minimum-norm solution of the full problem with the
rounding noise outside span(Q) removed: the "exact" answer that the cutoff of the full solve
tries to approximate (equal to the full NAC's within rounding whenever the full solve's noise is
below the cutoff; ``tests/test_nac_subspace.py``). It needs the features' span to be known (finite
MDPs); if some x or [0; φ(s')] left span(Q), the projection would silently change the
estimator, so the first consumed slice is checked (residual ‖x − QQᵀx‖ ≤ tol·max(1, ‖x‖), tol =
1e-8 in float64 and 1000 ulps of the coarser of Q's and the statistics' dtypes otherwise;
``ValueError`` naming ``basis`` otherwise). Q is validated at construction (shape, finite,
QᵀQ = I within the same tolerance). Every other option (λ, β, ``update_every``, episode ends,
``terminated``, ``angle``, ``max_pending``) acts on z and d before the projection and commutes
with it, so all combine with ``basis``; ``rank`` reports the numerical rank of Ã. One
difference is not rounding-small: where the exact ŵ is 0 (the two-state task before a run has
seen an action contrast) both solves return rounding noise (‖ŵ‖ ~ 1e-11), in span(Q) here and
in R^D there, and Peters' angle test may pass on it in one and not the other, so closed-loop
runs with ``angle`` agree step by step only until such a tie (``tests/test_fig3_4.py``).

**Shapes.** θ and ŵ are ``[*population, d]``, v̂ ``[*population, e]``; a slice is
``[*population, *rest, T]`` (``*rest``: chains of one learner, each with its own trace, see
:mod:`torchrl_nsg.modules.value_critic`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_nsg._validation import check_in_range, check_int
from torchrl_nsg.modules.actor_adapter import as_score_policy
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.objectives.common import (
    DEFAULT_FISHER_FORGETTING,
    StreamingLoss,
    Transition,
    basis_size,
    read_slice,
)

__all__ = ["DEFAULT_NAC_MAX_PENDING", "DEFAULT_NAC_RCOND", "NACLoss", "sigmoid_joint_basis"]

#: Relative singular-value cutoff of the LSTD-Q pseudo-inverse (see the module docstring).
DEFAULT_NAC_RCOND = 1e-10
#: Steps whose rank-one increments may wait before they are folded into A, b when deferring
#: (``max_pending``; the default of ``NACLoss`` is 1, see "Deferred rank-one updates").
DEFAULT_NAC_MAX_PENDING = 256


#: Tolerance of the orthonormality check QᵀQ = I of ``basis`` and of the span check (float64;
#: 1000 ulps for lower precisions, see :func:`_basis_tol`).
_BASIS_TOL = 1e-8


def _basis_tol(dtype: torch.dtype) -> float:
    return max(_BASIS_TOL, 1000.0 * torch.finfo(dtype).eps)


def _pinv_solve(
    A: torch.Tensor, b: torch.Tensor, rcond: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum-norm ``A⁺b`` for ``A[..., D, D]``, ``b[..., D]`` dropping singular values below
    ``rcond·σ_max``; returns ``(x [..., D], numerical rank [...])``."""
    U, s, Vh = torch.linalg.svd(A, full_matrices=False)
    keep = s > rcond * s[..., :1]
    inv = torch.where(keep, 1.0 / torch.where(keep, s, torch.ones_like(s)), torch.zeros_like(s))
    coef = torch.einsum("...mk,...m->...k", U, b) * inv
    return torch.einsum("...kn,...k->...n", Vh, coef), keep.sum(-1)


class NACLoss(StreamingLoss):
    """Natural actor-critic (Peters et al. 2003; LSTD-Q(λ) with forgetting) as a TorchRL loss.

    A :class:`~torchrl_nsg.objectives.common.StreamingLoss`: the per-transition recursion
    (steps 1–3 and the update schedule) is :meth:`step`, run by ``forward`` over a collected
    slice and by :func:`torchrl_nsg.training.run_online` per transition; :meth:`end_slice` closes
    the slice whose update steps :meth:`direction` sums (module docstring, "Updates and the
    optimizer").

    Args:
        actor_network: a :class:`~torchrl_nsg.modules.ScorePolicy` (``theta [*population, d]``);
            ψ = ``actor_network.score(obs, action)``.
        feature_map: maps the observation ``[..., *feature_shape]`` to the value features φ(s)
            ``[..., e]`` (``None``: the observation itself, which must then be 1-D).
        gamma: discount rate γ ∈ [0, 1).
        lam: eligibility decay λ ∈ [0, 1] of the LSTD-Q trace (Table 3.3: 0).
        beta: forgetting rate β ∈ [0, 1] of A, b (per step; Table 3.3: .999).
        update_every: update (solve and move the actor) after every k-th consumed step (k ≥ 1),
            or ``None`` for episode ends only.
        update_at_done: also update at each step whose ``done`` entry is set (when the slice
            holds the key); requires a ``done`` key in the data when ``update_every`` is None.
        rcond: relative singular-value cutoff of the pseudo-inverse, in (0, 1) (default 1e-10).
        angle: Peters' angle criterion ε ∈ (0, π] in radians (``None``: every candidate is an
            update).
        max_fisher_norm, fisher_forgetting: the Fisher-length actor step (``None``: off;
            :meth:`~torchrl_nsg.objectives.common.StreamingLoss.configure_fisher_step`).
        update: default of ``forward``'s ``update``.
        max_pending: at most this many consumed steps (≥ 1) are held before their increments
            are folded into A, b (module docstring, "Deferred rank-one updates"). Default 1:
            fold at every step (the per-step recursion's rounding, in one pass over A);
            ``DEFAULT_NAC_MAX_PENDING`` (256) when solves are far apart (the pendulum's
            episode-end solves). The statistics do not depend on it beyond rounding.
        basis: optional orthonormal Q ``[*population, D, k]`` or ``[D, k]`` (D = d + e,
            1 ≤ k ≤ D) spanning every x(s, a) = [ψ; φ(s)] and [0; φ(s')]: keep the statistics
            in its coordinates (module docstring, "Subspace solve"). ``None`` (default): the
            full D×D statistics.

    Attributes ``A`` ``[*pop, D, D]`` and ``b`` ``[*pop, D]`` (D = d + e; with ``basis``
    Ã = QᵀAQ ``[*pop, k, k]`` and b̃ = Qᵀb ``[*pop, k]``) fold the pending steps when read, as do
    ``state_dict()`` and :meth:`flush`.

    Output keys: ``loss_actor`` (scalar; gradient −Σ_updates ŵ); per learner ``npg_estimate`` the
    ŵ of the last solve ``[*pop, d]`` (zeros before any), ``value_weights`` v̂ ``[*pop, e]``,
    ``direction`` Σ_updates ŵ of this slice ``[*pop, d]``, ``updated`` ``[*pop]`` (bool),
    ``n_updates`` ``[*pop]`` (update steps in this slice), ``npg_norm`` ‖ŵ‖ ``[*pop]``,
    ``rank`` the numerical rank of A at the last solve ``[*pop]`` (``npg_estimate``,
    ``value_weights`` and ``rank`` are those of the last candidate, passed or not),
    ``diverged`` ``[*pop]`` (A, b or ŵ not finite: that learner's actor step is zero and the
    others are unaffected).

    Examples:
        Three learners, each on its own random 4-state MDP:

        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import NACLoss
        >>> mdp = random_mdp(4, batch_shape=(3,), generator=torch.Generator().manual_seed(0))
        >>> policy = SigmoidPolicy(4, population_shape=(3,), theta0=mdp.theta0)
        >>> _ = torch.manual_seed(0)
        >>> td = FiniteMDPEnv.from_mdp(mdp, seed=0).rollout(2, policy)  # a 2-step slice [3, 2]
        >>> out = NACLoss(policy, gamma=0.9, beta=0.999)(td)  # a solve after every step
        >>> out["npg_estimate"].shape, out["n_updates"].tolist(), out["updated"].all().item()
        (torch.Size([3, 4]), [2, 2, 2], True)
    """

    def __init__(
        self,
        actor_network: ScorePolicy,
        *,
        feature_map: Callable[[torch.Tensor], torch.Tensor] | None = None,
        gamma: float = 0.9,
        lam: float = 0.0,
        beta: float = 1.0,
        update_every: int | None = 1,
        update_at_done: bool = True,
        rcond: float = DEFAULT_NAC_RCOND,
        angle: float | None = None,
        max_fisher_norm: float | torch.Tensor | None = None,
        fisher_forgetting: float = DEFAULT_FISHER_FORGETTING,
        update: bool = True,
        max_pending: int = 1,
        basis: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.gamma = check_in_range("gamma", gamma, 0.0, 1.0, high_inclusive=False)
        self.lam = check_in_range("lam", lam, 0.0, 1.0)
        self.beta = check_in_range("beta", beta, 0.0, 1.0)
        if update_every is not None:
            update_every = check_int("update_every", update_every, 1)
        elif not update_at_done:
            raise ValueError("update_every: None requires update_at_done=True (no update ever)")
        self.update_every = update_every
        self.max_pending = check_int("max_pending", max_pending, 1)
        #: steps consumed but not yet folded into A, b (a plain int: no tensor sync per step).
        self._n_pending = 0
        self.update_at_done = bool(update_at_done)
        self.rcond = check_in_range(
            "rcond", rcond, 0.0, 1.0, low_inclusive=False, high_inclusive=False
        )
        self.angle = (
            None
            if angle is None
            else check_in_range("angle", angle, 0.0, math.pi, low_inclusive=False)
        )
        actor_network = as_score_policy(actor_network)
        if feature_map is None and len(actor_network.feature_shape) != 1:
            raise ValueError(
                "feature_map: required when the observation is not a feature vector (NAC's "
                f"value features); the policy's feature shape is {actor_network.feature_shape}"
            )
        if feature_map is not None and not callable(feature_map):
            raise ValueError(
                f"feature_map: expected a callable or None, got {type(feature_map).__name__}"
            )
        self.actor_network = actor_network
        self.feature_map = feature_map
        self.update_default = bool(update)
        pop = actor_network.population_shape
        d = actor_network.n_params
        dtype = actor_network.theta.dtype
        e = basis_size(actor_network, feature_map, dtype)
        self.n_score, self.n_value = d, e
        D = d + e
        if basis is None:
            S = D
            self.basis = None
        else:
            Q = self._check_basis(basis, pop, D)
            S = Q.shape[-1]
            self.register_buffer("basis", Q.to(dtype).expand(*pop, D, S).contiguous())
            self._span_tol = max(_basis_tol(Q.dtype), _basis_tol(dtype))
        self.register_buffer("A", torch.zeros((*pop, S, S), dtype=dtype))
        self.register_buffer("b", torch.zeros((*pop, S), dtype=dtype))
        #: traces ``[*pop, *rest, d+e]`` (chain dims fixed by the first slice).
        self.register_buffer("z", torch.zeros((*pop, D), dtype=dtype))
        #: last solution [ŵ; v̂].
        self.register_buffer("x", torch.zeros((*pop, D), dtype=dtype))
        self.register_buffer("rank", torch.zeros(pop, dtype=torch.long))
        #: ŵ of the previous update candidate (angle criterion).
        self.register_buffer("w_ref", torch.zeros((*pop, d), dtype=dtype))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))
        #: pending traces z_j, differences d_j ``[P, K, C, D]`` and rewards ``[P, K, C]``
        #: (allocated at the first slice; not part of the state dict, which is taken flushed).
        for name in ("_pend_z", "_pend_d", "_pend_r"):
            self.register_buffer(name, torch.zeros(0, dtype=dtype), persistent=False)
        #: Σ_updates ŵ ``[*pop, d]`` and the update count ``[*pop]`` of the current slice
        #: (:meth:`direction`; cleared lazily by the first step after :meth:`end_slice`).
        self.register_buffer("_dir", torch.zeros((*pop, d), dtype=dtype), persistent=False)
        self.register_buffer("_n_upd", torch.zeros(pop, dtype=torch.long), persistent=False)
        #: the slice is closed (the next step starts a new one) / its sums are not all zero.
        self._fresh, self._dirty = True, False
        #: ``int(steps)`` kept as a plain int by :meth:`step` (re-read by :meth:`prepare`).
        self._steps_int = 0
        self.configure_fisher_step(max_fisher_norm, fisher_forgetting)

    @staticmethod
    def _check_basis(basis: torch.Tensor, pop: torch.Size, D: int) -> torch.Tensor:
        """Validate ``basis`` (shape ``[*pop, D, k]`` or ``[D, k]``, finite, QᵀQ = I)."""
        if not isinstance(basis, torch.Tensor) or not basis.is_floating_point():
            raise ValueError(
                f"basis: expected a floating-point tensor or None, got {type(basis).__name__}"
            )
        shape = tuple(basis.shape)
        ok_lead = basis.dim() == 2 or tuple(basis.shape[:-2]) == tuple(pop)
        if basis.dim() < 2 or not ok_lead or shape[-2] != D or not 1 <= shape[-1] <= D:
            raise ValueError(
                f"basis: expected shape {(*pop, D, 'k')} or {(D, 'k')} with 1 <= k <= {D} "
                f"(D = d + e), got {shape}"
            )
        Q = basis.detach().double()
        if not bool(torch.isfinite(Q).all()):
            raise ValueError("basis: has non-finite entries")
        eye = torch.eye(shape[-1], dtype=Q.dtype, device=Q.device)
        err = float((Q.transpose(-1, -2) @ Q - eye).abs().max())
        tol = _basis_tol(basis.dtype)
        if err > tol:
            raise ValueError(
                f"basis: columns must be orthonormal, max |Q^T Q - I| = {err:.3g} > {tol:.3g}"
            )
        return basis.detach()

    def _check_span(self, x: torch.Tensor, what: str) -> None:
        """Raise if some rows ``x [P, M, D]`` leave span(Q) (relative residual > tol)."""
        Q = self._buffers["basis"].reshape(x.shape[0], x.shape[-1], -1)
        res = x - (x @ Q) @ Q.transpose(-1, -2)
        scale = x.norm(dim=-1).clamp_min(1.0)
        worst = float((res.norm(dim=-1) / scale).max()) if x.numel() else 0.0
        tol = self._span_tol
        if not worst <= tol:
            raise ValueError(
                f"basis: does not span the joint features {what} (relative residual "
                f"{worst:.3g} > {tol:.3g}); it must span every x(s, a) = [psi; phi(s)] "
                "and [0; phi(s')]"
            )

    def _check_span_of(self, transitions: list[Transition]) -> None:
        """The span check of ``basis`` on every x(s, a) and [0; φ(s')] of ``transitions``."""
        P, D = math.prod(self.actor_network.population_shape), self.n_score + self.n_value
        psi = torch.stack([tr.score for tr in transitions], -2)
        obs = torch.stack([self._value_features(tr.observation) for tr in transitions], -2)
        nxt = torch.stack([self._value_features(tr.next_observation) for tr in transitions], -2)
        self._check_span(torch.cat([psi, obs], -1).reshape(P, -1, D), "x(s, a) = [psi; phi(s)]")
        zeros = torch.zeros_like(psi)
        self._check_span(torch.cat([zeros, nxt], -1).reshape(P, -1, D), "[0; phi(s')]")

    def __getattr__(self, name: str):
        # Reading ``A`` or ``b`` folds the pending steps first (they are then current).
        if (name == "A" or name == "b") and self.__dict__.get("_n_pending", 0):
            self.flush()
        return super().__getattr__(name)

    def _save_to_state_dict(self, destination, prefix: str, keep_vars: bool) -> None:
        self.flush()
        super()._save_to_state_dict(destination, prefix, keep_vars)

    @torch.no_grad()
    def flush(self) -> None:
        """Fold the pending steps' increments into A, b (module docstring, "Deferred rank-one
        updates"): A := β^k A + Z_wᵀΔ, b := β^k b + Z_wᵀr with one batched product."""
        k = self._n_pending
        if k == 0:
            return
        self._n_pending = 0
        bufs = self._buffers
        for name in ("A", "b"):  # folded in place through a flat view
            if not bufs[name].is_contiguous():
                bufs[name] = bufs[name].contiguous()
        A, b = bufs["A"], bufs["b"]
        P, _, C, D = bufs["_pend_z"].shape
        if k == 1 and C == 1:  # one rank-one row (update_every = 1): no weights to apply
            z, diff, r = bufs["_pend_z"][:, :1, 0], bufs["_pend_d"][:, :1, 0], bufs["_pend_r"]
            r = r[:, :1, 0].unsqueeze(-1)
        else:
            powers = torch.arange(k - 1, -1, -1, dtype=A.dtype, device=A.device)
            weights = (torch.full_like(powers, self.beta) ** powers / C).repeat_interleave(C)
            z = bufs["_pend_z"][:, :k].reshape(P, k * C, D) * weights[:, None]
            diff = bufs["_pend_d"][:, :k].reshape(P, k * C, D)
            r = bufs["_pend_r"][:, :k].reshape(P, 1, k * C)
        decay = self.beta**k
        A_flat, b_flat = A.view(P, D, D), b.view(P, 1, D)
        if decay == 0.0:  # baddbmm ignores its input at beta = 0; the recursion keeps 0·NaN
            A_flat.mul_(0.0)
            b_flat.mul_(0.0)
            decay = 1.0
        zt = z.transpose(-1, -2)
        A_flat.baddbmm_(zt, diff, beta=decay)
        b_flat.baddbmm_(r, z, beta=decay)

    def _ensure_pending(self, chains: int) -> None:
        """Allocate the pending block ``[P, K, C, D]`` for ``chains`` chains per learner."""
        A = self._buffers["A"]
        P, D = math.prod(self.actor_network.population_shape), A.shape[-1]
        K = self.max_pending
        if self.update_every is not None:
            K = min(K, self.update_every)  # a candidate every update_every steps folds
        want = (P, K, chains, D)
        pend = self._buffers["_pend_z"]
        if pend.shape == want and pend.dtype == A.dtype and pend.device == A.device:
            return
        self.flush()
        opts = dict(dtype=A.dtype, device=A.device)
        self._pend_z = torch.zeros(want, **opts)
        self._pend_d = torch.zeros(want, **opts)
        self._pend_r = torch.zeros(want[:3], **opts)

    def _load_from_state_dict(self, state_dict, prefix: str, *args, **kwargs) -> None:
        self.flush()  # the loaded A, b replace the folded ones (and keep them if absent)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self.__dict__["_fresh"] = True  # a loaded state starts a new slice

    def _value_features(self, observation: torch.Tensor) -> torch.Tensor:
        """φ(s) ``[..., e]`` of the value part, in the statistics' dtype."""
        if self.feature_map is not None:
            observation = self.feature_map(observation)
        return observation.to(self._buffers["A"].dtype)

    # ----- the TorchRL face: checks of a collected slice ---------------------------------------
    def consume(self, tensordict: TensorDictBase) -> list[torch.Tensor | None]:
        """Check the slice (population dims; a ``done`` key when updates happen at episode ends
        only; with ``basis``, the span of the first slice's joint features), then feed its
        transitions to :meth:`step` in time order and call :meth:`end_slice`."""
        keys = self.tensor_keys
        pop = self.actor_network.population_shape
        npop = len(pop)
        if tensordict.batch_dims < 1 + npop or tensordict.batch_size[:npop] != pop:
            raise ValueError(
                "tensordict: expected batch dims [*population, *rest, T] with a time dim last "
                f"and population {tuple(pop)}, got batch size {tuple(tensordict.batch_size)}"
            )
        if self.update_every is None and tensordict.get(keys.done, None) is None:
            raise ValueError(
                f"{keys.done}: required in the data when update_every is None (updates happen "
                "at episode ends only)"
            )
        with torch.no_grad():
            trs = read_slice(tensordict, keys, self.actor_network, self._dtype)
            if not trs:
                return []
            self.prepare(trs[0].score.shape[:-1])
            if self.basis is not None and int(self.steps) == 0:
                self._check_span_of(trs)
                self.__dict__["_span_checked"] = True
            outs = [self.step(tr) for tr in trs]
            self.end_slice()
        self._keep_scores(tr.score for tr in trs)
        return outs

    def forward(self, tensordict: TensorDictBase, update: bool | None = None) -> TensorDict:
        """Consume ``tensordict`` (unless ``update=False``: no step, no update, a zero
        direction) and return the loss (see the class docstring)."""
        update = self.update_default if update is None else bool(update)
        if not update:
            self.end_slice()
            self._clear_slice()
        return super().forward(tensordict, update)

    #: the trace buffers a checkpoint may resize (the chain dims of the slice that saved it)
    _traces = ("z",)

    # ----- the recursion (one transition; both faces call it) ---------------------------------
    def prepare(self, chains: torch.Size) -> None:
        """Shape the trace for chains ``[*pop, *rest]``, allocate the pending block and cache
        what :meth:`step` reads (once per slice, not per step)."""
        pop = self.actor_network.population_shape
        npop = len(pop)
        if tuple(chains[:npop]) != tuple(pop):
            raise ValueError(
                f"{self.tensor_keys.observation}: expected chains [*population, *rest] with "
                f"population {tuple(pop)}, got {tuple(chains)}"
            )
        # the statistics' dtype from the buffer (not self.A: that would fold the pending steps)
        self._ensure_trace("z", chains, self.n_score + self.n_value, self._buffers["A"])
        P, C = math.prod(pop), math.prod(chains[npop:])
        self._ensure_pending(C)
        dd = self.__dict__  # plain attributes: LossModule's __getattr__ is slow per step
        bufs = self._buffers
        dd["_P"], dd["_C"] = P, C
        dd["_K"] = bufs["_pend_z"].shape[1]
        dd["_gl"] = self.gamma * self.lam
        dd["_pop"] = pop
        dd["_steps_int"] = int(bufs["steps"])
        dd["_fmap"] = self.feature_map
        dd["_stat_dtype"] = bufs["A"].dtype
        D = self.n_score + self.n_value
        dd["_Q"] = None if self.basis is None else bufs["basis"].reshape(P, D, -1)
        dd["_all"] = torch.ones(pop, dtype=torch.bool, device=bufs["A"].device)

    def step(self, transition: Transition) -> None:
        """Steps 1–3 of the module docstring for one transition of every chain (the statistics'
        increments queued for the next fold), the episode ends (trace reset) and, on an update
        candidate, the fold, the solve and the angle test (:meth:`_candidate`). Call
        :meth:`prepare` first (``forward`` and the runner do)."""
        dd = self.__dict__
        bufs = self._buffers
        if dd["_fresh"]:  # the first step of a slice: its sums start at 0
            dd["_fresh"] = False
            if dd["_dirty"]:
                self._clear_slice()
        Q = dd["_Q"]
        if Q is not None and dd["_steps_int"] == 0 and not dd.get("_span_checked", False):
            self._check_span_of([transition])  # the runner's first transition
            dd["_span_checked"] = True
        dtype, fmap, ns = dd["_stat_dtype"], dd["_fmap"], self.n_score
        obs, nxt = transition.observation, transition.next_observation
        if fmap is not None:
            obs, nxt = fmap(obs), fmap(nxt)
        if obs.dtype != dtype:
            obs, nxt = obs.to(dtype), nxt.to(dtype)
        x_t = torch.cat([transition.score, obs], -1)  # [ψ; φ(s_t)]
        boot = nxt * self.gamma  # γφ(s_{t+1})
        term = transition.terminated
        if term is not None:
            boot = torch.where(term.unsqueeze(-1), 0.0, boot)
        z = bufs["z"]
        gl = dd["_gl"]
        if gl == 0.0:
            z.copy_(x_t)
        else:
            z.mul_(gl).add_(x_t)
        P, C = dd["_P"], dd["_C"]
        j = dd["_n_pending"]
        if Q is None:
            bufs["_pend_z"][:, j].copy_(z.reshape(P, C, -1))
            dj = bufs["_pend_d"][:, j]
            dj.copy_(x_t.reshape(P, C, -1))
            dj[..., ns:].sub_(boot.reshape(P, C, -1))
        else:  # z̃ = Qᵀz, d̃ = Qᵀx − γ Q_vᵀ φ(s') ``[P, C, k]``
            bufs["_pend_z"][:, j].copy_(torch.bmm(z.reshape(P, C, -1), Q))
            dj = torch.bmm(x_t.reshape(P, C, -1), Q)
            dj -= torch.bmm(boot.reshape(P, C, -1), Q[:, ns:])
            bufs["_pend_d"][:, j].copy_(dj)
        bufs["_pend_r"][:, j].copy_(transition.reward.reshape(P, C))
        dd["_n_pending"] = j + 1
        steps = dd["_steps_int"] + 1
        dd["_steps_int"] = steps
        bufs["steps"].add_(1)
        every = self.update_every
        scheduled = every is not None and steps % every == 0
        upd = dd["_all"]
        candidate = scheduled
        done = transition.done if self.update_at_done else None
        if done is not None:
            ended = done.reshape(*dd["_pop"], -1).any(-1)
            if not scheduled:
                upd = ended
                candidate = bool(ended.any())
            z.mul_((~done).unsqueeze(-1).to(dtype))
        if candidate or j + 1 == dd["_K"]:
            self.flush()
        if candidate:
            self._candidate(upd)

    def _candidate(self, cand: torch.Tensor) -> None:
        """An update candidate of the learners ``cand [*pop]`` (A, b folded): solve
        [ŵ; v̂] = A⁺b, apply the angle criterion and add the passing ŵ to the slice's sum."""
        dd = self.__dict__
        bufs = self._buffers
        ns = self.n_score
        x, rank = self._solve()
        w = x[..., :ns]
        every = cand is dd["_all"]  # (every learner: no selection needed)
        upd = cand
        if self.angle is not None:
            upd = cand & self._angle_test(w)
            ref = bufs["w_ref"]
            ref.copy_(w if every else torch.where(cand.unsqueeze(-1), w, ref))
            every = False
        if every:
            bufs["_dir"].add_(w)
            bufs["_n_upd"].add_(1)
            bufs["x"].copy_(x)
            bufs["rank"].copy_(rank)
        else:
            bufs["_dir"].add_(torch.where(upd.unsqueeze(-1), w, 0.0))
            bufs["_n_upd"].add_(upd.long())
            bufs["x"].copy_(torch.where(cand.unsqueeze(-1), x, bufs["x"]))
            bufs["rank"].copy_(torch.where(cand, rank, bufs["rank"]))
        dd["_dirty"] = True

    def end_slice(self) -> None:
        """Close the slice: :meth:`direction` keeps its Σ_updates ŵ until the next step, which
        starts a new one (the runner calls this after every step: T = 1 slices)."""
        self.__dict__["_fresh"] = True

    def direction(self) -> torch.Tensor:
        """Σ_updates ŵ of the current slice ``[*pop, d]`` (zeros without an update)."""
        return self._buffers["_dir"]

    def _clear_slice(self) -> None:
        self._buffers["_dir"].zero_()
        self._buffers["_n_upd"].zero_()
        self.__dict__["_dirty"] = False

    def _angle_test(self, w: torch.Tensor) -> torch.Tensor:
        """∠(ŵ, ŵ_ref) ≤ ε per learner (False while ŵ_ref or ŵ is zero or not finite)."""
        ref = self._buffers["w_ref"]
        num = (w * ref).sum(-1)
        den = w.norm(dim=-1) * ref.norm(dim=-1)
        ok = torch.isfinite(num) & (den > 0)
        cos = torch.where(ok, num / torch.where(ok, den, 1.0), -1.0)
        return cos >= math.cos(self.angle)

    def _solve(self) -> tuple[torch.Tensor, torch.Tensor]:
        """[ŵ; v̂] = A⁺b (with ``basis``: Q Ã⁺ b̃) per learner (non-finite statistics give NaN
        for that learner only)."""
        bufs = self._buffers
        A, b = bufs["A"], bufs["b"]  # (folded by the caller)
        ok = torch.isfinite(A).flatten(-2).all(-1) & torch.isfinite(b).all(-1)
        A = torch.where(ok[..., None, None], A, 0.0)
        b = torch.where(ok[..., None], b, 0.0)
        x, rank = _pinv_solve(A, b, self.rcond)
        if self.basis is not None:  # [ŵ; v̂] = Q x̃
            x = (bufs["basis"] @ x.unsqueeze(-1)).squeeze(-1)
        return torch.where(ok.unsqueeze(-1), x, torch.nan), rank

    def _outputs(self, step_outputs: list, updated: bool) -> dict:
        bufs = self._buffers
        d = self.n_score
        x = bufs["x"]
        w = x[..., :d].clone()
        direction = bufs["_dir"].clone()
        # a learner whose last solve is not finite is diverged even between its updates
        diverged = ~torch.isfinite(w).all(-1) | ~torch.isfinite(direction).all(-1)
        step = torch.where(diverged.unsqueeze(-1), torch.zeros_like(direction), direction)
        return {
            # on the actor's own parameters (an ActorScorePolicy's θ is a read-only snapshot)
            "loss_actor": self.actor_network.loss_actor(step),
            "npg_estimate": w,
            "value_weights": x[..., d:].clone(),
            "direction": direction,
            "updated": bufs["_n_upd"] > 0,
            "n_updates": bufs["_n_upd"].clone(),
            "npg_norm": w.norm(dim=-1),
            "rank": bufs["rank"].clone(),
            "diverged": diverged,
        }


def sigmoid_joint_basis(features: torch.Tensor) -> torch.Tensor:
    """Orthonormal Q ``[N, 2n, 2k]`` = blockdiag(U, U) spanning every joint feature
    x(s, a) = [ψ(s, a); φ(s)] of a sigmoid policy on ``features [N, S, n]`` (ψ(s, a) =
    (1{a = 0} − π(0|s)) φ(s) lies in the span of the φ(s) too), for ``NACLoss(basis=Q)``:
    U ``[N, n, k]`` is an orthonormal basis of span{φ(s)} by QR, k = min(S, n) (the features
    linearly independent, as random ones are with probability 1).

    Examples:
        >>> phi = torch.rand(3, 2, 6, dtype=torch.float64)
        >>> Q = sigmoid_joint_basis(phi)
        >>> Q.shape, torch.allclose(Q.transpose(-1, -2) @ Q, torch.eye(4, dtype=Q.dtype))
        (torch.Size([3, 12, 4]), True)
    """
    u, _ = torch.linalg.qr(features.transpose(-1, -2))
    N, n, k = u.shape
    Q = features.new_zeros(N, 2 * n, 2 * k)
    Q[:, :n, :k] = u
    Q[:, n:, k:] = u
    return Q
