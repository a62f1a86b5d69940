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

import contextlib
import math
import subprocess
import sys
import tempfile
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


def _finite_env_td_step(n_actions: int, td_batch: tuple[int, ...]) -> Callable[[], object]:
    """``env.step`` (TorchRL's public step) of a 4-chain env given ``n_actions`` actions in a
    tensordict of batch size ``td_batch``."""

    def call():
        m = three_state()
        env = FiniteMDPEnv(m.P, m.R, m.features, batch_size=(4,), seed=0)
        env.reset()
        a = torch.zeros(n_actions, dtype=torch.long)
        return env.step(TensorDict({"action": a}, batch_size=td_batch))

    return call


def _finite_env_reset(td_batch: tuple[int, ...]) -> Callable[[], object]:
    def call():
        m = three_state()
        env = FiniteMDPEnv(m.P, m.R, m.features, batch_size=(4,), seed=0)
        return env.reset(TensorDict({}, batch_size=td_batch))

    return call


def _gym_make(env_id: str, **kwargs) -> Callable[[], object]:
    def call():
        import gymnasium

        import torchrl_nsg.envs  # noqa: F401  (registers the ids)

        return gymnasium.make(env_id, **kwargs)

    return call


def _gym_from_tensors(**kwargs) -> FiniteMDPGymEnv:
    m = three_state()
    return FiniteMDPGymEnv(m.P, m.R, m.features, **kwargs)


def _nan_obs(shape=(2, 5, N_FEAT), value: float = NAN) -> torch.Tensor:
    """Random features with one non-finite entry (in learner 1's row 3)."""
    obs = torch.randn(*shape, dtype=DTYPE, generator=torch.Generator().manual_seed(0))
    obs[(1, 3, *([0] * (len(shape) - 2)))] = value
    return obs


def _policy_forward(obs: torch.Tensor | None, policy=None) -> Callable[[], object]:
    def call():
        pol = policy() if policy is not None else SigmoidPolicy(N_FEAT, population_shape=(2,))
        td = TensorDict({} if obs is None else {"observation": obs}, batch_size=(2, 5))
        return pol(td)

    return call


