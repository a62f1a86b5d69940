"""run_online(compile=True): the uniform-fed draws and the compiled chunks (torchrl_nsg._compiled).

* Fast (default suite): ``FiniteMDPEnv.step_tensors(action, uniform)`` and the policies'
  ``sample_with_score(observation, uniform=...)`` give bit for bit what the generator paths give
  when fed the generator's own uniforms; the chunk driver (which uniforms are drawn when, where
  chunks end, records, checkpoint/resume, the 0-d float64 buffers swapped for 1-d views) with
  ``torch.compile`` replaced by the identity, so that these run eagerly in milliseconds.
* ``TORCHRL_NSG_TEST_COMPILE=1`` only (compiling takes tens of seconds): the compiled chunks of
  NTD, LSLSD-PG:b* and NSG equal an eager loop fed the same pre-drawn uniforms (1e-10, 1e-8);
  torch's dropped in-place writes to 0-d float64 inputs, the reason such buffers enter the
  graphs as 1-d views; NTD, GPOMDP, Kimura's and Konda's AC without a population dim, and
  GPOMDP's and Konda's populations, trace into one graph equal to the chunk path bit for bit
  (``aot_eager``); LSLSD-PG (each baseline) and NSG (both estimators), whose LSD critic runs its
  masked phases when traced, at populations (), (1,) and (10,), to 1e-10 (relative), with the
  same phases, and an eager run after them equal too.
"""

from __future__ import annotations

import math
import os

import pytest
import torch

import torchrl_nsg._compiled as compiled
from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.modules import SigmoidPolicy, SoftmaxPolicy
from torchrl_nsg.modules.finite_policies import FinitePolicy
from torchrl_nsg.objectives import NTDLoss
from torchrl_nsg.objectives.common import Transition
from torchrl_nsg.training import run_online

N, S, LR = 3, 5, 0.05


def _setup(seed: int = 0):
    mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(seed))
    env = FiniteMDPEnv.from_mdp(mdp, seed=seed + 1)
    policy = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
    loss = NTDLoss(policy, gamma=0.9, lam_w=0.5, beta=0.99, alpha_w=0.05)
    return env, policy, loss


def _reference(env, policy, loss, steps: int, lengths: list[int], gen: torch.Generator):
    """The eager loop of run_online fed the compiled path's draws: per stretch of n steps one
    ``torch.rand((n, *pop))`` from ``gen`` for the policy, then ``env.step_uniforms(n)``."""
    assert sum(lengths) == steps
    theta, pop = policy.theta, tuple(policy.population_shape)
    alpha = torch.full((*pop, 1), LR, dtype=theta.dtype)  # run_online's α [*pop, 1]
    obs = env.reset_tensors()
    loss.prepare(torch.Size(pop))
    with torch.no_grad():
        for n in lengths:
            u_pol = torch.rand((n, *pop), dtype=theta.dtype, generator=gen)
            u_env = env.step_uniforms(n)
            for k in range(n):
                a, psi = policy.sample_with_score(obs, uniform=u_pol[k])
                nobs, r, done, term = env.step_tensors(a, uniform=u_env[k])
                loss.step(Transition(obs, a, r, nobs, psi, done, term))
                loss.end_slice()
                w = loss.direction()
                ok = torch.isfinite(w).all(-1, keepdim=True)
                theta.addcmul_(alpha, torch.where(ok, w, 0.0))
                obs = nobs


def _assert_same(env, policy, loss, env2, policy2, loss2, atol: float) -> None:
    torch.testing.assert_close(policy.theta, policy2.theta, rtol=0, atol=atol)
    for key, ref in loss2.state_dict().items():
        torch.testing.assert_close(loss.state_dict()[key], ref, rtol=0, atol=atol, msg=key)
    assert torch.equal(env.state, env2.state)
    assert torch.equal(env.get_run_state()["rng"], env2.get_run_state()["rng"])


