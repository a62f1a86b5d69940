"""LSLSD(λ): least-squares estimate of the log stationary distribution derivative (ch. 4.2).

The critic fits a linear estimate of the LSD ``∇θ ln d(s) ≈ f(s; Ω) = Ωᵀφ(s)`` with
``φ(s) ∈ R^e`` the critic's basis and ``Ω ∈ R^{e×d}`` (``d`` = number of policy parameters; the
thesis writes ``Ωφ(s)`` with a ``d×e`` matrix, the transpose of ours). It implements Algorithm 1
(LSLSD(λ)) with the forgetting rate β of Algorithms 2/3, with the readings below of the places
where the printed formulas are garbled or disagree.

Statistics (per learner; ``t`` counts transitions ``(s_t, a_t, s_{t+1})`` in time order)::

    z_0 = φ(s_0),  z_t = λ z_{t-1} + (1-λ) φ(s_t)              (feature trace, e)
    g_t = λ g_{t-1} + ψ_t,   g_{-1} = 0,  ψ_t = ∇θ ln π(a_t|s_t)  (score trace, d)
    A  := β A + φ(s_{t+1}) (φ(s_{t+1}) - z_t)ᵀ                   (e×e)
    B  := β B + φ(s_{t+1}) g_tᵀ                                   (e×d)
    c  := β c + φ(s_{t+1}),  c_0 = φ(s_0)                         (e)
    n  := β n + 1,           n_0 = 1                              (effective count of c)

    Ω  = (A + s · c cᵀ / n)⁻¹ B,   s = +1 (``sign="plus"``) or -1 (``sign="printed"``)

Readings taken:

1. **Constraint divisor.** Algorithm 1 divides ``ccᵀ`` by the time step ``t``, Algorithms 2/3 by
   ``‖c‖``. The constraint term of eq 4.13 is ``E{φ}E{φ}ᵀω``; with A, B sums over the samples and
   c the sum of the features, ``E{φ}E{φ}ᵀ`` scaled like A is ``ccᵀ/n`` with n the (effective,
   ``Σ βᵏ`` under forgetting) number of terms in c. ``‖c‖`` is not a count (it is not even scale
   invariant in φ), so we use n.
2. **Sign.** Eq 4.13 is the instrumental-variable form of the gradient of eq 4.11. The TD error is
   ``δ̂(s_t) = g_{t-1} + Ωᵀ(z_{t-1} - φ(s_t))`` and its gradient in ω is ``z - φ``; the instrument
   replaces it by ``-φ(s_t)`` (the part correlated with the gradient, uncorrelated with δ̂), giving
   ``-E{φ δ̂ᵀ} + E{φ}E{φ}ᵀΩ = -(B - AΩ) + ccᵀΩ/n = 0``, i.e. ``(A + ccᵀ/n)Ω = B``. The thesis prints
   ``(A - ccᵀ)``. Where the features can represent the LSD both signs have the same solution (the
   true Ω satisfies ``AΩ = B`` and ``cᵀΩ = 0`` in the limit). With deficient features only the +
   form is well posed: in the stationary limit ``A/n + ccᵀ/n² = Φᵀ D (I - Q_λ + 1dᵀ) Φ`` with
   ``Q_λ`` a D-contraction (backward chain averaged over the λ-weights), whose symmetric part is
   positive definite for any full-column-rank Φ; ``Φᵀ D (I - Q_λ - 1dᵀ) Φ`` changes sign between
   centred features (where both forms agree) and features spanning the constants (where their
   determinants have opposite signs), so it is singular for some bases. As λ → 1,
   ``z → E{φ}`` and ``E{g|s} → ∇ln d(s)``, so the + form tends to
   ``(E{φφᵀ})⁻¹ E{φ ∇ln dᵀ}`` — Proposition 7's d-weighted least-squares Ω*. ``sign="plus"`` is
   the default; ``sign="printed"`` keeps the thesis's sign (with divisor n).
3. **Where β enters.** Algorithm 2 forgets g with βλ and z with λ; Algorithm 3 forgets both with
   βλ and starts ``z = φ(s_0)/β``. We put β on the statistics A, B, c, n only (identical to every
   printed variant at λ = 0); the traces are the λ-returns of Algorithm 1.

Phases and per-step cost. Early statistics are singular (A has rank ≤ t after t steps), so a
learner starts in the *accumulate-and-solve* phase: the statistics are accumulated and Ω is solved
from them when it is read (:meth:`LSDCritic.estimate`, the end of every :meth:`LSDCritic.update`,
:meth:`LSDCritic.lsd`). The solve is ``G⁻¹B`` with ``G = A + s ccᵀ/n`` where G passes the
condition test below, and otherwise the minimum-norm least-squares solution ``pinv(G) B``, with
singular values below ``pinv_rtol`` times the largest discarded (relative cutoff, default 1e-10).
``refresh_every = k`` lets a read reuse a solve made fewer than k transitions earlier (default
1: every read after new data solves afresh, as an O(e³) step).

*Visited span.* Every column and row of G and of B lies in the span V of the features seen so far
(``φ(s_0)`` and the ``φ(s_{t+1})``; the traces z and c/n are combinations of them by the chain
contract: the φ(s_t) of a transition is the φ(s_{t+1}) of the previous one). The critic keeps
``P``, the orthogonal projector onto V's complement, by Gram–Schmidt: a next feature x whose
residual ``r = P(Px)`` (projected twice, "twice is enough") has ``‖r‖ > 1e-8‖x‖`` adds
``q = r/‖r‖`` (``P := P - qqᵀ``; ``P := 0`` exactly once V is all of R^e). With ``G = QHQᵀ``
(Q an orthonormal basis of V, H invertible) and any ``μ > 0``, ``G + μP`` is block diagonal, so
``(G + μP)⁻¹ = QH⁻¹Qᵀ + P/μ`` and, since ``PB = 0``, ``(G + μP)⁻¹B = QH⁻¹QᵀB = pinv(G) B``: the
minimum-norm solution of a rank-deficient G is the solution of a nonsingular system. This is what
makes few visited states (tabular-like chains that stay in a few states) as cheap as the
well-conditioned case: the learner tracks ``M = (G + μP)⁻¹`` by the same low-rank updates.

**Switching rule.** From ``min_steps`` transitions on (default ``2e``) the learner forms
``G_μ = G + μP`` (``μ = ‖G‖₁``, so that the complement block has G's scale; ``G_μ = G`` once V is
all of R^e) and its inverse, and compares the reciprocal 1-norm condition number
``1/(‖G_μ‖₁‖G_μ⁻¹‖₁)`` with ``switch_rcond`` (default 1e-8). If it passes, the learner keeps
``M = G_μ⁻¹``, ``Ω = MB`` and switches to *low-rank* updates: the *rank-two* phase
(``recursive``) when V is all of R^e, the *subspace* phase (``subspace``) otherwise. If it fails,
the check is **backed off geometrically**: checks at ``min_steps``, then
``min_steps + check_every``, ``+ 2·check_every``, ``+ 4·check_every``, … (gap doubling after
every failure, capped at 2⁴⁰), so a learner whose statistics stay singular pays O(log t) checks
in t steps instead of t; a successful switch, or a fall-back from the low-rank phases, resets the
gap to ``check_every`` (and a fall-back is re-checked at once). A failed check at the step of a
read hands its verdict to the solve (no second inverse: straight to ``pinv``), and so does a
rank-deficient V (``G`` is then singular: straight to ``pinv``).

*Rank-two update.* Writing ``m = c/n`` and ``w = βn/(βn+1)``, the identity
``c'c'ᵀ/n' = β ccᵀ/n + x xᵀ - w (x - m)(x - m)ᵀ`` (x = φ(s_{t+1})) gives

    plus:     G' = β G + x (2x - z)ᵀ - w (x - m)(x - m)ᵀ
    printed:  G' = β G - x zᵀ        + w (x - m)(x - m)ᵀ

i.e. ``G' = βG + UVᵀ`` with ``U = [x, x - m]`` and ``V = [2x - z, -w(x - m)]`` (plus) or
``V = [-z, w(x - m)]`` (printed), all ``[e, 2]``. Woodbury gives ``M' = M̃ - M̃U K⁻¹ VᵀM̃`` with
``M̃ = M/β`` and ``K = I₂ + VᵀM̃U``, and, since ``M̃ βB = MB = Ω``, the estimate follows as
``Ω' = Ω - M̃U K⁻¹ (VᵀΩ) + (M'x) g_tᵀ``: O(e² + ed) per step, no O(e³) solve and no O(e²d)
product. The step computes these very terms in this order (the 2×2 K inverted in closed form,
on the host for small CPU populations), with the products with M in the row layout ``UᵀM̃ᵀ``,
``xᵀM'ᵀ``, M updated in place and, for one learner, unbatched 2-D products: the numbers are
those of the plain batched formulas bit for bit where the products run through the same kernels
(small populations, e.g. e = 5), and can differ in the last bits elsewhere (larger e, one
learner).

*Subspace phase:* the same update of ``M = (G + μP)⁻¹``, with the complement block
kept from decaying with β: ``(βG + μP)⁻¹ = M/β - (1-β)/(βμ) P`` (exact by the block structure) is
the ``M̃`` used. When a step adds a direction to V, the learner is switch-checked at once on the
grown span (a fresh inverse; V grows at most e times) rather than updated through the rank-one
change of P: a newly visited state has one sample's weight against n, so G is then far worse
conditioned than a few visits later, and low-rank updates started there keep that rounding.
For the same reason a subspace learner is inverted afresh when ``‖M‖_F`` has halved since its
last inverse (its smallest singular value has doubled; O(log κ) inverses per direction; looked
at after every transition: a new direction's weight doubles within a few steps).
A learner whose V fills up (``P = 0``) is checked on the full G and goes on in the rank-two phase,
the rank-two phase of the full-rank case (no refresh: as before).

*Fall-back.* If the 2×2 capacitance matrix K becomes ill conditioned (reciprocal condition below
``switch_rcond``), or M or Ω is not finite when read, the learner falls back to
accumulate-and-solve and is re-checked by the switching rule (per learner: a fault in one learner
does not touch the others). β = 0 keeps no memory, so such a learner never switches. The checks
happen at fixed step counts, so feeding T steps at once or T single steps gives the same states
(bit for bit in the absence of faults; when Ω is read changes only the accumulate-phase Ω when
``refresh_every > 1``, and ``solved_at``). ``recursive=False`` never
switches (re-solve at every read, the reference the bench ``bench/bench_lsd_update.py`` compares
with).

*Known limitation: forgetting and the visited span.* With β < 1 a direction of V that the chain
stops visiting keeps decaying (its weight in G falls as β^t) but stays in V, so after about
``ln(switch_rcond)/ln β`` steps without a visit (≈ 1800 at β = .99) G restricted to V fails the
condition test and the learner stays in accumulate-and-solve, paying a ``pinv`` per read. On
``random_mdp(20)`` with β = .99 (100 learners, LSLSD-PG:b*'s critic) the tracked learners fall
from 89 to 8 of 100 between steps 500 and 6000 and the step cost doubles. The estimate is right
(it is the minimum-norm solve); only the cost grows. ``refresh_every = k`` bounds it to one
``pinv`` per k transitions. Dropping decayed directions from V would need them to be exactly
orthogonal to the revisited features, which dense features do not give; not done.

*Measured cost of near-collinear features.* The deep-policy benchmark's LSD basis (32 random
Fourier features and a constant of CartPole's narrow scaled state; ``trainers/deep_gym.py``,
``lslsd_pg``, ``nsg``) gives a full-rank G far from the switch test: rcond₁ ≈ 1e-11 in float32
(the actor's dtype, which the losses' critic takes), 3e-12 in float64, against
``switch_rcond`` 1e-8. Such a learner pays, at every read, the condition test (an inverse), a
``pinv`` and the O(e²d) product (d = 4610, the benchmark's MLP actor). When every learner of a
read takes the same branch (always for one learner) the solve runs on the buffers and forms
only the product it keeps: ``bench/bench_lsd_update.py --part 3`` measures step + estimate at
about 1.5× its bare-torch floor (the statistics' updates, the test, ``pinv(G) @ B``) and
5.1–7.4× (float32) / 3.3–5.1× (float64) faster than before this path, with the same Ω bit for
bit. In the benchmark itself the critic was then no longer the largest cost: on CartPole the
γ-free learners ran at 1.2–1.4× their previous frames per CPU second, against 1.9–2.2× with
the critic's step and estimate removed altogether (the env, the actor, its score, the loss).
Low-rank updates would change the estimate here, not only its cost: on a recorded CartPole stream
(2087 transitions, Ω compared every 256) L̂(s) = Ωᵀφ(s) on the visited states moves by
18–53 % (relative L2) between the float32 and the float64 critic, by 17–53 % with a ``pinv``
cutoff of 1e-8 instead of 1e-10 and by 28–73 % with 1e-6, and by 4–21 % when rank-two updates
are forced (float64, ``switch_rcond`` 1e-13): the estimate rests on G's smallest singular
directions, so a visited span that drops numerically collinear directions is a truncation, not
the same estimator; not done.

**Compiled chunks.** Inside ``run_online(compile=True)``'s traced steps
(:mod:`torchrl_nsg._compiled`) no host read may happen, so the per-learner phase bookkeeping
above runs in its masked form (``torchrl_nsg._tracing``): the host-side summaries (some learner
fresh, tracked, in the subspace phase, with a deficient span; every learner tracked) are read as
"maybe", the rank-two step, the switch check and the accumulate-phase solve (both of its
branches, ``G⁻¹B`` and ``pinv(G)B``) are formed for every learner, and each learner keeps the
result of its own phase (``torch.where``; a learner whose ``pinv`` is not kept gets that of a
zero matrix). Each learner changes phase at the same steps and by the same tests as in the eager
step, so the numbers are the eager ones to rounding (the 2×2 capacitance arithmetic runs as
tensor ops: the same IEEE operations). The cost is every branch at every step (the inverses of
the switch check and of the solve, the SVD of the ``pinv``), where the eager step pays for a
check only at its scheduled steps and for a solve only in the accumulate phase. After each
chunk the summaries are re-read from the buffers (``_after_graph``).

Two faces, one recursion: :meth:`LSDCritic.step` consumes one transition of every learner from
plain tensors (no TensorDict, no validation, buffers updated in place), :meth:`LSDCritic.update`
validates a ``[*pop, T]`` TensorDict once and runs the same private step body T times, then
reads Ω. The design page ``docs/design.md`` describes the step-function/LossModule split.

**State features.** φ(s) is the critic's basis. On the finite MDPs it is the observation
itself (the one-hot or fixed feature row the env emits). ``feature_map`` (a callable or
``nn.Module``, ``observation [*, obs_dim] -> φ [*, e]``; e.g. a fixed random-feature or RBF map
of a gymnasium observation) makes φ(s) = ``feature_map(s)`` instead. The map is applied by
:meth:`LSDCritic.featurize`, :meth:`LSDCritic.update` and :meth:`LSDCritic.lsd`; the
plain-tensor :meth:`LSDCritic.step` takes φ already mapped (a loss needs φ for its own
statistics too, so it maps once and hands the critic the result). ``feature_map=None`` (default)
is the identity: the numbers are those of a critic without the option, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_nsg._tracing import host_any, tracing
from torchrl_nsg._validation import (
    check_float_dtype,
    check_in_range,
    check_int,
    check_shape,
    check_slice,
    tensordict_entry,
)

__all__ = ["LSDCritic", "resolve_lsd_critic"]

NestedKey = str | tuple[str, ...]

_SIGNS = ("plus", "printed")


def _check_key(name: str, key: object) -> NestedKey:
    ok = (isinstance(key, str) and key != "") or (
        isinstance(key, tuple) and len(key) > 0 and all(isinstance(k, str) and k for k in key)
    )
    if not ok:
        raise ValueError(f"{name}: expected a non-empty str or tuple of str, got {key!r}")
    return key


#: relative residual above which a next feature adds a direction to the visited span
_SPAN_RTOL = 1e-8
#: cap of the geometric back-off gap of the switch check
_MAX_GAP = 2**40
#: ``solved_at`` of an estimate that must be solved at the next read whatever ``refresh_every``
_NEVER = -(2**62)
#: largest population whose 2×2 capacitance arithmetic runs on the host (CPU)
_HOST_MAX = 32
_NAN4 = (math.nan,) * 4


_FLOAT = ("c", "z", "g", "A", "B", "n", "M", "omega", "P", "mu", "m_norm")
_INT = ("steps", "rank", "next_check", "check_gap", "failed_at", "solved_at", "recursive")
_BUFFERS = (*_FLOAT, *_INT, "subspace")


class _Buffers(dict):
    """``nn.Module._buffers`` counting its rebindings: ``version`` grows whenever a buffer is set
    or removed (``register_buffer``, attribute assignment, ``to``/``_apply`` and
    ``load_state_dict(assign=True)`` all write through ``__setitem__``), so that the flat views
    of ``_Flat`` are revalidated by one comparison per step."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.version = 0

    def __setitem__(self, key, value) -> None:
        super().__setitem__(key, value)
        self.version += 1

    def __delitem__(self, key) -> None:
        super().__delitem__(key)
        self.version += 1

    def __ior__(self, other):
        self.version += 1
        return super().__ior__(other)

    def pop(self, *args):
        self.version += 1
        return super().pop(*args)

    def popitem(self):
        self.version += 1
        return super().popitem()

    def clear(self) -> None:
        self.version += 1
        super().clear()

    def update(self, *args, **kwargs) -> None:
        self.version += 1
        super().update(*args, **kwargs)

    def setdefault(self, key, default=None):
        self.version += 1
        return super().setdefault(key, default)