def _exact_metric(features=None, actor=None) -> Callable[[], object]:
    """An ExactMetricLoss on _mdp's MDPs (4 states, 4 features); ``features(f)`` replaces the
    feature table, ``actor()`` the policy."""

    def call():
        m = random_mdp(S, batch_shape=(2,), generator=torch.Generator().manual_seed(0))
        pol = actor() if actor is not None else SigmoidPolicy(N_FEAT, population_shape=(2,))
        feats = m.features if features is None else features(m.features)
        return ExactMetricLoss(pol, m.P, m.R, feats)

    return call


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
    # TorchRL's public step: a tensordict of another batch (the wrong number of actions)
    ("FiniteMDPEnv.step 3 actions for 4 chains", _finite_env_td_step(3, (3,)), "action"),
    ("FiniteMDPEnv.step 5 actions for 4 chains", _finite_env_td_step(5, (5,)), "action"),
    ("FiniteMDPEnv.step 4 actions, unbatched tensordict", _finite_env_td_step(4, ()), "action"),
    ("FiniteMDPEnv.reset tensordict of batch 3", _finite_env_reset((3,)), "tensordict"),
    (
        "gym.make KakadeTwoState bogus keyword",
        _gym_make("torchrl_nsg/KakadeTwoState-v0", bogus=1),
        "bogus",
    ),
    ("gym.make RandomMDP bogus keyword", _gym_make("torchrl_nsg/RandomMDP-v0", bogus=1), "bogus"),
    ("gym.make Torus misspelt n_state", _gym_make("torchrl_nsg/Torus-v0", n_state=5), "n_state"),
    (
        "gym.make PendulumSwingUp bogus keyword",
        _gym_make("torchrl_nsg/PendulumSwingUp-v0", bogus=1),
        "bogus",
    ),
    (
        "FiniteMDPGymEnv tensors with a generator keyword",
        lambda: _gym_from_tensors(n_states=3),
        "n_states",
    ),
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
    # a non-finite observation on the TorchRL face (the per-step face contains it instead:
    # test_nan_observation_is_contained_on_the_per_step_path)
    ("SigmoidPolicy.forward observation nan", _policy_forward(_nan_obs()), "observation"),
    ("SigmoidPolicy.forward observation +inf", _policy_forward(_nan_obs(value=INF)), "observation"),
    ("SigmoidPolicy.forward observation missing", _policy_forward(None), "observation"),
    (
        "SoftmaxPolicy.forward observation nan",
        _policy_forward(_nan_obs((2, 5, 3, 2)), _softmax),
        "observation",
    ),
    (
        "SigmoidPolicy.log_prob observation nan",
        lambda: SigmoidPolicy(N_FEAT, population_shape=(2,)).log_prob(
            _nan_obs(), torch.zeros(2, 5, dtype=torch.long)
        ),
        "observation",
    ),
    (
        "SigmoidPolicy.probs observation -inf",
        lambda: SigmoidPolicy(N_FEAT, population_shape=(2,)).probs(_nan_obs(value=-INF)),
        "observation",
    ),
    # ExactMetricLoss: a feature table that does not fit the policy
    (
        "ExactMetricLoss features 3 for a 4-feature policy",
        _exact_metric(features=lambda f: f[..., :3]),
        "features",
    ),
    (
        "ExactMetricLoss features 5 for a 4-feature policy",
        _exact_metric(features=lambda f: torch.cat([f, f[..., :1]], -1)),
        "features",
    ),
    (
        "ExactMetricLoss features 4 for a 2-feature policy",
        _exact_metric(actor=lambda: SigmoidPolicy(2, population_shape=(2,))),
        "features",
    ),
    (
        "ExactMetricLoss features batch 3 vs population 2",
        _exact_metric(features=lambda f: f[:1].expand(3, -1, -1)),
        "features",
    ),
    (
        "ExactMetricLoss actor not a FinitePolicy",
        _exact_metric(actor=lambda: _pol_module()),
        "actor_network",
    ),
]


def _pol_module() -> torch.nn.Module:
    m = torch.nn.Linear(2, 2)
    m.population_shape = torch.Size((2,))
    return m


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
    w0, r0 = analysis.min_norm_lstsq(X, y, exact.DEFAULT_RCOND)
    for k in range(1, 6):
        w, r = analysis.min_norm_lstsq(_offset_copy(X, k), _offset_copy(y, k), exact.DEFAULT_RCOND)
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
    w, rank = analysis.min_norm_lstsq(X, y, exact.DEFAULT_RCOND)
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


def _run_online(n: int = 2, loss=None, env=None, **kw):
    """``run_online`` of NTD on ``n`` learners (2 steps unless ``steps`` is given)."""
    from torchrl_nsg.objectives import NTDLoss
    from torchrl_nsg.training import run_online

    m = random_mdp(S, batch_shape=(n,), generator=torch.Generator().manual_seed(1))
    env = FiniteMDPEnv.from_mdp(m, seed=0) if env is None else env
    loss = NTDLoss(SigmoidPolicy(N_FEAT, population_shape=(n,))) if loss is None else loss
    return run_online(env, loss, **{"steps": 2, "lr": 0.1, **kw})


