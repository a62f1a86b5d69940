"""Layer 2: the batched TorchRL environment, the gymnasium environment and their registration.

Statistical tests compare frequencies with the exact probabilities at 5 binomial standard errors:
a 5σ two-sided normal tail is 5.7e-7, so with at most a few hundred cells per test a correct
sampler fails with probability < 1e-4, while a sampler that is off by a few σ is caught.
"""

from __future__ import annotations

import gymnasium
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical
from torchrl.envs import GymEnv
from torchrl.envs.libs.gym import default_info_dict_reader
from torchrl.envs.utils import check_env_specs, step_mdp

import torchrl_nsg.envs as envs_pkg
from torchrl_nsg.envs import (
    ENV_IDS,
    FiniteMDPEnv,
    FiniteMDPGymEnv,
    kakade_two_state,
    random_mdp,
    register_envs,
    three_state,
)
from torchrl_nsg.exact import policy_chain, stationary_distribution
from torchrl_nsg.modules import SigmoidPolicy, SoftmaxPolicy

DTYPE = torch.float64
N_SIGMA = 5.0


def dense_mdp(batch: tuple[int, ...], S: int, A: int, n: int, seed: int):
    """Random MDPs whose transition probabilities are all >= 0.2/(1 + 0.2 S) (fast mixing, and
    every (s, a, s') cell gets enough counts for the normal approximation of the binomial)."""
    g = torch.Generator().manual_seed(seed)
    P = torch.rand((*batch, S, A, S), generator=g, dtype=DTYPE) + 0.2
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn((*batch, S, A, S), generator=g, dtype=DTYPE)
    features = torch.randn((*batch, S, n), generator=g, dtype=DTYPE)
    return P, R, features


class RandomActions:
    """A policy drawing uniform actions from its own generator (independent of torch's RNG)."""

    def __init__(self, n_actions: int, seed: int) -> None:
        self.n_actions = n_actions
        self.gen = torch.Generator().manual_seed(seed)

    def __call__(self, td: TensorDict) -> TensorDict:
        a = torch.randint(0, self.n_actions, td.batch_size, generator=self.gen)
        td.set("action", a)
        return td


def transition_counts(P_shape, mdp_index, s, a, s_next) -> torch.Tensor:
    """Counts ``N[m, s, a, s']`` of observed transitions, ``mdp_index`` the MDP of each sample."""
    M, S, A = P_shape[0], P_shape[-1], P_shape[-2]
    flat = ((mdp_index * S + s) * A + a) * S + s_next
    return torch.bincount(flat.reshape(-1), minlength=M * S * A * S).reshape(M, S, A, S)


# ----- TorchRL env: specs --------------------------------------------------------------------


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)], ids=str)
@pytest.mark.parametrize("per_chain", [False, True], ids=["shared", "per_chain"])
def test_check_env_specs(batch, per_chain):
    if per_chain:
        mdp = random_mdp(5, batch_shape=batch, generator=torch.Generator().manual_seed(0))
        env = FiniteMDPEnv.from_mdp(mdp, seed=1)
    else:
        env = FiniteMDPEnv.from_mdp(three_state(), batch_size=batch, seed=1)
    assert env.batch_size == torch.Size(batch)
    check_env_specs(env)
    check_env_specs(env, seed=3)
    td = env.rollout(7)
    assert td.shape == (*batch, 7)
    assert td["observation"].dtype == DTYPE
    assert td["state"].dtype == torch.long
    assert td["next", "reward"].shape == (*batch, 7, 1)
    assert not td["next", "done"].any() and not td["next", "terminated"].any()
    # observation is the feature vector of the state, reward the table entry r(s, a, s')
    feats = env.features.expand(*batch, *env.features.shape[-2:])
    obs = torch.take_along_dim(feats, td["next", "state"][..., None], dim=-2)
    torch.testing.assert_close(td["next", "observation"], obs, rtol=0, atol=0)
    R = env.R.expand(*batch, *env.R.shape[-3:]).unsqueeze(-4)  # [*batch, 1, S, A, S]
    sa = td["state"] * env.n_actions + td["action"]
    R_rows = R.flatten(-3, -2).expand(*batch, 7, -1, -1)
    r = torch.take_along_dim(R_rows, sa[..., None, None], dim=-2).squeeze(-2)
    r = torch.take_along_dim(r, td["next", "state"][..., None], dim=-1)
    torch.testing.assert_close(td["next", "reward"], r, rtol=0, atol=0)
    # the trajectory is continuous: next state of step t is the state of step t+1
    assert torch.equal(td["next", "state"][..., :-1], td["state"][..., 1:])


