r"""When to add a hidden unit: the random walk on the criterion ĉ(π) (thesis §3.4.2, Algorithm 3).

The criterion c(π) = Σ_s dπ(s)|B(s, ŵ*)| of §3.4.1 is zero when the policy parameterization is
nondegenerate and positive otherwise; its estimate ĉ(π) is the mean of |B̂(s_t, ŵ)| (the extended
NTD's auxiliary function, :class:`~torchrl_nsg.objectives.ExtendedNTDLoss`, output key
``baseline_criterion``). §3.4.2 asks for four behaviours:

1. ĉ increasing → add a hidden unit;
2. ĉ decreasing → do nothing;
3. ĉ not changing and larger than a small constant → add a hidden unit;
4. ĉ not changing and smaller than that constant → do nothing,

and Algorithm 3 decides between them with a random walk χ over blocks of k steps. Per learner the
state is χ (walk position), e (blocks since the walk last decided), c₋₁ (the previous block's
level of ĉ, reading (d)), the running sum c of the current block and the step counter t; the
meta-parameters are k, c_max (the "small constant" of bullets 3/4, also the initial c₋₁), χ_max
and e_max. The printed algorithm lists a β among the meta-parameters that none of its lines
uses; it is not one here (forgetting, if wanted, belongs to the estimate of ĉ). Given ĉ the rule
is deterministic; χ is a random walk because ĉ is noisy (fig 3.12: an up-step with some
probability per block).

**The rule implemented** (one block = k steps; at each step c := c + |B̂(s_t, ŵ)|):

* at the end of a block (t ≡ 0 mod k, t counting consumed steps from 1): c := c/k, e := e + 1;

  - if c > c₋₁: χ := χ + 1, c₋₁ := min(c, 2c₋₁); if χ > χ_max: **add a unit**, χ := 0, e := 0;
  - if c < c₋₁: χ := χ − 1, c₋₁ := max(c, c₋₁/2); if χ < −χ_max: χ := 0, e := 0;
  - if c = c₋₁: χ and c₋₁ unchanged;

  then, if e > e_max: **add a unit** when c_max ≤ c₋₁; in either case χ := 0, e := 0;
  finally c := 0.

**Readings taken of the printed Algorithm 3, with their reasons.**

(a) *Block end.* ``For t = 0, 1, 2 …`` with ``If mod(t, k) = 0`` would close a first block of one
step and divide it by k; c := c/k is the block mean only if the block holds k steps, so t counts
the consumed steps from 1 (buffer ``t``) and a block ends when t is a multiple of k.

(b) *c is reset to 0 after each block* (not printed): c := c + |B̂| accumulates and c := c/k takes
the mean, which is the block mean only if c restarts at 0 — otherwise c would carry 1/k of the
previous block. The same quantity is ExtendedNTDLoss's ``criterion()`` with ``reset_criterion()``
every k steps, which :meth:`HiddenUnitAdjuster.block` accepts directly.

(c) ``If −χ < −χmax (c is decreasing)`` reads χ < −χ_max: as printed it is the increasing test
χ > χ_max again, and the comment says the walk has gone χ_max steps *down*.

(d) *c₋₁ := min(c, 2c₋₁) and c₋₁ := max(c, c₋₁/2) are executed at every block of their branch,
outside the inner ifs* (the printed ``end`` follows them, but that layout also produced (c)).
c₋₁ is then the previous block's mean (its name) with a jump limited to a factor 2 per block, and
the walk's steps are the signs of block-to-block changes. Inside the inner ifs c₋₁ would be a
level frozen between two decisions; a flat but noisy ĉ compared with a frozen sample of itself has
a drift of random sign, reaches a boundary in a few blocks and half of those exits are upwards:
units would be added while ĉ is flat and small, against bullet 4. With the per-block update a
flat ĉ gives steps of zero mean (for i.i.d. noise the signs of successive differences have
covariance −1/3 at lag 1, so Var χ ≈ n/3 after n blocks), and the walk leaves ±χ_max only after
a number of blocks of order 3(χ_max + 1)² (mean 35 for χ_max = 3, 87 for χ_max = 5 by
simulation), while a steady trend leaves in χ_max + 1 blocks (bullets 1, 2).

(e) *A tie c = c₋₁ leaves χ unchanged.* The printed if/else counts it as a decrease. For a noisy
ĉ ties have probability zero, so this only matters for an exactly constant ĉ, which bullets 3/4
call "does not change": counting ties as decreases would make the walk reset e every χ_max + 1
blocks, so a constant large ĉ would never reach the e_max deadline (bullet 3 would fail whenever
e_max > χ_max, the setting that bullet 2 needs, see below).

(f) ``If emax < e and cmax <= c−1`` *is read as a deadline on the walk*: once e > e_max blocks
have passed without the walk deciding, ĉ "does not change"; the walk restarts (χ := 0, e := 0)
and a unit is added only when c_max ≤ c₋₁ (c₋₁ being the recent level of ĉ). As printed, the walk
would restart only when a unit is added: for a flat ĉ below c_max it would run on until it leaves
±χ_max by chance, upwards half the time, adding a unit against bullet 4; the restart bounds that
chance by the probability of a flat walk leaving ±χ_max within e_max + 1 blocks. The check is
made at block ends (e and c₋₁ change only there, so checking at every step is the same). A unit
added by the walk resets e, so at most one unit is added per block.

(g) *An exactly zero c₋₁* (reached only by halving it about 1075 times on a criterion of exactly
0) would make min(c, 2c₋₁) = 0 forever and every positive block an increase; the doubling cap is
vacuous from 0, so then c₋₁ := c.

**Choosing the meta-parameters.** A trend is decided in χ_max + 1 blocks; the deadline fires at
block e_max + 1 since the last decision. Bullet 2 for a decreasing ĉ above c_max needs the walk
to decide first: e_max ≥ χ_max. Bullet 4 for a noisy flat ĉ needs e_max small against the walk's
exit time (above). c₋₁ starts at c_max, so the first blocks read a ĉ above c_max as an
increase (c₋₁ at most doubles per block): a ĉ starting above 2^χ_max c_max adds a unit at block
χ_max + 1 even if it then decreases. The thesis gives no values.

**Compiled chunks.** Between block ends the state changes only by c := c + |B̂| and
t := t + 1, so a run of steps can be split at its block ends: :meth:`~HiddenUnitAdjuster.accumulate`
(the addition alone, tensor ops only: traced into a compiled chunk of
``run_online(..., compile=True)``) once per step, then :meth:`~HiddenUnitAdjuster.advance`
(t := t + n and, at a block end, the decision; on the host) once per chunk, gives
:meth:`~HiddenUnitAdjuster.step`'s numbers bit for bit, provided every block end is a chunk's
last step (``advance`` refuses n that crosses one). :meth:`~HiddenUnitAdjuster.step_sum` takes
the sum of n steps' |B̂| at once (the same decisions to the rounding of the sum).

**Populations.** Every buffer is ``[*population]``; learners' walks are independent and updated
together by elementwise tensor operations (no loop over learners). A non-finite block mean
(a numerical fault, or ``criterion()`` with no step consumed) leaves that learner's walk
unchanged, adds no unit and is counted in ``nonfinite_blocks``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from torchrl_nsg._validation import check_float_dtype, check_int, check_shape, per_learner

__all__ = ["HiddenUnitAdjuster"]


class HiddenUnitAdjuster(nn.Module):
    """Algorithm 3's random walk on ĉ(π), deciding per learner when to add a hidden unit.

    Args:
        k: block length in steps (integer ≥ 1); ĉ is averaged over each block.
        c_max: level of ĉ above which a flat criterion calls for a unit, and the initial c₋₁
            unless ``c_init`` is given (finite, > 0; one number or one per learner
            ``[*population]``).
        chi_max: walk boundary: χ_max + 1 net steps up (down) decide "increasing" ("decreasing")
            (integer ≥ 1).
        e_max: deadline: e_max + 1 blocks without a walk decision mean "does not change"
            (integer ≥ 1).
        population_shape: leading dims of independent learners (``()``: a single learner).
        dtype: floating dtype of c and c₋₁ (float64 by default).
        c_init: the initial c₋₁ (finite, > 0, one number or one per learner; ``None``: c_max,
            the reading of the module docstring).
            The thesis does not say where c₋₁ starts. A high start (above the first blocks'
            ĉ) makes the first blocks read as decreases, so an early ĉ that is large but falling
            adds no unit at block χ_max + 1 (the last paragraph of *Choosing the
            meta-parameters*); c₋₁ then halves per block until it meets ĉ.

    Buffers (all ``[*population]``, in ``state_dict``): ``chi``, ``e``, ``t`` (long), ``c_prev``
    (c₋₁), ``c`` (running sum of the current block), and the counters ``units_added``,
    ``capacity_hits``, ``nonfinite_blocks`` (long). See the module docstring for the rule and the
    readings of the printed algorithm.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.modules import GaussianMLPPolicy, HiddenUnitAdjuster
        >>> g = torch.Generator().manual_seed(0)
        >>> policy = GaussianMLPPolicy(3, 2, max_hidden=4, population_shape=(2,), generator=g)
        >>> adj = HiddenUnitAdjuster(k=1, c_max=1.0, chi_max=1, e_max=10, population_shape=(2,))
        >>> for c in (2.0, 3.0):  # learner 0: ĉ rises χ_max + 1 times; learner 1: ĉ falls
        ...     add = adj.step(torch.tensor([c, 1.0 / c], dtype=torch.float64))
        >>> add.tolist(), adj.apply(policy, add).tolist(), policy.n_active.tolist()
        ([True, False], [True, False], [3, 2])
    """

    #: settings the traced :meth:`accumulate` does not read (not part of a compiled graph's key)
    _not_graph_settings = ("k", "c_max", "c_init", "chi_max", "e_max")

    def __init__(
        self,
        k: int,
        c_max: float,
        chi_max: int,
        e_max: int,
        *,
        population_shape: Sequence[int] = (),
        dtype: torch.dtype = torch.float64,
        c_init: float | None = None,
    ) -> None:
        super().__init__()
        self.k = check_int("k", k, 1, strict=False)
        self.population_shape = check_shape("population_shape", population_shape)
        pop = tuple(self.population_shape)
        # one number, or one per learner (a sweep of Algorithm 3's constants is one population)
        open_range = {"low_inclusive": False, "high_inclusive": False}
        self.c_max = per_learner("c_max", c_max, 0.0, math.inf, self.population_shape, **open_range)
        self.c_init = self.c_max
        if c_init is not None:
            self.c_init = per_learner(
                "c_init", c_init, 0.0, math.inf, self.population_shape, **open_range
            )
        self.chi_max = check_int("chi_max", chi_max, 1, strict=False)
        self.e_max = check_int("e_max", e_max, 1, strict=False)
        check_float_dtype("dtype", dtype)
        if torch.is_tensor(self.c_max):  # per learner: a graph input, not a setting
            self.register_buffer(
                "c_max_", self.c_max.to(dtype).expand(pop).clone(), persistent=False
            )
        long = torch.long
        self.register_buffer("chi", torch.zeros(pop, dtype=long))
        self.register_buffer("e", torch.zeros(pop, dtype=long))
        self.register_buffer("t", torch.zeros(pop, dtype=long))
        c_init = torch.as_tensor(self.c_init, dtype=torch.float64)  # as torch.full rounds it
        self.register_buffer("c_prev", c_init.to(dtype).expand(pop).clone())
        self.register_buffer("c", torch.zeros(pop, dtype=dtype))
        self.register_buffer("units_added", torch.zeros(pop, dtype=long))
        self.register_buffer("capacity_hits", torch.zeros(pop, dtype=long))
        self.register_buffer("nonfinite_blocks", torch.zeros(pop, dtype=long))

    def extra_repr(self) -> str:
        def show(v) -> str:
            return "per learner" if torch.is_tensor(v) else f"{v}"

        init = "" if self.c_init is self.c_max else f"c_init={show(self.c_init)}, "
        return (
            f"k={self.k}, c_max={show(self.c_max)}, chi_max={self.chi_max}, e_max={self.e_max}, "
            f"{init}population_shape={tuple(self.population_shape)}"
        )

    # ----- input checks ----------------------------------------------------------------------
    def _check_values(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """``x [*population]`` floating, no negative entries (NaN/inf pass: counted as faults)."""
        if not torch.is_tensor(x) or not torch.is_floating_point(x):
            kind = x.dtype if torch.is_tensor(x) else type(x).__name__
            raise ValueError(f"{name}: expected a floating point tensor, got {kind}")
        if x.shape != self.population_shape:
            raise ValueError(
                f"{name}: expected the population shape {tuple(self.population_shape)}, got "
                f"{tuple(x.shape)}"
            )
        if bool((x < 0).any()):
            raise ValueError(f"{name}: must be >= 0 (an absolute value), min {x.min().item():.3g}")
        return x.to(device=self.c.device, dtype=self.c.dtype)

    # ----- Algorithm 3 -----------------------------------------------------------------------
    @torch.no_grad()
    def step(self, abs_b: torch.Tensor) -> torch.Tensor:
        """One time step of Algorithm 3: c := c + |B̂(s_t, ŵ)|, and at the end of a k-step block
        the walk's decision (:meth:`block` on c/k, then c := 0).

        ``abs_b [*population]``: |B̂(s_t, ŵ)| per learner (the mean over that learner's chains).
        Returns a bool ``[*population]``: the learners that must add a hidden unit now (only at
        block ends). Exactly equivalent to summing ``abs_b`` over k steps in order and calling
        :meth:`block` with sum/k.
        """
        abs_b = self._check_values("abs_b", abs_b)
        self.c.add_(abs_b)
        self.t.add_(1)
        done = self.t.remainder(self.k) == 0  # [*pop]
        add = self._block(self.c / self.k, done)
        self.c.masked_fill_(done, 0.0)
        return add

    @torch.no_grad()
    def step_sum(self, abs_b_sum: torch.Tensor, n: int) -> torch.Tensor:
        """``n`` time steps of Algorithm 3 at once, given the sum of their |B̂(s_t, ŵ)|
        ``abs_b_sum [*population]``: c := c + Σ|B̂|, t := t + n, and the decision if the n-th
        step ends a block (:meth:`advance`).

        The same decisions as ``n`` calls of :meth:`step` on the summands, to the rounding of
        the sum (c := c + Σ|B̂| instead of n additions in order). ``n`` must not cross a block
        end (a block end strictly before the n-th step would need its own decision): refused
        with a ValueError naming ``n``, before any state changes. Returns the add mask
        ``[*population]`` (all False unless a block ended).
        """
        self._check_advance(n)
        abs_b_sum = self._check_values("abs_b_sum", abs_b_sum)
        self.accumulate(abs_b_sum)
        return self.advance(n)

    def accumulate(self, abs_b: torch.Tensor) -> None:
        """c := c + |B̂(s_t, ŵ)| for ``abs_b [*population]`` (same dtype and device as ``c``):
        the running-sum half of :meth:`step`, without its checks and without counting the
        step (:meth:`advance` does). Tensor ops only, no host read, so that a compiled chunk
        traces it into its graph (``run_episodes(..., compile=True)``): n calls followed by
        ``advance(n)`` are n calls of :meth:`step` bit for bit (the same additions in the same
        order)."""
        self.c.add_(abs_b)

    @torch.no_grad()
    def advance(self, n: int) -> torch.Tensor:
        """Count ``n`` steps whose |B̂| :meth:`accumulate` has already added to ``c``:
        t := t + n, and if the n-th step ends a block (t ≡ 0 mod k) the walk's decision on
        c/k for those learners (as :meth:`step`), then c := 0 there.

        ``n`` (integer ≥ 1) must not cross a block end: t + m ≡ 0 mod k for some m < n is
        refused with a ValueError naming ``n`` before any state changes (every block end must
        fall on a call's last step, e.g. a chunk of ``run_online(..., compile=True)`` whose
        length divides k). Returns the add mask ``[*population]`` (all False unless a block
        ended).
        """
        n = self._check_advance(n)
        self.t.add_(n)
        done = self.t.remainder(self.k) == 0  # [*pop]
        if not bool(done.any()):  # no block ends: _block would change nothing
            return torch.zeros_like(done)
        add = self._block(self.c / self.k, done)
        self.c.masked_fill_(done, 0.0)
        return add

    def _check_advance(self, n: int) -> int:
        """``n`` as an int ≥ 1 that does not cross a block end for any learner."""
        n = check_int("n", n, 1, strict=False)
        # a block end at t + m for some 1 <= m < n: the last block end at or before t + n - 1
        # lies after t
        if n > 1 and bool(((self.t + (n - 1)) // self.k > self.t // self.k).any()):
            raise ValueError(
                f"n: {n} steps from t = {int(self.t.max())} cross a block end (k = {self.k}); "
                "every block end must be the last of the steps counted at once"
            )
        return n

    @torch.no_grad()
    def block(self, c_mean: torch.Tensor) -> torch.Tensor:
        """The end-of-block decision for a block mean ĉ ``c_mean [*population]`` already at hand
        (e.g. ``ExtendedNTDLoss.criterion()`` with ``reset_criterion()`` every k steps).

        Does not touch the running sum ``c`` nor the step counter ``t`` (those belong to
        :meth:`step`). Returns a bool ``[*population]``: the learners that must add a unit now.
        """
        c_mean = self._check_values("c_mean", c_mean)
        return self._block(c_mean, torch.ones_like(self.chi, dtype=torch.bool))

    def _block(self, c: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """Walk update for the learners in ``active [*pop]`` given their block means
        ``c [*pop]``; the others' state is left as it is. Returns the add mask ``[*pop]``."""
        finite = torch.isfinite(c)
        self.nonfinite_blocks.add_((active & ~finite).long())
        valid = active & finite
        c = torch.where(finite, c, torch.zeros_like(c))
        cp = self.c_prev
        up = c > cp
        down = c < cp
        e = self.e + 1
        chi = self.chi + up.long() - down.long()
        cp_up = torch.where(cp > 0, torch.minimum(c, 2 * cp), c)  # reading (g)
        cp_new = torch.where(up, cp_up, torch.where(down, torch.maximum(c, cp / 2), cp))
        add_up = up & (chi > self.chi_max)  # "c is increasing"
        decided = add_up | (down & (chi < -self.chi_max))  # or "c is decreasing"
        chi = torch.where(decided, torch.zeros_like(chi), chi)
        e = torch.where(decided, torch.zeros_like(e), e)
        deadline = e > self.e_max  # "c does not change", reading (f)
        add_flat = deadline & (cp_new >= self._buffers.get("c_max_", self.c_max))
        chi = torch.where(deadline, torch.zeros_like(chi), chi)
        e = torch.where(deadline, torch.zeros_like(e), e)
        self.chi.copy_(torch.where(valid, chi, self.chi))
        self.e.copy_(torch.where(valid, e, self.e))
        self.c_prev.copy_(torch.where(valid, cp_new, cp))
        return (add_up | add_flat) & valid

    # ----- acting on a policy ----------------------------------------------------------------
    @torch.no_grad()
    def apply(self, policy: nn.Module, add_mask: torch.Tensor) -> torch.Tensor:
        """Add a hidden unit (``policy.add_hidden_unit(mask)``, Algorithm 3's addHiddenUnit) to
        the learners of ``add_mask [*population]`` that have a free slot.

        Learners already at ``policy.max_hidden`` are skipped and counted in ``capacity_hits``;
        ``units_added`` counts the units actually added. ``add_hidden_unit`` is called on every
        call, also with an all-False mask, so that the weights a learner's new unit receives
        (drawn from the policy's own stream, one draw per call) depend only on how many times
        ``apply`` was called, never on the other learners' decisions. Returns the bool mask
        ``[*population]`` of the learners that were given a unit.
        """
        pop = getattr(policy, "population_shape", None)
        if pop is None or not hasattr(policy, "add_hidden_unit"):
            raise ValueError(
                "policy: expected a growable policy (population_shape, n_active, max_hidden, "
                f"add_hidden_unit), got {type(policy).__name__}"
            )
        if torch.Size(pop) != self.population_shape:
            raise ValueError(
                f"policy: population shape {tuple(pop)} differs from the adjuster's "
                f"{tuple(self.population_shape)}"
            )
        if (
            not torch.is_tensor(add_mask)
            or add_mask.dtype != torch.bool
            or add_mask.shape != self.population_shape
        ):
            got = (
                f"{add_mask.dtype} {tuple(add_mask.shape)}"
                if torch.is_tensor(add_mask)
                else type(add_mask).__name__
            )
            raise ValueError(
                f"add_mask: expected a bool tensor of the population shape "
                f"{tuple(self.population_shape)}, got {got}"
            )
        add_mask = add_mask.to(policy.n_active.device)
        room = policy.n_active < policy.max_hidden
        added = add_mask & room
        policy.add_hidden_unit(added)
        self.capacity_hits.add_((add_mask & ~room).long().to(self.capacity_hits.device))
        added = added.to(self.units_added.device)
        self.units_added.add_(added.long())
        return added