def _train_online(n: int = 2, **kw):
    """``train_online`` of the exact learner on ``n`` learners (2 steps unless given)."""
    from torchrl_nsg.training import train_online

    m = random_mdp(S, batch_shape=(n,), generator=torch.Generator().manual_seed(1))
    pol = SigmoidPolicy(N_FEAT, population_shape=(n,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features)
    opt = torch.optim.SGD(pol.parameters(), lr=0.1)
    return train_online(loss, opt, **{"steps": 2, **kw})


#: the directory the table's rows write their checkpoints in (removed at exit).
_TMP_ROOT: tempfile.TemporaryDirectory | None = None


def _tmp() -> Path:
    """A fresh empty directory (the rows take no pytest fixtures)."""
    global _TMP_ROOT
    if _TMP_ROOT is None:
        _TMP_ROOT = tempfile.TemporaryDirectory(prefix="bad-inputs-")
    return Path(tempfile.mkdtemp(dir=_TMP_ROOT.name))


def _under_a_file(runner: Callable) -> Callable[[], object]:
    """A checkpoint path whose parent "directory" is a regular file."""

    def call():
        blocker = _tmp() / "file"
        blocker.write_text("not a directory")
        return runner(checkpoint_path=blocker / "ckpt.pt")

    return call


def _resume_after(write: Callable, resume: Callable, spoil=None) -> Callable[[], object]:
    """``write(path)`` makes a checkpoint, ``spoil(path)`` (optional) damages it, then
    ``resume(path)`` must refuse it."""

    def call():
        path = _tmp() / "ckpt.pt"
        write(path)
        if spoil is not None:
            spoil(path)
        return resume(path)

    return call


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _ntd_least_squares(n: int = 2):
    from torchrl_nsg.objectives import NTDLoss

    return NTDLoss(SigmoidPolicy(N_FEAT, population_shape=(n,)), estimator="least_squares")


def _chains_env(batch_size: tuple[int, ...]) -> FiniteMDPEnv:
    """One random MDP shared by ``batch_size`` chains (e.g. 3 chains for each of 2 learners)."""
    m = random_mdp(S, generator=torch.Generator().manual_seed(1))
    return FiniteMDPEnv.from_mdp(m, batch_size=batch_size, seed=0)


class _NoRunState:
    """An env's tensor face without get_run_state/set_run_state."""

    def __init__(self, env) -> None:
        self.reset_tensors, self.step_tensors = env.reset_tensors, env.step_tensors


def _ntd(**kw):
    return _losses()[0](_pol(), **kw)


def _critic(kind: str = "td", **kw):
    from torchrl_nsg.modules import LSTDLambdaValueCritic, TDLambdaValueCritic

    if kind == "td":
        return TDLambdaValueCritic(N_FEAT, alpha_v=0.1, gamma=0.9, population_shape=(2,), **kw)
    return LSTDLambdaValueCritic(N_FEAT, gamma=0.9, population_shape=(2,), **kw)


def _critic_update(kind: str = "td", critic=None, **changes) -> Callable[[], object]:
    """A value critic's ``update`` on :func:`_slice` with keys (``a__b`` for ``("a", "b")``)
    dropped (``None``) or with one entry, learner 1 at t = 2, set to a number."""

    def call():
        td = _slice()
        for name, value in changes.items():
            key = tuple(name.split("__")) if "__" in name else name
            if value is None:
                td.del_(key)
            else:
                x = td.get(key).clone()
                x[(1, 2, *([0] * (x.ndim - 2)))] = value
                td.set(key, x)
        return (critic() if critic is not None else _critic(kind)).update(td)

    return call


def _rbf_critic():
    """A TD critic whose φ is the RBF of a [ẋ, sin x, cos x] reading of the first 3 features."""
    from torchrl_nsg.modules import NormalizedRBF, TDLambdaValueCritic

    rbf = NormalizedRBF((3, 3))
    return TDLambdaValueCritic(
        rbf.n_features,
        alpha_v=0.1,
        gamma=0.9,
        population_shape=(2,),
        feature_map=lambda obs: rbf.from_observation(obs[..., :3]),
    )


def _loss_missing(loss_name: str, key) -> Callable[[], object]:
    def call():
        import torchrl_nsg.objectives as objectives

        loss = getattr(objectives, loss_name)(_pol())
        td = _slice()
        td.del_(key)
        return loss(td)

    return call


#: (loss, key dropped from the slice, field named): every streaming loss; the losses reading
#: their slice with ``read_slice`` name the key, the LSD losses (``read_lsd_slice``) their field.
_MISSING_KEYS = [
    (loss, key, field)
    for loss in (
        "NTDLoss",
        "ExtendedNTDLoss",
        "KimuraACLoss",
        "GPOMDPLoss",
        "KondaActorCriticLoss",
        "NACLoss",
    )
    for key, field in (
        ("observation", "observation"),
        ("action", "action"),
        (("next", "reward"), "('next', 'reward')"),
        (("next", "observation"), "('next', 'observation')"),
    )
] + [
    (loss, key, field)
    for loss, nxt in (("LSLSDPGLoss", "next_observation"), ("NSGLoss", "next_lsd_observation"))
    for key, field in (
        ("observation", "observation"),
        ("action", "action"),
        (("next", "reward"), "reward"),
        (("next", "observation"), nxt),
    )
]


#: what a resume into another population size says (the field, then what differs).
_POP_MISMATCH = (
    "checkpoint_path: the checkpoint holds a population of shape (2,), this run's has shape (3,)"
)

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
    # step counts that are not integers
    ("run-steps-2.5", lambda: _run_online(steps=2.5), "steps"),
    ("run-steps-str", lambda: _run_online(steps="10"), "steps"),
    ("run-steps-bool", lambda: _run_online(steps=True), "steps"),
    ("run-log-every-str", lambda: _run_online(log_every="2"), "log_every"),
    ("run-max-abs-theta-str", lambda: _run_online(max_abs_theta="big"), "max_abs_theta"),
    ("train-steps-2.5", lambda: _train_online(steps=2.5), "steps"),
    ("train-steps-str", lambda: _train_online(steps="10"), "steps"),
    ("train-steps-bool", lambda: _train_online(steps=True), "steps"),
    ("train-steps-neg", lambda: _train_online(steps=-1), "steps"),
    ("train-record-every-1.5", lambda: _train_online(record_every=1.5), "record_every"),
    ("train-checkpoint-every-str", lambda: _train_online(checkpoint_every="2"), "checkpoint_every"),
    ("train-log-every-neg", lambda: _train_online(log_every=-1), "log_every"),
    # checkpoint paths refused before any work (a missing directory is created instead:
    # test_checkpoint_directory_is_created)
    ("run-checkpoint-path-int", lambda: _run_online(checkpoint_path=3), "checkpoint_path"),
    ("run-checkpoint-path-empty", lambda: _run_online(checkpoint_path=""), "checkpoint_path"),
    ("run-checkpoint-path-dir", lambda: _run_online(checkpoint_path=_tmp()), "checkpoint_path"),
    ("run-checkpoint-under-a-file", _under_a_file(_run_online), "checkpoint_path"),
    ("train-checkpoint-path-dir", lambda: _train_online(checkpoint_path=_tmp()), "checkpoint_path"),
    ("train-checkpoint-under-a-file", _under_a_file(_train_online), "checkpoint_path"),
    (
        "run-checkpoint-env-without-run-state",
        lambda: _run_online(
            env=_NoRunState(FiniteMDPEnv.from_mdp(random_mdp(S, batch_shape=(2,)), seed=0)),
            checkpoint_path=_tmp() / "ckpt.pt",
        ),
        "env",
    ),
    # resuming from a checkpoint that does not fit
    (
        "run-resume-population-3-from-2",
        _resume_after(
            lambda p: _run_online(checkpoint_path=p),
            lambda p: _run_online(3, steps=4, checkpoint_path=p),
        ),
        _POP_MISMATCH,
    ),
    (
        "train-resume-population-3-from-2",
        _resume_after(
            lambda p: _train_online(checkpoint_path=p),
            lambda p: _train_online(3, steps=4, checkpoint_path=p),
        ),
        _POP_MISMATCH,
    ),
    (
        "run-resume-another-estimator",
        _resume_after(
            lambda p: _run_online(checkpoint_path=p),
            lambda p: _run_online(loss=_ntd_least_squares(), steps=4, checkpoint_path=p),
        ),
        "checkpoint_path: the checkpoint's loss state does not fit this run's NTDLoss",
    ),
    (
        "run-resume-3-chains-per-learner",
        _resume_after(
            lambda p: _run_online(checkpoint_path=p),
            lambda p: _run_online(env=_chains_env((2, 3)), steps=4, checkpoint_path=p),
        ),
        "checkpoint_path: the checkpoint's env state does not fit this run's FiniteMDPEnv",
    ),
    (
        "run-resume-train-checkpoint",
        _resume_after(
            lambda p: _train_online(checkpoint_path=p),
            lambda p: _run_online(steps=4, checkpoint_path=p),
        ),
        "checkpoint_path",
    ),
    (
        "run-resume-truncated",
        _resume_after(
            lambda p: _run_online(checkpoint_path=p),
            lambda p: _run_online(steps=4, checkpoint_path=p),
            _truncate,
        ),
        "checkpoint_path",
    ),
    (
        "train-resume-truncated",
        _resume_after(
            lambda p: _train_online(checkpoint_path=p),
            lambda p: _train_online(steps=4, checkpoint_path=p),
            _truncate,
        ),
        "checkpoint_path",
    ),
    (
        "run-resume-garbage",
        _resume_after(
            lambda p: p.write_bytes(b"\x80\x02not a pickle"),
            lambda p: _run_online(checkpoint_path=p),
        ),
        "checkpoint_path",
    ),
    (
        "train-resume-empty-file",
        _resume_after(lambda p: p.write_bytes(b""), lambda p: _train_online(checkpoint_path=p)),
        "checkpoint_path",
    ),
    (
        "run-resume-not-a-mapping",
        _resume_after(lambda p: torch.save([1, 2], p), lambda p: _run_online(checkpoint_path=p)),
        "checkpoint_path",
    ),
    # a value critic's update (the TorchRL face): missing or non-finite entries
    ("td-critic-update-observation-nan", _critic_update(observation=NAN), "observation"),
    (
        "td-critic-update-next-observation-inf",
        _critic_update(next__observation=INF),
        "('next', 'observation')",
    ),
    ("td-critic-update-reward-nan", _critic_update(next__reward=NAN), "('next', 'reward')"),
    ("td-critic-update-missing-reward", _critic_update(next__reward=None), "('next', 'reward')"),
    ("td-critic-update-missing-observation", _critic_update(observation=None), "observation"),
    ("lstd-critic-update-observation-nan", _critic_update("lstd", observation=NAN), "observation"),
    (
        "rbf-critic-update-observation-nan",
        _critic_update(critic=_rbf_critic, observation=NAN),
        "observation",
    ),
    (
        "td-critic-update-not-a-tensordict",
        lambda: _critic().update({"observation": 1}),
        "tensordict",
    ),
    # a loss given a slice without a key it reads (every streaming loss)
    *[
        (
            f"{loss}-missing-{key if isinstance(key, str) else '.'.join(key)}",
            _loss_missing(loss, key),
            field,
        )
        for loss, key, field in _MISSING_KEYS
    ],
    ("ntd-not-a-tensordict", lambda: _ntd()({"observation": 1}), "tensordict"),
    ("nac-not-a-tensordict", lambda: _losses_nac()({"observation": 1}), "tensordict"),
]