def test_per_action_features_softmax():
    """Per-action features ``[S, A, n]`` (``feature_ndim=2``) for the softmax policy."""
    mdp = three_state()
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(3, 2, 4, generator=g, dtype=DTYPE)
    env = FiniteMDPEnv(mdp.P, mdp.R, feats, batch_size=(5,), feature_ndim=2, seed=0)
    check_env_specs(env)
    policy = SoftmaxPolicy(2, 4, population_shape=(5,))
    torch.manual_seed(0)
    td = env.rollout(6, policy)
    assert td["observation"].shape == (5, 6, 2, 4)
    assert td["action_log_prob"].shape == (5, 6)


def test_float32():
    """float32 tables are accepted (row sums to 1e-6) and ``dtype`` sets observation/reward."""
    mdp = random_mdp(4, batch_shape=(3,), generator=torch.Generator().manual_seed(0))
    env = FiniteMDPEnv(
        mdp.P.float(), mdp.R.float(), mdp.features.float(), batch_size=(3,), dtype=torch.float32
    )
    check_env_specs(env)
    td = env.rollout(4)
    assert td["observation"].dtype == td["next", "reward"].dtype == torch.float32


# ----- reproducibility, resets -----------------------------------------------------------------


def test_reproducible_under_seed():
    mdp = random_mdp(6, batch_shape=(8,), generator=torch.Generator().manual_seed(0))

    def run(seed, env=None):
        env = env or FiniteMDPEnv.from_mdp(mdp, seed=seed)
        env.set_seed(seed)
        return env.rollout(50, RandomActions(2, 123))

    a, b, c = run(5), run(5), run(6)
    assert torch.equal(a["next", "state"], b["next", "state"])
    assert torch.equal(a["state"][..., 0], b["state"][..., 0])
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    assert not torch.equal(a["next", "state"], c["next", "state"])
    # re-seeding the same instance replays the stream; construction with seed= as well
    env = FiniteMDPEnv.from_mdp(mdp, seed=5)
    first = env.rollout(50, RandomActions(2, 123))
    assert torch.equal(first["next", "state"], a["next", "state"])
    assert torch.equal(run(5, env)["next", "state"], a["next", "state"])


def test_partial_reset_and_step():
    env = FiniteMDPEnv.from_mdp(three_state(), batch_size=(2, 3), seed=0)
    td = env.reset()
    td = step_mdp(env.step(env.rand_action(td)))
    before = env.state.clone()
    mask = torch.tensor([[True, False, True], [False, False, True]])
    td["_reset"] = mask.unsqueeze(-1)
    out = env.reset(td)
    assert torch.equal(env.state[~mask], before[~mask])
    assert torch.equal(out["state"], env.state)
    torch.testing.assert_close(out["observation"], env.features[env.state])
    # a `_step` mask moves only the selected chains
    before = env.state.clone()
    td = env.rand_action(out.exclude("_reset"))
    step_mask = torch.tensor([[True, False, False], [False, True, False]])
    td["_step"] = step_mask
    env.step(td)
    assert torch.equal(env.state[~step_mask], before[~step_mask])


def test_initial_distribution_and_errors_at_step():
    P, R, features = dense_mdp((), 4, 2, 3, seed=0)
    d0 = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=DTYPE)
    env = FiniteMDPEnv(P, R, features, batch_size=(100,), initial_distribution=d0, seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.rand_action(TensorDict(batch_size=[100])))
    td = env.reset()
    assert (td["state"] == 2).all()
    td["action"] = torch.full((100,), 2)
    with pytest.raises(ValueError, match=r"^action:"):
        env.step(td)


# ----- statistics: transitions and stationary distribution ---------------------------------------


