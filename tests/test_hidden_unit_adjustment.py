"""Algorithm 3's random walk on ĉ(π) (``torchrl_nsg.modules.hidden_unit_adjustment``, §3.4.2):
the four behaviours of §3.4.2 on synthetic criterion sequences with the exact blocks at which
units are added, agreement with a scalar transcription of the rule, step() against block(),
populations, faults, checkpoints, growing a GaussianMLPPolicy population, argument checks."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_nsg.modules.gaussian_mlp import GaussianMLPPolicy
from torchrl_nsg.modules.hidden_unit_adjustment import HiddenUnitAdjuster

DTYPE = torch.float64
# the walk settings of the exact-step tests: a trend decides in CHI_MAX + 1 = 4 blocks, the
# deadline fires at block E_MAX + 1 = 21 after the last decision
C_MAX, CHI_MAX, E_MAX = 1.0, 3, 20


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def reference_walk(blocks: list[float], c_max: float, chi_max: int, e_max: int) -> list[int]:
    """Scalar transcription of the module docstring's rule for one learner: the 1-based blocks
    at which a unit is added. Non-finite block means are skipped."""
    chi, e, cp, adds = 0, 0, c_max, []
    for n, c in enumerate(blocks, start=1):
        if not math.isfinite(c):
            continue
        e += 1
        add = False
        if c > cp:
            chi += 1
            cp = min(c, 2 * cp) if cp > 0 else c
            if chi > chi_max:
                add, chi, e = True, 0, 0
        elif c < cp:
            chi -= 1
            cp = max(c, cp / 2)
            if chi < -chi_max:
                chi, e = 0, 0
        if e > e_max:
            add = add or cp >= c_max
            chi, e = 0, 0
        if add:
            adds.append(n)
    return adds


def _run_blocks(adj: HiddenUnitAdjuster, seq: torch.Tensor) -> torch.Tensor:
    """Feed block means ``seq [n_blocks, *pop]``; the add masks ``[n_blocks, *pop]``."""
    return torch.stack([adj.block(c) for c in seq])


def _add_blocks(masks: torch.Tensor) -> list[int]:
    """1-based block indices where a single learner's mask ``[n_blocks]`` is True."""
    return (masks.nonzero().flatten() + 1).tolist()


n = torch.arange(1, 101, dtype=DTYPE)
ALT = torch.where(n.remainder(2) == 1, 1.05, 0.95).to(DTYPE)  # deterministic ±5% "noise"

# (name, ĉ per block, expected 1-based add blocks, why)
CASES = [
    # c > c₋₁ every block: χ = 1, 2, 3, 4 > χ_max -> add at 4, restart, add every 4 blocks
    ("increasing_large", 2 + 0.1 * n, list(range(4, 101, 4))),
    # starts below c_max: 4 blocks down (c₋₁ halves 1 -> .5 -> .25 -> .125 -> .0625, decision
    # "decreasing" at block 4), block 5 down (c₋₁ = .05), block 6 back to χ = 0, then up
    # 7, 8, 9, 10 -> add at 10, then every 4 blocks
    ("increasing_small", 0.01 * n, list(range(10, 101, 4))),
    # from 4.9 down: c₋₁ doubles 1 -> 2 -> 4 -> 4.7 (χ = 3, < χ_max + 1), then a step down per
    # block: decisions "decreasing" reset e long before the deadline; ĉ >= c_max throughout
    # the first 88 blocks, yet nothing is added (bullet 2)
    ("decreasing_large", 5 - 0.045 * n, []),
    ("decreasing_small", 0.9 * 0.95**n, []),
    # c₋₁ reaches 3 at block 2 (1 -> 2 -> 3), then ties: e reaches 21 at block 21 -> add
    ("constant_large", torch.full_like(n, 3.0), [21, 42, 63, 84]),
    ("constant_at_c_max", torch.full_like(n, C_MAX), [21, 42, 63, 84]),  # c_max <= c₋₁
    ("constant_small", torch.full_like(n, 0.3), []),
    # χ oscillates 2, 3, 2, 3 ... (up, up, up, down, up, down ...): never past ±χ_max, the
    # deadline decides "does not change" every 21 blocks
    ("noisy_flat_large", 3 * ALT, [21, 42, 63, 84]),
    ("noisy_flat_small", 0.3 * ALT, []),
]