def _losses_nac():
    from torchrl_nsg.objectives import NACLoss

    return NACLoss(_pol())


@pytest.mark.parametrize(
    ("case", "call", "field"), LOSS_BAD_INPUTS, ids=[r[0] for r in LOSS_BAD_INPUTS]
)
def test_loss_bad_input_refused_by_name(case: str, call: Callable[[], object], field: str) -> None:
    with pytest.raises(ValueError, match="^" + __import__("re").escape(field)):
        call()


# ----- checkpoints: a missing directory is created, a refused resume changes nothing -------------
@pytest.mark.parametrize("runner", ["run_online", "train_online"])
def test_checkpoint_directory_is_created(runner: str, tmp_path: Path) -> None:
    """A checkpoint path in a directory that does not exist: the directory is created before
    any work (as ``check_writable`` creates a run directory), the run writes its checkpoint
    there and a longer run resumes from it."""
    run = _run_online if runner == "run_online" else _train_online
    path = tmp_path / "not" / "there" / "ckpt.pt"
    run(steps=2, checkpoint_path=path)
    assert path.is_file()
    out = run(steps=4, checkpoint_path=path)
    assert out["step"].tolist()[-1] == 4


def test_refused_resume_leaves_the_loss_as_it_was(tmp_path: Path) -> None:
    """A checkpoint whose loss state does not fit (NTD's gradient estimator resumed by its
    least-squares one: the shared entries fit, the others are missing) is refused naming
    ``checkpoint_path`` and the loss keeps every entry of its own state, bit for bit (PyTorch
    copies the entries that fit before it raises; they are put back)."""
    path = tmp_path / "ckpt.pt"
    _run_online(steps=3, checkpoint_path=path)
    loss = _ntd_least_squares()
    _run_online(loss=loss, steps=2)  # a state of its own
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    with pytest.raises(ValueError, match=r"^checkpoint_path: the checkpoint's loss state"):
        _run_online(loss=loss, steps=5, checkpoint_path=path)
    after = loss.state_dict()
    assert after.keys() == before.keys()
    for k, v in before.items():
        assert torch.equal(after[k], v), k