def test_transition_frequencies_match_P():
    """Next states of a long batched rollout, counted per (MDP, s, a), match p(s'|s, a).

    Given the visit count n(m, s, a), the next states of those visits are independent draws from
    p(·|s, a) (Markov property), so N(m, s, a, s') ~ Binomial(n, p) and p̂ = N/n has standard error
    sqrt(p(1 - p)/n). Exact zeros of P (a leading and a trailing one: the edge cases of the
    inverse-CDF table) must never be drawn.
    """
    M, C, S, A, T = 4, 250, 4, 2, 100
    P, R, features = dense_mdp((M,), S, A, 3, seed=1)
    P[:, 0, :, S - 1] = 0.0  # trailing zero of the cumulative table
    P[:, 1, :, 0] = 0.0  # leading zero
    P = P / P.sum(-1, keepdim=True)
    batch = (M, C)  # each of the M MDPs runs C chains: per-chain tables built by expansion
    env = FiniteMDPEnv(
        P.unsqueeze(1).expand(M, C, S, A, S),
        R.unsqueeze(1).expand(M, C, S, A, S),
        features.unsqueeze(1).expand(M, C, S, 3),
        batch_size=batch,
        seed=2,
    )
    td = env.rollout(T, RandomActions(A, 3))
    m = torch.arange(M)[:, None, None].expand(M, C, T)
    N = transition_counts(P.shape, m, td["state"], td["action"], td["next", "state"])
    n = N.sum(-1, keepdim=True)
    assert (n > 1000).all()
    assert (N[P == 0] == 0).all()
    p_hat = N / n
    se = (P * (1 - P) / n).sqrt()
    assert ((p_hat - P).abs() <= N_SIGMA * se).all(), ((p_hat - P).abs() / se).max()


def test_stationary_distribution_population():
    """A population of L learners (own MDP, own θ) with C chains each: after a burn-in the states
    of the C independent chains are i.i.d. draws from the t-step distribution, which equals the
    exact stationary d(s) up to |λ₂|^t (asserted negligible), so the frequencies have binomial
    standard errors sqrt(d(1 - d)/C). All chains start in state 0 so that the test sees mixing."""
    L, C, S, n, T = 3, 20000, 5, 4, 40
    P, R, features = dense_mdp((L,), S, 2, n, seed=4)
    theta = torch.randn(L, n, generator=torch.Generator().manual_seed(5), dtype=DTYPE)
    policy = SigmoidPolicy(n, population_shape=(L,), theta0=theta)
    with torch.no_grad():
        pi, _ = policy.table(features)  # [L, S, 2]
    P_pi = policy_chain(P, pi)
    d = stationary_distribution(P_pi)
    lam2 = torch.linalg.eigvals(P_pi).abs().sort(-1, descending=True).values[..., 1]
    assert (lam2**T < 1e-8).all()

    d0 = torch.zeros(S, dtype=DTYPE)
    d0[0] = 1.0
    ex = (L, C, S, 2, S)
    env = FiniteMDPEnv(
        P.unsqueeze(1).expand(ex),
        R.unsqueeze(1).expand(ex),
        features.unsqueeze(1).expand(L, C, S, n),
        batch_size=(L, C),
        initial_distribution=d0,
        seed=6,
    )
    torch.manual_seed(7)  # the policy samples from torch's global RNG
    td = env.reset()
    with torch.no_grad():
        for _ in range(T):
            td = step_mdp(env.step(policy(td)))
    freq = torch.nn.functional.one_hot(td["state"], S).to(DTYPE).mean(1)  # [L, S]
    se = (d * (1 - d) / C).sqrt()
    assert ((freq - d).abs() <= N_SIGMA * se).all(), ((freq - d).abs() / se).max()


# ----- SigmoidPolicy rollouts -----------------------------------------------------------------


def test_rollout_with_sigmoid_population():
    """N learners, env batch [N] (each learner its own MDP and θ), through ``env.rollout``."""
    N, T = 6, 25
    mdp = random_mdp(5, batch_shape=(N,), generator=torch.Generator().manual_seed(8))
    env = FiniteMDPEnv.from_mdp(mdp, seed=9)
    policy = SigmoidPolicy(5, population_shape=(N,), theta0=mdp.theta0)
    torch.manual_seed(10)
    with torch.no_grad():
        td = env.rollout(T, policy)
    assert td.shape == (N, T)
    assert set(td["action"].unique().tolist()) <= {0, 1}
    with torch.no_grad():
        lp = policy.log_prob(td["observation"], td["action"])
        score = policy.score(td["observation"], td["action"])
    torch.testing.assert_close(td["action_log_prob"], lp)
    assert score.shape == (N, T, 5)
    # a population-of-one ordinary actor works on an unbatched env too
    env1 = FiniteMDPEnv.from_mdp(kakade_two_state(), seed=0)
    pol1 = SigmoidPolicy(2, theta0=kakade_two_state().theta0)
    with torch.no_grad():
        td1 = env1.rollout(T, pol1)
    assert td1.shape == (T,)