@pytest.mark.parametrize("name,seq,expected", CASES, ids=[c[0] for c in CASES])
def test_four_behaviours_exact_blocks(name, seq, expected):
    adj = HiddenUnitAdjuster(1, C_MAX, CHI_MAX, E_MAX)
    got = _add_blocks(_run_blocks(adj, seq))
    assert got == expected
    assert got == reference_walk(seq.tolist(), C_MAX, CHI_MAX, E_MAX)
    # the same through step() with k = 5 steps per block (each step's |B̂| = the block mean):
    # the adds come at the last step of the same blocks
    k = 5
    adj5 = HiddenUnitAdjuster(k, C_MAX, CHI_MAX, E_MAX)
    steps = seq.repeat_interleave(k)
    masks = torch.stack([adj5.step(s) for s in steps])
    assert (masks.nonzero().flatten() + 1).tolist() == [k * b for b in expected]


def test_c_init_high_reads_a_falling_start_as_a_decrease():
    """ĉ starts far above c_max and falls slowly (100·0.99ⁿ). From c₋₁ = c_max the first
    blocks read as increases (c₋₁ doubles 1 -> 2 -> 4 -> 8 while ĉ ≈ 99-96): χ passes χ_max
    at block 4 and a unit is added although ĉ falls throughout. From ``c_init`` = 1000 the
    same blocks read as decreases (c₋₁ halves 1000 -> 500 -> 250 -> 125, decision
    "decreasing" at block 4) and no unit is added in 100 blocks; ``c_init`` = c_max is the
    default bit for bit."""
    seq = 100 * 0.99**n
    assert _add_blocks(_run_blocks(HiddenUnitAdjuster(1, C_MAX, CHI_MAX, E_MAX), seq)) == [4]
    high = HiddenUnitAdjuster(1, C_MAX, CHI_MAX, E_MAX, c_init=1000.0)
    assert high.c_prev.item() == 1000.0
    assert _add_blocks(_run_blocks(high, seq)) == []
    same = HiddenUnitAdjuster(1, C_MAX, CHI_MAX, E_MAX, c_init=C_MAX)
    default = HiddenUnitAdjuster(1, C_MAX, CHI_MAX, E_MAX)
    seq2 = 3 * ALT
    assert torch.equal(_run_blocks(same, seq2), _run_blocks(default, seq2))
    assert same.state_dict().keys() == default.state_dict().keys()


def test_noisy_flat_population_rates():
    """I.i.d. noise, 2000 learners x 200 blocks, χ_max = 5, e_max = 10, ±10% Gaussian noise
    around 0.3 (small) and 3 (large), c_max = 1. Flat large: the deadline adds a unit every
    e_max + 1 = 11 blocks unless the walk exits first (rate <= 1/11 + the exit rate); seen
    0.0896. Flat small: units only when the flat walk leaves ±6 within 11 blocks; seen 3.7e-4
    (146 events in 4e5 learner-blocks, Poisson sd ~12). The bounds are 5x that and 10% below
    the large rate, far outside the sampling noise; the rates are independent of the noise
    law while the cap c₋₁ <= 2c does not bind."""
    N, B = 2000, 200
    g = _gen(0)
    for mu, lo, hi in [(0.3, 0.0, 2e-3), (3.0, 0.08, 1 / 11 + 2e-3)]:
        adj = HiddenUnitAdjuster(1, 1.0, 5, 10, population_shape=(N,))
        seq = mu * (1 + 0.1 * torch.randn(B, N, generator=g, dtype=DTYPE))
        rate = _run_blocks(adj, seq).double().mean().item()
        assert lo <= rate <= hi, (mu, rate)
        assert adj.chi.abs().max() <= 5


