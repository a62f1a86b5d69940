"""Bad inputs are refused by name, before any work: one table across the layers.

Every row of :data:`BAD_INPUTS` is ``(id, call, field)``: ``call()`` must raise a ValueError whose
message starts with ``field``. To cover a new entry point, append rows (build what they need
lazily inside the callable, so that a broken fixture fails one row, not the module).

Also here: the checks run once per public call (not again in nested calls, not at all with
``validate=False`` and in the chapter-5 learners), inputs that are fine are accepted, the exact
solves are bitwise reproducible, and ``_validation`` (the base every layer imports) imports
nothing above it.
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import torchrl_nsg._validation as validation
from torchrl_nsg import exact
from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.envs.generators import random_mdp, three_state
from torchrl_nsg.envs.gym import FiniteMDPGymEnv
from torchrl_nsg.envs.pendulum import PendulumSwingUpEnv, PendulumSwingUpGymEnv
from torchrl_nsg.exact import analysis
from torchrl_nsg.modules import SigmoidPolicy, SoftmaxPolicy
from torchrl_nsg.objectives import ExactMetricLoss

DTYPE = torch.float64
NAN, INF = float("nan"), float("inf")
S, A = 4, 2
N_FEAT = S  # random_mdp's features are S x S


def _mdp():
    """A batch of 2 random 4-state MDPs with a sigmoid policy at θ0: ``(P, R, pi, score)``."""
    m = random_mdp(S, batch_shape=(2,), generator=torch.Generator().manual_seed(0))
    pol = SigmoidPolicy(N_FEAT, population_shape=(2,), theta0=m.theta0)
    with torch.no_grad():
        pi, score = pol.table(m.features)
    return m.P.clone(), m.R.clone(), pi.clone(), score.clone()


def _set(t: torch.Tensor, value: float, index=(0, 1, 0, 2)) -> torch.Tensor:
    t = t.clone()
    t[index[: t.ndim]] = value
    return t


def _shift(t: torch.Tensor) -> torch.Tensor:
    """The first row set to -0.25 in its first entry, the mass moved to the second: the row
    still sums to 1 but has a negative entry."""
    t = t.clone()
    row = (0,) * (t.ndim - 1)
    t[(*row, 1)] += t[(*row, 0)] + 0.25
    t[(*row, 0)] = -0.25
    return t


def _analyze(**change):
    def call():
        P, R, pi, score = _mdp()
        args = {"P": P, "R": R, "pi": pi, "score": score}
        kw = {k: v for k, v in change.items() if k not in args}
        for k, f in change.items():
            if k in args:
                args[k] = f(args[k])
        return exact.analyze(args["P"], args["R"], args["pi"], args["score"], **kw)

    return call


def _with_mdp(fn: Callable) -> Callable[[], object]:
    def call():
        return fn(*_mdp())

    return call


def _chain() -> torch.Tensor:
    P, _, pi, _ = _mdp()
    return exact.policy_chain(P, pi)


def _finite_env_step(action) -> Callable[[], object]:
    def call():
        m = three_state()
        env = FiniteMDPEnv(m.P, m.R, m.features, batch_size=(4,), seed=0)
        env.reset()
        return env._step(TensorDict({"action": action}, batch_size=()))

    return call


def _gym_step(action) -> Callable[[], object]:
    def call():
        env = FiniteMDPGymEnv(task="three_state")
        env.reset(seed=0)
        return env.step(action)

    return call


def _pendulum_step(torque: float) -> Callable[[], object]:
    def call():
        env = PendulumSwingUpEnv(batch_size=(3,), seed=0)
        env.reset()
        u = torch.tensor([[0.0], [torque], [1.0]], dtype=DTYPE)
        return env.step(TensorDict({"action": u}, batch_size=(3,)))

    return call


def _pendulum_gym_step(action) -> Callable[[], object]:
    def call():
        env = PendulumSwingUpGymEnv()
        env.reset(seed=0)
        return env.step(action)

    return call


def _policy_call(method: str, action, features_shape=(2, 5, N_FEAT), policy=None):
    def call():
        pol = policy() if policy is not None else SigmoidPolicy(N_FEAT, population_shape=(2,))
        feats = torch.randn(*features_shape, dtype=DTYPE)
        return getattr(pol, method)(feats, action)

    return call


def _softmax():
    return SoftmaxPolicy(3, 2, population_shape=(2,))


def _hessian_policy(out_shape):
    def policy(theta):
        return torch.full(out_shape, 1.0 / out_shape[-1], dtype=DTYPE) + 0 * theta.sum()

    return policy


#: (id, call, field): ``call()`` raises ValueError("<field>: ...").
BAD_INPUTS: list[tuple[str, Callable[[], object], str]] = [
    # ----- exact.analyze -------------------------------------------------------------------------
    ("analyze P nan", _analyze(P=lambda P: _set(P, NAN)), "P"),
    ("analyze P +inf", _analyze(P=lambda P: _set(P, INF)), "P"),
    ("analyze P negative entry", _analyze(P=_shift), "P"),
    ("analyze P rows sum 1.1", _analyze(P=lambda P: P * 1.1), "P"),
    ("analyze P 2-d", _analyze(P=lambda P: P[0, :, :, 0]), "P"),
    ("analyze P [S, A, S'] with S' != S", _analyze(P=lambda P: P[..., :3]), "P"),
    ("analyze P integer dtype", _analyze(P=lambda P: P.round().long()), "P"),
    ("analyze R nan", _analyze(R=lambda R: _set(R, NAN)), "R"),
    ("analyze R -inf", _analyze(R=lambda R: _set(R, -INF)), "R"),
    ("analyze R wrong shape", _analyze(R=lambda R: R[..., :3]), "R"),
    ("analyze pi rows sum 0.9", _analyze(pi=lambda pi: pi * 0.9), "pi"),
    ("analyze pi negative entry", _analyze(pi=lambda pi: _set(pi, -0.1, (0, 0, 0))), "pi"),
    ("analyze pi nan", _analyze(pi=lambda pi: _set(pi, NAN, (0, 0, 0))), "pi"),
    ("analyze pi 3 actions", _analyze(pi=lambda pi: torch.full((2, S, 3), 1 / 3)), "pi"),
    ("analyze pi batch 3 vs 2", _analyze(pi=lambda pi: pi[:1].expand(3, S, A)), "pi"),
    ("analyze score nan", _analyze(score=lambda s: _set(s, NAN)), "score"),
    ("analyze score wrong S", _analyze(score=lambda s: s[:, :3]), "score"),
    ("analyze score batch 3 vs 2", _analyze(score=lambda s: s[:1].expand(3, S, A, -1)), "score"),
    ("analyze rcond 0", _analyze(rcond=0.0), "rcond"),
    ("analyze stationary off simplex", _analyze(stationary=torch.full((S,), 0.3)), "stationary"),
    # ----- other exact.analysis entry points -----------------------------------------------------
    (
        "discounted P rows sum 2",
        _with_mdp(lambda P, R, pi, s: exact.discounted(2 * P, R, pi, s, 0.9)),
        "P",
    ),
    (
        "discounted pi off simplex",
        _with_mdp(lambda P, R, pi, s: exact.discounted(P, R, pi + 0.1, s, 0.9)),
        "pi",
    ),
    (
        "discounted gamma 1",
        _with_mdp(lambda P, R, pi, s: exact.discounted(P, R, pi, s, 1.0)),
        "gamma",
    ),
    (
        "average_reward pi negative",
        _with_mdp(lambda P, R, pi, s: exact.average_reward(P, R, _set(pi, -1.0, (0, 0, 0)))),
        "pi",
    ),
    (
        "average_reward R nan",
        _with_mdp(lambda P, R, pi, s: exact.average_reward(P, _set(R, NAN), pi)),
        "R",
    ),
    ("policy_chain P 2-d", _with_mdp(lambda P, R, pi, s: exact.policy_chain(P[0, 0], pi)), "P"),
    (
        "expected_reward R wrong shape",
        _with_mdp(lambda P, R, pi, s: exact.expected_reward(P, R[..., :2])),
        "R",
    ),
    (
        "log_stationary_derivative score nan",
        _with_mdp(lambda P, R, pi, s: exact.log_stationary_derivative(P, pi, _set(s, NAN))),
        "score",
    ),
    (
        "differential_action_values d off simplex",
        _with_mdp(lambda P, R, pi, s: exact.differential_action_values(P, R, pi, torch.ones(S))),
        "d",
    ),
    (
        "hessian P rows sum 2",
        _with_mdp(
            lambda P, R, pi, s: exact.hessian(
                2 * P, R, _hessian_policy((S, A)), torch.zeros(N_FEAT)
            )
        ),
        "P",
    ),
    (
        "hessian theta nan",
        _with_mdp(
            lambda P, R, pi, s: exact.hessian(
                P, R, _hessian_policy((S, A)), torch.full((N_FEAT,), NAN)
            )
        ),
        "theta",
    ),
    (
        "hessian policy output wrong shape",
        _with_mdp(
            lambda P, R, pi, s: exact.hessian(P, R, _hessian_policy((S, 3)), torch.zeros(N_FEAT))
        ),
        "policy",
    ),
    (
        "sigmoid_logit_hessian 3 actions",
        _with_mdp(
            lambda P, R, pi, s: exact.sigmoid_logit_hessian(P, R, torch.full((2, S, 3), 1 / 3))
        ),
        "pi",
    ),
    (
        "weighted_least_squares weights negative",
        lambda: exact.weighted_least_squares(-torch.ones(5), torch.ones(5, 2), torch.ones(5)),
        "weights",
    ),
    (
        "weighted_least_squares basis nan",
        lambda: exact.weighted_least_squares(torch.ones(5), torch.full((5, 2), NAN), torch.ones(5)),
        "basis",
    ),
    (
        "weighted_least_squares target wrong shape",
        lambda: exact.weighted_least_squares(torch.ones(5), torch.ones(5, 2), torch.ones(4)),
        "target",
    ),
    ("solve_metric G not square", lambda: exact.solve_metric(torch.ones(3, 2), torch.ones(2)), "G"),
    (
        "pseudo_newton_direction H nan",
        lambda: exact.pseudo_newton_direction(torch.full((2, 2), NAN), torch.ones(2)),
        "H",
    ),
    (
        "pseudo_newton_direction grad wrong shape",
        lambda: exact.pseudo_newton_direction(-torch.eye(2), torch.ones(3)),
        "grad",
    ),
    # ----- exact.markov --------------------------------------------------------------------------
    (
        "stationary_distribution rows sum 2",
        lambda: exact.stationary_distribution(2 * _chain()),
        "P_pi",
    ),
    (
        "stationary_distribution nan",
        lambda: exact.stationary_distribution(_set(_chain(), NAN, (0, 1, 1))),
        "P_pi",
    ),
    (
        "stationary_distribution negative",
        lambda: exact.stationary_distribution(_shift(_chain())),
        "P_pi",
    ),
    (
        "stationary_distribution not square",
        lambda: exact.stationary_distribution(_chain()[..., :3]),
        "P_pi",
    ),
    (
        "fundamental_solve rhs nan",
        lambda: exact.markov.fundamental_solve(
            _chain(), torch.full((S,), 1 / S), torch.full((S, 1), NAN)
        ),
        "rhs",
    ),
    (
        "fundamental_solve d wrong size",
        lambda: exact.markov.fundamental_solve(
            _chain(), torch.full((S + 1,), 1 / (S + 1)), torch.zeros(S, 1)
        ),
        "d",
    ),
    ("limiting_matrix rows sum 0.5", lambda: exact.limiting_matrix(0.5 * _chain()), "P"),
    ("is_ergodic negative", lambda: exact.is_ergodic(-_chain()), "P"),
    ("reachability nan", lambda: exact.reachability(_set(_chain(), NAN, (0, 1, 1))), "P"),
    (
        "has_unique_recurrent_class not square",
        lambda: exact.has_unique_recurrent_class(torch.ones(3, 2)),
        "P",
    ),
    # ----- exact.optimal -------------------------------------------------------------------------
    ("reward_range P nan", _with_mdp(lambda P, R, pi, s: exact.reward_range(_set(P, NAN), R)), "P"),
    (
        "reward_range P negative",
        _with_mdp(lambda P, R, pi, s: exact.reward_range(_shift(P[0]), R[0])),
        "P",
    ),
    ("reward_range R inf", _with_mdp(lambda P, R, pi, s: exact.reward_range(P, _set(R, INF))), "R"),
    (
        "reward_range method",
        _with_mdp(lambda P, R, pi, s: exact.reward_range(P, R, method="exact")),
        "method",
    ),
    (
        "optimal_gain P rows sum 1.5",
        _with_mdp(lambda P, R, pi, s: exact.optimal_gain(1.5 * P, R)),
        "P",
    ),
    (
        "optimal_gain max_iter 0",
        _with_mdp(lambda P, R, pi, s: exact.optimal_gain(P, R, max_iter=0)),
        "max_iter",
    ),
    (
        "deterministic_gains action 2 of 2",
        _with_mdp(lambda P, R, pi, s: exact.deterministic_gains(P, R, torch.full((S,), 2))),
        "actions",
    ),
    (
        "deterministic_gains float actions",
        _with_mdp(lambda P, R, pi, s: exact.deterministic_gains(P, R, torch.zeros(S))),
        "actions",
    ),
    # ----- envs ----------------------------------------------------------------------------------
    ("FiniteMDPEnv action 1.7", _finite_env_step(torch.tensor([0.0, 1.7, 1.0, 0.0])), "action"),
    ("FiniteMDPEnv action nan", _finite_env_step(torch.tensor([0.0, NAN, 1.0, 0.0])), "action"),
    ("FiniteMDPEnv action 2 of 2", _finite_env_step(torch.tensor([0, 2, 1, 0])), "action"),
    ("FiniteMDPEnv action -1", _finite_env_step(torch.tensor([0, -1, 1, 0])), "action"),
    (
        "FiniteMDPEnv action shape (3,)",
        _finite_env_step(torch.zeros(3, dtype=torch.long)),
        "action",
    ),
    (
        "FiniteMDPEnv action shape (2, 2)",
        _finite_env_step(torch.zeros(2, 2, dtype=torch.long)),
        "action",
    ),
    ("gym action 0.9", _gym_step(0.9), "action"),
    ("gym action np.float64 1.5", _gym_step(np.float64(1.5)), "action"),
    ("gym action nan", _gym_step(NAN), "action"),
    ("gym action array [0, 1]", _gym_step(np.array([0, 1])), "action"),
    ("gym action array [1]", _gym_step(np.array([1])), "action"),
    ("gym action tensor [1]", _gym_step(torch.tensor([1])), "action"),
    ("gym action string", _gym_step("1"), "action"),
    ("gym action bool", _gym_step(True), "action"),
    ("gym action 2 of 2", _gym_step(2), "action"),
    ("pendulum torque +inf", _pendulum_step(INF), "action"),
    ("pendulum torque -inf", _pendulum_step(-INF), "action"),
    ("pendulum torque nan", _pendulum_step(NAN), "action"),
    ("pendulum gym torque +inf", _pendulum_gym_step(np.array([INF])), "action"),
    ("pendulum gym torque -inf", _pendulum_gym_step(-INF), "action"),
    ("pendulum gym torque string", _pendulum_gym_step("abc"), "action"),
    ("pendulum gym two torques", _pendulum_gym_step(np.array([1.0, 2.0])), "action"),
    # ----- modules -------------------------------------------------------------------------------
    ("SigmoidPolicy.score action 2 of 2", _policy_call("score", torch.full((2, 5), 2)), "action"),
    ("SigmoidPolicy.score action -1", _policy_call("score", torch.full((2, 5), -1)), "action"),
    ("SigmoidPolicy.score action 1.7", _policy_call("score", torch.full((2, 5), 1.7)), "action"),
    (
        "SigmoidPolicy.score action shape",
        _policy_call("score", torch.zeros(2, 4, dtype=torch.long)),
        "action",
    ),
    ("SigmoidPolicy.log_prob action 5", _policy_call("log_prob", torch.full((2, 5), 5)), "action"),
    (
        "SigmoidPolicy.score feature shape",
        _policy_call("score", torch.zeros(2, 5, dtype=torch.long), (2, 5, N_FEAT + 1)),
        "observation",
    ),
    (
        "SoftmaxPolicy.score action 3 of 3",
        _policy_call("score", torch.full((2, 5), 3), (2, 5, 3, 2), _softmax),
        "action",
    ),
]


@pytest.mark.parametrize("call,field", [r[1:] for r in BAD_INPUTS], ids=[r[0] for r in BAD_INPUTS])
def test_bad_input_refused_by_name(call, field):
    with pytest.raises(ValueError, match=rf"^{field}: "):
        call()


def test_table_size_and_unique_ids():
    assert len(BAD_INPUTS) >= 40
    assert len({r[0] for r in BAD_INPUTS}) == len(BAD_INPUTS)


# ----- good inputs pass; checks run once per public call ------------------------------------------


def test_good_inputs_accepted():
    """Integral floats are actions; 0-dim arrays and numpy integers go to the gym env; a
    float32 table whose rows sum to 1 within 1e-6 (STOCHASTIC_ATOL) passes; finite torques
    beyond ±max_torque are clipped (here to the same state as max_torque itself)."""
    m = three_state()
    env = FiniteMDPEnv(m.P, m.R, m.features, batch_size=(4,), seed=0)
    env.reset()
    env._step(TensorDict({"action": torch.tensor([0.0, 1.0, 1.0, 0.0])}, batch_size=()))
    env._step(TensorDict({"action": torch.tensor([[0], [1], [1], [0]])}, batch_size=()))
    gym = FiniteMDPGymEnv(task="three_state")
    gym.reset(seed=0)
    for a in (1, np.int64(0), np.array(1), torch.tensor(0), 1.0):
        gym.step(a)
    P, R, pi, score = _mdp()
    P32 = P.float()
    assert (P32.double().sum(-1) - 1).abs().max() < validation.STOCHASTIC_ATOL
    exact.analyze(P32.double(), R, pi, score)
    p1, p2 = PendulumSwingUpGymEnv(), PendulumSwingUpGymEnv()
    p1.reset(seed=0)
    p2.reset(seed=0)
    assert np.array_equal(p1.step(1e300)[0], p2.step(5.0)[0])


def test_checks_run_once_per_public_call():
    """analyze checks P and pi (two probability checks); its nested stationary_distribution call
    (on P_pi) is not checked again; validate=False checks nothing."""
    P, R, pi, score = _mdp()
    with mock.patch.object(
        validation, "check_probabilities", wraps=validation.check_probabilities
    ) as spy:
        exact.analyze(P, R, pi, score)
        assert [c.args[0] for c in spy.call_args_list] == ["P", "pi"]
        spy.reset_mock()
        exact.stationary_distribution(exact.policy_chain(P, pi))
        assert [c.args[0] for c in spy.call_args_list] == ["P", "pi", "P_pi"]
        spy.reset_mock()
        exact.analyze(P, R, pi, score, validate=False)
        exact.stationary_distribution(exact.policy_chain(P, pi, validate=False), validate=False)
        assert spy.call_count == 0


@pytest.mark.parametrize("metric", ["identity", "kakade", "nsg", "newton"])
def test_exact_metric_learner_steps_skip_checks(metric):
    """The chapter-5 learners check P, R, features once at construction, not at every step."""
    m = random_mdp(5, batch_shape=(3,), generator=torch.Generator().manual_seed(1))
    pol = SigmoidPolicy(5, population_shape=(3,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric=metric)
    opt = torch.optim.SGD(pol.parameters(), lr=0.5)
    with mock.patch.object(validation, "check_probabilities", side_effect=AssertionError):
        for _ in range(2):
            opt.zero_grad()
            loss(None)["loss_actor"].backward()
            opt.step()
            loss.after_step()


# ----- deterministic exact solves -----------------------------------------------------------------


def _offset_copy(t: torch.Tensor, k: int) -> torch.Tensor:
    """A copy of ``t`` at another memory offset (MKL's gelsy gave other bits for other
    alignments, even single-threaded)."""
    buf = torch.empty(t.numel() + k, dtype=t.dtype)[k:]
    return buf.view(t.shape).copy_(t)


def test_least_squares_bitwise_reproducible_and_accurate():
    """Five identical solves at other memory offsets give the same bits; the QR solution agrees
    with the SVD pseudo-inverse on these full-rank problems to 1e-12 relative (both backward
    stable; cond ≤ 1e4 here after the 1e-4 column scales)."""
    gen = torch.Generator().manual_seed(0)
    X = torch.randn(64, 30, 12, generator=gen, dtype=DTYPE) * torch.logspace(0, -4, 12)
    y = torch.randn(64, 30, generator=gen, dtype=DTYPE)
    w0, r0 = analysis._min_norm_lstsq(X, y, exact.DEFAULT_RCOND)
    for k in range(1, 6):
        w, r = analysis._min_norm_lstsq(_offset_copy(X, k), _offset_copy(y, k), exact.DEFAULT_RCOND)
        assert torch.equal(w, w0) and torch.equal(r, r0)
    w_svd, r_svd = analysis._svd_lstsq(X, y, exact.DEFAULT_RCOND)
    assert torch.equal(r0, r_svd) and (r0 == 12).all()
    assert ((w0 - w_svd).norm(dim=-1) / w_svd.norm(dim=-1)).max() < 1e-12


def test_least_squares_rank_test():
    """A duplicated column (null vector (1, -1, 0, ...), orthogonal to an all-ones start vector)
    and a column at 1e-14 of the others (below the 1e-12 cutoff) are rank deficient; a column at
    1e-10 is not. Rank-deficient problems get the minimum-norm solution (= pinv)."""
    gen = torch.Generator().manual_seed(1)
    B = torch.randn(20, 5, generator=gen, dtype=DTYPE)
    dup = torch.cat([B, B[:, :1]], -1)
    tiny = torch.cat([B, 1e-14 * torch.randn(20, 1, generator=gen, dtype=DTYPE)], -1)
    small = torch.cat([B, 1e-10 * torch.randn(20, 1, generator=gen, dtype=DTYPE)], -1)
    X = torch.stack([dup, tiny, small])
    y = torch.randn(3, 20, generator=gen, dtype=DTYPE)
    w, rank = analysis._min_norm_lstsq(X, y, exact.DEFAULT_RCOND)
    assert rank.tolist() == [5, 5, 6]
    for i in range(2):
        torch.testing.assert_close(w[i], torch.linalg.pinv(X[i], rtol=1e-12) @ y[i])


def test_analyze_bitwise_reproducible_with_small_residuals():
    """Two identical analyses of a population give the same bits, and F·w = ∇R holds to 1e-8
    relative (docs/design.md's requirement; observed ~1e-14 on these well-conditioned MDPs)."""
    m = random_mdp(8, batch_shape=(16,), generator=torch.Generator().manual_seed(3))
    pol = SigmoidPolicy(m.features.shape[-1], population_shape=(16,), theta0=m.theta0)
    with torch.no_grad():
        pi, score = pol.table(m.features)
    a = exact.analyze(m.P, m.R, pi, score)
    b = exact.analyze(_offset_copy(m.P, 3), _offset_copy(m.R, 5), pi.clone(), score.clone())
    for key in ("kakade_npg", "nsg", "kakade_residual", "nsg_residual", "policy_gradient"):
        assert torch.equal(a[key], b[key]), key
    assert a["kakade_residual"].max() < 1e-8 and a["nsg_residual"].max() < 1e-8


@pytest.mark.parametrize("metric", ["kakade", "nsg"])
def test_exact_metric_runs_bitwise_reproducible(metric):
    """Two identical short chapter-5 runs (ExactMetricLoss, 4 steps, 12 learners on 10-state
    random MDPs, logit coordinates and monotone line search) end at the same θ, bit for bit."""

    def run() -> torch.Tensor:
        m = random_mdp(10, batch_shape=(12,), generator=torch.Generator().manual_seed(4))
        pol = SigmoidPolicy(10, population_shape=(12,), theta0=m.theta0)
        loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric=metric, step_rule="metric_length")
        opt = torch.optim.SGD(pol.parameters(), lr=0.3)
        for _ in range(4):
            opt.zero_grad()
            loss(None)["loss_actor"].backward()
            opt.step()
            loss.after_step()
        return pol.theta.detach().clone()

    t1, t2 = run(), run()
    assert torch.equal(t1, t2)
    assert math.isfinite(t1.abs().max().item())