# ----- the uniform-fed draws (bit for bit) ----------------------------------------------------
@pytest.mark.parametrize("batch", [(N,), (2, 3)])
def test_env_uniform_equals_generator_draw(batch: tuple[int, ...]) -> None:
    mdp = random_mdp(S, generator=torch.Generator().manual_seed(0))
    env, env2 = (FiniteMDPEnv.from_mdp(mdp, batch_size=batch, seed=3) for _ in range(2))
    env.reset_tensors()
    env2.reset_tensors()
    rng_after_reset = env2.get_run_state()["rng"]
    actions = torch.Generator().manual_seed(4)
    for _ in range(50):
        a = torch.randint(0, 2, batch, generator=actions)
        # the uniforms the generator path is about to draw: [n, 1] from a copy of its generator
        g = torch.Generator()
        g.set_state(env.get_run_state()["rng"])
        u = torch.rand((env2.state.numel(), 1), generator=g, dtype=torch.float64)
        out = env.step_tensors(a)
        out2 = env2.step_tensors(a, uniform=u.reshape(batch))
        for x, y in zip(out[:2], out2[:2], strict=True):
            assert torch.equal(x, y)
        assert torch.equal(env.state, env2.state)
    # the uniform path leaves the env's generator alone
    assert torch.equal(env2.get_run_state()["rng"], rng_after_reset)
    assert not torch.equal(env.get_run_state()["rng"], rng_after_reset)
    assert env2.step_uniforms(7).shape == (7, *batch)


def _policies():
    mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(1))
    sig = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
    obs_sig = mdp.features[:, :1].expand(N, 4, S)  # [pop, rest, n]
    soft = SoftmaxPolicy(3, S, population_shape=(N,), theta0=torch.randn(N, S).double())
    obs_soft = torch.randn(N, 4, 3, S, dtype=torch.float64)
    return {
        "sigmoid_fast": (sig.sample_with_score, obs_sig),
        "sigmoid_generic": (lambda *a, **k: FinitePolicy.sample_with_score(sig, *a, **k), obs_sig),
        "softmax": (soft.sample_with_score, obs_soft),
    }