def test_population_matches_scalar_reference():
    """Each learner of a [4, 6] population, on its own random sequence (levels spread over two
    decades so the doubling/halving caps bind, trends, noise, a few NaN blocks), adds units at
    exactly the blocks of the scalar rule: the walks are independent and vectorized."""
    g = _gen(1)
    B, pop = 300, (4, 6)
    level = 10 ** (2 * torch.rand(pop, generator=g, dtype=DTYPE) - 1)  # 0.1 .. 10
    trend = 0.01 * torch.randn(pop, generator=g, dtype=DTYPE)
    t = torch.arange(B, dtype=DTYPE)[:, None, None]
    noise = 1 + 0.3 * torch.randn(B, *pop, generator=g, dtype=DTYPE)
    seq = (level * (1 + trend * t).clamp(min=0.05) * noise).abs()
    seq[17, 1, 2] = math.nan
    seq[40:43, 3, 0] = math.inf
    adj = HiddenUnitAdjuster(1, 1.0, 4, 12, population_shape=pop)
    masks = _run_blocks(adj, seq)
    n_adds = 0
    for i in range(pop[0]):
        for j in range(pop[1]):
            ref = reference_walk(seq[:, i, j].tolist(), 1.0, 4, 12)
            assert _add_blocks(masks[:, i, j]) == ref, (i, j)
            n_adds += len(ref)
    assert n_adds > 50  # the comparison is not vacuous
    expected_faults = torch.zeros(pop, dtype=torch.long)
    expected_faults[1, 2], expected_faults[3, 0] = 1, 3
    assert torch.equal(adj.nonfinite_blocks, expected_faults)


def test_per_learner_constants_equal_separate_learners():
    """c_max and c_init one per learner ([4]: a sweep of Algorithm 3's constants as one
    population) give each learner the walk, the adds and the c₋₁ of a single learner with its
    own constants, bit for bit. All four see the same noisy flat ĉ ≈ 0.5 (±30 %), so the
    constants alone tell them apart: a deadline adds a unit only while c₋₁ ≥ c_max."""
    g = _gen(3)
    B, c_max, c_init = 200, [0.05, 0.5, 2.0, 0.05], [0.05, 0.5, 2.0, 50.0]
    seq = (0.5 * (1 + 0.3 * torch.randn(B, 1, generator=g, dtype=DTYPE))).abs().expand(B, 4)
    pop = HiddenUnitAdjuster(1, c_max, 2, 6, population_shape=(4,), c_init=c_init)
    masks = _run_blocks(pop, seq)
    for i in range(4):
        one = HiddenUnitAdjuster(1, c_max[i], 2, 6, c_init=None if i < 3 else c_init[i])
        assert torch.equal(_run_blocks(one, seq[:, i]), masks[:, i]), i
        assert torch.equal(one.c_prev, pop.c_prev[i]) and torch.equal(one.chi, pop.chi[i])
    adds = masks.sum(0).tolist()
    # the constants matter here: fewer deadline adds as c_max rises (c_max = 2 above ĉ adds
    # only by the walk's exits, 7 of them), and the high start skips the early "increases"
    assert adds[0] > adds[1] > adds[2] > 0 and adds[3] < adds[0], adds
    assert "c_max_" not in pop.state_dict()  # a setting, not state: checkpoints unchanged
    with pytest.raises(ValueError, match=r"^c_max\[1\]"):
        HiddenUnitAdjuster(1, [0.1, 0.0], 2, 6, population_shape=(2,))


def test_step_equals_block_every_k_steps():
    """step() on per-step |B̂| == accumulating the k steps in order (as ExtendedNTDLoss's
    criterion_sum does, divided by its float count) and calling block(): identical masks at
    every block end, all-False masks between, identical walk states (bitwise)."""
    g = _gen(2)
    k, B, pop = 7, 120, (5,)
    ab = 2 * torch.rand(B * k, *pop, generator=g, dtype=DTYPE)
    ab *= (1 + 0.02 * torch.arange(B * k, dtype=DTYPE))[:, None] ** torch.tensor([0, 1, -1, 0, 1])
    by_step = HiddenUnitAdjuster(k, 1.0, 3, 10, population_shape=pop)
    by_block = HiddenUnitAdjuster(k, 1.0, 3, 10, population_shape=pop)
    total = 0
    for b in range(B):
        s = torch.zeros(pop, dtype=DTYPE)
        for i in range(k):
            s.add_(ab[b * k + i])
            m = by_step.step(ab[b * k + i])
            if i < k - 1:
                assert not m.any()
        mb = by_block.block(s / torch.tensor(float(k), dtype=DTYPE))
        assert torch.equal(m, mb)
        total += int(m.sum())
        for name in ("chi", "e", "c_prev"):
            assert torch.equal(getattr(by_step, name), getattr(by_block, name)), name
        assert torch.equal(by_step.c, torch.zeros(pop, dtype=DTYPE))
    assert total > 20
    assert torch.equal(by_step.t, torch.full(pop, B * k))