# ----- layering -----------------------------------------------------------------------------------

_PROBE = textwrap.dedent(
    """
    import sys, types
    import torch
    pkg = types.ModuleType("torchrl_nsg")  # the package without its __init__
    pkg.__path__ = [{pkg_dir!r}]
    sys.modules["torchrl_nsg"] = pkg
    import torchrl_nsg._validation as v
    P = torch.softmax(torch.randn(3, 2, 3, dtype=torch.float64), -1)
    v.check_transition_tensor("P", P, ergodic=True)  # the ergodicity check imports nothing lazily
    print(sorted(m for m in sys.modules if m.startswith("torchrl_nsg")))
    """
)


def test_validation_imports_nothing_above_it():
    """``_validation`` (and the support routines it uses) load without any other package module,
    also after an ergodicity check (which used to import exact/markov.py lazily)."""
    pkg_dir = str(Path(validation.__file__).parent)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE.format(pkg_dir=pkg_dir)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    loaded = eval(out.strip().splitlines()[-1])
    assert set(loaded) == {"torchrl_nsg", "torchrl_nsg._validation", "torchrl_nsg._markov_base"}


# ----- losses, critics and the runner -------------------------------------------------------------


def _pol(n: int = 2) -> SigmoidPolicy:
    return SigmoidPolicy(N_FEAT, population_shape=(n,))


