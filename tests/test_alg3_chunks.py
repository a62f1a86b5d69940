"""Algorithm 3 (hidden-unit adjustment) through compiled chunks (run_episodes, compile=True).

* Fast (default suite): :meth:`HiddenUnitAdjuster.step_sum` and ``accumulate`` + ``advance``
  against per-step ``step`` on a seeded criterion stream; the refusals (``n`` crossing a block
  end, ``on_chunk`` without ``compile``); the chunk path with ``torch.compile`` replaced by the
  identity equals the eager driver fed the same noise (records and hidden units exactly),
  and a population whose blocks do not end on chunk ends runs eagerly.
* ``TORCHRL_NSG_TEST_COMPILE=1`` only (inductor, minutes with a cold cache): the real graphs
  equal the identity path to 1e-9 with the same hidden units, and adding units builds no new
  graph.
"""

from __future__ import annotations

import os

import pytest
import torch
from chunk_helpers import chunked_then_replayed

import torchrl_nsg._compiled as compiled
from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.experiments.swing_up import (
    CHUNK,
    PendulumAlgoConfig,
    PendulumConfig,
    build_population,
    train_setting,
)
from torchrl_nsg.modules import GaussianMLPPolicy, HiddenUnitAdjuster, SigmoidPolicy
from torchrl_nsg.objectives import NTDLoss
from torchrl_nsg.training import run_online

RECORDS = ("reward", "rotations", "alive", "hidden", "criterion", "upright", "diverged_at")