def test_population_of_one_equals_single_learner():
    g = _gen(3)
    ab = torch.rand(200, generator=g, dtype=DTYPE) * 3
    one = HiddenUnitAdjuster(4, 1.0, 2, 6, population_shape=(1,))
    single = HiddenUnitAdjuster(4, 1.0, 2, 6)
    for x in ab:
        assert torch.equal(one.step(x[None]), single.step(x)[None])
    for name, buf in single.named_buffers():
        assert buf.shape == ()
        assert torch.equal(getattr(one, name), buf[None]), name


def test_nonfinite_step_is_contained():
    """A NaN |B̂| in one learner's step spoils that learner's current block only: the block is
    skipped (counted), c restarts at 0, the next blocks and the other learners are untouched."""
    g = _gen(4)
    k, pop = 3, (3,)
    ab = torch.rand(60 * k, *pop, generator=g, dtype=DTYPE) * 2
    bad = ab.clone()
    bad[5, 1] = math.nan  # step 6: last step of block 2 of learner 1
    a = HiddenUnitAdjuster(k, 1.0, 2, 5, population_shape=pop)
    b = HiddenUnitAdjuster(k, 1.0, 2, 5, population_shape=pop)
    ma = torch.stack([a.step(x) for x in ab])
    mb = torch.stack([b.step(x) for x in bad])
    assert torch.equal(ma[:, [0, 2]], mb[:, [0, 2]])
    assert torch.equal(b.nonfinite_blocks, torch.tensor([0, 1, 0]))
    assert torch.isfinite(b.c).all() and torch.isfinite(b.c_prev).all()
    # learner 1 == the scalar rule with block 2 skipped
    blocks = (bad[:, 1].reshape(-1, k).sum(-1) / k).tolist()
    assert _add_blocks(mb[k - 1 :: k, 1]) == reference_walk(blocks, 1.0, 2, 5)
    assert math.isnan(blocks[1])


def test_state_dict_round_trip_mid_block():
    g = _gen(5)
    k, pop = 4, (2, 3)
    ab = torch.rand(150, *pop, generator=g, dtype=DTYPE) * 2
    a = HiddenUnitAdjuster(k, 0.8, 2, 7, population_shape=pop)
    for x in ab[:53]:  # 53 = 13 blocks + 1 step: c and t mid-block
        a.step(x)
    sd = a.state_dict()
    assert set(sd) == {
        "chi", "e", "t", "c_prev", "c", "units_added", "capacity_hits", "nonfinite_blocks",
    }  # fmt: skip
    assert (sd["c"] != 0).all()
    b = HiddenUnitAdjuster(k, 0.8, 2, 7, population_shape=pop)
    b.load_state_dict(sd)
    ma = torch.stack([a.step(x) for x in ab[53:]])
    mb = torch.stack([b.step(x) for x in ab[53:]])
    assert torch.equal(ma, mb) and ma.any()
    for name, buf in a.named_buffers():
        assert torch.equal(buf, getattr(b, name)), name


def _obs(*batch, seed=0) -> torch.Tensor:
    """Pendulum-like observations [ẋ, sin x, cos x] ``[*batch, 3]``."""
    g = _gen(seed)
    x = (2 * torch.rand(batch, generator=g, dtype=DTYPE) - 1) * math.pi
    v = 15 * (2 * torch.rand(batch, generator=g, dtype=DTYPE) - 1)
    return torch.stack([v, x.sin(), x.cos()], -1)


