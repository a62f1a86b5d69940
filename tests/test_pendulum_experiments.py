"""The pendulum runner (figs 3.7, 3.8, 3.11, 3.13–3.15) on tiny settings: every algorithm runs,
divergence is contained per learner, a resumed run equals an uninterrupted one, hidden units
grow only under Algorithm 3, and the Hydra entry points refuse bad configs."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from chunk_helpers import chunked_then_replayed

import torchrl_nsg._compiled as compiled
from torchrl_nsg.episodic import EpisodeStats
from torchrl_nsg.experiments._common import run_hash
from torchrl_nsg.experiments.swing_up import (
    ALGOS,
    CHUNK,
    PendulumAlgoConfig,
    PendulumConfig,
    build_population,
    group_settings,
    run,
    setting_hash,
    train_setting,
)
from torchrl_nsg.modules import GaussianMLPPolicy
from torchrl_nsg.training import run_online

ROOT = Path(__file__).parents[1]


def tiny(**kw) -> PendulumConfig:
    """3 runs, 4 episodes of 0.2 s (10 steps), 1 warm-up episode."""
    base = dict(
        runs=3,
        episodes=4,
        warmup_episodes=1,
        episode_seconds=0.2,
        progress=False,
        plot=False,
        checkpoint_every=0,
        algos={"NTD": PendulumAlgoConfig(rbf=[3, 3])},
    )
    base.update(kw)
    return PendulumConfig(**base)


@pytest.mark.parametrize("algo", ALGOS)
def test_every_algorithm_learns_something(algo):
    """Each algorithm runs and moves θ after the warm-up (and not during it)."""
    cfg = tiny(episodes=3)
    a = PendulumAlgoConfig(algo=algo, rbf=[3, 3], angle=0.0)
    _, policy0, *_ = build_population(cfg, [a])
    theta0 = policy0.theta.detach().clone()
    torch.manual_seed(0)
    warm = train_setting(tiny(episodes=1), a)  # warm-up only: the policy is never stepped
    assert warm["reward"].shape == (1, 3)
    torch.manual_seed(0)
    res = train_setting(cfg, a)
    assert res["reward"].shape == (3, 3)
    assert torch.isfinite(res["reward"]).all()
    assert res["reward"].min() >= -1.0 - 1e-3  # r = cos x − (ẋ/50π)² ≥ −1 − 0.1
    assert bool(res["alive"].all())
    assert (res["hidden"] == 10).all()
    # the warm-up does not move θ: the first episode's rewards agree between both runs
    torch.testing.assert_close(warm["reward"][0], res["reward"][0], rtol=0, atol=0)
    _, policy, *_ = build_population(cfg, [a])
    assert torch.equal(policy.theta, theta0)  # building is deterministic in the seed


@pytest.fixture
def eager_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Compiled chunks with ``torch.compile`` replaced by the identity: the chunk path (draws up
    front, the traced step hook, the 8-step and 1-step stretches) runs eagerly in milliseconds."""
    monkeypatch.setattr(compiled.torch, "compile", lambda fn, **kwargs: fn)
    monkeypatch.setattr(compiled, "_CACHE", {})
    monkeypatch.setattr(compiled, "_COMPILE_SECONDS", {})


@pytest.mark.parametrize("chunks", [False, True])
def test_resume_equals_uninterrupted(tmp_path, chunks, request):
    """Stop after 2 of 4 episodes, resume from the checkpoint: the records equal those of a
    straight 4-episode run (checkpoints sit at episode boundaries; tolerance: rounding), eager
    and through compiled chunks (``torch.compile`` as the identity)."""
    if chunks:
        request.getfixturevalue("eager_chunks")
    # extended NTD runs eagerly under compile (swing_up's *Speed*): the chunks resume NTD
    a = PendulumAlgoConfig(algo="ntd" if chunks else "extended_ntd", rbf=[3, 3])
    torch.manual_seed(0)
    straight = train_setting(tiny(compile=chunks), a)
    ckpt = tmp_path / "ck.pt"
    torch.manual_seed(0)
    train_setting(tiny(episodes=2, checkpoint_every=1, compile=chunks), a, ckpt)
    torch.manual_seed(123)  # the resumed run must restore the RNG itself
    resumed = train_setting(tiny(checkpoint_every=1, compile=chunks), a, ckpt)
    for k in ("reward", "rotations", "alive", "hidden", "criterion", "upright"):
        torch.testing.assert_close(resumed[k], straight[k], rtol=1e-12, atol=1e-12, equal_nan=True)