# ----- a non-finite observation on the per-step path: contained to its learner ---------------
class _SensorFault:
    """The env's tensor face with the next observation of learner ``who`` replaced by NaN
    after its ``at``-th step (a sensor fault, once)."""

    def __init__(self, env, who: int, at: int) -> None:
        self.env, self.who, self.at, self.t = env, who, at, 0

    def reset_tensors(self, mask=None):
        return self.env.reset_tensors(mask)

    def step_tensors(self, action):
        nobs, r, done, term = self.env.step_tensors(action)
        self.t += 1
        if self.t == self.at:
            nobs = nobs.clone()
            nobs[self.who] = NAN
        return nobs, r, done, term


def _rbf_ntd_run(fault: bool, spy=None):
    """NTD on 3 learners, each its own 5-state MDP observed through 3 features read as
    ``[ẋ, sin x, cos x]``: a SigmoidPolicy on them and a TD(0) critic on their NormalizedRBF
    (3 x 3) features. 120 steps; with ``fault`` learner 1's observation is NaN after step 40.
    ``spy``: a mock of ``_validation._all_finite`` in force during the run itself."""
    from torchrl_nsg.modules import NormalizedRBF, TDLambdaValueCritic
    from torchrl_nsg.objectives import NTDLoss
    from torchrl_nsg.training import run_online

    gen = torch.Generator().manual_seed(11)
    m = random_mdp(5, batch_shape=(3,), generator=gen)
    feats = torch.randn(3, 5, 3, dtype=DTYPE, generator=gen)
    env = FiniteMDPEnv(m.P, m.R, feats, batch_size=(3,), seed=0)
    policy = SigmoidPolicy(3, population_shape=(3,))
    rbf = NormalizedRBF((3, 3))
    critic = TDLambdaValueCritic(
        rbf.n_features, alpha_v=0.1, gamma=0.9, population_shape=(3,),
        feature_map=rbf.from_observation,
    )  # fmt: skip
    loss = NTDLoss(policy, critic, gamma=0.9, alpha_w=0.1)
    record = {"theta": lambda: policy.theta}
    with (
        contextlib.nullcontext()
        if spy is None
        else mock.patch.object(validation, "_all_finite", spy)
    ):
        out = run_online(
            _SensorFault(env, 1, 40) if fault else env, loss, steps=120, lr=0.5,
            record=record, generator=torch.Generator().manual_seed(5),
        )  # fmt: skip
    return out, policy, loss