class _Flat:
    """Flat ``[N, ...]`` views of a critic's buffers, built for ``bufs`` at its ``version``
    (rebuilt when a buffer is rebound); ``rec``/``sub``/``gap`` name the
    ``recursive``/``subspace``/``check_gap`` buffers. ``omega`` is Ω in the step's shape.

    The step's operands (``s*``): the same buffers in the shapes the step computes in, which
    for one learner (``one``) drop the learner dim (``[e]``, ``[e, e]``, ...: 2-D products, no
    batch) and otherwise are the flat views; ``sn`` (n as ``[N, 1]``, ``[]``), ``sgrow`` (g as
    a row), ``smu`` (μ as ``[N, 1, 1]``, ``[]``), ``smix`` (``[N, 5, 3]``: the rows Uᵀ, V₁ᵀ,
    (x - z)ᵀ of ``_advance`` from [x; m; z], a zero row for V₂), ``sel`` (the
    shape of a per-learner mask against them), and the products ``mm``/``addmm``/``iaddmm``
    (``torch.mm``/``addmm``/``Tensor.addmm_`` or their batched forms) with the stacking dim
    ``sd``. For a float64 population of at most ``_HOST_MAX`` on the CPU, ``skinv`` (``[N, 2, 2]``
    workspace of the closed-form capacitance inverse) with ``kinv_host`` (the same memory as a
    numpy array ``[4N]``); None elsewhere (tensor ops)."""

    __slots__ = ("bufs", "version", *_FLOAT, "steps", "rank", "next_check", "gap", "failed_at")
    __slots__ += ("solved_at", "rec", "sub", "one", "sc", "sz", "sg", "sn", "sA", "sB", "sM")
    __slots__ += ("sMT", "sP", "smu", "sgrow", "smix", "sel", "mm", "addmm", "iaddmm")
    __slots__ += ("sd", "skinv", "kinv_host")