def test_bad_checkpoint_is_refused_naming_checkpoint_path(tmp_path):
    """A truncated checkpoint, one of another population or one holding another setting's
    state is refused with a ValueError naming ``checkpoint_path`` (the runner's checks,
    :mod:`torchrl_nsg._io`), before any episode runs."""
    a = PendulumAlgoConfig(algo="ntd", rbf=[3, 3])
    ckpt = tmp_path / "ck.pt"
    torch.manual_seed(0)
    train_setting(tiny(episodes=2, checkpoint_every=1), a, ckpt)
    good = ckpt.read_bytes()
    ckpt.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match=r"^checkpoint_path: .* not a readable checkpoint"):
        train_setting(tiny(), a, ckpt)
    ckpt.write_bytes(good)
    with pytest.raises(ValueError, match=r"^checkpoint_path: .*another config"):
        train_setting(tiny(runs=4), a, ckpt)
    state = torch.load(ckpt, weights_only=False)
    state["loss"].pop(next(iter(state["loss"])))  # a state of another loss
    torch.save(state, ckpt)
    with pytest.raises(ValueError, match=r"^checkpoint_path: the checkpoint's loss state"):
        train_setting(tiny(), a, ckpt)


@pytest.mark.parametrize("chunks", [False, True])
def test_divergence_is_contained(chunks, request):
    """Learners whose θ leaves |θ| ≤ theta_limit are stopped and counted; the others go on
    (eager, and inside compiled chunks with ``torch.compile`` as the identity)."""
    if chunks:
        request.getfixturevalue("eager_chunks")
    a = PendulumAlgoConfig(algo="ntd", rbf=[3, 3], alpha_theta=1e-4)
    base = tiny(runs=6)
    _, policy, *_ = build_population(base, [a])
    peak = policy.theta.detach().abs().amax(-1)  # [6], max |θ0| per learner, all < .5
    # put the threshold in the widest gap between the learners' peaks
    s = peak.sort().values
    gaps = s[1:] - s[:-1]
    i = int(gaps.argmax())
    limit = float((s[i] + s[i + 1]) / 2)
    # every step moves each θ entry by at most α_θ‖ŵ‖∞; over 30 steps that stays ≪ the gap
    assert gaps[i] > 0.01
    cfg = tiny(runs=6, theta_limit=limit, compile=chunks)
    torch.manual_seed(0)
    res = train_setting(cfg, a)
    expect = peak > limit
    assert torch.equal(res["diverged_at"] >= 0, expect)
    assert (res["diverged_at"][expect] == cfg.warmup_episodes).all()
    assert not res["alive"][-1][expect].any() and res["alive"][-1][~expect].all()
    assert torch.isfinite(res["reward"]).all()


def growing_alg3(**kw) -> PendulumAlgoConfig:
    """Algorithm 3 from 2 units (cap 6) that adds units: a tiny c_max and e_max = 1."""
    base = dict(algo="extended_ntd", rbf=[3, 3], n_hidden=2, max_hidden=6, adjust_hidden=True)
    return PendulumAlgoConfig(**base, k=5, c_max=1e-12, chi_max=100, e_max=1, **kw)


def test_hidden_units_grow_only_with_algorithm_3():
    """A tiny c_max and e_max = 1 make Algorithm 3 add units; the fixed policy keeps 10."""
    a = growing_alg3()
    torch.manual_seed(0)
    res = train_setting(tiny(), a)
    assert (res["hidden"][0] == 2).all()  # the warm-up episode adds nothing
    assert (res["hidden"][-1] > 2).all() and (res["hidden"][-1] <= 6).all()
    assert (res["hidden"][1:] >= res["hidden"][:-1]).all()
    assert torch.isfinite(res["criterion"]).all()


#: every reading off its default (docs/design.md, *Pendulum readings*): protocol and setting
_OFF_PROTOCOL = dict(sigma_map="softplus", init_angle_noise=0.5, init_velocity_noise=1.0)
_OFF_SETTING = dict(policy_velocity_scale=15.0)