@pytest.mark.parametrize("name", ["sigmoid_fast", "sigmoid_generic", "softmax"])
def test_policy_uniform_equals_generator_draw(name: str) -> None:
    sample, obs = _policies()[name]
    batch = (N, 4)
    for seed in range(20):
        a, psi = sample(obs, torch.Generator().manual_seed(seed))
        u = torch.rand(batch, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
        a2, psi2 = sample(obs, uniform=u)
        assert torch.equal(a, a2) and torch.equal(psi, psi2)
    assert 0 < a.float().mean() < 2  # both kinds of actions drawn


# ----- the chunk driver, with torch.compile replaced by the identity ----------------------------
@pytest.fixture
def eager_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(compiled.torch, "compile", lambda fn, **kwargs: fn)
    monkeypatch.setattr(compiled, "_CACHE", {})
    monkeypatch.setattr(compiled, "_COMPILE_SECONDS", {})


@pytest.mark.usefixtures("eager_chunks")
def test_chunks_draw_per_stretch_and_end_at_records() -> None:
    """K = 4, records every 10 steps: stretches 4, 4, 2 (the last two single steps of one draw);
    the same ops as the reference, so bit for bit."""
    env, policy, loss = _setup()
    out = run_online(
        env,
        loss,
        steps=40,
        lr=LR,
        generator=torch.Generator().manual_seed(7),
        record={"theta": lambda: policy.theta},
        record_every=10,
        compile=True,
        chunk=4,
    )
    env2, policy2, loss2 = _setup()
    _reference(env2, policy2, loss2, 40, [4, 4, 2] * 4, torch.Generator().manual_seed(7))
    assert out["step"].tolist() == [0, 10, 20, 30, 40]
    assert (policy.theta - _setup()[1].theta).abs().max() > 1e-3  # θ moved
    _assert_same(env, policy, loss, env2, policy2, loss2, atol=0)
    torch.testing.assert_close(out["theta"][-1], policy2.theta, rtol=0, atol=0)


@pytest.mark.usefixtures("eager_chunks")
def test_chunks_run_through_steps_that_only_note_themselves() -> None:
    """No record fns and no θ bound: record_every=1 only notes the steps, so the chunks run
    K = 8 long (stretches 8, 8, 8, 8, 5) and ``step`` lists every step as the eager run's does."""
    env, policy, loss = _setup()
    out = run_online(env, loss, steps=37, lr=LR, generator=torch.Generator().manual_seed(3),
                     compile=True, chunk=8)  # fmt: skip
    env2, policy2, loss2 = _setup()
    _reference(env2, policy2, loss2, 37, [8, 8, 8, 8, 5], torch.Generator().manual_seed(3))
    _assert_same(env, policy, loss, env2, policy2, loss2, atol=0)
    env3, _, loss3 = _setup()
    eager = run_online(env3, loss3, steps=37, lr=LR)
    assert out["step"].tolist() == eager["step"].tolist() == list(range(38))


@pytest.mark.usefixtures("eager_chunks")
def test_chunks_checkpoint_resume_equals_uninterrupted(tmp_path) -> None:
    """Killed after 24 steps (checkpoint every 12) and resumed == the uninterrupted run, bit for
    bit: chunks end at checkpoint steps and the generators are saved between chunks."""
    kw = dict(steps=60, lr=LR, record_every=30, checkpoint_every=12, compile=True, chunk=5)
    env, policy, loss = _setup()
    run_online(env, loss, generator=torch.Generator().manual_seed(2), **kw)

    path = tmp_path / "run.pt"
    env2, _, loss2 = _setup()
    run_online(env2, loss2, generator=torch.Generator().manual_seed(2), **{**kw, "steps": 24},
               checkpoint_path=path, config={"a": 1})  # fmt: skip
    env3, policy3, loss3 = _setup(seed=0)
    env3.reset_tensors()  # a different env state: the checkpoint must restore it
    gen = torch.Generator().manual_seed(99)
    run_online(env3, loss3, generator=gen, checkpoint_path=path, config={"a": 1}, **kw)
    _assert_same(env, policy, loss, env3, policy3, loss3, atol=0)


@pytest.mark.usefixtures("eager_chunks")
def test_chunks_start_with_the_reset_due_after_a_resume(tmp_path) -> None:
    """A compiled run of one 30-step pendulum episode, checkpointed at its end, then resumed for
    60 steps: the resumed run first resets the chains whose episode ended at step 30 (the reset
    due after the last step of a call, as in the eager loop), so its second episode runs its
    30 steps and ends at the run's last step."""
    from torchrl_nsg.envs import PendulumSwingUpEnv
    from torchrl_nsg.modules import GaussianMLPPolicy, NormalizedRBF, TDLambdaValueCritic

    def setup():
        env = PendulumSwingUpEnv(batch_size=[2], seed=1, episode_seconds=0.6)  # 30 steps
        policy = GaussianMLPPolicy(3, 4, population_shape=(2,),
                                   generator=torch.Generator().manual_seed(0))  # fmt: skip
        rbf = NormalizedRBF((5, 4))
        critic = TDLambdaValueCritic(
            rbf.n_features, alpha_v=0.1, gamma=0.95, population_shape=(2,),
            feature_map=rbf.from_observation,
        )  # fmt: skip
        return env, policy, NTDLoss(policy, critic, gamma=0.95, alpha_w=0.01)

    path, gen = tmp_path / "p.pt", torch.Generator().manual_seed(3)
    env, policy, loss = setup()
    run_online(env, loss, steps=30, lr=LR, generator=gen, compile=True, chunk=8,
               checkpoint_path=path)  # fmt: skip
    theta30 = policy.theta.detach().clone()
    env2, policy2, loss2 = setup()
    out = run_online(env2, loss2, steps=60, lr=LR, generator=gen, compile=True, chunk=8,
                     checkpoint_path=path)  # fmt: skip
    assert out["steps_run"] == 60 and not out["diverged"].any()
    assert (policy2.theta - theta30).abs().max() > 1e-6  # the second episode learned
    # the chains were reset at step 30 and counted 30 steps again (not 60 past an ended episode)
    assert env2.get_run_state()["_steps"].flatten().tolist() == [30, 30]


def test_chunk_and_env_are_checked() -> None:
    env, _, loss = _setup()
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match=r"^chunk:"):
            run_online(env, loss, steps=4, lr=LR, compile=True, chunk=bad)

    class NoUniforms:
        def reset_tensors(self, mask=None):
            raise AssertionError("reset before the check")

        step_tensors = reset_tensors

    with pytest.raises(ValueError, match=r"^env:"):
        run_online(NoUniforms(), loss, steps=4, lr=LR, compile=True)
    with pytest.raises(ValueError, match=r"^step_hook:"):
        run_online(env, loss, steps=4, lr=LR, step_hook=3)
    with pytest.raises(ValueError, match=r"^on_step: .*step_hook"):
        run_online(env, loss, steps=4, lr=LR, compile=True, on_step=lambda t, tr: None)