def _slice(**drop_or_replace) -> TensorDict:
    """A valid ``[2, 3]`` slice of a random 4-state MDP; keyword ``key=None`` drops a key, any
    other value replaces it."""
    m = random_mdp(S, batch_shape=(2,), generator=torch.Generator().manual_seed(1))
    env = FiniteMDPEnv.from_mdp(m, seed=0)
    pol = SigmoidPolicy(N_FEAT, population_shape=(2,), theta0=m.theta0)
    from torchrl.envs.utils import step_mdp

    td, steps = env.reset(), []
    with torch.no_grad():
        for _ in range(3):
            td = env.step(pol(td))
            steps.append(td)
            td = step_mdp(td, keep_other=False)
    td = torch.stack(steps, -1)
    for key, value in drop_or_replace.items():
        key = tuple(key.split("__")) if "__" in key else key
        if value is None:
            td.del_(key)
        else:
            td.set(key, value)
    return td


def _losses():
    from torchrl_nsg.objectives import (
        ExtendedNTDLoss,
        GPOMDPLoss,
        KimuraACLoss,
        KondaActorCriticLoss,
        NTDLoss,
    )

    return NTDLoss, ExtendedNTDLoss, KimuraACLoss, GPOMDPLoss, KondaActorCriticLoss


def _run_online(**kw):
    from torchrl_nsg.objectives import NTDLoss
    from torchrl_nsg.training import run_online

    m = random_mdp(S, batch_shape=(2,), generator=torch.Generator().manual_seed(1))
    env = FiniteMDPEnv.from_mdp(m, seed=0)
    loss = NTDLoss(SigmoidPolicy(N_FEAT, population_shape=(2,)))
    return run_online(env, loss, **{"steps": 2, "lr": 0.1, **kw})