@pytest.mark.parametrize(
    ("algo", "off"),
    [
        ("ntd", False),
        ("kimura_ac", False),
        ("extended_ntd", False),
        ("extended_ntd_star", False),
        ("ntd", True),
        ("extended_ntd_star", True),
    ],
)
def test_compiled_chunks_equal_eager_fed_the_same_noise(eager_chunks, monkeypatch, algo, off):
    """``compile=True`` with ``torch.compile`` as the identity: the chunks' path (noise drawn
    up front per stretch, the step hook inside the chunk, an episode of 10 steps = one 8-step
    chunk and two single steps) gives the eager driver's records when the eager policy is fed
    the same standard normals, for every record; and it differs from the eager default (other
    draws). Exact: both paths run the same ops on the same numbers. ``off``: with every reading
    off its default."""
    a = PendulumAlgoConfig(algo=algo, rbf=[3, 3], alpha_theta=0.01, **(_OFF_SETTING if off else {}))
    protocol = _OFF_PROTOCOL if off else {}
    chunked, eager, n_drawn = chunked_then_replayed(
        monkeypatch,
        lambda: train_setting(tiny(compile=True, **protocol), a),
        lambda: train_setting(tiny(**protocol), a),
    )
    assert n_drawn == 4 * 10 and CHUNK == 8
    torch.manual_seed(0)
    default = train_setting(tiny(**protocol), a)
    for k in ("reward", "rotations", "alive", "hidden", "criterion", "upright", "diverged_at"):
        torch.testing.assert_close(chunked[k], eager[k], rtol=0, atol=0, equal_nan=True)
    assert (chunked["reward"][1:] - default["reward"][1:]).abs().max() > 1e-6
    if algo.startswith("extended"):
        assert torch.isfinite(chunked["criterion"]).all()


@pytest.mark.skipif(
    os.environ.get("TORCHRL_NSG_TEST_COMPILE") != "1",
    reason="compiles with inductor (minutes with a cold cache); set TORCHRL_NSG_TEST_COMPILE=1",
)
@pytest.mark.filterwarnings("ignore::DeprecationWarning:torch.*")
@pytest.mark.parametrize(
    ("algo", "loss", "off"),
    [
        ("ntd", "NTDLoss", False),
        ("kimura_ac", "KimuraACLoss", False),
        ("extended_ntd", "ExtendedNTDLoss", False),
        ("extended_ntd_star", "ExtendedNTDLoss", False),
        ("ntd", "NTDLoss", True),
    ],
)
def test_compiled_chunks_equal_the_identity_path(monkeypatch, algo, loss, off):
    """The real inductor graphs of NTD, Kimura's AC and extended NTD/NTD* on the pendulum give
    the records of the same chunks run eagerly (``torch.compile`` as the identity, same draws)
    to 1e-9, ĉ(π) included: the graph may round sums and products differently (≈1e-16 per op
    over 40 steps); an action flip would show as O(α). ``off``: every reading off its
    default."""
    a = PendulumAlgoConfig(algo=algo, rbf=[3, 3], alpha_theta=0.01, **(_OFF_SETTING if off else {}))
    protocol = _OFF_PROTOCOL if off else {}
    torch.manual_seed(0)
    real = train_setting(tiny(compile=True, **protocol), a)
    assert compiled.compiled_losses().get(loss) is True
    monkeypatch.setattr(compiled.torch, "compile", lambda fn, **kwargs: fn)
    monkeypatch.setattr(compiled, "_CACHE", {})
    torch.manual_seed(0)
    eager = train_setting(tiny(compile=True, **protocol), a)
    for k in ("reward", "criterion"):
        torch.testing.assert_close(real[k], eager[k], rtol=0, atol=1e-9, equal_nan=True)
    if algo.startswith("extended"):
        assert torch.isfinite(real["criterion"]).all()
    for k in ("rotations", "alive", "upright", "diverged_at"):
        assert torch.equal(real[k], eager[k]), k