def test_apply_grows_policy_population():
    """apply() switches on one unit only where asked and where a slot is free, counts the
    capacity hits, and leaves µ, σ and ln π unchanged bit for bit."""
    pop = (3,)
    policy = GaussianMLPPolicy(3, 2, max_hidden=4, population_shape=pop, generator=_gen(6))
    adj = HiddenUnitAdjuster(2, 1.0, 2, 5, population_shape=pop)
    obs = _obs(3, 8)
    act = 3 * torch.randn(3, 8, 1, generator=_gen(7), dtype=DTYPE)
    mu0, sd0 = policy.mean_std(obs)
    lp0 = policy.log_prob(obs, act)
    theta0 = policy.theta.detach().clone()
    T, F = True, False
    for mask, added, n_active, hits in [
        ([T, F, T], [T, F, T], [3, 2, 3], [0, 0, 0]),
        ([F, F, F], [F, F, F], [3, 2, 3], [0, 0, 0]),
        ([T, T, T], [T, T, T], [4, 3, 4], [0, 0, 0]),
        ([T, T, T], [F, T, F], [4, 4, 4], [1, 0, 1]),
        ([F, T, F], [F, F, F], [4, 4, 4], [1, 1, 1]),
    ]:
        got = adj.apply(policy, torch.tensor(mask))
        assert got.tolist() == added
        assert policy.n_active.tolist() == n_active
        assert adj.capacity_hits.tolist() == hits
        mu, sd = policy.mean_std(obs)
        assert torch.equal(mu, mu0) and torch.equal(sd, sd0)
        assert torch.equal(policy.log_prob(obs, act), lp0)
    assert adj.units_added.tolist() == [2, 2, 2]
    # only the new units' incoming weights changed, to U[-.5, .5] draws
    W1, W2 = policy.layers()
    W1_0, W2_0 = policy._split(theta0)
    assert torch.equal(W2, W2_0)
    assert torch.equal(W1[:, :2], W1_0[:, :2])
    assert (W1[:, 2:] != 0).all() and (W1[:, 2:].abs() <= 0.5).all()


def test_apply_new_weights_do_not_depend_on_other_learners():
    """The unit learner 1 receives is the same whether or not learner 0 was asked for one."""
    T, F = True, False
    masks_a = [[T, F], [F, T]]
    masks_b = [[F, F], [F, T]]
    thetas = []
    for masks in (masks_a, masks_b):
        policy = GaussianMLPPolicy(3, 1, max_hidden=3, population_shape=(2,), generator=_gen(8))
        adj = HiddenUnitAdjuster(1, 1.0, 1, 1, population_shape=(2,))
        for m in masks:
            adj.apply(policy, torch.tensor(m))
        thetas.append(policy.theta.detach().clone())
    assert torch.equal(thetas[0][1], thetas[1][1])
    assert not torch.equal(thetas[0][0], thetas[1][0])


def test_driven_by_step_into_policy():
    """The loop of Algorithm 3: step() -> apply(); a learner with a rising criterion grows,
    one with a falling criterion does not; the unit count follows the walk's decisions."""
    pop = (2,)
    policy = GaussianMLPPolicy(3, 1, max_hidden=3, population_shape=pop, generator=_gen(9))
    adj = HiddenUnitAdjuster(3, 1.0, 2, 10, population_shape=pop)
    t = torch.arange(1, 61, dtype=DTYPE)
    ab = torch.stack([1 + 0.05 * t, 1.8 * 0.97**t], -1)  # [60 steps, 2]
    for x in ab:
        adj.apply(policy, adj.step(x))
    blocks = [(ab[:, i].reshape(-1, 3).sum(-1) / 3).tolist() for i in range(2)]
    ref = [len(reference_walk(b, 1.0, 2, 10)) for b in blocks]
    assert ref[1] == 0 and ref[0] >= 3
    assert adj.units_added.tolist() == [min(ref[0], 2), 0]
    assert adj.capacity_hits.tolist() == [ref[0] - 2, 0]
    assert policy.n_active.tolist() == [3, 1]


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"k": 0}, "k"),
        ({"k": 2.5}, "k"),
        ({"k": True}, "k"),
        ({"c_max": 0.0}, "c_max"),
        ({"c_max": -1.0}, "c_max"),
        ({"c_max": math.inf}, "c_max"),
        ({"c_init": 0.0}, "c_init"),
        ({"c_init": math.nan}, "c_init"),
        ({"chi_max": 0}, "chi_max"),
        ({"e_max": 0}, "e_max"),
        ({"e_max": "3"}, "e_max"),
        ({"population_shape": (2, 0)}, "population_shape"),
        ({"dtype": torch.int64}, "dtype"),
    ],
)
def test_constructor_refuses_bad_arguments(kwargs, field):
    args = {"k": 2, "c_max": 1.0, "chi_max": 2, "e_max": 4, **kwargs}
    with pytest.raises(ValueError, match=f"^{field}:"):
        HiddenUnitAdjuster(**args)