def _ntd(**kw):
    return _losses()[0](_pol(), **kw)


LOSS_BAD_INPUTS: list[tuple[str, Callable[[], object], str]] = [
    ("ntd-gamma-1", lambda: _ntd(gamma=1.0), "gamma"),
    ("ntd-gamma-nan", lambda: _ntd(gamma=NAN), "gamma"),
    ("ntd-lam_w-neg", lambda: _ntd(lam_w=-0.1), "lam_w"),
    ("ntd-beta-2", lambda: _ntd(beta=2.0), "beta"),
    ("ntd-beta-per-learner", lambda: _ntd(beta=[0.5, 1.5]), "beta[1]"),
    ("ntd-alpha_w-0", lambda: _ntd(alpha_w=0.0), "alpha_w"),
    ("ntd-iota-inf", lambda: _ntd(iota=INF), "iota"),
    ("ntd-estimator", lambda: _ntd(estimator="newton"), "estimator"),
    ("ntd-ridge-neg", lambda: _ntd(ridge=-1.0), "ridge"),
    ("ntd-actor", lambda: _losses()[0](torch.nn.Linear(2, 2)), "actor_network"),
    ("ntd-missing-reward", lambda: _ntd()(_slice(next__reward=None)), "('next', 'reward')"),
    ("ntd-missing-action", lambda: _ntd()(_slice(action=None)), "action"),
    (
        "ntd-reward-shape",
        lambda: _ntd()(_slice(next__reward=torch.zeros(2, 3, 2, dtype=DTYPE))),
        "('next', 'reward')",
    ),
    ("ntd-action-range", lambda: _ntd()(_slice(action=torch.full((2, 3), 5))), "action"),
    ("ntd-no-time-dim", lambda: _ntd()(TensorDict({}, batch_size=[])), "tensordict"),
    ("extended-alpha_b", lambda: _losses()[1](_pol(), alpha_b=-1.0), "alpha_b"),
    ("kimura-lam", lambda: _losses()[2](_pol(), lam=1.5), "lam"),
    ("kimura-gamma", lambda: _losses()[2](_pol(), gamma=-0.1), "gamma"),
    ("gpomdp-gamma", lambda: _losses()[3](_pol(), gamma=1.0), "gamma"),
    ("gpomdp-baseline", lambda: _losses()[3](_pol(), baseline="mean"), "baseline"),
    ("konda-lam_w", lambda: _losses()[4](_pol(), lam_w=-1.0), "lam_w"),
    ("konda-gamma", lambda: _losses()[4](_pol(), gamma=1.0), "gamma"),
    ("run-steps", lambda: _run_online(steps=-1), "steps"),
    ("run-lr-nan", lambda: _run_online(lr=NAN), "lr"),
    ("run-lr-shape", lambda: _run_online(lr=[0.1, 0.2, 0.3]), "lr"),
    ("run-record-every", lambda: _run_online(record_every=0), "record_every"),
    ("run-max-abs-theta", lambda: _run_online(max_abs_theta=-1.0), "max_abs_theta"),
    ("run-num-threads", lambda: _run_online(num_threads=0), "num_threads"),
    ("run-chunk", lambda: _run_online(chunk=0), "chunk"),
]