def test_algorithm_3_stays_eager_under_compile(eager_chunks, monkeypatch):
    """An Algorithm 3 population whose blocks do not end on chunk ends (``tiny``'s 10-step
    episodes against chunks of 8; episodic.run_episodes) runs eagerly under ``compile=True``:
    no chunk draws, and the records are the eager default's exactly, ĉ(π) and the hidden
    units included (the compiled case: tests/test_alg3_chunks.py)."""
    monkeypatch.setattr(GaussianMLPPolicy, "chunk_draws", lambda *a, **k: pytest.fail("drawn"))
    a = growing_alg3(alpha_theta=0.01)
    torch.manual_seed(0)
    under = train_setting(tiny(compile=True), a)
    torch.manual_seed(0)
    eager = train_setting(tiny(), a)
    for k in ("reward", "criterion", "upright", "diverged_at", "hidden"):
        torch.testing.assert_close(under[k], eager[k], rtol=0, atol=0, equal_nan=True)
    assert torch.isfinite(under["criterion"]).all()
    assert (under["hidden"][-1] > 2).all()  # units were added


def test_compile_enters_the_hash_only_when_on():
    """The eager protocol's checkpoints keep the hash they had before ``compile`` existed;
    compiled chunks (other draws) are bound to their own, with the chunk length."""
    from dataclasses import fields

    a = PendulumAlgoConfig(rbf=[3, 3])
    cfg = tiny()
    old = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
    for name in ("figure", "algos", "tail", "hold_seconds", "compile", *READINGS):
        old.pop(name, None)
    # c_init came later than these checkpoints: at its default it is not hashed either
    a_old = {f.name: getattr(a, f.name) for f in fields(a) if f.name not in {*READINGS, "c_init"}}
    assert setting_hash(cfg, [a]) == run_hash({**old, "settings": [a_old]})
    on = setting_hash(tiny(compile=True), [a])
    assert (
        on
        == run_hash({**old, "compile_chunk": CHUNK, "settings": [a_old]})
        != setting_hash(cfg, [a])
    )


#: the reading fields (docs/design.md, *Pendulum policy input and σ*, *Pendulum start state*)
#: and a value other than the default of each; ``algo`` marks the per-setting ones
READINGS = {
    "policy_velocity_scale": ("algo", 15.0),
    "sigma_max": ("cfg", 3.0),
    "sigma_map": ("cfg", "softplus"),
    "init_angle_noise": ("cfg", math.pi),
    "init_velocity_noise": ("cfg", 1.0),
}
_DEFAULTS = {"policy_velocity_scale": None, "sigma_max": 5.0, "sigma_map": "sigmoid"}
_DEFAULTS.update(init_angle_noise=0.0, init_velocity_noise=0.0)


def _reading(name: str, value: object, algo: str = "ntd") -> tuple[PendulumConfig, list]:
    where = READINGS[name][0]
    a = PendulumAlgoConfig(algo=algo, rbf=[3, 3], **({name: value} if where == "algo" else {}))
    return tiny(**({name: value} if where == "cfg" else {})), [a]


@pytest.mark.parametrize("name", READINGS)
def test_reading_fields_reach_the_run(name):
    """Each reading changes a short seeded run when set off its default, and the default
    given explicitly is the implicit default bit for bit (records and the checkpoint hash);
    off the default, the hash binds the value."""

    def train(cfg, settings):
        torch.manual_seed(cfg.seed)
        return train_setting(cfg, settings)

    base = train(tiny(), [PendulumAlgoConfig(rbf=[3, 3])])
    explicit = train(*_reading(name, _DEFAULTS[name]))
    for k in base.keys() - {"train_seconds"}:
        torch.testing.assert_close(explicit[k], base[k], rtol=0, atol=0, equal_nan=True)
    other = train(*_reading(name, READINGS[name][1]))
    assert not torch.equal(other["reward"], base["reward"])
    assert setting_hash(*_reading(name, _DEFAULTS[name])) == setting_hash(
        tiny(), [PendulumAlgoConfig(rbf=[3, 3])]
    )
    assert setting_hash(*_reading(name, READINGS[name][1])) != setting_hash(
        tiny(), [PendulumAlgoConfig(rbf=[3, 3])]
    )


def test_compiled_alg3_is_bound_apart():
    """Algorithm 3 under compile=True ran eagerly before it compiled: its compiled checkpoints
    carry a marker in the hash, the other settings' compiled hashes are unchanged."""
    from dataclasses import fields

    a = PendulumAlgoConfig(algo="extended_ntd", rbf=[3, 3], adjust_hidden=True, max_hidden=12)
    cfg = tiny(compile=True)
    old = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
    for name in ("figure", "algos", "tail", "hold_seconds", "compile", *READINGS):
        old.pop(name, None)
    a_old = {f.name: getattr(a, f.name) for f in fields(a) if f.name not in {*READINGS, "c_init"}}
    before = run_hash({**old, "compile_chunk": CHUNK, "settings": [a_old]})
    marked = run_hash(
        {**old, "compile_chunk": CHUNK, "compile_adjuster": True, "settings": [a_old]}
    )
    assert setting_hash(cfg, [a]) == marked != before