_ALIAS = {"recursive": "rec", "subspace": "sub", "check_gap": "gap"}


class LSDCritic(nn.Module):
    """Linear LSD estimate ``∇̂θ ln d(s) = Ωᵀφ(s)`` fitted by LSLSD(λ) (ch. 4, Alg. 1–3).

    See the module docstring for the statistics, the readings of the printed algorithms, the
    switching rule between accumulate-and-solve and the low-rank inverse updates, and the visited
    span that makes rank-deficient statistics as cheap as full-rank ones.

    Args:
        n_features: e, dimension of the critic's basis φ(s).
        n_params: d, number of policy parameters (dimension of the score ψ).
        lam: eligibility decay λ ∈ [0, 1).
        beta: forgetting rate β ∈ [0, 1] (1: no forgetting, Algorithm 1).
        sign: ``"plus"`` — ``(A + ccᵀ/n)Ω = B`` (well posed, default); ``"printed"`` —
            ``(A - ccᵀ/n)Ω = B`` as printed in the thesis.
        population_shape: leading shape of independent learners (``()``: one learner).
        recursive: use low-rank inverse updates once the statistics are well conditioned;
            ``False`` re-solves from the statistics at every read (O(e³)).
        min_steps: first transition count at which the switch is checked (default ``2e``).
        check_every: first gap of the geometrically backed-off switch check.
        switch_rcond: reciprocal condition number required to switch (and to stay recursive).
        pinv_rtol: relative singular-value cutoff of the accumulate-phase solve.
        refresh_every: an accumulate-phase estimate younger than this many transitions is not
            solved again when read (1: every read after new data solves).
        observation_key, next_observation_key, score_key: tensordict keys of φ(s_t) (the
            observation s_t when there is a ``feature_map``), φ(s_{t+1}) (resp. s_{t+1}) and ψ_t.
        feature_map: ``None`` (φ(s) is the observation) or a callable / ``nn.Module``
            ``observation [*, obs_dim] -> φ(s) [*, e]`` (module docstring, *State features*;
            a module is a submodule, its buffers are in ``state_dict``).
        dtype, device: of the statistics (float64 recommended).

    Buffers (all in ``state_dict``): ``c [*pop, e]``, ``z [*pop, e]``, ``g [*pop, d]``,
    ``A [*pop, e, e]``, ``B [*pop, e, d]``, ``n [*pop]``, the inverse ``M [*pop, e, e]``, the
    estimate ``omega [*pop, e, d]`` (current after :meth:`estimate`), the complement projector
    of the visited span ``P [*pop, e, e]``, its complement scale ``mu [*pop]``, ``m_norm [*pop]``
    (``‖M‖_F²`` at the last inverse), ``rank [*pop]``
    (dimension of the visited span), ``steps [*pop]`` (transitions seen), ``recursive [*pop]``
    (rank-two phase), ``subspace [*pop]`` (low-rank updates on a rank-deficient span), and the
    schedule ``next_check``, ``check_gap``, ``failed_at`` (step of the last failed check) and
    ``solved_at`` (step of the last accumulate-phase solve), all ``[*pop]`` int64.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.modules import LSDCritic, SigmoidPolicy
        >>> mdp = kakade_two_state()
        >>> env = FiniteMDPEnv.from_mdp(mdp, batch_size=(3,), seed=0)  # 3 learners, one chain each
        >>> policy = SigmoidPolicy(2, population_shape=(3,), theta0=mdp.theta0)
        >>> _ = torch.manual_seed(0)
        >>> td = env.rollout(20, policy)  # a slice [3, 20]; observation = one-hot φ(s)
        >>> td["score"] = policy.score(td["observation"], td["action"]).detach()  # ψ_t [3, 20, 2]
        >>> critic = LSDCritic(2, 2, lam=0.5, population_shape=(3,))  # e = 2 features, d = 2 params
        >>> omega = critic.update(td)  # Ω [*pop, e, d]
        >>> omega.shape, critic(td["observation"]).shape  # ∇θ ln d(s) ≈ Ωᵀφ(s) at every step
        (torch.Size([3, 2, 2]), torch.Size([3, 20, 2]))
    """

    c: torch.Tensor
    z: torch.Tensor
    g: torch.Tensor
    A: torch.Tensor
    B: torch.Tensor
    n: torch.Tensor
    M: torch.Tensor
    omega: torch.Tensor
    P: torch.Tensor
    mu: torch.Tensor
    steps: torch.Tensor
    rank: torch.Tensor
    next_check: torch.Tensor
    check_gap: torch.Tensor
    failed_at: torch.Tensor
    solved_at: torch.Tensor
    recursive: torch.Tensor
    subspace: torch.Tensor
    #: host-side summaries of the buffers, not settings of a compiled graph (torchrl_nsg._compiled's
    #: key; a traced step does not read them, module docstring, *Compiled chunks*).
    _not_graph_settings = ("_maybe_fresh", "_all_full", "_any_tracked", "_all_tracked")
    _not_graph_settings += ("_any_sub", "_dirty")

    def __init__(
        self,
        n_features: int,
        n_params: int,
        *,
        lam: float = 0.0,
        beta: float = 1.0,
        sign: str = "plus",
        population_shape: Sequence[int] = (),
        recursive: bool = True,
        min_steps: int | None = None,
        check_every: int = 1,
        switch_rcond: float = 1e-8,
        pinv_rtol: float = 1e-10,
        refresh_every: int = 1,
        observation_key: NestedKey = "observation",
        next_observation_key: NestedKey = ("next", "observation"),
        score_key: NestedKey = "score",
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        feature_map: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> None:
        super().__init__()
        self.__dict__["_buffers"] = _Buffers()
        if feature_map is not None and not callable(feature_map):
            raise ValueError(
                f"feature_map: expected a callable or None, got {type(feature_map).__name__}"
            )
        self.feature_map = feature_map
        e = check_int("n_features", n_features, 1, strict=False)
        d = check_int("n_params", n_params, 1, strict=False)
        self.n_features, self.n_params = e, d
        self.lam = check_in_range("lam", lam, 0.0, 1.0, high_inclusive=False)
        self.beta = check_in_range("beta", beta, 0.0, 1.0)
        if sign not in _SIGNS:
            raise ValueError(f"sign: must be one of {_SIGNS}, got {sign!r}")
        self.sign = sign
        self.population_shape = pop = check_shape("population_shape", population_shape)
        if not isinstance(recursive, bool):
            raise ValueError(f"recursive: expected a bool, got {recursive!r}")
        self.use_recursive = recursive
        self.min_steps = (
            2 * e if min_steps is None else check_int("min_steps", min_steps, 1, strict=False)
        )
        self.check_every = check_int("check_every", check_every, 1, strict=False)
        self.switch_rcond = check_in_range(
            "switch_rcond", switch_rcond, 0.0, 1.0, low_inclusive=False
        )
        self.pinv_rtol = check_in_range("pinv_rtol", pinv_rtol, 0.0, 1.0, low_inclusive=False)
        self.refresh_every = check_int("refresh_every", refresh_every, 1, strict=False)
        self.observation_key = _check_key("observation_key", observation_key)
        self.next_observation_key = _check_key("next_observation_key", next_observation_key)
        self.score_key = _check_key("score_key", score_key)
        check_float_dtype("dtype", dtype)
        self._n_learners = max(1, math.prod(pop))
        # the step's Ω ([e, d] for one learner, else [N, e, d]) has the buffer's shape
        self._om_is_buf = not pop or (len(pop) == 1 and self._n_learners > 1)
        self._omega_shape = (*pop, e, d)
        self._can_recurse = recursive and self.beta > 0.0
        kw = {"dtype": dtype, "device": device}
        ikw = {"dtype": torch.int64, "device": device}
        self.register_buffer("c", torch.zeros(*pop, e, **kw))
        self.register_buffer("z", torch.zeros(*pop, e, **kw))
        self.register_buffer("g", torch.zeros(*pop, d, **kw))
        self.register_buffer("A", torch.zeros(*pop, e, e, **kw))
        self.register_buffer("B", torch.zeros(*pop, e, d, **kw))
        self.register_buffer("n", torch.zeros((*pop,), **kw))
        self.register_buffer("M", torch.zeros(*pop, e, e, **kw))
        self.register_buffer("omega", torch.zeros(*pop, e, d, **kw))
        self.register_buffer("P", torch.eye(e, **kw).expand(*pop, e, e).clone())
        self.register_buffer("mu", torch.ones((*pop,), **kw))
        self.register_buffer("m_norm", torch.zeros((*pop,), **kw))
        self.register_buffer("steps", torch.zeros((*pop,), **ikw))
        self.register_buffer("rank", torch.zeros((*pop,), **ikw))
        self.register_buffer("next_check", torch.full((*pop,), self.min_steps, **ikw))
        self.register_buffer("check_gap", torch.full((*pop,), self.check_every, **ikw))
        self.register_buffer("failed_at", torch.full((*pop,), -1, **ikw))
        self.register_buffer("solved_at", torch.zeros((*pop,), **ikw))
        self.register_buffer("recursive", torch.zeros((*pop,), dtype=torch.bool, device=device))
        self.register_buffer("subspace", torch.zeros((*pop,), dtype=torch.bool, device=device))
        self._flat: _Flat | None = None
        self._sync_flags()
        self.register_load_state_dict_post_hook(lambda module, keys: module._sync_flags())

    # ------------------------------------------------------------------------------------------
    def set_keys(self, **kwargs: NestedKey) -> LSDCritic:
        """Change ``observation_key``, ``next_observation_key`` and/or ``score_key``."""
        allowed = ("observation_key", "next_observation_key", "score_key")
        for name, key in kwargs.items():
            if name not in allowed:
                raise ValueError(f"{name}: unknown key name; allowed are {allowed}")
            setattr(self, name, _check_key(name, key))
        return self

    def reset(self) -> None:
        """Forget all statistics and traces (every learner starts afresh)."""
        for buf in (self.c, self.z, self.g, self.A, self.B, self.n, self.M, self.omega):
            buf.zero_()
        self.P.copy_(torch.eye(self.n_features, dtype=self.P.dtype, device=self.P.device))
        self.mu.fill_(1.0)
        self.m_norm.zero_()
        self.steps.zero_()
        self.rank.zero_()
        self.next_check.fill_(self.min_steps)
        self.check_gap.fill_(self.check_every)
        self.failed_at.fill_(-1)
        self.solved_at.zero_()
        self.recursive.zero_()
        self.subspace.zero_()
        self._sync_flags()

    def _sync_flags(self) -> None:
        """Python-side summaries of the buffers that let a step skip work (no tensor syncs):
        whether some learner may be fresh, has a deficient span, is tracked or in the subspace
        phase, and whether all are tracked. Each is exact or conservative."""
        tracked = self.recursive | self.subspace
        self._maybe_fresh = bool((self.n == 0).any())
        self._all_full = bool((self.rank == self.n_features).all())
        self._any_tracked = bool(tracked.any())
        self._all_tracked = bool(tracked.all())
        self._any_sub = bool(self.subspace.any())
        self._dirty = True

    def _after_graph(self) -> None:
        """After a compiled chunk (torchrl_nsg._compiled), whose traced steps leave the host-side
        summaries alone: re-read them from the buffers."""
        self._sync_flags()

    def _views(self) -> _Flat:
        f = self._flat
        bufs = self._buffers
        traced = tracing()  # (traced: built afresh, no memo, no host workspace)
        if not traced and f is not None and f.bufs is bufs and f.version == bufs.version:
            return f
        if not isinstance(bufs, _Buffers):  # replaced wholesale (an old pickle): count again
            bufs = self.__dict__["_buffers"] = _Buffers(bufs)
        f = _Flat()
        N, e, d = self._n_learners, self.n_features, self.n_params
        shapes = {"c": (N, e), "z": (N, e), "g": (N, d), "A": (N, e, e), "B": (N, e, d)}
        shapes.update(M=(N, e, e), omega=(N, e, d), P=(N, e, e))
        for k in _BUFFERS:
            setattr(f, _ALIAS.get(k, k), bufs[k].view(shapes.get(k, (N,))))
        A = f.A
        kw = {"dtype": A.dtype, "device": A.device}
        v1 = (2, 0, -1) if self.sign == "plus" else (0, 0, -1)  # V₁ = 2x - z or -z
        mix = ((1, 0, 0), (1, -1, 0), v1, (0, 0, 0), (1, 0, -1))  # x, x - m, V₁, (V₂), x - z
        mix = torch.tensor(mix, **kw).expand(N, 5, 3).contiguous()
        f.one = N == 1
        f.skinv = f.kinv_host = None
        if not traced and N <= _HOST_MAX and A.device.type == "cpu" and A.dtype == torch.float64:
            f.skinv = torch.zeros(N, 2, 2, dtype=A.dtype)
            f.kinv_host = f.skinv.numpy().reshape(4 * N)
        if f.one:
            f.sc, f.sz, f.sg, f.sn = f.c.view(e), f.z.view(e), f.g.view(d), f.n.view(())
            f.sA, f.sB, f.sM, f.sP = A.view(e, e), f.B.view(e, d), f.M.view(e, e), f.P.view(e, e)
            f.smu, f.sgrow, f.smix = f.mu.view(()), f.g.view(1, d), mix[0]
            f.omega, f.sel, f.sd = f.omega.view(e, d), (), 0
            f.mm, f.addmm, f.iaddmm = torch.mm, torch.addmm, torch.Tensor.addmm_
            if f.skinv is not None:
                f.skinv = f.skinv[0]
        else:
            f.sc, f.sz, f.sg, f.sn = f.c, f.z, f.g, f.n.view(N, 1)
            f.sA, f.sB, f.sM, f.sP = A, f.B, f.M, f.P
            f.smu, f.sgrow, f.smix = f.mu.view(N, 1, 1), f.g.view(N, 1, d), mix
            f.sel, f.sd = (N, 1, 1), 1
            f.mm, f.addmm, f.iaddmm = torch.bmm, torch.baddbmm, torch.Tensor.baddbmm_
        f.sMT = f.sM.mT
        if traced:
            return f
        f.bufs, f.version = bufs, bufs.version
        self._flat = f
        return f

    def _set_omega(self, f: _Flat, om: torch.Tensor) -> None:
        """Rebind Ω to ``om``, in the step's shape or ``[N, e, d]`` (estimates handed out earlier
        keep their values)."""
        if f.one and om.ndim == 3:
            om = om[0]
        view = om if self._om_is_buf else om.view(self._omega_shape)
        dict.__setitem__(self._buffers, "omega", view)  # (the flat views stay valid)
        f.omega = om

    @property
    def _s(self) -> float:
        return 1.0 if self.sign == "plus" else -1.0

    def system_matrix(self) -> torch.Tensor:
        """``G = A ± ccᵀ/n`` ``[*pop, e, e]`` from the current statistics (zero before data)."""
        n = self.n.clamp_min(1.0)[..., None, None]
        return self.A + self._s * self.c.unsqueeze(-1) * self.c.unsqueeze(-2) / n

    # ------------------------------------------------------------------------------------------
    def _get(
        self, td: TensorDictBase, key: NestedKey, name: str, last: int, mapped: bool = False
    ) -> torch.Tensor:
        x = tensordict_entry(td, key, name)
        if mapped and self.feature_map is not None:
            if not torch.is_tensor(x):
                raise ValueError(f"{name}: entry {key!r} must be a tensor")
            x = self.feature_map(x)
            if not torch.is_tensor(x):
                raise ValueError(f"feature_map: must return a tensor, got {type(x).__name__}")
        if not torch.is_tensor(x) or not torch.is_floating_point(x):
            raise ValueError(f"{name}: entry {key!r} must be a floating point tensor")
        want = (*td.batch_size, last)
        if tuple(x.shape) != want:
            raise ValueError(f"{name}: entry {key!r} must have shape {want}, got {tuple(x.shape)}")
        x = x.to(dtype=self.A.dtype, device=self.A.device)
        if not torch.isfinite(x).all():
            raise ValueError(f"{name}: entry {key!r} contains NaN or infinite entries")
        return x

    def _inverse_check(self, G: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(G⁻¹, ok)`` for ``G [N, e, e]``; ok where G⁻¹ exists and rcond₁ ≥ switch_rcond."""
        Ginv, info = torch.linalg.inv_ex(G)
        ok = (info == 0) & torch.isfinite(Ginv).all(-1).all(-1)
        Ginv = torch.where(ok[:, None, None], Ginv, torch.zeros_like(Ginv))
        norm = torch.linalg.matrix_norm(G, ord=1) * torch.linalg.matrix_norm(Ginv, ord=1)
        ok = ok & (norm > 0) & (norm * self.switch_rcond <= 1.0)
        return Ginv, ok

    def _system(self, f: _Flat, idx: torch.Tensor | None) -> torch.Tensor:
        """``G = A + s ccᵀ/n`` of the learners ``idx`` ``[k, e, e]`` (``None``: all, ``[N, e, e]``,
        from the buffers without gathered copies; the same operations)."""
        if idx is None:
            c, n, A = f.c, f.n.clamp_min(1.0), f.A
        else:
            c, n, A = f.c[idx], f.n[idx].clamp_min(1.0), f.A[idx]
        return A + self._s * c.unsqueeze(-1) * c.unsqueeze(-2) / n[:, None, None]

    # ------------------------------------------------------------------------------------------
    def _advance(self, f: _Flat, x: torch.Tensor, xn: torch.Tensor, p: torch.Tensor) -> None:
        """One transition ``(φ(s_t), φ(s_{t+1}), ψ_t)`` ``[N, e], [N, e], [N, d]`` (one learner:
        ``[e], [e], [d]``) of every learner: the recursion of the module docstring, written once
        (``step`` and ``update`` both call it). Statistics and M are updated in place; Ω is
        rebound."""
        lam, beta, e = self.lam, self.beta, self.n_features
        c, z, g, n = f.sc, f.sz, f.sg, f.n
        # traced (module docstring, *Compiled chunks*): the host-side summaries are read as
        # "maybe" (some learner fresh, tracked, in the subspace phase, with a deficient span;
        # not all tracked) and the masked forms run for every learner
        traced = tracing()
        if lam == 0.0:  # the λ = 0 and β = 1 special cases below are the same numbers
            z.copy_(x)
        else:
            z.mul_(lam).add_(x, alpha=1.0 - lam)
        if traced or self._maybe_fresh:  # a learner is fresh only before its first transition
            fresh = n == 0
            if host_any(fresh):
                f.z.copy_(torch.where(fresh[:, None], x, f.z))
                f.c.copy_(torch.where(fresh[:, None], x, f.c))
                n.masked_fill_(fresh, 1.0)
                if traced or not self._all_full:
                    self._grow_span(f, x, fresh)
            self._maybe_fresh = False
        tracked = traced or self._any_tracked
        if tracked and f.one and not traced:  # n, w = βn/(βn + 1) as floats (the same IEEE ops)
            nf = f.sn.item()
            m = c / nf  # the mean c/n before this transition
            bn = nf * beta
            f.sn.fill_(bn + 1.0)  # n := βn + 1
            w = bn / (bn + 1.0)
        elif tracked:
            m = c / f.sn
            bn = f.sn * beta
            torch.add(bn, 1.0, out=f.sn)
            w = bn.div_(f.sn)  # [N, 1]
        else:
            n.mul_(beta).add_(1.0)
        if beta != 1.0:
            c.mul_(beta)
        c.add_(xn)
        if lam == 0.0:
            g.copy_(p)
        else:
            g.mul_(lam).add_(p)
        if tracked:  # rows Uᵀ = [x; x - m], Vᵀ, (x - z)ᵀ: one product of [x; m; z], then V₂
            R = f.mm(f.smix, torch.stack([xn, m, z], f.sd))  # [N, 5, e]
            rows = R.unbind(f.sd)  # rows[1] = x - m, rows[3] = V₂ (zero so far)
            wv = -w if self.sign == "plus" else w
            if traced:  # (a traced out= must be contiguous; the same product)
                rows[3].copy_(rows[1] * wv)
            else:
                torch.mul(rows[1], wv, out=rows[3])
            Ut, Vt, dz = R.split_with_sizes((2, 2, 1), f.sd)
        else:
            dz = (xn - z).unsqueeze(-2)
        xcol = xn.unsqueeze(-1)  # [N, e, 1]
        f.iaddmm(f.sA, xcol, dz, beta=beta)
        f.iaddmm(f.sB, xcol, f.sgrow, beta=beta)
        f.steps.add_(1)
        self._set_dirty(True)
        if not self._can_recurse:
            return
        q = None if not traced and self._all_full else self._new_direction(f, xn)
        if tracked:
            self._low_rank(f, xn, Ut, Vt)
        if q is not None:
            new = q.ne(0).any(-1)
            f.P.sub_(q.unsqueeze(-1) * q.unsqueeze(-2))
            f.rank.add_(new)
            f.P.masked_fill_((new & (f.rank == e))[:, None, None], 0.0)
            if not traced:
                self._all_full = bool((f.rank == e).all())
            if traced or self._any_sub:  # the span grew: switch check now, on the new span
                self._fall_back(f, f.sub & new)
        if traced or self._any_sub:  # ‖M‖_F halved since its inverse: invert afresh
            shrunk = f.sub & (4.0 * f.M.pow(2).sum((-1, -2)) <= f.m_norm)
            self._fall_back(f, shrunk)  # (module docstring)
        if traced or not self._all_tracked:
            self._check(f)

    def _new_direction(self, f: _Flat, xn: torch.Tensor) -> torch.Tensor | None:
        """The unit direction ``q [N, e]`` that ``xn`` adds to the visited span (zero rows where
        none), or None when no learner's span grows."""
        P = f.P
        r = P @ xn.unsqueeze(-1)
        nr = torch.linalg.vector_norm(r, dim=(-1, -2))
        new = (f.rank < self.n_features) & (nr > _SPAN_RTOL * torch.linalg.vector_norm(xn, dim=-1))
        if not host_any(new):
            return None
        r = (P @ r).squeeze(-1)  # projected twice only when the span grows
        nr = torch.linalg.vector_norm(r, dim=-1)
        return torch.where(new[:, None], r / torch.where(new, nr, 1.0)[:, None], 0.0)

    def _grow_span(self, f: _Flat, x: torch.Tensor, mask: torch.Tensor) -> None:
        """Add ``x [N, e]`` to the visited span of the learners in ``mask`` (their first state;
        the learners are not tracked yet, so only P and the rank change)."""
        q = self._new_direction(f, x)
        if q is None:
            return
        q = torch.where(mask[:, None], q, 0.0)
        new = q.ne(0).any(-1)
        f.P.sub_(q.unsqueeze(-1) * q.unsqueeze(-2))
        f.rank.add_(new)
        f.P.masked_fill_((new & (f.rank == self.n_features))[:, None, None], 0.0)
        if not tracing():
            self._all_full = bool((f.rank == self.n_features).all())

    def _low_rank(self, f: _Flat, xn: torch.Tensor, Ut: torch.Tensor, Vt: torch.Tensor) -> None:
        """Woodbury rank-two update of ``M = (G + μP)⁻¹`` and Ω for the tracked learners
        (module docstring, *Rank-two update*), after the statistics took the transition.

        ``Uᵀ = [x; x - m]`` and ``Vᵀ = [2x - z; -w(x - m)]`` (plus) or ``[-z; w(x - m)]``
        (printed), ``[N, 2, e]`` (one learner: ``[2, e]``; x = φ(s_{t+1}), m = c/n before the
        transition, z = z_t). The arithmetic is that of the module docstring, term for term:
        ``M̃U``, ``VᵀM̃``, ``K = I₂ + VᵀM̃U``, ``M' = M/β - M̃U (K⁻¹ VᵀM̃)``,
        ``Ω' = Ω - M̃U (K⁻¹ (VᵀΩ)) + (M'x) gᵀ``; the products with M are taken in the row layout
        (``(M̃U)ᵀ = UᵀM̃ᵀ``, ``(M'x)ᵀ = xᵀM'ᵀ``: the same sums, several times faster on MKL than
        a narrow right factor), M is updated in place, Ω' is a new tensor."""
        beta = self.beta
        M, Om, mm, addmm = f.sM, f.omega, f.mm, f.addmm
        MUt = mm(Ut, f.sMT)  # (MU)ᵀ [N, 2, e]
        VM = mm(Vt, M)  # VᵀM [N, 2, e]
        if beta != 1.0:
            MUt, VM = MUt / beta, VM / beta  # M̃ = M/β
        traced = tracing()  # (traced: every learner, masked below; module docstring)
        decay = (traced or self._any_sub) and beta < 1.0
        if decay:  # (βG + μP)⁻¹ = M/β - (1-β)/(βμ) P; P = 0 (exact zeros) in rank two
            cP = ((1.0 - beta) / (beta * f.smu)) * f.sP
            MUt = MUt - mm(Ut, cP.mT)
            VM = VM - mm(Vt, cP)
        MU = MUt.mT
        Kinv, good = self._capacitance(f, mm(Vt, MU))  # K = I₂ + VᵀM̃U [N, 2, 2]
        Omnew = addmm(Om, MU, mm(Kinv, mm(Vt, Om)), alpha=-1.0)  # Ω - M̃U K⁻¹ VᵀΩ
        tr = None if not traced and self._all_tracked else f.rec | f.sub
        if tr is not None:
            good = tr if good is None else good & tr
        if good is None and not decay:
            Mnew = f.iaddmm(M, MU, mm(Kinv, VM), beta=1.0 / beta, alpha=-1.0)
        else:
            Mnew = addmm(M, MU, mm(Kinv, VM), beta=1.0 / beta, alpha=-1.0)
            if decay:
                Mnew = Mnew - cP
        # Ω' = M'(βB + x gᵀ) = Ω - M̃U K⁻¹ VᵀΩ + (M'x) gᵀ, since M̃βB = MB = Ω
        if f.one:
            Omnew.addr_(torch.mv(Mnew, xn), f.sg)
        else:
            MT = f.sMT if Mnew is M else Mnew.mT
            Omnew.baddbmm_(torch.bmm(Ut.narrow(1, 0, 1), MT).mT, f.sgrow)
        if good is None:
            if Mnew is not M:
                M.copy_(Mnew)
            self._set_omega(f, Omnew)
            return
        sel = good.view(f.sel)
        M.copy_(torch.where(sel, Mnew, M))
        self._set_omega(f, torch.where(sel, Omnew, Om))
        self._fall_back(f, ~good if tr is None else tr & ~good)

    def _capacitance(self, f: _Flat, VMU: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(K⁻¹, good)`` for ``K = I₂ + VMU = [[a, b], [c, d]]`` (``VMU = VᵀM̃U [N, 2, 2]``,
        overwritten for the tensor ops) in closed form,
        ``K⁻¹ = [[d, -b], [-c, a]]/det``: ``good [N]`` marks the learners whose K passes the
        condition test (``None``: all of them), ``rcond₁ = |det|/(‖K‖₁‖K‖_∞) ≥ switch_rcond``
        with a finite det (``‖K⁻¹‖₁ = ‖adj K‖₁/|det| = ‖K‖_∞/|det|``); the other learners get
        placeholder values (discarded by the caller). A small float64 population on the CPU does
        the 2×2 arithmetic on the host (Python floats: the same IEEE double operations as the
        tensor ops, bit for bit, into the workspace ``skinv``; a few µs where a dozen tensor ops
        on [N] cost tens); otherwise tensor ops."""
        rc = self.switch_rcond
        out = f.skinv
        if out is None:
            K = VMU
            K.diagonal(dim1=-2, dim2=-1).add_(1.0)
            kf = K.view(-1, 4)
            k00, k01, k10, k11 = kf.unbind(-1)
            a00, a01, a10, a11 = kf.abs().unbind(-1)
            det = k00 * k11 - k01 * k10
            # ‖K‖₁ ‖K‖_∞ (‖K⁻¹‖₁ = ‖adj K‖₁/|det| = ‖K‖_∞/|det|)
            knorms = torch.maximum(a00 + a10, a01 + a11) * torch.maximum(a00 + a01, a10 + a11)
            good = torch.isfinite(det) & (det.abs() >= rc * knorms)
            if not host_any(~good):
                safe, good = det, None
            else:
                safe = torch.where(good, det, 1.0)
            Kinv = torch.stack([k11, -k01, -k10, k00], -1).view(-1, 2, 2) / safe[:, None, None]
            return Kinv.view(K.shape), good
        inf = math.inf
        if f.one:  # VMU [2, 2]
            ((a, b), (c, d)) = VMU.tolist()
            a, d = a + 1.0, d + 1.0
            det = a * d - b * c
            if -inf < det < inf:
                aa, ab, ac, a_d = abs(a), abs(b), abs(c), abs(d)
                n1, n2, i1, i2 = aa + ac, ab + a_d, aa + ab, ac + a_d  # columns, rows
                if abs(det) >= rc * (n1 if n1 > n2 else n2) * (i1 if i1 > i2 else i2):
                    # det = 0 passes only for K = 0, whose tensor-op inverse is 0/0
                    f.kinv_host[:] = (d / det, -b / det, -c / det, a / det) if det else _NAN4
                    return out, None
            return out, torch.zeros(1, dtype=torch.bool)
        vals: list[float] = []
        bad: list[int] = []
        for i, ((a, b), (c, d)) in enumerate(VMU.tolist()):
            a, d = a + 1.0, d + 1.0
            det = a * d - b * c
            if -inf < det < inf:
                aa, ab, ac, a_d = abs(a), abs(b), abs(c), abs(d)
                n1, n2, i1, i2 = aa + ac, ab + a_d, aa + ab, ac + a_d
                if abs(det) >= rc * (n1 if n1 > n2 else n2) * (i1 if i1 > i2 else i2):
                    vals += (d / det, -b / det, -c / det, a / det) if det else _NAN4
                    continue
            vals += (0.0, 0.0, 0.0, 0.0)
            bad.append(i)
        f.kinv_host[:] = vals
        if not bad:
            return out, None
        good = torch.ones(len(vals) // 4, dtype=torch.bool)
        good[bad] = False
        return out, good

    def _fall_back(self, f: _Flat, lost: torch.Tensor) -> None:
        """Send the learners ``lost [N]`` back to accumulate-and-solve, re-checked at once."""
        if not host_any(lost):
            return
        f.rec.masked_fill_(lost, False)
        f.sub.masked_fill_(lost, False)
        f.next_check.copy_(torch.where(lost, f.steps, f.next_check))
        f.gap.masked_fill_(lost, self.check_every)
        f.solved_at.masked_fill_(lost, _NEVER)
        if tracing():
            return
        tracked = f.rec | f.sub
        self._any_tracked = bool(tracked.any())
        self._all_tracked = False
        self._any_sub = bool(f.sub.any())

    def _check(self, f: _Flat) -> None:
        """The switch check of the untracked learners that are due (module docstring).

        Eager, on the due learners gathered (``index_copy`` back); traced, on every learner,
        each result kept only where due (``torch.where``: the same numbers for the due ones)."""
        steps = f.steps
        due = steps >= f.next_check
        traced = tracing()
        if traced or self._any_tracked:
            due = due & ~(f.rec | f.sub)
        if not host_any(due):
            return
        e = self.n_features
        if traced:
            idx = None

            def take(t: torch.Tensor) -> torch.Tensor:
                return t

            def put(t: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
                return torch.where(due.view(-1, *([1] * (t.ndim - 1))), new, t)

            def put_(t: torch.Tensor, new: torch.Tensor) -> None:
                t.copy_(put(t, new))
        else:
            idx = due.nonzero().squeeze(-1)

            def take(t: torch.Tensor) -> torch.Tensor:
                return t[idx]

            def put(t: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
                return t.index_copy(0, idx, new)

            def put_(t: torch.Tensor, new: torch.Tensor) -> None:
                t.index_copy_(0, idx, new)

        G = self._system(f, idx)
        full = take(f.rank) == e
        if host_any(~full):
            mu = torch.linalg.matrix_norm(G, ord=1)
            mu = torch.where(full | (mu <= 0) | ~torch.isfinite(mu), 1.0, mu)
            G = G + mu[:, None, None] * take(f.P)  # (P = 0 where full: G itself)
        else:
            mu = torch.ones_like(take(f.mu))
        Ginv, ok = self._inverse_check(G)
        okm = ok[:, None, None]
        put_(f.M, torch.where(okm, Ginv, take(f.M)))
        om = f.omega.view(f.B.shape)  # [N, e, d]
        self._set_omega(f, put(om, torch.where(okm, Ginv @ take(f.B), take(om))))
        put_(f.mu, torch.where(ok, mu, take(f.mu)))
        put_(f.m_norm, torch.where(ok, Ginv.pow(2).sum((-1, -2)), take(f.m_norm)))
        put_(f.rec, ok & full)
        put_(f.sub, ok & ~full)
        st = take(steps)
        gap = take(f.gap)
        put_(f.next_check, torch.where(ok, take(f.next_check), st + gap))
        gap = torch.where(ok, self.check_every, (2 * gap).clamp_max(_MAX_GAP))
        put_(f.gap, gap)
        put_(f.failed_at, torch.where(ok, take(f.failed_at), st))
        if not traced and bool(ok.any()):
            tracked = f.rec | f.sub
            self._any_tracked = True
            self._all_tracked = bool(tracked.all())
            self._any_sub = bool(f.sub.any())

    # ------------------------------------------------------------------------------------------
    def step(self, x: torch.Tensor, x_next: torch.Tensor, psi: torch.Tensor) -> None:
        """One transition of every learner from plain tensors, in place on the buffers.

        ``x = φ(s_t) [*pop, e]``, ``x_next = φ(s_{t+1}) [*pop, e]``, ``psi = ψ_t [*pop, d]``, in
        the critic's dtype and device (the caller's contract: nothing is validated or
        converted). Ω is not solved here: read it with :meth:`estimate` (the rank-two and
        subspace phases keep it current at O(e² + ed) per step; the accumulate phase solves it
        at the read). Runs without autograd (inputs that require grad are read as constants).
        """
        if torch.is_grad_enabled() and (
            x.requires_grad or x_next.requires_grad or psi.requires_grad
        ):
            with torch.no_grad():
                return self.step(x, x_next, psi)
        f = self._views()
        if x_next.ndim != (1 if f.one else 2):  # the step's shapes: [e] or [N, e]
            shape = () if f.one else (self._n_learners,)
            e, d = self.n_features, self.n_params
            x, x_next, psi = x.reshape(*shape, e), x_next.reshape(*shape, e), psi.reshape(*shape, d)
        self._advance(f, x, x_next, psi)

    def estimate(self) -> torch.Tensor:
        """Ω ``[*pop, e, d]`` of the statistics so far.

        Tracked learners (rank-two or subspace phase) whose M or Ω is not finite fall back to
        accumulate-and-solve; accumulate-phase learners whose last solve is ``refresh_every`` or
        more transitions old are solved now (``G⁻¹B`` or ``pinv(G)B``, module docstring). The
        returned tensor is the ``omega`` buffer, which later steps rebind, not modify (it reads
        the buffers only: no autograd).
        """
        bufs = self._buffers
        if not self._dirty:
            return bufs["omega"]
        traced = tracing()  # (traced: every learner, masked; module docstring)
        f = self._flat
        if (
            not traced
            and self._all_tracked
            and f is not None
            and f.bufs is bufs
            and f.version == bufs.version
        ):
            # every learner tracked (the common case, at no cost beyond the check below)
            if math.isfinite(float(f.M.sum()) + float(f.omega.sum())):
                self._set_dirty(False)
                return bufs["omega"]
        f = self._views()
        if traced:
            fin = torch.isfinite(f.M.sum((-1, -2)) + f.omega.sum((-1, -2)))
            self._fall_back(f, (f.rec | f.sub) & ~fin)
        elif self._any_tracked:
            # a sum is finite only if every term is (an overflowing sum only re-solves); one
            # sum over all learners first, per learner only when it is not finite
            if not math.isfinite(float(f.M.sum()) + float(f.omega.sum())):
                fin = torch.isfinite(f.M.sum((-1, -2)) + f.omega.sum((-1, -2)))
                if not bool(fin.all()):
                    self._fall_back(f, (f.rec | f.sub) & ~fin)
        if traced or not self._all_tracked:
            stale = f.steps - f.solved_at >= self.refresh_every
            if traced or self._any_tracked:
                stale = stale & ~(f.rec | f.sub)
            if traced:  # every learner solved, kept where stale
                with torch.no_grad():
                    sel = stale[:, None, None]
                    omega = torch.where(sel, self._solve(f, None, stale), f.omega.view(f.B.shape))
                self._set_omega(f, omega)
                f.solved_at.copy_(torch.where(stale, f.steps, f.solved_at))
            elif bool(stale.all()):  # (one learner, or none tracked: no gathers, no scatter)
                with torch.no_grad():
                    self._set_omega(f, self._solve(f, None))
                f.solved_at.copy_(f.steps)
            elif bool(stale.any()):
                idx = stale.nonzero().squeeze(-1)
                with torch.no_grad():
                    omega = f.omega.view(f.B.shape).index_copy(0, idx, self._solve(f, idx))
                self._set_omega(f, omega)
                f.solved_at.index_copy_(0, idx, f.steps[idx])
        self._set_dirty(False)
        return self._buffers["omega"]

    def _set_dirty(self, value: bool) -> None:
        """Whether Ω may be out of date (a plain attribute: no ``nn.Module.__setattr__``)."""
        self.__dict__["_dirty"] = value

    def _solve(
        self, f: _Flat, idx: torch.Tensor | None, used: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Accumulate-phase estimate ``G⁻¹B`` (well conditioned) or ``pinv(G)B`` ``[k, e, d]``
        of the learners ``idx`` (``None``: all, ``[N, e, d]``); a failed switch check at this
        step, or a rank-deficient visited span, goes straight to ``pinv`` (G is known to fail the
        condition test). When every learner takes the same branch, its one product runs on the
        buffers as they are (no gathered copy of B, no product that is thrown away: in the
        ``pinv`` branch the inverse's ``G⁻¹B`` is not formed); the numbers are those of the
        general path, which forms the same products on the same shapes.

        Traced (``idx = None``): both branches for every learner, each learner's kept (the
        general path's numbers); ``used [N]`` marks the learners whose result is kept, the
        others' ``pinv`` is of a zero matrix (no SVD of a matrix whose result is discarded)."""
        pinv = torch.linalg.pinv
        if tracing():
            G, B = self._system(f, None), f.B
            known_bad = f.failed_at == f.steps
            if self._can_recurse:
                known_bad = known_bad | (f.rank < self.n_features)
            Ginv, ok = self._inverse_check(G)
            bad = (known_bad | ~ok)[:, None, None]
            Gp = torch.where(bad if used is None else bad & used[:, None, None], G, 0.0)
            return torch.where(bad, pinv(Gp, rtol=self.pinv_rtol) @ B, Ginv @ B)
        if idx is None:
            G, B = self._system(f, None), f.B
            known_bad = f.failed_at == f.steps
            if self._can_recurse and not self._all_full:
                known_bad = known_bad | (f.rank < self.n_features)
            if bool(known_bad.all()):
                return pinv(G, rtol=self.pinv_rtol) @ B
            if not bool(known_bad.any()):
                Ginv, ok = self._inverse_check(G)
                if bool(ok.all()):
                    return Ginv @ B
                if not bool(ok.any()):
                    return pinv(G, rtol=self.pinv_rtol) @ B
            idx = torch.arange(G.shape[0], device=G.device)  # mixed branches: the general path
        G, B = self._system(f, idx), f.B[idx]
        known_bad = f.failed_at[idx] == f.steps[idx]
        if self._can_recurse:
            known_bad = known_bad | (f.rank[idx] < self.n_features)
        omega = torch.empty_like(B)
        bad = known_bad
        if not bool(known_bad.all()):
            try_inv = (~known_bad).nonzero().squeeze(-1)
            Ginv, ok = self._inverse_check(G[try_inv])
            omega[try_inv] = Ginv @ B[try_inv]
            bad = known_bad.index_copy(0, try_inv, ~ok)
        if bool(bad.any()):
            omega[bad] = torch.linalg.pinv(G[bad], rtol=self.pinv_rtol) @ B[bad]
        return omega

    @torch.no_grad()
    def update(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Consume ``[*pop, T]`` transitions in time order and return Ω ``[*pop, e, d]``.

        Reads ``observation_key`` (φ(s_t), ``[*pop, T, e]``; with a ``feature_map`` the
        observation ``[*pop, T, *obs_shape]``, mapped here), ``next_observation_key``
        (φ(s_{t+1}), likewise) and ``score_key`` (ψ_t, ``[*pop, T, d]``). Each
        learner's chain must continue where its previous update stopped (the traces carry over).
        Validates once, runs the step body of :meth:`step` T times and returns :meth:`estimate`.
        """
        bs = check_slice(tensordict, self.population_shape, "*population_shape")
        e, d = self.n_features, self.n_params
        phi = self._get(tensordict, self.observation_key, "observation_key", e, mapped=True)
        phin = self._get(
            tensordict, self.next_observation_key, "next_observation_key", e, mapped=True
        )
        psi = self._get(tensordict, self.score_key, "score_key", d)
        T, N = bs[-1], self._n_learners
        f = self._views()
        if f.one:  # the step's shapes [e], [e], [d]
            phi, phin, psi = phi.reshape(T, e), phin.reshape(T, e), psi.reshape(T, d)
            for t in range(T):
                self._advance(f, phi[t], phin[t], psi[t])
        else:
            phi, phin, psi = phi.reshape(N, T, e), phin.reshape(N, T, e), psi.reshape(N, T, d)
            for t in range(T):
                self._advance(f, phi[:, t], phin[:, t], psi[:, t])
        return self.estimate()

    # ------------------------------------------------------------------------------------------
    def featurize(self, observation: torch.Tensor) -> torch.Tensor:
        """φ(s) ``[*batch, e]`` in the critic's dtype: ``feature_map(observation)`` for
        ``observation [*batch, *obs_shape]``, or the input itself (cast) without a map. No
        validation (the per-step path calls it): :meth:`update` and :meth:`lsd` check shapes."""
        if self.feature_map is not None:
            observation = self.feature_map(observation)
        return observation.to(self.A.dtype)

    def featurize_pair(
        self, observation: torch.Tensor, next_observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(φ(s_t), φ(s_{t+1}))`` of one step of every chain, in the critic's dtype (the
        per-step path's :meth:`featurize`). With a ``feature_map``, φ(s_t) of a step is
        φ(s_{t+1}) of the step before when ``observation`` is that step's ``next_observation``
        tensor, unchanged (the runner's case): it is mapped once, not twice."""
        fmap = self.feature_map
        dt = self._buffers["A"].dtype
        if fmap is None:
            return observation.to(dt), next_observation.to(dt)
        last = self.__dict__.get("_last_next")
        if last is not None and last[0] is observation and last[1] == observation._version:
            phi = last[2]
        else:
            phi = fmap(observation).to(dt)
        phin = fmap(next_observation).to(dt)
        self.__dict__["_last_next"] = (next_observation, next_observation._version, phin)
        return phi, phin

    def lsd(self, features: torch.Tensor) -> torch.Tensor:
        """The estimate ``Ωᵀφ(s)``: ``features [*pop, *rest, e]`` -> ``[*pop, *rest, d]``
        (with a ``feature_map``: the observations ``[*pop, *rest, *obs_shape]``, mapped first).

        With no population, any leading shape is accepted; with one, the leading dims of the
        features must be the population shape.
        """
        if not torch.is_tensor(features) or features.ndim < 1:
            raise ValueError("features: expected a tensor [..., n_features]")
        if self.feature_map is not None:
            features = self.feature_map(features)
        e = self.n_features
        if features.shape[-1] != e:
            raise ValueError(
                f"features: last dim must be n_features={e}, got {tuple(features.shape)}"
            )
        pop = self.population_shape
        omega = self.estimate()
        features = features.to(omega.dtype)
        if not pop:
            return features @ omega
        npop = len(pop)
        if features.shape[:npop] != pop:
            raise ValueError(
                f"features: leading dims {tuple(features.shape)} must start with the population "
                f"shape {tuple(pop)}"
            )
        rest = features.ndim - 1 - npop
        omega = omega.reshape(*pop, *([1] * rest), e, self.n_params)
        return (features.unsqueeze(-2) @ omega).squeeze(-2)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`lsd`."""
        return self.lsd(features)

    def extra_repr(self) -> str:
        return (
            f"n_features={self.n_features}, n_params={self.n_params}, lam={self.lam}, "
            f"beta={self.beta}, sign={self.sign!r}, population_shape={tuple(self.population_shape)}"
        )


def resolve_lsd_critic(
    actor_network,
    lsd_critic: LSDCritic | None,
    chain_shape: Sequence[int],
    *,
    lam: float,
    beta: float,
    sign: str,
    feature_map: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> LSDCritic:
    """The LSD critic of a loss: ``lsd_critic`` checked against ``actor_network`` (population
    shape starting with the policy's, ``n_params`` = the policy's d), or, when ``None``, a new
    :class:`LSDCritic` with population ``(*pop, *chain_shape)`` (one critic per chain), the given
    ``lam``, ``beta``, ``sign``, the policy's dtype and basis φ(s) = ``feature_map(s)`` (e from
    one call on a zero observation) or, without a map, the policy's 1-D observation. Every
    refusal is a ValueError naming the field (``feature_map`` is a loss's ``lsd_feature_map``)."""
    pop = actor_network.population_shape
    d = actor_network.n_params
    if feature_map is not None and not callable(feature_map):
        raise ValueError(
            f"lsd_feature_map: expected a callable or None, got {type(feature_map).__name__}"
        )
    if lsd_critic is None:
        fshape = tuple(actor_network.feature_shape)
        dtype = actor_network.theta.dtype
        if feature_map is None:
            if len(fshape) != 1:
                raise ValueError(
                    "lsd_feature_map: required when the observation is not a feature vector "
                    f"(feature shape {fshape}): give a map observation -> φ(s) [*, e] (or an "
                    "lsd_critic)"
                )
            e = fshape[0]
        else:
            with torch.no_grad():
                probe = feature_map(torch.zeros(fshape, dtype=dtype))
            if not torch.is_tensor(probe) or probe.ndim != 1:
                got = tuple(probe.shape) if torch.is_tensor(probe) else type(probe).__name__
                raise ValueError(
                    f"lsd_feature_map: must map an observation {fshape} to a vector [e], got {got}"
                )
            e = int(probe.shape[0])
        chains = check_shape("chain_shape", chain_shape)
        return LSDCritic(
            e,
            d,
            lam=lam,
            beta=beta,
            sign=sign,
            population_shape=(*pop, *chains),
            dtype=dtype,
            feature_map=feature_map,
        )
    if not isinstance(lsd_critic, LSDCritic):
        raise ValueError(f"lsd_critic: expected an LSDCritic, got {type(lsd_critic).__name__}")
    if feature_map is not None and lsd_critic.feature_map is not feature_map:
        raise ValueError(
            "lsd_feature_map: the given lsd_critic has its own feature_map; pass the map to the "
            "LSDCritic (feature_map=...) instead"
        )
    if lsd_critic.population_shape[: len(pop)] != pop:
        raise ValueError(
            f"lsd_critic: population shape {tuple(lsd_critic.population_shape)} must "
            f"start with the policy's {tuple(pop)}"
        )
    if lsd_critic.n_params != d:
        raise ValueError(
            f"lsd_critic: n_params {lsd_critic.n_params} differs from the policy's {d}"
        )
    return lsd_critic