def test_inputs_refused():
    adj = HiddenUnitAdjuster(2, 1.0, 2, 4, population_shape=(3,))
    with pytest.raises(ValueError, match=r"^abs_b:"):
        adj.step(torch.ones(4, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"^abs_b:"):
        adj.step(torch.ones(3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"^abs_b:"):
        adj.step(torch.tensor([1.0, -0.5, 0.0], dtype=DTYPE))
    with pytest.raises(ValueError, match=r"^c_mean:"):
        adj.block(torch.ones(1, 3, dtype=DTYPE))
    policy = GaussianMLPPolicy(3, 1, max_hidden=2, population_shape=(3,), generator=_gen(0))
    with pytest.raises(ValueError, match=r"^add_mask:"):
        adj.apply(policy, torch.ones(3))
    with pytest.raises(ValueError, match=r"^add_mask:"):
        adj.apply(policy, torch.ones(2, dtype=torch.bool))
    other = GaussianMLPPolicy(3, 1, max_hidden=2, population_shape=(2,), generator=_gen(0))
    with pytest.raises(ValueError, match=r"^policy:"):
        adj.apply(other, torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"^policy:"):
        adj.apply(torch.nn.Linear(2, 2), torch.ones(3, dtype=torch.bool))
    # nothing refused changed the state
    assert adj.t.eq(0).all() and adj.c.eq(0).all() and adj.units_added.eq(0).all()


def test_fed_by_extended_ntd_criterion():
    """The two ways of feeding the walk from ExtendedNTDLoss on 3 learners x 5 chains x 90 steps
    of the value-critic tests' random MDPs: step() on the per-step mean |B̂(s_t)| (criterion()
    after a one-step slice, reset before each) and block() on criterion() over k = 3 steps
    (reset_criterion() every k steps). With one-step slices the losses are identical, so the
    walks agree bitwise; with k-step slices the loss agrees with stepping to ~1e-12
    (test_extended_ntd's batched-equals-stepwise), the add masks are the same and c₋₁ agrees
    to 1e-10. ĉ rises from 0 while b is learnt (levels 0.002 .. 0.04), so units are added."""
    from test_value_critic import GAMMA, S, population_rollout

    from torchrl_nsg.modules import TDLambdaValueCritic
    from torchrl_nsg.objectives.extended_ntd import ExtendedNTDLoss

    policy, _, td = population_rollout(5, 5, 90)
    pop = policy.population_shape

    def make_loss():
        critic = TDLambdaValueCritic(S, alpha_v=0.2, gamma=GAMMA, lam=0.5, population_shape=pop)
        return ExtendedNTDLoss(
            policy, critic, gamma=GAMMA, alpha_b=0.05, lam_b=0.6, lam_w=0.6, beta=0.95,
            alpha_w=0.1,
        )  # fmt: skip

    k = 3
    losses = [make_loss() for _ in range(3)]
    adjs = [HiddenUnitAdjuster(k, 0.02, 2, 6, population_shape=pop) for _ in range(3)]
    masks: list[list[torch.Tensor]] = [[], [], []]
    for t in range(90):
        losses[0].reset_criterion()
        losses[0](td[..., t : t + 1])
        m = adjs[0].step(losses[0].criterion())
        losses[1](td[..., t : t + 1])
        if (t + 1) % k == 0:
            masks[0].append(m)
            masks[1].append(adjs[1].block(losses[1].criterion()))
            losses[1].reset_criterion()
            losses[2](td[..., t + 1 - k : t + 1])
            masks[2].append(adjs[2].block(losses[2].criterion()))
            losses[2].reset_criterion()
        else:
            assert not m.any()
    m0, m1, m2 = (torch.stack(m) for m in masks)
    assert torch.equal(m0, m1) and torch.equal(m0, m2)
    assert 3 <= int(m0.sum()) and m0.any(0).all()
    for name in ("chi", "e", "c_prev"):
        assert torch.equal(getattr(adjs[0], name), getattr(adjs[1], name)), name
    assert torch.equal(adjs[0].chi, adjs[2].chi) and torch.equal(adjs[0].e, adjs[2].e)
    torch.testing.assert_close(adjs[0].c_prev, adjs[2].c_prev, atol=1e-10, rtol=0)
