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

Per-step cost. A learner starts in the *accumulate-and-solve* phase: the statistics are
accumulated and, at the end of every :meth:`LSDCritic.update`, Ω is solved from them. Early
statistics are singular (A has rank ≤ t after t steps); there Ω is the minimum-norm least-squares
solution ``pinv(G) B`` of ``G = A + s ccᵀ/n``, with singular values below ``pinv_rtol`` times the
largest discarded (relative cutoff, default 1e-10). **Switching rule:** from ``min_steps``
transitions on (default ``2e``), every ``check_every`` steps, ``G⁻¹`` is formed and its reciprocal
1-norm condition number ``1/(‖G‖₁‖G⁻¹‖₁)`` compared with ``switch_rcond`` (default 1e-8); once it
passes, the learner keeps ``M = G⁻¹`` and switches to *rank-two* Sherman–Morrison–Woodbury
updates: writing ``m = c/n`` and ``w = βn/(βn+1)``, the identity
``c'c'ᵀ/n' = β ccᵀ/n + x xᵀ - w (x - m)(x - m)ᵀ`` (x = φ(s_{t+1})) gives

    plus:     G' = β G + x (2x - z)ᵀ - w (x - m)(x - m)ᵀ
    printed:  G' = β G - x zᵀ        + w (x - m)(x - m)ᵀ

i.e. ``G' = βG + UVᵀ`` with ``U = [x, x - m]`` and ``V = [2x - z, -w(x - m)]`` (plus) or
``V = [-z, w(x - m)]`` (printed), all ``[e, 2]``. Woodbury gives ``M' = M̃ - M̃U K⁻¹ VᵀM̃`` with
``M̃ = M/β`` and ``K = I₂ + VᵀM̃U``, and, since ``M̃ βB = MB = Ω``, the estimate follows as
``Ω' = Ω - M̃U K⁻¹ (VᵀΩ) + (M'x) g_tᵀ``: O(e² + ed) per step, no O(e³) solve and no O(e²d)
product. If the 2×2 capacitance matrix K becomes ill conditioned (reciprocal condition below
``switch_rcond``), or M or Ω is not finite at the end of an update, the learner falls back to
accumulate-and-solve and is re-checked by the switching rule (per learner: a fault in one learner
does not touch the others). β = 0 keeps no memory, so such a learner never switches. The checks
happen at fixed step counts, so feeding T steps at once or T single steps gives the same states
(bit for bit in the absence of faults). ``recursive=False`` never switches (re-solve at every
update, the reference the bench ``bench/bench_lsd_update.py`` compares with).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_nsg._validation import check_in_range, check_int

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