def test_step_hook_runs_in_chunks_and_may_stop_learners(eager_chunks) -> None:
    """A step hook is called once per step inside the chunks (as in the eager loop) and the
    learners it flags take no further step: learner 0, stopped by the hook of the first step
    (which runs after that step's update), keeps the θ of that moment."""
    env, policy, loss = _setup()
    theta0 = policy.theta.detach().clone()
    seen = []

    def hook(tr):
        seen.append(policy.theta.detach().clone())
        return torch.tensor([True] + [False] * (N - 1))

    run_online(env, loss, steps=10, lr=LR, compile=True, chunk=4, step_hook=hook)
    assert len(seen) == 10
    assert not torch.equal(seen[0][0], theta0[0])  # the first update happened
    assert all(torch.equal(th[0], seen[0][0]) for th in seen)
    assert torch.equal(policy.theta[0], seen[0][0])
    assert (policy.theta[1:] - seen[0][1:]).abs().max() > 1e-4


def test_zero_dim_float64_buffers_enter_chunks_as_1d_views(eager_chunks, monkeypatch) -> None:
    """A loss holding 0-d float64 buffers (one learner, no population dim: NTD's step size and
    running ‖ψ‖ mean, normalize_step on) runs its chunks with each such buffer replaced by the
    0-d view of a 1-d view of its storage, and put back after each call (torchrl_nsg._compiled,
    *0-d float64 state*): the buffer objects are the same tensors, updated in place, and the
    run is the reference's bit for bit."""
    monkeypatch.setattr(compiled, "_LOSS_COMPILED", {})

    def setup():
        mdp = random_mdp(S, generator=torch.Generator().manual_seed(0))
        policy = SigmoidPolicy(S, theta0=mdp.theta0)
        loss = NTDLoss(policy, gamma=0.9, alpha_w=0.05, normalize_step=True, norm_forgetting=0.9)
        return FiniteMDPEnv.from_mdp(mdp, seed=1), policy, loss

    env, policy, loss = setup()
    flat = compiled._zero_dim_float64(env, loss)
    names = ["psi_norm_sum", "psi_norm_count", "step_size"]
    assert [(m, k, p) for m, k, p in flat] == [(loss, k, False) for k in names]
    before = {k: loss._buffers[k] for k in names}
    seen = []

    def hook(tr):  # inside the chunk: the buffer is a 0-d view of another tensor
        x = loss._buffers["psi_norm_count"]
        seen.append((x.shape, x._base is not None, x is before["psi_norm_count"]))

    gen = torch.Generator().manual_seed(7)
    run_online(env, loss, steps=10, lr=LR, generator=gen, compile=True, chunk=4, step_hook=hook)
    assert compiled.compiled_losses() == {"NTDLoss": True}
    assert seen == [(torch.Size([]), True, False)] * 10
    assert all(loss._buffers[k] is before[k] for k in names)
    # the reference: the eager loop fed the chunk path's draws (one learner: [n] policy draws)
    env2, policy2, loss2 = setup()
    _reference(env2, policy2, loss2, 10, [4, 4, 1, 1], torch.Generator().manual_seed(7))
    assert float(loss2.psi_norm_count) > 0 and float(loss2.step_size) != 0.05
    _assert_same(env, policy, loss, env2, policy2, loss2, atol=0)