def test_nan_observation_is_contained_on_the_per_step_path() -> None:
    """Learner 1 of 3 reads a NaN observation after its 40th env step (the next observation of
    step t = 39). The per-step path reads nothing back to check it (no finiteness check runs
    during the run): the NaN reaches learner 1's SigmoidPolicy score, its NormalizedRBF
    features and its TD critic, so its direction is not finite; it is flagged ``diverged``
    and keeps the θ it had before step 39, while learners 0 and 2 end bit for bit where the
    fault-free run ends (θ, critic v, every per-learner buffer of the loss)."""
    clean, policy0, loss0 = _rbf_ntd_run(False)
    spy = mock.Mock(wraps=validation._all_finite)
    out, policy, loss = _rbf_ntd_run(True, spy)
    assert spy.call_count == 0
    assert out["diverged"].tolist() == [False, True, False]
    assert not clean["diverged"].any()
    assert not torch.isfinite(loss.value_critic.v[1]).all()
    assert torch.isfinite(loss.value_critic.v[[0, 2]]).all()
    theta = out["theta"][:, 1]
    assert torch.equal(theta[39:], theta[39:40].expand_as(theta[39:]))
    assert (theta[39] != theta[38]).any()  # it was learning before the fault
    assert torch.isfinite(policy.theta).all()
    assert torch.equal(policy.theta[[0, 2]], policy0.theta[[0, 2]])
    assert (policy.theta[[0, 2]] != out["theta"][0][[0, 2]]).any()  # they learned
    ref = loss0.state_dict()
    n_compared = 0
    for key, v in loss.state_dict().items():
        if v.is_floating_point() and v.ndim >= 1 and v.shape[0] == 3:
            assert torch.equal(v[[0, 2]], ref[key][[0, 2]]), key
            n_compared += 1
    assert n_compared >= 4  # w, z_w, the critic's v and z at least