# ----- bad inputs -------------------------------------------------------------------------------


def _bad(kind: str):
    P, R, features = dense_mdp((), 3, 2, 2, seed=11)
    kw: dict = {}
    if kind == "P_not_stochastic":
        P = P * 0.9
    elif kind == "P_negative":
        P = P.clone()
        P[0, 0, 0] -= 2 * P[0, 0, 0]
        P[0, 0, 1] += 2 * P[0, 0, 0].abs()
    elif kind == "P_nan":
        P = P.clone()
        P[1, 1, 1] = float("nan")
    elif kind == "P_not_ergodic":
        P = torch.eye(3, dtype=DTYPE)[:, None, :].expand(3, 2, 3).clone()
    elif kind == "P_shape":
        P = P[..., :2]
    elif kind == "R_nan":
        R = R.clone()
        R[0, 1, 2] = float("nan")
    elif kind == "R_shape":
        R = R[:, :1]
    elif kind == "features_shape":
        features = features[:2]
    elif kind == "features_nan":
        features = features.clone()
        features[1, 0] = float("inf")
    elif kind == "P_batch":
        P = P.expand(3, 3, 2, 3)
        kw["batch_size"] = (4,)
    elif kind == "features_batch":
        features = features.expand(5, 3, 2)
        kw["batch_size"] = (4,)
    elif kind == "initial_distribution":
        kw["initial_distribution"] = torch.tensor([0.5, 0.6, -0.1], dtype=DTYPE)
    elif kind == "initial_distribution_size":
        kw["initial_distribution"] = torch.ones(4, dtype=DTYPE) / 4
    elif kind == "batch_size":
        kw["batch_size"] = (0,)
    return P, R, features, kw


@pytest.mark.parametrize(
    ("kind", "field"),
    [
        ("P_not_stochastic", "P"),
        ("P_negative", "P"),
        ("P_nan", "P"),
        ("P_not_ergodic", "P"),
        ("P_shape", "P"),
        ("R_nan", "R"),
        ("R_shape", "R"),
        ("features_shape", "features"),
        ("features_nan", "features"),
        ("P_batch", "P"),
        ("features_batch", "features"),
        ("initial_distribution", "initial_distribution"),
        ("initial_distribution_size", "initial_distribution"),
        ("batch_size", "batch_size"),
    ],
)
def test_bad_inputs(kind, field):
    P, R, features, kw = _bad(kind)
    with pytest.raises(ValueError, match=rf"^{field}:"):
        FiniteMDPEnv(P, R, features, **kw)
    if "batch" not in kind:  # the gymnasium env refuses the same inputs
        with pytest.raises(ValueError, match=rf"^{field}:"):
            FiniteMDPGymEnv(P, R, features, **kw)


def test_batch_mismatch_message_names_batch_size():
    P, R, features, kw = _bad("P_batch")
    with pytest.raises(ValueError, match=r"^P: leading dims \(3,\).*batch_size=\(4,\)"):
        FiniteMDPEnv(P, R, features, **kw)


def test_gym_bad_construction():
    with pytest.raises(ValueError, match=r"^task:"):
        FiniteMDPGymEnv()
    with pytest.raises(ValueError, match=r"^mdp_seed:"):
        FiniteMDPGymEnv(task="kakade_two_state", mdp_seed=0)
    with pytest.raises(ValueError, match=r"^name:"):
        FiniteMDPGymEnv(task="no_such_task")
    with pytest.raises(ValueError, match=r"^P:"):  # a batch of MDPs is not one chain
        FiniteMDPGymEnv(task="random_mdp", n_states=4, batch_shape=(2,), mdp_seed=0)


# ----- gymnasium ---------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", [i for i in ENV_IDS if not i.endswith("FiniteMDP-v0")])
def test_gymnasium_make(env_id):
    env = gymnasium.make(env_id)
    assert env.spec.max_episode_steps is None  # continuing task: no TimeLimit
    assert "TimeLimit" not in str(env)
    base = env.unwrapped
    assert isinstance(base, FiniteMDPGymEnv)

    def run(seed):
        obs, info = env.reset(seed=seed)
        states, rewards = [info["state"]], []
        env.action_space.seed(seed)
        for _ in range(200):
            obs, r, terminated, truncated, info = env.step(env.action_space.sample())
            assert not terminated and not truncated
            assert env.observation_space.contains(obs)
            assert (obs == base.mdp.features[info["state"]].numpy()).all()
            states.append(info["state"])
            rewards.append(r)
        return states, rewards

    assert run(0) == run(0)
    assert run(0) != run(1)