def test_c_init_enters_the_hash_only_when_set():
    """Algorithm 3's ``c_init`` (added after checkpoints existed): ``None`` keeps the hash of
    a setting without the field, a value binds it."""
    from dataclasses import fields

    a = PendulumAlgoConfig(algo="extended_ntd", rbf=[3, 3], adjust_hidden=True, max_hidden=12)
    cfg = tiny()
    old = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
    for name in ("figure", "algos", "tail", "hold_seconds", "compile", *READINGS):
        old.pop(name, None)
    skip = {*READINGS, "c_init"}
    a_old = {f.name: getattr(a, f.name) for f in fields(a) if f.name not in skip}
    assert setting_hash(cfg, [a]) == run_hash({**old, "settings": [a_old]})
    high = PendulumAlgoConfig(**{**a_old, "c_init": 10.0})
    assert setting_hash(cfg, [high]) != setting_hash(cfg, [a])
    with pytest.raises(ValueError, match=r"^c_init:"):
        PendulumAlgoConfig(c_init=-1.0)


def test_alg3_constants_sweep_as_one_population():
    """Settings of Algorithm 3 that differ only in c_max / c_init train as one population:
    the adjuster gets them per learner (setting-major), c_init None read as that setting's
    c_max; settings without c_init keep a float c_max (the adjuster as before)."""
    kw = dict(algo="extended_ntd", rbf=[3, 3], adjust_hidden=True, n_hidden=2, max_hidden=4)
    algos = {
        "a": PendulumAlgoConfig(**kw, c_max=0.05),
        "b": PendulumAlgoConfig(**kw, c_max=0.5),
        "c": PendulumAlgoConfig(**kw, c_max=0.05, c_init=10.0),
    }
    assert group_settings(algos) == [["a", "b", "c"]]
    cfg = tiny()
    R = cfg.runs
    *_, adj, _alpha = build_population(cfg, list(algos.values()))
    want = torch.tensor([0.05, 0.5, 0.05], dtype=torch.float64).repeat_interleave(R)
    assert torch.equal(adj.c_max, want)
    want_init = torch.tensor([0.05, 0.5, 10.0], dtype=torch.float64).repeat_interleave(R)
    assert torch.equal(adj.c_prev, want_init)
    *_, one, _ = build_population(cfg, [algos["a"]])
    assert one.c_max == 0.05
    assert torch.equal(one.c_prev, torch.full((R,), 0.05, dtype=torch.float64))


def test_reading_fields_reach_env_and_policy():
    """The readings arrive where they act: the env's start perturbation, the policy's σ map and
    bounds, and one ẋ input factor per learner (settings that differ only in
    ``policy_velocity_scale`` train as one population)."""
    cfg = tiny(sigma_min=0.2, sigma_max=4.0, sigma_map="softplus", init_angle_noise=0.5)
    cfg.init_velocity_noise = 2.0
    plain = PendulumAlgoConfig(algo="kimura_ac", rbf=[3, 3])
    scaled = PendulumAlgoConfig(algo="kimura_ac", rbf=[3, 3], policy_velocity_scale=15.0)
    assert group_settings({"a": plain, "b": scaled}) == [["a", "b"]]
    env, policy, *_ = build_population(cfg, [plain, scaled])
    assert (env.params.init_angle_noise, env.params.init_velocity_noise) == (0.5, 2.0)
    assert (policy.sigma_min, policy.sigma_max, policy.sigma_map) == (0.2, 4.0, "softplus")
    want = [[1.0, 1.0, 1.0]] * 3 + [[1 / 15, 1.0, 1.0]] * 3
    assert policy.input_scale.squeeze(-2).tolist() == want
    x0 = env.reset_tensors()
    assert x0.shape == (6, 3) and len(set(x0[:, 0].tolist())) == 6  # ẋ0 ~ U(−2, 2) each
    _, policy, *_ = build_population(tiny(), [plain])
    assert not policy.scaled_inputs and policy.sigma_map == "sigmoid"