def test_rbf_maps_a_non_finite_state_to_a_nan_row_only() -> None:
    """NormalizedRBF is a per-step feature map: it reads nothing back. A NaN or infinite
    state gives a row of NaN features for that state only (never finite wrong numbers); the
    other rows are bit for bit those of the clean states. The TorchRL face that feeds it (a
    value critic's ``update``) refuses such observations (table above)."""
    from torchrl_nsg.modules import NormalizedRBF

    rbf = NormalizedRBF((5, 5))
    gen = torch.Generator().manual_seed(2)
    states = torch.randn(6, 2, dtype=DTYPE, generator=gen)
    bad = states.clone()
    bad[1, 0], bad[3, 1], bad[4, 1] = NAN, INF, -INF
    phi, phi_bad = rbf(states), rbf(bad)
    assert torch.isnan(phi_bad[[1, 3, 4]]).all()
    assert torch.equal(phi_bad[[0, 2, 5]], phi[[0, 2, 5]])
    obs = torch.stack([states[:, 1], states[:, 0].sin(), states[:, 0].cos()], -1)
    obs_bad = obs.clone()
    obs_bad[2, 1] = NAN
    b, b_bad = rbf.from_observation(obs), rbf.from_observation(obs_bad)
    assert torch.isnan(b_bad[2]).all()
    assert torch.equal(b_bad[[0, 1, 3, 4, 5]], b[[0, 1, 3, 4, 5]])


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
            {"policy": SigmoidPolicy(2, population_shape=(2,))},  # three_state: 2 features
            {"actor_network": SigmoidPolicy(2, population_shape=(2,))},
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