def test_generic_id_and_registration_idempotent():
    with pytest.raises(ValueError, match=r"^task:"):
        gymnasium.make("torchrl_nsg/FiniteMDP-v0")
    mdp = three_state()
    env = gymnasium.make("torchrl_nsg/FiniteMDP-v0", P=mdp.P, R=mdp.R, features=mdp.features)
    env.reset(seed=0)
    env = gymnasium.make("torchrl_nsg/Torus-v0", n_states=4, mdp_seed=3)
    assert env.unwrapped.n_states == 4
    assert register_envs() == []  # already registered at import; no "Overriding" warning
    assert set(ENV_IDS) <= set(gymnasium.registry)
    assert envs_pkg.register_envs is register_envs


def test_gym_transition_frequencies():
    """The numpy sampler of the gymnasium env matches P (same binomial argument as above)."""
    mdp = three_state()  # has exact zeros
    env = FiniteMDPGymEnv(mdp=mdp)
    env.reset(seed=0)
    S, A, T = 3, 2, 30000
    rng = torch.Generator().manual_seed(0)
    actions = torch.randint(0, A, (T,), generator=rng).tolist()
    N = torch.zeros(S, A, S, dtype=DTYPE)
    s = env._state
    for a in actions:
        _, r, _, _, info = env.step(a)
        assert r == mdp.R[s, a, info["state"]].item()
        N[s, a, info["state"]] += 1
        s = info["state"]
    n = N.sum(-1, keepdim=True)
    assert (n > 100).all()
    assert (N[mdp.P == 0] == 0).all()
    se = (mdp.P * (1 - mdp.P) / n).sqrt()
    assert ((N / n - mdp.P).abs() <= N_SIGMA * se).all()


def test_torchrl_gymenv():
    env = GymEnv("torchrl_nsg/KakadeTwoState-v0", categorical_action_encoding=True)
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(50)
    assert not td["next", "done"].any()
    # one-hot features: the state is the argmax of the observation; kakade's MDP is deterministic
    s = td["observation"].argmax(-1)
    s_next = td["next", "observation"].argmax(-1)
    mdp = kakade_two_state()
    expected = mdp.R[s, td["action"], s_next].to(td["next", "reward"].dtype)
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), expected)
    assert (mdp.P[s, td["action"], s_next] == 1).all()
    # the default (one-hot actions) wrapper works as well
    check_env_specs(GymEnv("torchrl_nsg/ThreeState-v0"))
    # info["state"] through TorchRL's info reader
    env = GymEnv("torchrl_nsg/ThreeState-v0", categorical_action_encoding=True)
    env.set_info_dict_reader(default_info_dict_reader(["state"], spec={"state": Categorical(3)}))
    check_env_specs(env)
    td = env.rollout(20)
    feats = three_state().features
    torch.testing.assert_close(td["next", "observation"], feats[td["next", "state"]])
    torch.testing.assert_close(td["observation"], feats[td["state"]])


def test_env_seed_and_global_seed_do_not_collide():
    """FiniteMDPEnv(seed=k) beside torch.manual_seed(k): the env's transition uniforms and the
    policy's action uniforms must be different streams, else π(a|s) is sampled as 0/1. With 4000
    chains × 20 steps (~40 000 draws per state) the binomial s.e. is < 0.005; allow 0.03."""
    from torchrl_nsg.envs import kakade_two_state
    from torchrl_nsg.modules import SigmoidPolicy

    m = kakade_two_state()
    env = FiniteMDPEnv.from_mdp(m, batch_size=(4000,), seed=3)
    torch.manual_seed(3)
    theta = torch.tensor([0.3, -1.0], dtype=torch.float64)
    td = env.rollout(20, SigmoidPolicy(2, theta0=theta))
    for s in (0, 1):
        freq = (td["action"][td["state"] == s] == 0).double().mean()
        assert abs(freq - torch.sigmoid(theta[s])) < 0.03