def _stream(steps: int, pop: int, seed: int) -> torch.Tensor:
    """|B̂| ``[steps, pop]``: log-normal noise around a per-learner trend (rising for learner
    0, falling for 1, flat above and below c_max for the others), so that walks go up, go
    down and meet their deadline."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(steps, dtype=torch.float64).unsqueeze(-1) / steps
    slope = torch.tensor([3.0, -3.0] + [0.0] * (pop - 2), dtype=torch.float64)
    level = torch.tensor([1.0, 1.0] + [1.0, 1e-3] * ((pop - 2) // 2), dtype=torch.float64)
    noise = torch.randn((steps, pop), generator=g, dtype=torch.float64)
    return level * torch.exp(slope * t + 0.3 * noise)


def _adjuster(pop: int) -> HiddenUnitAdjuster:
    return HiddenUnitAdjuster(k=8, c_max=0.05, chi_max=1, e_max=2, population_shape=(pop,))


def _assert_walks(a: HiddenUnitAdjuster, b: HiddenUnitAdjuster, atol: float) -> None:
    for name in ("chi", "e", "t", "units_added", "capacity_hits", "nonfinite_blocks"):
        assert torch.equal(a._buffers[name], b._buffers[name]), name
    for name in ("c", "c_prev"):
        torch.testing.assert_close(a._buffers[name], b._buffers[name], rtol=0, atol=atol)


def test_step_sum_and_advance_equal_per_step_step() -> None:
    """Over 40 blocks of k = 8, split into calls of 1–8 steps that never cross a block end:
    ``step_sum`` (the calls' sums of |B̂|) gives per-step ``step``'s add masks (at the calls'
    last steps; ``step`` adds nothing elsewhere), χ, e, t, and c, c₋₁ to 1e-12 (the sum's
    rounding: values O(1–30), ≈1e-15 each); ``accumulate`` per step then ``advance`` per call
    gives them bit for bit (the same additions in the same order)."""
    pop, k, blocks = 6, 8, 40
    x = _stream(k * blocks, pop, seed=0)
    g = torch.Generator().manual_seed(1)
    sizes = []  # per block: a random composition of k
    for _ in range(blocks):
        left = k
        while left:
            n = int(torch.randint(1, left + 1, (), generator=g))
            sizes.append(n)
            left -= n
    ref, summed, split = _adjuster(pop), _adjuster(pop), _adjuster(pop)
    t, adds = 0, torch.zeros(pop, dtype=torch.long)
    for n in sizes:
        step_adds = [ref.step(x[t + i]) for i in range(n)]
        for m in step_adds[:-1]:
            assert not m.any()
        got = summed.step_sum(x[t : t + n].sum(0), n)
        for i in range(n):
            split.accumulate(x[t + i])
        got_split = split.advance(n)
        assert torch.equal(got, step_adds[-1]) and torch.equal(got_split, step_adds[-1])
        adds += got.long()
        t += n
        _assert_walks(summed, ref, atol=1e-12)
        _assert_walks(split, ref, atol=0)
    assert t == k * blocks and len(sizes) > blocks  # some blocks were split
    # units were added, at different blocks per learner (16, 10, 11, 1, 14, 2 of 40 blocks)
    assert int(adds.sum()) >= 20 and adds.min() < adds.max() // 4, adds


def test_step_sum_refuses_n_across_a_block_end() -> None:
    """``n`` that would cross a block end (a block end strictly before its last step), or is
    not an integer ≥ 1, is refused with a ValueError naming ``n``, the state untouched."""
    adj = _adjuster(2)
    one = torch.ones(2, dtype=torch.float64)
    adj.step_sum(6 * one, 6)  # t = 6
    before = {k: v.clone() for k, v in adj.state_dict().items()}
    for n in (3, 10, 0, 2.5):
        with pytest.raises(ValueError, match=r"^n: "):
            adj.step_sum(n * one, n)
        with pytest.raises(ValueError, match=r"^n: "):
            adj.advance(n)
    for key, v in adj.state_dict().items():
        assert torch.equal(v, before[key]), key
    assert not adj.step_sum(one, 1).any() and int(adj.t[0]) == 7
    adj.advance(1)  # t = 8: a block end, then a whole block at once
    assert int(adj.t[0]) == 8 and float(adj.c.abs().max()) == 0.0
    adj.step_sum(8 * one, 8)
    assert int(adj.t[0]) == 16 and float(adj.c.abs().max()) == 0.0


def test_on_chunk_needs_compile() -> None:
    """run_online refuses an ``on_chunk`` without ``compile`` (ValueError naming it)."""
    mdp = random_mdp(3, batch_shape=(2,), generator=torch.Generator().manual_seed(0))
    env = FiniteMDPEnv.from_mdp(mdp, seed=1)
    policy = SigmoidPolicy(3, population_shape=(2,), theta0=mdp.theta0)
    loss = NTDLoss(policy, gamma=0.9, beta=0.99, alpha_w=0.05)
    with pytest.raises(ValueError, match=r"^on_chunk: "):
        run_online(env, loss, steps=4, lr=0.05, on_chunk=lambda t, n: None)
    with pytest.raises(ValueError, match=r"^on_chunk: "):
        run_online(env, loss, steps=4, lr=0.05, compile=True, on_chunk=3)


def _tiny(**kw) -> PendulumConfig:
    """3 runs, 4 episodes of 0.32 s (16 steps: two chunks of 8), 1 warm-up episode."""
    base = dict(
        runs=3, episodes=4, warmup_episodes=1, episode_seconds=0.32, progress=False, plot=False,
        checkpoint_every=0,
    )  # fmt: skip
    base.update(kw)
    return PendulumConfig(algos={"alg3": _alg3()}, **base)


def _alg3(**kw) -> PendulumAlgoConfig:
    """Algorithm 3 from 2 units (cap 6) with blocks of k = 8 steps (one chunk): a tiny c_max
    and e_max = 1 add a unit at every second block end, i.e. once per 16-step episode."""
    base = dict(
        algo="extended_ntd", rbf=[3, 3], n_hidden=2, max_hidden=6, adjust_hidden=True, k=8,
        c_max=1e-12, chi_max=100, e_max=1, alpha_theta=0.01,
    )  # fmt: skip
    base.update(kw)
    return PendulumAlgoConfig(**base)


@pytest.fixture
def eager_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Compiled chunks with ``torch.compile`` replaced by the identity (the chunk path run
    eagerly: draws up front, the step hook inside the chunk, ``on_chunk`` between chunks)."""
    monkeypatch.setattr(compiled.torch, "compile", lambda fn, **kwargs: fn)
    monkeypatch.setattr(compiled, "_CACHE", {})
    monkeypatch.setattr(compiled, "_COMPILE_SECONDS", {})


@pytest.mark.parametrize("k", [8, 16])
@pytest.mark.parametrize("stop", [False, True])
def test_chunked_alg3_equals_eager_fed_the_same_noise(eager_chunks, monkeypatch, k, stop):
    """``compile=True`` with ``torch.compile`` as the identity: an Algorithm 3 population runs
    as chunks (noise drawn up front, ĉ summed into the adjuster in the chunk, the block end's
    decision and the new units between chunks) and gives the eager driver's records exactly —
    hidden units, ĉ(π), rewards — when the eager policy is fed the same standard normals: the
    same additions and decisions on the same numbers. ``k`` = one or two chunks per block;
    ``stop``: a θ bound that stops some learners at the first learning step (their ĉ counts 0
    and they get no unit, as eagerly)."""
    a = _alg3(k=k, alpha_theta=1e-4 if stop else 0.01)
    kw: dict = dict(runs=6)
    if stop:  # between the learners' 3rd and 4th initial max |θ| (seeded)
        _, policy, *_ = build_population(_tiny(**kw), [a])
        s = policy.theta.detach().abs().amax(-1).sort().values
        kw["theta_limit"] = float((s[2] + s[3]) / 2)
    chunked, eager, n_drawn = chunked_then_replayed(
        monkeypatch,
        lambda: train_setting(_tiny(compile=True, **kw), a),
        lambda: train_setting(_tiny(**kw), a),
    )
    assert n_drawn == 4 * 16 and CHUNK == 8
    for key in RECORDS:
        torch.testing.assert_close(chunked[key], eager[key], rtol=0, atol=0, equal_nan=True)
    hidden, live = chunked["hidden"], chunked["alive"][-1]
    assert (hidden[0] == 2).all()  # the warm-up adds nothing
    # a unit at every second block end: 3 learning episodes of 16 steps hold 48 / k blocks
    assert (hidden[-1][live] == 2 + 48 // k // 2).all()
    if stop:  # 3 learners stop at the first learning step (with k = 8 a 4th in episode 3,
        # measured): a learner stopped in episode e has the units of episodes 1 … e − 1 only
        at = chunked["diverged_at"]
        assert int((at == 1).sum()) == 3 and int(live.sum()) >= 2
        assert int((at == 3).sum()) == (1 if k == 8 else 0)
        assert torch.equal(hidden[-1][~live], 2 + (at[~live] - 1) * 16 // k // 2)


def test_chunked_alg3_resume_equals_uninterrupted(eager_chunks, tmp_path):
    """Through the chunk path (``torch.compile`` as the identity): stop after 2 of 4 episodes
    and resume from the checkpoint (the adjuster's walk and sums with it): the records equal
    those of a straight run exactly, hidden units included."""
    a = _alg3()
    torch.manual_seed(0)
    straight = train_setting(_tiny(compile=True), a)
    ckpt = tmp_path / "ck.pt"
    torch.manual_seed(0)
    train_setting(_tiny(episodes=2, checkpoint_every=1, compile=True), a, ckpt)
    torch.manual_seed(123)  # the resumed run restores the RNG itself
    resumed = train_setting(_tiny(checkpoint_every=1, compile=True), a, ckpt)
    for key in RECORDS:
        torch.testing.assert_close(resumed[key], straight[key], rtol=0, atol=0, equal_nan=True)
    assert (straight["hidden"][-1] == 5).all()


def test_alg3_whose_blocks_do_not_end_on_chunk_ends_runs_eagerly(eager_chunks, monkeypatch):
    """k = 12 with chunks of 8 (a block end inside a chunk): ``compile=True`` runs that
    population eagerly (no chunk draws), its records the eager default's exactly."""
    monkeypatch.setattr(GaussianMLPPolicy, "chunk_draws", lambda *a, **k: pytest.fail("drawn"))
    a = _alg3(k=12)
    torch.manual_seed(0)
    under = train_setting(_tiny(compile=True), a)
    torch.manual_seed(0)
    eager = train_setting(_tiny(), a)
    for key in RECORDS:
        torch.testing.assert_close(under[key], eager[key], rtol=0, atol=0, equal_nan=True)
    assert (under["hidden"][-1] > 2).all()


@pytest.mark.skipif(
    os.environ.get("TORCHRL_NSG_TEST_COMPILE") != "1",
    reason="compiles with inductor (minutes with a cold cache); set TORCHRL_NSG_TEST_COMPILE=1",
)
@pytest.mark.filterwarnings("ignore::DeprecationWarning:torch.*")
def test_compiled_alg3_equals_the_identity_path(monkeypatch):
    """The real inductor graph of an Algorithm 3 population (extended NTD, k = 8) gives the
    hidden units of the same chunks run eagerly (``torch.compile`` as the identity, same draws)
    exactly and their records to 1e-9 (the tolerance of the other pendulum losses' compiled
    test: the graph may round sums and products differently, ≈1e-16 per op over 64 steps; a
    flipped decision would show as a unit count, an action flip as O(α)). Units added
    between chunks build no new graph: one graph (8 steps; no shorter stretch) for the run."""
    monkeypatch.setattr(compiled, "_CACHE", {})
    monkeypatch.setattr(compiled, "_COMPILE_SECONDS", {})
    monkeypatch.setattr(compiled, "_LOSS_COMPILED", {})
    a = _alg3()
    torch._dynamo.reset()
    frames = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    torch.manual_seed(0)
    real = train_setting(_tiny(compile=True), a)
    assert compiled.compiled_losses().get("ExtendedNTDLoss") is True
    assert len(compiled.compile_times()) == 1
    # a recompilation (a guard failing on the grown policy) would capture a second graph
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] - frames == 1
    monkeypatch.setattr(compiled.torch, "compile", lambda fn, **kwargs: fn)
    monkeypatch.setattr(compiled, "_CACHE", {})
    torch.manual_seed(0)
    eager = train_setting(_tiny(compile=True), a)
    for key in ("reward", "criterion"):
        torch.testing.assert_close(real[key], eager[key], rtol=0, atol=1e-9, equal_nan=True)
    for key in ("hidden", "rotations", "alive", "upright", "diverged_at"):
        assert torch.equal(real[key], eager[key]), key
    assert (real["hidden"][-1] == 5).all()
    torch._dynamo.reset()