@pytest.mark.parametrize(
    ("case", "call", "field"), LOSS_BAD_INPUTS, ids=[r[0] for r in LOSS_BAD_INPUTS]
)
def test_loss_bad_input_refused_by_name(case: str, call: Callable[[], object], field: str) -> None:
    with pytest.raises(ValueError, match="^" + __import__("re").escape(field)):
        call()


# ----- renamed arguments: the old names are deprecated aliases for one release ---------------
def _renames():
    from torchrl_nsg.objectives import GPOMDPLoss, KondaActorCriticLoss

    m = three_state()
    return [
        # (loss, old kwargs, new kwargs, attribute read back, value)
        (GPOMDPLoss, {"beta": 0.7}, {"gamma": 0.7}, "gamma", 0.7),
        (GPOMDPLoss, {"forgetting": 0.9}, {"mean_forgetting": 0.9}, "mean_forgetting", 0.9),
        (KondaActorCriticLoss, {"lam": 0.5}, {"lam_w": 0.5}, "lam_w", 0.5),
        (KondaActorCriticLoss, {"forgetting": 0.9}, {"beta": 0.9}, "beta", 0.9),
        (
            lambda **kw: ExactMetricLoss(P=m.P, R=m.R, features=m.features, **kw),
            {"policy": _pol()},
            {"actor_network": _pol()},
            "actor_network",
            None,
        ),
    ]


