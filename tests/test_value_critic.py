"""Linear value critics (TD(λ), LSTD(λ)) against the exact discounted value V_γ.

Setup: a population of 3 learners, each in its own random 4-state MDP (Dirichlet(1) transitions,
N(0, 1) rewards, so every state is visited often) with its own fixed sigmoid policy; one-hot
features, so V_γ is exactly representable and both critics' fixed points are V_γ itself
(LSTD(λ) and TD(λ) share the fixed point for every λ when the features are complete). Each
learner runs 256 chains for 2000 steps (512k transitions per learner).
"""

from __future__ import annotations

import pytest
import torch

from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.exact import discounted
from torchrl_nsg.modules import LSTDLambdaValueCritic, SigmoidPolicy, TDLambdaValueCritic

DTYPE = torch.float64
S, L, N, T, GAMMA = 4, 3, 256, 2000, 0.8


def dirichlet_mdps(n_mdps: int, n_states: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``P, R [n_mdps, S, 2, S]``: rows ~ Dirichlet(1) (ergodic: all entries > 0), R ~ N(0, 1)."""
    g = torch.Generator().manual_seed(seed)
    P = -torch.rand(n_mdps, n_states, 2, n_states, generator=g, dtype=DTYPE).log()
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn(n_mdps, n_states, 2, n_states, generator=g, dtype=DTYPE)
    return P, R


def population_rollout(seed: int, n_chains: int, steps: int):
    """``(policy, exact discounted TensorDict, rollout [L, n_chains, steps])``.

    The env's generator gets a seed different from the global RNG (which the actor samples
    from): equal seeds would draw the same uniforms for actions and transitions.
    """
    P, R = dirichlet_mdps(L, S, seed)
    g = torch.Generator().manual_seed(seed + 1)
    theta = torch.randn(L, S, generator=g, dtype=DTYPE)
    feats = torch.eye(S, dtype=DTYPE)
    policy = SigmoidPolicy(S, population_shape=(L,), theta0=theta)
    with torch.no_grad():
        pi, score = policy.table(feats)
    exact = discounted(P, R, pi, score, GAMMA)
    shape = (L, n_chains, S, 2, S)
    env = FiniteMDPEnv(
        P.unsqueeze(1).expand(shape),
        R.unsqueeze(1).expand(shape),
        feats,
        batch_size=[L, n_chains],
        seed=seed + 1000,
    )
    torch.manual_seed(seed)
    with torch.no_grad():
        td = env.rollout(steps, policy, break_when_any_done=False)
    return policy, exact, td


@pytest.fixture(scope="module")
def data():
    return population_rollout(0, N, T)


def feed_in_chunks(critic, td, chunk: int) -> list[float]:
    """Feed ``td`` in time chunks of ``chunk`` steps; returns v after each chunk."""
    out = []
    for k in range(0, td.batch_size[-1], chunk):
        critic.update(td[..., k : k + chunk])
        out.append(critic.v.clone())
    return out


# Observed on this setup over 5 seeds (3 learners each, max-norm error, |V_γ| ≤ 3.5): after
# 512k transitions per learner LSTD(0) and LSTD(0.7) ≤ 0.018; after the first 32k ~0.03-0.05
# (error ∝ 1/√n). TD with a constant α_v = 0.1 stalls at a noise floor (it scales like
# √(α_v / N)): final errors ≤ 0.12 (λ = 0.7 is the noisier: the effective step is
# α_v/(1 − γλ)). Tolerances are ~2.5× / ~1.7× the worst observed; a wrong fixed point (an
# off-by-one reward index, a missing γ) moves V by O(1).
LSTD_TOL = 0.05
TD_TOL = 0.2


@pytest.mark.parametrize("lam", [0.0, 0.7])
def test_lstd_converges_to_exact_value(data, lam):
    _, exact, td = data
    critic = LSTDLambdaValueCritic(S, gamma=GAMMA, lam=lam, population_shape=(L,))
    vs = feed_in_chunks(critic, td, T // 16)
    errs = [(v - exact["value"]).abs().max().item() for v in vs]
    assert errs[-1] < LSTD_TOL, errs
    # consistent estimator: 16x the data, ~4x smaller error (asserted: at least 1.5x)
    assert errs[-1] < errs[0] / 1.5, errs


@pytest.mark.parametrize("lam", [0.0, 0.7])
def test_td_lambda_converges_to_exact_value(data, lam):
    _, exact, td = data
    critic = TDLambdaValueCritic(S, alpha_v=0.1, gamma=GAMMA, lam=lam, population_shape=(L,))
    critic.update(td)
    err = (critic.v - exact["value"]).abs().max().item()
    assert err < TD_TOL, err


def small_slice(seed: int = 3, steps: int = 40):
    return population_rollout(seed, 4, steps)


def _state(module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


def assert_same_state(a, b, atol: float = 1e-12) -> None:
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].shape == sb[k].shape, k
        torch.testing.assert_close(sa[k], sb[k], atol=atol, rtol=0, msg=k)


CRITICS = {
    "td": lambda **kw: TDLambdaValueCritic(S, alpha_v=0.3, gamma=GAMMA, lam=0.6, **kw),
    "lstd": lambda **kw: LSTDLambdaValueCritic(S, gamma=GAMMA, lam=0.6, beta=0.95, **kw),
    "lstd_step": lambda **kw: LSTDLambdaValueCritic(
        S, gamma=GAMMA, lam=0.6, beta=0.95, solve="step", **kw
    ),
}


@pytest.mark.parametrize("name", sorted(CRITICS))
def test_batched_equals_stepwise(name):
    """T steps in one slice == T slices of one step (same state; same TD errors except for
    LSTD with ``solve="update"``, whose v, by design, changes only at the end of an update)."""
    _, _, td = small_slice()
    whole, steps = CRITICS[name](population_shape=(L,)), CRITICS[name](population_shape=(L,))
    d_whole = whole.update(td)
    d_steps = torch.cat([steps.update(td[..., t : t + 1]) for t in range(td.batch_size[-1])], -1)
    if name != "lstd":
        torch.testing.assert_close(d_whole, d_steps, atol=1e-12, rtol=0)
    assert_same_state(whole, steps)
    assert int(whole.steps) == td.batch_size[-1]


@pytest.mark.parametrize("name", sorted(CRITICS))
def test_population_matches_single_learners(name):
    """Learner i of a population == a single learner (population ``()``) fed learner i's data;
    a population of one (shape ``(1,)``) == the single learner."""
    _, _, td = small_slice()
    pop = CRITICS[name](population_shape=(L,))
    pop.update(td)
    for i in range(L):
        single, one = CRITICS[name](), CRITICS[name](population_shape=(1,))
        single.update(td[i])
        one.update(td[i : i + 1])
        torch.testing.assert_close(single.v, pop.v[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(one.v[0], single.v, atol=1e-12, rtol=0)
        torch.testing.assert_close(single.z, pop.z[i], atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", sorted(CRITICS))
def test_state_dict_resume(name):
    """Saving after half the slice and loading into a fresh critic (whose trace has no chain
    dims yet) continues exactly like the uninterrupted run."""
    _, _, td = small_slice()
    ref = CRITICS[name](population_shape=(L,))
    ref.update(td)
    first = CRITICS[name](population_shape=(L,))
    first.update(td[..., :20])
    resumed = CRITICS[name](population_shape=(L,))
    resumed.load_state_dict(first.state_dict())
    resumed.update(td[..., 20:])
    assert_same_state(ref, resumed)


def test_frozen_critic_only_reports_td_errors():
    _, exact, td = small_slice()
    v = exact["value"]
    critic = TDLambdaValueCritic(
        S, alpha_v=0.5, gamma=GAMMA, population_shape=(L,), v0=v, frozen=True
    )
    delta = critic.update(td)
    torch.testing.assert_close(critic.v, v, atol=0, rtol=0)
    # δ = r + γV(s') − V(s) by hand, from the integer states
    vs = torch.gather(v.unsqueeze(1).expand(L, 4, S), 2, td["state"])
    vn = torch.gather(v.unsqueeze(1).expand(L, 4, S), 2, td["next", "state"])
    ref = td["next", "reward"].squeeze(-1) + GAMMA * vn - vs
    torch.testing.assert_close(delta, ref, atol=1e-12, rtol=0)
    torch.testing.assert_close(
        critic.td_error(td["observation"], td["next", "observation"], td["next", "reward"]),
        ref,
        atol=1e-12,
        rtol=0,
    )


def test_lstd_ridge_keeps_unvisited_states_at_zero():
    """Before a state is visited A is singular; the ridge keeps the solve defined and the
    unvisited state's value at 0 (no NaN)."""
    critic = LSTDLambdaValueCritic(3, gamma=0.5)
    obs = torch.eye(3, dtype=DTYPE)[[0, 1, 0, 1]].unsqueeze(0)  # states 0,1 only: [1, 4, 3]
    nxt = torch.eye(3, dtype=DTYPE)[[1, 0, 1, 0]].unsqueeze(0)
    from tensordict import TensorDict

    td = TensorDict(
        {"observation": obs, "next": {"observation": nxt, "reward": torch.ones(1, 4, 1)}},
        batch_size=[1, 4],
    )
    critic.update(td)
    assert torch.isfinite(critic.v).all()
    assert critic.v[2].item() == 0.0
    assert not bool(critic.solve_failed)
    # V(0) = V(1) = 1 / (1 − γ) = 2 for a reward of 1 on every step, up to the ridge 1e-8/n
    torch.testing.assert_close(critic.v[:2], torch.full((2,), 2.0, dtype=DTYPE), atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(lam=-0.1), "lam"),
        (dict(lam=1.5), "lam"),
        (dict(gamma=1.0), "gamma"),
        (dict(gamma=-0.2), "gamma"),
        (dict(alpha_v=0.0), "alpha_v"),
        (dict(alpha_v=-1.0), "alpha_v"),
        (dict(n_features=0), "n_features"),
        (dict(population_shape=(0,)), "population_shape"),
        (dict(v0=torch.zeros(5)), "v0"),
    ],
)
def test_td_bad_arguments(kwargs, field):
    args = dict(n_features=S, alpha_v=0.1, gamma=0.9) | kwargs
    with pytest.raises(ValueError, match=f"^{field}"):
        TDLambdaValueCritic(args.pop("n_features"), **args)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(beta=1.1), "beta"),
        (dict(beta=-0.1), "beta"),
        (dict(ridge=-1.0), "ridge"),
        (dict(solve="never"), "solve"),
        (dict(lam=2.0), "lam"),
    ],
)
def test_lstd_bad_arguments(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        LSTDLambdaValueCritic(S, gamma=0.9, **kwargs)


def test_bad_inputs_name_the_field():
    _, _, td = small_slice(steps=3)
    critic = TDLambdaValueCritic(S, alpha_v=0.1, gamma=GAMMA, population_shape=(2,))
    with pytest.raises(ValueError, match=r"^observation"):
        critic.update(td)  # population 3 in the data, 2 in the critic
    critic = TDLambdaValueCritic(S, alpha_v=0.1, gamma=GAMMA, population_shape=(L,))
    critic.update(td)
    with pytest.raises(ValueError, match=r"^observation: the chain shape changed"):
        critic.update(td[:, :2])
    critic.reset_traces()
    critic.update(td[:, :2])  # allowed after a reset
    with pytest.raises(ValueError, match=r"^reward"):
        critic.td_error(td["observation"], td["next", "observation"], torch.zeros(L, 4, 3, 2))