def test_zero_dim_float64_parameter_runs_eagerly(eager_chunks, monkeypatch) -> None:
    """A 0-d float64 *parameter* is not swapped: the loss's chunks run eagerly, with a warning
    naming it, and the run is the chunk path's bit for bit."""
    monkeypatch.setattr(compiled, "_LOSS_COMPILED", {})
    env, policy, loss = _setup()
    loss.register_parameter("scale", torch.nn.Parameter(torch.ones((), dtype=torch.float64)))
    with pytest.warns(RuntimeWarning, match=r"^loss: NTDLoss holds 0-d float64 parameters \(NTD"):
        run_online(env, loss, steps=10, lr=LR, generator=torch.Generator().manual_seed(7),
                   compile=True, chunk=4)  # fmt: skip
    assert compiled.compiled_losses() == {"NTDLoss": False}
    env2, policy2, loss2 = _setup()
    _reference(env2, policy2, loss2, 10, [4, 4, 1, 1], torch.Generator().manual_seed(7))
    _assert_same(env, policy, loss, env2, policy2, loss2, atol=0)


# ----- compiled (opt-in: TORCHRL_NSG_TEST_COMPILE=1) ---------------------------------------------
@pytest.mark.skipif(
    os.environ.get("TORCHRL_NSG_TEST_COMPILE") != "1",
    reason="compiles (seconds); set TORCHRL_NSG_TEST_COMPILE=1",
)
def test_torch_drops_in_place_writes_to_0d_float64_inputs() -> None:
    """Why 0-d float64 buffers enter the chunks as 1-d views: torch 2.13's compiled graphs drop
    an in-place update of a 0-d float64 input (the add is lost, the graph reads the old value),
    while a 0-d int64 or a 1-d float64 input is updated, and so is a 0-d view of a 1-d input
    taken inside the graph. If the first case starts failing, torch has fixed it and the swap
    in torchrl_nsg._compiled can go."""

    def f(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        x.add_(y.sum())
        return x * 2

    y = torch.ones(3, dtype=torch.float64)
    for shape, dtype, lost in [((), torch.float64, True), ((), torch.long, False),
                               ((1,), torch.float64, False)]:  # fmt: skip
        torch._dynamo.reset()
        x = torch.full(shape, 5, dtype=dtype)
        out = torch.compile(f, backend="aot_eager", fullgraph=True)(x, y.to(dtype))
        assert out.sum().item() == (10 if lost else 16), (shape, dtype)
        assert x.sum().item() == (5 if lost else 8), (shape, dtype)

    def g(x1: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return f(x1.view(()), y)

    torch._dynamo.reset()
    x = torch.full((), 5, dtype=torch.float64)
    out = torch.compile(g, backend="aot_eager", fullgraph=True)(x.view(1), y)
    assert out.item() == 16 and x.item() == 8
    torch._dynamo.reset()


@pytest.mark.skipif(
    os.environ.get("TORCHRL_NSG_TEST_COMPILE") != "1",
    reason="compiles with inductor (tens of seconds); set TORCHRL_NSG_TEST_COMPILE=1",
)
# importing inductor triggers torch.jit's own deprecation warning
@pytest.mark.filterwarnings("ignore::DeprecationWarning:torch.*")
def test_compiled_ntd_equals_eager_fed_same_uniforms() -> None:
    """NTD on random_mdp(5), N = 3, K = 4, 40 steps, records every 10 (so both graphs, the
    4-step one and the 1-step one, run): equal to the eager loop fed the same uniforms. 1e-10:
    the graph may round products and sums differently from eager (≈1e-16 per operation, over 40
    steps of O(1) quantities); an action flip would show as O(α) = 1e-2."""
    env, policy, loss = _setup()
    with torch.no_grad():
        out = run_online(
            env,
            loss,
            steps=40,
            lr=LR,
            generator=torch.Generator().manual_seed(7),
            record={"w": loss.direction},
            record_every=10,
            compile=True,
            chunk=4,
        )
    assert compiled.compiled_losses().get("NTDLoss") is True
    env2, policy2, loss2 = _setup()
    _reference(env2, policy2, loss2, 40, [4, 4, 2] * 4, torch.Generator().manual_seed(7))
    assert out["step"].tolist() == [0, 10, 20, 30, 40]
    assert (policy.theta - _setup()[1].theta).abs().max() > 1e-3  # θ moved
    _assert_same(env, policy, loss, env2, policy2, loss2, atol=1e-10)
    torch.testing.assert_close(out["w"][-1], loss2.w, rtol=0, atol=1e-10)


_REAL_COMPILE = torch.compile


def _patch_compile(monkeypatch, identity: bool) -> None:
    """Fresh graph caches, and ``torch.compile`` as the identity (the eager chunk path) or as
    ``aot_eager`` with one full graph (the traced path)."""
    monkeypatch.setattr(compiled, "_CACHE", {})
    monkeypatch.setattr(compiled, "_LOSS_COMPILED", {})
    if identity:
        monkeypatch.setattr(compiled.torch, "compile", lambda fn, **kwargs: fn)
    else:
        monkeypatch.setattr(
            compiled.torch, "compile",
            lambda fn, **kwargs: _REAL_COMPILE(
                fn, backend="aot_eager", fullgraph=True, dynamic=False
            ),
        )  # fmt: skip


@pytest.mark.skipif(
    os.environ.get("TORCHRL_NSG_TEST_COMPILE") != "1",
    reason="traces with dynamo (seconds each); set TORCHRL_NSG_TEST_COMPILE=1",
)
@pytest.mark.parametrize(
    ("name", "pop"),
    [("ntd", ()), ("gpomdp", ()), ("kimura", ()), ("konda", ()), ("gpomdp", (N,)),
     ("konda", (N,))],
)  # fmt: skip
def test_traced_losses_equal_their_chunk_path(name: str, pop: tuple[int, ...], monkeypatch) -> None:
    """One learner without a population dim (0-d float64 state, fed as 1-d views) and GPOMDP's
    and Konda's populations (a 0-d forgetting weight n; Konda's ĝ without a host read) trace
    into one graph, which, run by AOT autograd with eager kernels (backend ``aot_eager``: the
    traced, functionalized step without inductor's codegen), equals the chunk path with
    ``torch.compile`` replaced by the identity bit for bit. Inductor's graphs round differently
    (bench/bench_step.py --compile checks them against eager)."""
    from torchrl_nsg.objectives import GPOMDPLoss, KimuraACLoss, KondaActorCriticLoss

    def setup():
        mdp = random_mdp(S, batch_shape=pop, generator=torch.Generator().manual_seed(0))
        policy = SigmoidPolicy(S, population_shape=pop, theta0=mdp.theta0)
        loss = {
            "ntd": lambda: NTDLoss(policy, gamma=0.9, lam_w=0.5, beta=0.99, alpha_w=0.05),
            "gpomdp": lambda: GPOMDPLoss(policy, gamma=0.9, mean_forgetting=0.99),
            "kimura": lambda: KimuraACLoss(policy, gamma=0.9, lam=0.5, alpha_v=0.05),
            "konda": lambda: KondaActorCriticLoss(policy, gamma=0.9, beta=0.99),
        }[name]()
        return FiniteMDPEnv.from_mdp(mdp, seed=1), policy, loss

    runs = []
    for identity in (True, False):
        _patch_compile(monkeypatch, identity)
        env, policy, loss = setup()
        with torch.no_grad():  # 9 chunks of 4 steps, then 2 single steps: both graphs
            run_online(env, loss, steps=38, lr=LR, generator=torch.Generator().manual_seed(7),
                       compile=True, chunk=4)  # fmt: skip
        runs.append((env, policy, loss))
    assert compiled.compiled_losses() == {type(runs[1][2]).__name__: True}
    assert (runs[0][1].theta - setup()[1].theta).abs().max() > 1e-3  # θ moved
    _assert_same(*runs[1], *runs[0], atol=0)
    torch._dynamo.reset()


def _rel_diff(a: torch.Tensor, ref: torch.Tensor) -> float:
    """Largest |a − ref| relative to ref's scale max(1, max|ref|); NaN where ref is NaN is equal;
    inf for a NaN pattern or a non-float tensor that differs."""
    if not ref.is_floating_point():
        return 0.0 if torch.equal(a, ref) else math.inf
    if not torch.equal(a.isnan(), ref.isnan()):
        return math.inf
    if not ref.numel():
        return 0.0
    d = (a - ref).nan_to_num(0.0).abs().max().item()
    return d / max(1.0, ref.nan_to_num(0.0).abs().max().item())


def _lsd_setup(name: str, pop: tuple[int, ...], seed: int = 0):
    """LSLSD-PG (``lslsd_<baseline>``) or NSG (``nsg``: least squares, ``nsg_gradient``) with
    forgetting on random_mdp(5) (e = d = 5), population ``pop``."""
    from torchrl_nsg.objectives import LSLSDPGLoss, NSGLoss

    mdp = random_mdp(S, batch_shape=pop, generator=torch.Generator().manual_seed(seed))
    policy = SigmoidPolicy(S, population_shape=pop, theta0=mdp.theta0)
    if name.startswith("lslsd_"):
        loss = LSLSDPGLoss(policy, baseline=name[len("lslsd_") :], beta=0.99)
    else:
        est = "gradient" if name == "nsg_gradient" else "least_squares"
        loss = NSGLoss(policy, estimator=est, iota=1.0, beta=0.99)
    return FiniteMDPEnv.from_mdp(mdp, seed=seed + 1), policy, loss


@pytest.mark.skipif(
    os.environ.get("TORCHRL_NSG_TEST_COMPILE") != "1",
    reason="traces with dynamo (tens of seconds each); set TORCHRL_NSG_TEST_COMPILE=1",
)
@pytest.mark.parametrize(
    ("name", "pop"),
    [(name, pop) for name in ("lslsd_none", "lslsd_b", "lslsd_b_star", "nsg")
     for pop in ((), (1,), (10,))] + [("nsg_gradient", (N,))],
)  # fmt: skip
def test_traced_lsd_losses_equal_their_chunk_path(name: str, pop: tuple[int, ...], monkeypatch):
    """LSLSD-PG and NSG trace into one graph (no fall-back to eager chunks) whose run, by AOT
    autograd with eager kernels (``aot_eager``), equals the chunk path with ``torch.compile``
    replaced by the identity: every learner in the same phase (the critic's int and bool
    buffers equal: the same switch steps, checks and fall-backs) and the float state to 1e-10
    relative. The traced critic runs the masked form of its phases (lsd_critic.py, *Compiled
    chunks*: every learner's rank-two step, check and solve, each learner keeping its own),
    the eager one the gathered or host-side forms: the same operations per learner, which round
    alike but for a few (measured ≤ 5e-15 in the critic's state over these 38 steps), where a
    phase decided differently would differ by O(1). Two solves amplify such a difference:
    LSLSD-PG's baseline weight υ = (X + ϱI)⁻¹y, X singular, by up to 1/ϱ in X's null space
    (which no observed pair sees): 1e-10/ϱ (measured 1e-7 at N = 10); NSG's early ŵ = Ā⁺b̄ on
    rank-deficient statistics, whose kept eigenvalues reach rcond = 1e-12 of the largest, by up
    to 1/rcond, and θ with it, and every statistic of the steps after (built from ψ(θ)):
    1e-16/rcond for NSG's whole state (measured 2e-6 at N = 10). After the chunks, 12 eager
    steps equal too: the host-side summaries that the eager step reads were re-read from the
    buffers after each graph (``_after_graph``)."""
    runs = []
    for identity in (True, False):
        _patch_compile(monkeypatch, identity)
        env, policy, loss = _lsd_setup(name, pop)
        gen = torch.Generator().manual_seed(7)
        with torch.no_grad():  # 9 chunks of 4 steps, then 2 single steps: both graphs
            run_online(env, loss, steps=38, lr=LR, generator=gen, compile=True, chunk=4)
            mid = (policy.theta.clone(), {k: v.clone() for k, v in loss.state_dict().items()})
            run_online(env, loss, steps=12, lr=LR, generator=gen)  # eager, after the chunks
        runs.append((mid, (policy.theta.clone(), loss.state_dict())))
    assert compiled.compiled_losses() == {type(loss).__name__: True}
    start = _lsd_setup(name, pop)[1].theta
    assert (runs[0][0][0] - start).abs().max() > 1e-3  # θ moved
    crit = runs[0][0][1]
    assert crit["lsd_critic.steps"].min() == 38
    amplified = 1e-16 / loss.rcond if name == "nsg" else 1e-10 / getattr(loss, "ridge", 1.0)
    for k in range(2):  # after the compiled chunks, then after the eager steps
        (th, sd), (th_ref, sd_ref) = runs[1][k], runs[0][k]
        diffs = {key: _rel_diff(sd[key], ref) for key, ref in sd_ref.items()}
        diffs["theta"] = _rel_diff(th, th_ref)
        tol = dict.fromkeys(diffs, 1e-10)
        if name.startswith("lslsd"):
            tol["upsilon"] = amplified
        elif name == "nsg":
            tol = dict.fromkeys(diffs, amplified)
        bad = {key: d for key, d in diffs.items() if not d <= tol[key]}
        assert not bad, (k, bad)
    torch._dynamo.reset()


@pytest.mark.skipif(
    os.environ.get("TORCHRL_NSG_TEST_COMPILE") != "1",
    reason="compiles with inductor (minutes); set TORCHRL_NSG_TEST_COMPILE=1",
)
@pytest.mark.filterwarnings("ignore::DeprecationWarning:torch.*")
# inductor's lowering of torch.diagonal calls a deprecated check of torch's own
@pytest.mark.filterwarnings("ignore::FutureWarning:torch.*")
@pytest.mark.parametrize("name", ["lslsd_b_star", "nsg"])
def test_compiled_lsd_losses_equal_eager_fed_same_uniforms(name: str) -> None:
    """LSLSD-PG:b* and NSG (least squares) on random_mdp(5), N = 3, K = 4, 38 steps (both
    graphs run), compiled by inductor: equal to the eager loop fed the same uniforms, every
    learner in the same phase, θ and the float state to 1e-8 relative. Inductor rounds products
    and sums differently from eager (≈1e-16 per operation); the critic's solves amplify it by
    their condition (switch_rcond = 1e-8 bounds the rank-two phase's, pinv's cutoff 1e-10 the
    accumulate phase's): measured ≤ 4e-11 here (LSLSD-PG:b*'s Ω). LSLSD-PG's baseline weight υ
    = (X + ϱI)⁻¹y, X singular (lslsd_pg.py), amplifies X's rounding by up to 1/ϱ in X's null
    space (which no observed pair sees: ρ and ∇̂R are not affected): 1e-10/ϱ = 1e-2 (measured
    1e-6), as bench/bench_step.py's Konda AC. An action flip or another phase would be
    O(α) = 5e-2 in θ or O(1)."""
    env, policy, loss = _lsd_setup(name, (N,))
    with torch.no_grad():
        run_online(env, loss, steps=38, lr=LR, generator=torch.Generator().manual_seed(7),
                   compile=True, chunk=4)  # fmt: skip
    assert compiled.compiled_losses().get(type(loss).__name__) is True
    env2, policy2, loss2 = _lsd_setup(name, (N,))
    _reference(env2, policy2, loss2, 38, [4] * 9 + [2], torch.Generator().manual_seed(7))
    assert (policy.theta - _lsd_setup(name, (N,))[1].theta).abs().max() > 1e-3  # θ moved
    assert torch.equal(env.state, env2.state)
    ref = {"theta": policy2.theta, **loss2.state_dict()}
    got = {"theta": policy.theta, **loss.state_dict()}
    diffs = {key: _rel_diff(got[key], r) for key, r in ref.items()}
    ups = diffs.pop("upsilon", 0.0)
    worst = max(diffs, key=diffs.get)
    assert diffs[worst] <= 1e-8, (worst, diffs[worst])
    assert ups <= 1e-10 / loss.ridge, ups