@pytest.mark.parametrize("case", range(5))
def test_renamed_argument_warns_and_means_the_new_one(case):
    make, old, new, attr, value = _renames()[case]
    pol = _pol()
    args = () if "policy" in old else (pol,)
    with pytest.warns(DeprecationWarning, match=f"{next(iter(old))!r} is deprecated, use"):
        by_old = make(*args, **old)
    by_new = make(*args, **new)
    if value is None:  # the actor itself
        assert isinstance(getattr(by_old, attr), SigmoidPolicy)
    else:
        assert getattr(by_old, attr) == getattr(by_new, attr) == value
    # same state: the alias changes nothing but the name
    assert by_old.state_dict().keys() == by_new.state_dict().keys()


@pytest.mark.parametrize("case", range(4))
def test_renamed_argument_with_its_new_name_is_refused(case):
    make, old, new, _, _ = _renames()[case]
    new_name = next(iter(new))
    both = {**old, new_name: 0.3}
    with pytest.raises(ValueError, match=f"^{new_name}: given together with its deprecated alias"):
        make(_pol(), **both)


def test_exact_metric_loss_needs_its_actor():
    m = three_state()
    with pytest.raises(ValueError, match=r"^actor_network: required"):
        ExactMetricLoss(P=m.P, R=m.R, features=m.features)