def test_compiled_run_refuses_an_episode_ending_inside(eager_chunks):
    """A compiled run longer than the episode would reset pendulums inside a chunk: refused
    after the chunk, naming the env; a run of exactly the episode's length is fine."""
    from torchrl_nsg.training import run_online

    cfg = tiny()
    env, _policy, loss, _adj, alpha = build_population(cfg, [PendulumAlgoConfig(rbf=[3, 3])])
    with pytest.raises(ValueError, match=r"^env: an episode ended before step"):
        run_online(env, loss, steps=env.episode_steps + 3, lr=alpha, compile=True, chunk=4)
    out = run_online(env, loss, steps=env.episode_steps, lr=alpha, compile=True, chunk=4)
    assert not out["diverged"].any()


def test_sweeps_train_as_one_population():
    """Fig 3.8's four λ_w form one population; within a population each setting's learners get
    its own α_θ and λ_w, and run i of every setting starts from the same θ0."""
    from omegaconf import OmegaConf

    from torchrl_nsg.config import to_dataclass

    raw = OmegaConf.load(ROOT / "conf" / "fig3_8.yaml")
    raw.pop("defaults")
    raw.pop("hydra")
    conf = OmegaConf.merge(OmegaConf.structured(PendulumConfig), raw)
    cfg8 = to_dataclass(conf, PendulumConfig)
    assert group_settings(cfg8.algos) == [list(cfg8.algos)]
    moving = PendulumAlgoConfig(algo="ntd", rbf=[3, 3], alpha_theta=0.01)
    still = PendulumAlgoConfig(algo="ntd", rbf=[3, 3], alpha_theta=1e-12, lam_w=0.5)
    assert group_settings({"a": moving, "b": still}) == [["a", "b"]]
    cfg = tiny()
    _, policy, *_ = build_population(cfg, [moving, still])
    theta0 = policy.theta.detach().clone()
    torch.testing.assert_close(theta0[:3], theta0[3:], rtol=0, atol=0)
    torch.manual_seed(0)
    _, policy, loss, _, alpha = build_population(cfg, [moving, still])
    assert alpha.tolist() == [0.01] * 3 + [1e-12] * 3
    assert loss.lam_w.tolist() == [0.0] * 3 + [0.5] * 3


def _start_upright(monkeypatch):
    """Every reset puts the pendulums upright at rest (x = 0) instead of hanging down."""
    from torchrl_nsg.envs import PendulumSwingUpEnv

    reset = PendulumSwingUpEnv._reset_state

    def upright(self, mask):
        reset(self, mask)
        x = torch.zeros_like(self._x)
        self._set(_x=x, _k=torch.round((x - math.pi) / (2 * math.pi)))

    monkeypatch.setattr(PendulumSwingUpEnv, "_reset_state", upright)


def test_upright_streak_and_hold(monkeypatch, tmp_path):
    """The recorded upright streak counts the steps at the episode's end within hold_angle of
    upright; a run holds when the streak covers hold_seconds.

    Hanging down (the default start) for 10 steps of 0.02 s no pendulum comes within π/4 of
    upright (the torque is at most 5 N·m < m g l: it cannot lift the pendulum that far in
    0.2 s), so the streak is 0. Started upright at rest, |ẍ| ≤ g/l sin|x| + u_max/(ml²) keeps
    |x| < ½ (9.8 · 0.1 + 5) 0.2² ≈ 0.12 < π/4 for the 0.2 s episode, so every step is upright:
    the streak is exactly 10, a run holds with hold_seconds = 0.2 (10 steps) but not with
    0.22 (11 steps); with hold_angle = 1e-6 rad (a torque of 5e-3 N·m moves x by 1e-6 in one
    step) it is out of the band before the end."""
    a = PendulumAlgoConfig(algo="ntd", rbf=[3, 3])
    torch.manual_seed(0)
    down = train_setting(tiny(), a)
    assert down["upright"].shape == (4, 3) and (down["upright"] == 0).all()
    _start_upright(monkeypatch)
    torch.manual_seed(0)
    up = train_setting(tiny(), a)
    assert (up["upright"] == 10).all()
    torch.manual_seed(0)
    narrow = train_setting(tiny(hold_angle=1e-6), a)
    assert (narrow["upright"] < 10).all()
    for hold_s, runs in ((0.2, 3), (0.22, 0)):
        cfg = tiny(hold_seconds=hold_s, tail=2, plot=False)
        torch.manual_seed(0)
        summary = run(cfg, tmp_path / str(hold_s))
        s = summary["settings"]["NTD"]
        assert s["swing_up_runs"] == runs and s["final_hold_fraction"] == runs / 3
        rows = (tmp_path / str(hold_s) / f"{cfg.figure}.csv").read_text().splitlines()
        col = rows[0].split(",").index("hold_fraction")
        assert {r.split(",")[col] for r in rows[1:]} == {f"{runs / 3:.4f}"}