class LSDCritic(nn.Module):
    """Linear LSD estimate ``∇̂θ ln d(s) = Ωᵀφ(s)`` fitted by LSLSD(λ) (ch. 4, Alg. 1–3).

    See the module docstring for the statistics, the readings of the printed algorithms, and the
    switching rule between accumulate-and-solve and rank-two inverse updates.

    Args:
        n_features: e, dimension of the critic's basis φ(s).
        n_params: d, number of policy parameters (dimension of the score ψ).
        lam: eligibility decay λ ∈ [0, 1).
        beta: forgetting rate β ∈ [0, 1] (1: no forgetting, Algorithm 1).
        sign: ``"plus"`` — ``(A + ccᵀ/n)Ω = B`` (well posed, default); ``"printed"`` —
            ``(A - ccᵀ/n)Ω = B`` as printed in the thesis.
        population_shape: leading shape of independent learners (``()``: one learner).
        recursive: use rank-two inverse updates once the statistics are well conditioned;
            ``False`` re-solves from the statistics at every :meth:`update` (O(e³)).
        min_steps: first transition count at which the switch is checked (default ``2e``).
        check_every: check the switch every this many transitions.
        switch_rcond: reciprocal condition number required to switch (and to stay recursive).
        pinv_rtol: relative singular-value cutoff of the accumulate-phase solve.
        observation_key, next_observation_key, score_key: tensordict keys of φ(s_t),
            φ(s_{t+1}) and ψ_t.
        dtype, device: of the statistics (float64 recommended).

    Buffers (all in ``state_dict``): ``c [*pop, e]``, ``z [*pop, e]``, ``g [*pop, d]``,
    ``A [*pop, e, e]``, ``B [*pop, e, d]``, ``n [*pop]``, the inverse ``M [*pop, e, e]``, the
    estimate ``omega [*pop, e, d]``, ``steps [*pop]`` (transitions seen) and ``recursive [*pop]``
    (whether the learner is in the rank-two phase).
    """

    c: torch.Tensor
    z: torch.Tensor
    g: torch.Tensor
    A: torch.Tensor
    B: torch.Tensor
    n: torch.Tensor
    M: torch.Tensor
    omega: torch.Tensor
    steps: torch.Tensor
    recursive: torch.Tensor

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
        observation_key: NestedKey = "observation",
        next_observation_key: NestedKey = ("next", "observation"),
        score_key: NestedKey = "score",
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        e = check_int("n_features", n_features, 1, strict=False)
        d = check_int("n_params", n_params, 1, strict=False)
        self.n_features, self.n_params = e, d
        self.lam = check_in_range("lam", lam, 0.0, 1.0, high_inclusive=False)
        self.beta = check_in_range("beta", beta, 0.0, 1.0)
        if sign not in _SIGNS:
            raise ValueError(f"sign: must be one of {_SIGNS}, got {sign!r}")
        self.sign = sign
        try:
            pop = torch.Size([int(p) for p in population_shape])
        except (TypeError, ValueError):
            raise ValueError(
                f"population_shape: expected a sequence of positive ints, got {population_shape!r}"
            ) from None
        if any(p < 1 for p in pop):
            raise ValueError(f"population_shape: sizes must be positive, got {tuple(pop)}")
        self.population_shape = pop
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
        self.observation_key = _check_key("observation_key", observation_key)
        self.next_observation_key = _check_key("next_observation_key", next_observation_key)
        self.score_key = _check_key("score_key", score_key)
        if not dtype.is_floating_point:
            raise ValueError(f"dtype: must be a floating point dtype, got {dtype}")
        kw = {"dtype": dtype, "device": device}
        self.register_buffer("c", torch.zeros(*pop, e, **kw))
        self.register_buffer("z", torch.zeros(*pop, e, **kw))
        self.register_buffer("g", torch.zeros(*pop, d, **kw))
        self.register_buffer("A", torch.zeros(*pop, e, e, **kw))
        self.register_buffer("B", torch.zeros(*pop, e, d, **kw))
        self.register_buffer("n", torch.zeros((*pop,), **kw))
        self.register_buffer("M", torch.zeros(*pop, e, e, **kw))
        self.register_buffer("omega", torch.zeros(*pop, e, d, **kw))
        self.register_buffer("steps", torch.zeros((*pop,), dtype=torch.int64, device=device))
        self.register_buffer("recursive", torch.zeros((*pop,), dtype=torch.bool, device=device))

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
        self.steps.zero_()
        self.recursive.zero_()

    @property
    def _s(self) -> float:
        return 1.0 if self.sign == "plus" else -1.0

    def system_matrix(self) -> torch.Tensor:
        """``G = A ± ccᵀ/n`` ``[*pop, e, e]`` from the current statistics (zero before data)."""
        n = self.n.clamp_min(1.0)[..., None, None]
        return self.A + self._s * self.c.unsqueeze(-1) * self.c.unsqueeze(-2) / n

    # ------------------------------------------------------------------------------------------
    def _get(self, td: TensorDictBase, key: NestedKey, name: str, last: int) -> torch.Tensor:
        try:
            x = td.get(key)
        except KeyError:
            x = None
        if x is None:
            raise ValueError(f"{name}: key {key!r} not found in the tensordict")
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

    def _solve(self, G: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
        """Accumulate-phase estimate ``G⁻¹B`` (well conditioned) or ``pinv(G)B`` ``[N, e, d]``."""
        Ginv, ok = self._inverse_check(G)
        omega = Ginv @ B
        bad = ~ok
        if bad.any():
            omega[bad] = torch.linalg.pinv(G[bad], rtol=self.pinv_rtol) @ B[bad]
        return omega

    @torch.no_grad()
    def update(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Consume ``[*pop, T]`` transitions in time order and return Ω ``[*pop, e, d]``.

        Reads ``observation_key`` (φ(s_t), ``[*pop, T, e]``), ``next_observation_key``
        (φ(s_{t+1}), ``[*pop, T, e]``) and ``score_key`` (ψ_t, ``[*pop, T, d]``). Each
        learner's chain must continue where its previous update stopped (the traces carry over).
        """
        if not isinstance(tensordict, TensorDictBase):
            raise ValueError(
                f"tensordict: expected a TensorDictBase, got {type(tensordict).__name__}"
            )
        pop = self.population_shape
        bs = tensordict.batch_size
        if len(bs) != len(pop) + 1 or bs[:-1] != pop:
            want = [*map(str, pop), "T"]
            raise ValueError(
                f"tensordict: batch size must be [*population_shape, T] = [{', '.join(want)}], "
                f"got {list(bs)}"
            )
        e, d = self.n_features, self.n_params
        phi = self._get(tensordict, self.observation_key, "observation_key", e)
        phin = self._get(tensordict, self.next_observation_key, "next_observation_key", e)
        psi = self._get(tensordict, self.score_key, "score_key", d)
        T = bs[-1]
        N = max(1, math.prod(pop))
        phi, phin, psi = phi.reshape(N, T, e), phin.reshape(N, T, e), psi.reshape(N, T, d)

        c, z, g = self.c.reshape(N, e), self.z.reshape(N, e), self.g.reshape(N, d)
        A, B, n = self.A.reshape(N, e, e), self.B.reshape(N, e, d), self.n.reshape(N)
        M, steps = self.M.reshape(N, e, e), self.steps.reshape(N)
        Om = self.omega.reshape(N, e, d)
        rec = self.recursive.reshape(N)
        lam, beta, s = self.lam, self.beta, self._s
        can_recurse = self.use_recursive and beta > 0.0
        eye2 = torch.eye(2, dtype=A.dtype, device=A.device)

        any_fresh = bool((n == 0).any())  # a learner is fresh only before its first step
        for t in range(T):
            x, xn, p = phi[:, t], phin[:, t], psi[:, t]
            if t == 0 and any_fresh:
                fresh = (n == 0).unsqueeze(-1)
                z = torch.where(fresh, x, lam * z + (1.0 - lam) * x)
                c = torch.where(fresh, x, c)
                n = torch.where(fresh.squeeze(-1), torch.ones_like(n), n)
            else:
                z = lam * z + (1.0 - lam) * x
            m = c / n.unsqueeze(-1)
            w = (beta * n / (beta * n + 1.0)).unsqueeze(-1)
            c = beta * c + xn
            n = beta * n + 1.0
            g = lam * g + p
            xcol = xn.unsqueeze(-1)  # [N, e, 1]
            A = torch.baddbmm(A, xcol, (xn - z).unsqueeze(-2), beta=beta)
            B = torch.baddbmm(B, xcol, g.unsqueeze(-2), beta=beta)
            steps = steps + 1
            if not can_recurse:
                continue
            if rec.any():
                # rank-two Woodbury update of M = G⁻¹ (module docstring)
                xm = xn - m
                U = torch.stack([xn, xm], -1)  # [N, e, 2]
                if s > 0:
                    V = torch.stack([2.0 * xn - z, -w * xm], -1)
                else:
                    V = torch.stack([-z, w * xm], -1)
                Vt = V.transpose(-1, -2)  # [N, 2, e]
                MU = (M @ U) / beta  # M̃U [N, e, 2]
                VM = (Vt @ M) / beta  # VᵀM̃ [N, 2, e]
                K = eye2 + Vt @ MU  # [N, 2, 2]
                det = K[:, 0, 0] * K[:, 1, 1] - K[:, 0, 1] * K[:, 1, 0]
                k1 = K.abs().sum(-2).amax(-1)  # ‖K‖₁ ; ‖K⁻¹‖₁ = ‖adj K‖₁/|det| = ‖K‖_∞/|det|
                kinf = K.abs().sum(-1).amax(-1)
                good = rec & torch.isfinite(det) & (det.abs() >= self.switch_rcond * k1 * kinf)
                adj = torch.stack(
                    [
                        torch.stack([K[:, 1, 1], -K[:, 0, 1]], -1),
                        torch.stack([-K[:, 1, 0], K[:, 0, 0]], -1),
                    ],
                    -2,
                )
                safe = torch.where(good, det, torch.ones_like(det))
                Kinv = adj / safe[:, None, None]
                Mnew = torch.baddbmm(M, MU, Kinv @ VM, beta=1.0 / beta, alpha=-1.0)
                # Ω' = M'(βB + x gᵀ) = Ω - M̃U K⁻¹ VᵀΩ + (M'x) gᵀ, since M̃βB = MB = Ω
                Omnew = torch.baddbmm(Om, MU, Kinv @ (Vt @ Om), alpha=-1.0)
                Omnew = torch.baddbmm(Omnew, Mnew @ xcol, g.unsqueeze(-2))
                if bool(good.all()):
                    M, Om = Mnew, Omnew
                else:
                    M = torch.where(good[:, None, None], Mnew, M)
                    Om = torch.where(good[:, None, None], Omnew, Om)
                rec = good
            if bool(rec.all()):
                continue
            due = (
                ~rec
                & (steps >= self.min_steps)
                & ((steps - self.min_steps) % self.check_every == 0)
            )
            if due.any():
                G = A + s * c.unsqueeze(-1) * c.unsqueeze(-2) / n[:, None, None]
                idx = due.nonzero().squeeze(-1)
                Ginv, ok = self._inverse_check(G[idx])
                okm = ok[:, None, None]
                M = M.index_copy(0, idx, torch.where(okm, Ginv, M[idx]))
                Om = Om.index_copy(0, idx, torch.where(okm, Ginv @ B[idx], Om[idx]))
                rec = rec.index_copy(0, idx, ok)

        if T > 0:
            # a non-finite inverse or estimate (overflow in one learner) sends it back to solving
            rec = rec & torch.isfinite(M).all(-1).all(-1) & torch.isfinite(Om).all(-1).all(-1)
            acc = ~rec
            if acc.any():
                G = A + s * c.unsqueeze(-1) * c.unsqueeze(-2) / n.clamp_min(1.0)[:, None, None]
                Om = Om.clone()
                Om[acc] = self._solve(G[acc], B[acc])
            # the new values replace the buffers (no copy; results handed out earlier keep theirs)
            for name, val in (
                ("omega", Om),
                ("c", c),
                ("z", z),
                ("g", g),
                ("A", A),
                ("B", B),
                ("n", n),
                ("M", M),
                ("steps", steps),
                ("recursive", rec),
            ):
                setattr(self, name, val.reshape(getattr(self, name).shape))
        return self.omega

    # ------------------------------------------------------------------------------------------
    def lsd(self, features: torch.Tensor) -> torch.Tensor:
        """The estimate ``Ωᵀφ(s)``: ``features [*pop, *rest, e]`` -> ``[*pop, *rest, d]``.

        With no population, any leading shape is accepted; with one, the leading dims of the
        features must be the population shape.
        """
        if not torch.is_tensor(features) or features.ndim < 1:
            raise ValueError("features: expected a tensor [..., n_features]")
        e = self.n_features
        if features.shape[-1] != e:
            raise ValueError(
                f"features: last dim must be n_features={e}, got {tuple(features.shape)}"
            )
        pop = self.population_shape
        features = features.to(self.omega.dtype)
        if not pop:
            return features @ self.omega
        npop = len(pop)
        if features.shape[:npop] != pop:
            raise ValueError(
                f"features: leading dims {tuple(features.shape)} must start with the population "
                f"shape {tuple(pop)}"
            )
        rest = features.ndim - 1 - npop
        omega = self.omega.reshape(*pop, *([1] * rest), e, self.n_params)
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
) -> LSDCritic:
    """The LSD critic of a loss: ``lsd_critic`` checked against ``actor_network`` (population
    shape starting with the policy's, ``n_params`` = the policy's d), or, when ``None``, a new
    :class:`LSDCritic` on the policy's 1-D observation with population ``(*pop, *chain_shape)``
    (one critic per chain) and the given ``lam``, ``beta``, ``sign``. Every refusal is a
    ValueError naming the field."""
    pop = actor_network.population_shape
    d = actor_network.n_features
    if lsd_critic is None:
        if len(actor_network.feature_shape) != 1:
            raise ValueError(
                "lsd_critic: required for policies whose observation is not a feature "
                f"vector (feature shape {actor_network.feature_shape})"
            )
        try:
            chains = torch.Size([int(c) for c in chain_shape])
        except (TypeError, ValueError):
            raise ValueError(
                f"chain_shape: expected a sequence of positive ints, got {chain_shape!r}"
            ) from None
        if any(c < 1 for c in chains):
            raise ValueError(f"chain_shape: sizes must be positive, got {tuple(chains)}")
        return LSDCritic(
            actor_network.feature_shape[0],
            d,
            lam=lam,
            beta=beta,
            sign=sign,
            population_shape=(*pop, *chains),
            dtype=actor_network.theta.dtype,
        )
    if not isinstance(lsd_critic, LSDCritic):
        raise ValueError(f"lsd_critic: expected an LSDCritic, got {type(lsd_critic).__name__}")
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