def test_stability_diagnostics_per_episode(tmp_path):
    """The per-episode gain peak of the ŵ recursion recorded by the step hook is the largest
    α_w·|ψ_tᵀz_w| of the episode: with ``max_gain`` far above every gain (nothing capped) it
    equals the loss's own GainMonitor peak over the same steps; the Fisher length is recorded
    when ``max_fisher_norm`` is set, NaN otherwise; AC has no ŵ (NaN)."""
    cfg = tiny(episodes=3, warmup_episodes=1)
    a = PendulumAlgoConfig(rbf=[3, 3], max_gain=1e9, max_fisher_norm=0.5)
    torch.manual_seed(0)
    res = train_setting(cfg, a)
    assert torch.isfinite(res["gain_peak"]).all() and (res["gain_peak"] > 0).all()
    assert ((res["overshoot"] >= 0) & (res["overshoot"] <= 1)).all()
    assert torch.isfinite(res["fisher_norm"][1:]).all()
    # the hook's own gain (a faithful loss: no monitor) against the loss's monitor over the
    # same episode (max_gain far above every gain: nothing capped, the same steps)
    peaks = []
    for setting in (PendulumAlgoConfig(rbf=[3, 3]), a):
        env, policy, loss, _, alpha = build_population(cfg, [setting])
        stats = EpisodeStats(loss, cfg.runs, policy.theta.dtype, 0.0, 1e3)
        torch.manual_seed(0)
        run_online(env, loss, steps=env.episode_steps, lr=alpha, step_hook=stats)
        peaks.append(stats.gain_peak)
    torch.testing.assert_close(peaks[0], loss.gain_monitor.peak, rtol=1e-12, atol=0.0)
    assert torch.equal(peaks[1], loss.gain_monitor.peak)  # the hook reads the monitor
    assert (loss.gain_monitor.capped == 0).all()
    torch.manual_seed(0)
    ac = train_setting(cfg, PendulumAlgoConfig(algo="kimura_ac", rbf=[3, 3]))
    assert torch.isnan(ac["gain_peak"]).all() and torch.isnan(ac["fisher_norm"]).all()
    summary = run(tiny(episodes=3), tmp_path / "s")["settings"]["NTD"]
    assert summary["max_gain"] is None and summary["gain_peak_max"] > 0
    assert "theta_limit = 1000" in summary["divergence_criterion"]


@pytest.mark.parametrize("runs", [3, 4])
def test_summary_median_run(tmp_path, runs):
    """``final_median_reward`` is the middle run's mean reward over the tail (the midpoint of
    the two middle runs for an even count), next to the live runs' mean; ``None`` when every
    run diverged (θ bound 1e-9: all stop at the end of the warm-up episode)."""
    cfg = tiny(runs=runs, tail=2)
    summary = run(cfg, tmp_path / "live")
    torch.manual_seed(cfg.seed)
    res = train_setting(cfg, cfg.algos["NTD"])
    assert res["alive"][-1].all()
    per_run = res["reward"][-2:].double().mean(0).sort().values
    mid = per_run[runs // 2] if runs % 2 else (per_run[runs // 2 - 1] + per_run[runs // 2]) / 2
    s = summary["settings"]["NTD"]
    assert s["final_median_reward"] == pytest.approx(float(mid), rel=1e-12)
    assert s["final_average_reward"] == pytest.approx(float(per_run.mean()), rel=1e-12)
    dead = run(tiny(runs=runs, tail=2, theta_limit=1e-9), tmp_path / "dead")["settings"]["NTD"]
    assert dead["live_runs"] == 0 and dead["diverged"] == runs
    assert dead["final_median_reward"] is None and dead["final_average_reward"] is None


def test_run_writes_outputs(tmp_path):
    cfg = tiny(
        episodes=2,
        figure="figx",
        plot=True,
        tail=1,
        algos={
            "NTD": PendulumAlgoConfig(algo="ntd", rbf=[3, 3]),
            "AC": PendulumAlgoConfig(algo="kimura_ac", rbf=[3, 3]),
        },
    )
    summary = run(cfg, tmp_path)
    assert (tmp_path / "figx.png").stat().st_size > 0
    rows = (tmp_path / "figx.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2
    assert set(summary["settings"]) == {"NTD", "AC"}
    assert summary["settings"]["NTD"]["divergence_rate"] == 0.0
    assert summary["settings"]["NTD"]["final_criterion"] is None  # NTD has no B̂


def test_figure_split_across_jobs_shares_checkpoints(tmp_path, monkeypatch):
    """Two jobs that train disjoint settings into one ``checkpoint_dir``, then the whole figure
    pointed at it: the last run trains nothing (it only reads the finished populations) and its
    summary equals that of one uninterrupted run; a setting changed after the fact is refused."""
    algos = {
        "NTD": PendulumAlgoConfig(algo="ntd", rbf=[3, 3]),
        "AC": PendulumAlgoConfig(algo="kimura_ac", rbf=[3, 3]),
    }
    ck = str(tmp_path / "ck")
    whole = run(tiny(algos=algos, tail=2), tmp_path / "whole")
    for name in algos:
        run(tiny(algos={name: algos[name]}, tail=2, checkpoint_dir=ck), tmp_path / name)

    def no_training(*args, **kwargs):
        raise AssertionError("a finished population was trained again")

    monkeypatch.setattr("torchrl_nsg.episodic.run_online", no_training)
    written = {p.name: p.stat().st_mtime_ns for p in Path(ck).iterdir()}
    split = run(tiny(algos=algos, tail=2, checkpoint_dir=ck), tmp_path / "all")
    assert {p.name: p.stat().st_mtime_ns for p in Path(ck).iterdir()} == written  # only read
    for name, s in whole["settings"].items():
        for k in ("final_average_reward", "final_rotations", "diverged", "final_hold_fraction"):
            assert split["settings"][name][k] == pytest.approx(s[k], rel=1e-12, abs=1e-12)
    # a population's checkpoint is bound to its settings, not to the figure's name or tail
    changed = {**algos, "AC": PendulumAlgoConfig(algo="kimura_ac", rbf=[3, 3], lam_w=0.5)}
    with pytest.raises(ValueError, match="another config"):
        run(tiny(algos=changed, tail=2, checkpoint_dir=ck), tmp_path / "bad")


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("algo", "ppo"),
        ("rbf", [1, 3]),
        ("gamma", 1.0),
        ("beta", 1.5),
        ("alpha_theta", 0.0),
        ("lam_w", -0.1),
        ("angle", 4.0),
        ("max_hidden", 3),
        ("adjust_hidden", True),
        ("policy_velocity_scale", 0.0),
        ("policy_velocity_scale", -15.0),
    ],
)
def test_bad_algo_config(field, value):
    with pytest.raises(ValueError, match=rf"^{field}"):
        PendulumAlgoConfig(**{field: value})


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("runs", 0),
        ("episodes", -1),
        ("episode_seconds", 0.0),
        ("algos", {}),
        ("compile", "yes"),
        ("compile_env", 1),
        ("sigma_max", 0.1),
        ("sigma_max", math.inf),
        ("sigma_map", "exp"),
        ("init_angle_noise", -0.1),
        ("init_angle_noise", 4.0),
        ("init_velocity_noise", -1.0),
        ("init_velocity_noise", math.nan),
    ],
)
def test_bad_config(field, value):
    kw = {"algos": {"NTD": PendulumAlgoConfig()}, field: value}
    with pytest.raises(ValueError, match=rf"^{field}"):
        PendulumConfig(**kw)


def test_entry_point_refuses_bad_values(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "trainers" / "fig3_8.py"),
            "algos.lam_w_0.lam_w=2.0",
            f"hydra.run.dir={tmp_path}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "lam_w" in proc.stderr
