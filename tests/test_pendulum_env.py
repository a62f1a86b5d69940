"""Pendulum swing-up (thesis §3.2.5): dynamics, reward, rotations, episodes, specs, gymnasium.

Tolerances. Everything is float64. Closed-form cases (no gravity: constant torque or free rotation)
are polynomials of degree <= 2 in t that RK4 integrates exactly, so they are checked to rounding
(1e-12 after up to 250 steps). The energy bound: RK4 loses a fraction ~(ωh)⁶/72 of the energy of a
small swing per substep (ω = √(g/l) = 3.13 s⁻¹, h = 4 ms: 5.3e-14, i.e. 2.7e-10 over the 5000
substeps of one episode); near the separatrix and in fast rotation it is larger, measured 6.1e-10
and 3.9e-9 (deterministic runs; the module docstring lists the drift for 1, 2, 5, 10 substeps):
1e-8 leaves a factor 2.5 and catches any lower-order integrator or a step error (3e-7 and more).
Against an independent textbook RK4 with h = 1e-4 s, the default h = 4 ms has a global error
C h⁴ (measured 9.9e-10 after 1 s); halving h must divide it by ~16 (asserted in [10, 25]).
"""

from __future__ import annotations

import math
import os

import gymnasium
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Unbounded
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs, step_mdp

import torchrl_nsg.envs  # noqa: F401  (registers the gymnasium ids)
from torchrl_nsg.envs.gym import PENDULUM_ID, register_envs
from torchrl_nsg.envs.pendulum import (
    PendulumSwingUpEnv,
    PendulumSwingUpGymEnv,
    wrap_angle,
)

DTYPE = torch.float64
G = 9.8


def run(env: PendulumSwingUpEnv, torques: torch.Tensor) -> TensorDict:
    """Step ``env`` (already reset/placed) with ``torques[T, *batch, 1]``; stacked next-tds."""
    out = []
    td = TensorDict({}, batch_size=env.batch_size)
    for u in torques:
        td["action"] = u
        nxt = env.step(td)["next"]
        out.append(nxt.clone())
        td = nxt.exclude("reward", "done", "terminated", "truncated")
    return torch.stack(out, 0)


def constant(env: PendulumSwingUpEnv, u: float, steps: int) -> torch.Tensor:
    return torch.full((steps, *env.batch_size, 1), u, dtype=DTYPE)


# ----- specs -------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)], ids=str)
def test_check_env_specs(batch):
    env = PendulumSwingUpEnv(batch_size=batch, seed=0, init_angle_noise=0.1)
    assert env.batch_size == torch.Size(batch)
    assert env.episode_steps == 1000
    check_env_specs(env)
    check_env_specs(env, seed=3)
    td = env.reset()
    assert td["observation"].shape == (*batch, 3)
    assert td["state"].shape == (*batch, 2)
    assert td["rotations"].dtype == torch.int64 and td["step_count"].dtype == torch.int64


def test_float32_and_episode_length():
    env = PendulumSwingUpEnv(batch_size=(2,), dtype=torch.float32, episode_seconds=1.0, seed=0)
    assert env.episode_steps == 50
    check_env_specs(env)
    assert env.reset()["observation"].dtype == torch.float32


# ----- dynamics ----------------------------------------------------------------------------------


def test_energy_drift_frictionless():
    """μ = 0, u = 0: E = ½ m l² ẋ² + m g l cos x is conserved to < 1e-8 relative over 20 s."""
    x0 = torch.tensor([math.pi - 1e-3, math.pi / 2, 0.05, 1e-6, math.pi, math.pi, math.pi])
    sep = 2 * math.sqrt(G)  # separatrix speed at the bottom (reaches the top with zero speed)
    v0 = torch.tensor([0.0, 0.0, 0.0, 0.0, sep - 1e-3, sep + 1e-3, 20.0])
    n = x0.numel()
    env = PendulumSwingUpEnv(batch_size=(n,), friction=0.0, seed=0)
    env.reset()
    env.set_state(x0.to(DTYPE).unsqueeze(-1), v0.to(DTYPE).unsqueeze(-1))
    E0 = 0.5 * env.velocity**2 + G * torch.cos(env.angle)
    traj = run(env, constant(env, 0.0, env.episode_steps))
    x, v = traj["state"][..., :1], traj["state"][..., 1:]
    E = 0.5 * v**2 + G * torch.cos(x)
    drift = ((E - E0) / E0.abs().clamp_min(G)).abs().amax(0).squeeze(-1)
    assert drift.max() < 1e-8, drift
    # the near-separatrix cases stay on their side: one oscillates, the other rotates
    assert traj["rotations"][-1, 4].item() == 0
    assert traj["rotations"][-1, 5].item() >= 1


def reference_rk4(x: float, v: float, torques, p: dict, h: float) -> list[tuple[float, float]]:
    """Textbook RK4 on y = (x, v) (not the env's Nyström form), ``h`` per substep, ZOH torque."""
    m, l, mu, umax, dt = p["mass"], p["length"], p["friction"], p["max_torque"], p["dt"]
    n_sub = round(dt / h)

    def f(x: float, v: float, u: float) -> tuple[float, float]:
        return v, (-mu * v + m * G * l * math.sin(x) + u) / (m * l * l)

    out = []
    for u in torques:
        u = max(-umax, min(umax, u))
        for _ in range(n_sub):
            a1, b1 = f(x, v, u)
            a2, b2 = f(x + h / 2 * a1, v + h / 2 * b1, u)
            a3, b3 = f(x + h / 2 * a2, v + h / 2 * b2, u)
            a4, b4 = f(x + h * a3, v + h * b3, u)
            x, v = x + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4), v + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
        out.append((x, v))
    return out


def test_against_tiny_step_reference():
    """1 s of mixed torques (several clipped) from a perturbed start, with friction."""
    params = {"mass": 1.3, "length": 0.8, "friction": 0.05, "max_torque": 5.0, "dt": 0.02}
    gen = torch.Generator().manual_seed(1)
    torques = (torch.rand(50, generator=gen, dtype=DTYPE) * 16 - 8).tolist()  # ~40% clipped
    ref = torch.tensor(reference_rk4(math.pi - 0.3, 1.0, torques, params, h=1e-4), dtype=DTYPE)
    errs = []
    for substeps in (5, 10):
        env = PendulumSwingUpEnv(substeps=substeps, seed=0, **params)
        env.reset()
        env.set_state(math.pi - 0.3, 1.0)
        traj = run(env, torch.tensor(torques, dtype=DTYPE).reshape(50, 1))
        obs = traj["observation"]  # [50, 3] = [ẋ, sin x, cos x] after every step
        expect = torch.stack((ref[:, 1], torch.sin(ref[:, 0]), torch.cos(ref[:, 0])), -1)
        torch.testing.assert_close(obs, expect, rtol=0, atol=1e-7)
        x, v = env.angle.item(), env.velocity.item()  # unwrapped final state
        errs.append(max(abs(x - ref[-1, 0].item()), abs(v - ref[-1, 1].item())))
    assert errs[0] < 1e-8, errs  # measured 9.9e-10 (5 substeps) and 6.2e-11 (10)
    assert 10 < errs[0] / errs[1] < 25, errs  # fourth order


def test_torque_clipping_exact():
    """No gravity, no friction: from rest ẋ(Δt) = ũ Δt/(m l²), x = π + ½ ũ Δt²/(m l²)."""
    u = torch.tensor([[100.0], [-7.0], [3.0], [-5.0], [0.0]], dtype=DTYPE)
    env = PendulumSwingUpEnv(batch_size=(5,), gravity=0.0, friction=0.0, mass=2.0, length=0.5)
    env.reset()
    nxt = env.step(TensorDict({"action": u}, batch_size=(5,)))["next"]
    u_clip = torch.tensor([5.0, -5.0, 3.0, -5.0, 0.0], dtype=DTYPE).unsqueeze(-1)
    inertia, dt = 2.0 * 0.25, 0.02
    torch.testing.assert_close(nxt["observation"][:, :1], u_clip * dt / inertia, rtol=0, atol=1e-14)
    torch.testing.assert_close(
        env.angle, math.pi + 0.5 * u_clip * dt**2 / inertia, rtol=0, atol=1e-14
    )


def test_reward_at_known_states():
    # upright at rest is an exact equilibrium (sin 0 = 0): reward exactly 1 every step
    env = PendulumSwingUpEnv(seed=0)
    env.reset()
    env.set_state(0.0, 0.0)
    traj = run(env, constant(env, 0.0, 5))
    assert (traj["reward"] == 1.0).all()
    # hanging down at rest: −1 (sin π = 1.2e-16 moves it by ~1e-20)
    env.reset()
    torch.testing.assert_close(
        run(env, constant(env, 0.0, 5))["reward"], torch.full((5, 1), -1.0, dtype=DTYPE)
    )
    # free rotation (no gravity/friction): x = x0 + v t exactly; both velocity scales
    for vs in (50 * math.pi, 5 * math.pi):
        env = PendulumSwingUpEnv(gravity=0.0, friction=0.0, velocity_scale=vs)
        env.reset()
        env.set_state(0.3, 10.0)
        traj = run(env, constant(env, 0.0, 20))
        t = 0.02 * torch.arange(1, 21, dtype=DTYPE).unsqueeze(-1)
        expect = torch.cos(0.3 + 10.0 * t) - (10.0 / vs) ** 2
        torch.testing.assert_close(traj["reward"], expect, rtol=0, atol=1e-12)
        obs = traj["observation"]
        torch.testing.assert_close(obs[:, 1:2], torch.sin(0.3 + 10.0 * t), rtol=0, atol=1e-12)
        torch.testing.assert_close(obs[:, 0:1], torch.full_like(t, 10.0), rtol=0, atol=1e-12)
        # the state's angle is wrapped to (−π, π]
        torch.testing.assert_close(
            traj["state"][:, :1], wrap_angle(0.3 + 10.0 * t), rtol=0, atol=1e-12
        )
        assert (traj["state"][:, 0].abs() <= math.pi).all()
    ends = wrap_angle(torch.tensor([math.pi, -math.pi, 0.5, -0.5, 7.0], dtype=DTYPE))
    assert ends.tolist() == [math.pi, math.pi, 0.5, -0.5, 7.0 - 2 * math.pi]


# ----- rotations ---------------------------------------------------------------------------------


def test_rotations_continuous_spin_both_directions():
    """Free rotation at ±1.01 turns/s: after n steps ⌊1.01·0.02·n⌋ turns (never an exact hit)."""
    w = 2 * math.pi * 1.01
    env = PendulumSwingUpEnv(batch_size=(2,), gravity=0.0, friction=0.0)
    env.reset()
    env.set_state(math.pi, torch.tensor([[w], [-w]], dtype=DTYPE))
    traj = run(env, constant(env, 0.0, 1000))
    n = torch.arange(1, 1001)
    expect = torch.floor(1.01 * 0.02 * n.to(DTYPE)).to(torch.int64)
    assert (traj["rotations"][:, 0, 0] == expect).all()
    assert (traj["rotations"][:, 1, 0] == expect).all()
    assert traj["rotations"][-1].tolist() == [[20], [20]]


def test_rotations_reversal():
    """No gravity, torque −5 against ẋ₀ = 3π: x − π = 3πt − 2.5t² goes +1.41 turns, back through
    0 at t = 3.77 s and on to −2.45 turns at t = 5 s: lines +1, 0, −1, −2 are reached, 4 turns."""
    env = PendulumSwingUpEnv(gravity=0.0, friction=0.0)
    env.reset()
    env.set_state(math.pi, 3 * math.pi)
    traj = run(env, constant(env, -5.0, 250))
    rot = traj["rotations"][:, 0]
    assert rot[74].item() == 1  # t = 1.5 s: +1.35 turns
    assert rot[174].item() == 1  # t = 3.5 s: back to +0.38 turns, not yet at the start line
    assert rot[199].item() == 2  # t = 4.0 s: −0.37 turns (went back over the top)
    assert rot[-1].item() == 4  # t = 5.0 s: −2.45 turns
    assert (rot.diff() >= 0).all()


def test_rotations_swing_over_the_top_or_not():
    """Frictionless, from the bottom just below/above the separatrix speed 2√g: the first swings
    up to within 1e-3 of the top and back for the whole episode (0 rotations); the second goes
    over and falls down the far side (1 rotation when it first reaches the next bottom, then one
    per turn: rotations = ⌊|x − π|/2π⌋ for a motion in one direction)."""
    sep = 2 * math.sqrt(G)
    env = PendulumSwingUpEnv(batch_size=(2,), friction=0.0)
    env.reset()
    env.set_state(math.pi, torch.tensor([[sep * 0.9999], [sep * 1.0001]], dtype=DTYPE))
    rots, turns = [], []
    for u in constant(env, 0.0, 1000):
        td = env.step(TensorDict({"action": u}, batch_size=(2,)))["next"]
        rots.append(td["rotations"][:, 0])
        turns.append(torch.floor((env.angle[:, 0] - math.pi).abs() / (2 * math.pi)))
    rots, turns = torch.stack(rots), torch.stack(turns).to(torch.int64)
    assert (rots[:, 0] == 0).all()
    assert (rots[:, 1] == turns[:, 1]).all()
    assert rots[-1, 1].item() >= 2


# ----- episodes, resets, seeding -----------------------------------------------------------------


def test_truncation_at_episode_end_and_reset():
    env = PendulumSwingUpEnv(batch_size=(2,), seed=0)
    gen = torch.Generator().manual_seed(0)
    policy_u = torch.randn(1001, 2, 1, generator=gen, dtype=DTYPE) * 3
    it = iter(policy_u)

    def policy(td):
        td["action"] = next(it)
        return td

    ro = env.rollout(1001, policy, break_when_any_done=False)  # [2, 1001]: time is the last dim
    assert ro.batch_size == (2, 1001)
    done = ro["next", "done"][..., 0].T
    assert (ro["next", "truncated"][..., 0].T == done).all()
    assert not ro["next", "terminated"].any()
    assert done[999].all() and not done[:999].any() and not done[1000].any()
    assert (ro["next", "step_count"][:, 999] == 1000).all()
    # step 1000 started from a fresh reset: hanging down at rest, counters 0
    assert (ro["step_count"][:, 1000] == 0).all() and (ro["rotations"][:, 1000] == 0).all()
    torch.testing.assert_close(
        ro["state"][:, 1000], torch.tensor([[math.pi, 0.0]] * 2, dtype=DTYPE), rtol=0, atol=0
    )
    # stepping past the end without a reset is refused
    env.reset()
    env.set_state(0.0, 0.0)
    td = TensorDict({"action": torch.zeros(2, 1, dtype=DTYPE)}, batch_size=(2,))
    for _ in range(1000):
        env.step(td)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(td)


def test_partial_reset_keeps_the_others():
    env = PendulumSwingUpEnv(batch_size=(3,), seed=0, init_velocity_noise=0.5)
    env.reset()
    u = torch.tensor([[5.0], [-5.0], [2.0]], dtype=DTYPE)
    traj = run(env, u.expand(30, 3, 1))
    before = traj[-1]
    mask = torch.tensor([[True], [False], [True]])
    # as in a rollout, the reset tensordict carries the current entries (TorchRL fills the kept
    # pendulums' entries from it and pads missing keys with 0)
    td = before.exclude("reward", "done", "terminated", "truncated")
    td["_reset"] = mask
    td = env.reset(td)
    assert env.velocity[1].item() == before["state"][1, 1].item()
    assert td["step_count"].squeeze(-1).tolist() == [0, 30, 0]
    assert td["state"][1].tolist() == before["state"][1].tolist()
    assert td["observation"][1].tolist() == before["observation"][1].tolist()
    assert td["state"][[0, 2], 0].tolist() == [math.pi, math.pi]  # no angle noise
    assert (td["state"][[0, 2], 1].abs() <= 0.5).all()
    assert not td["done"].any()
    # the kept pendulum continues exactly as it would have without the reset
    env2 = PendulumSwingUpEnv(batch_size=(3,), seed=0, init_velocity_noise=0.5)
    env2.reset()
    ref = run(env2, u.expand(40, 3, 1))
    cont = run(env, u.expand(10, 3, 1))
    assert cont["state"][-1, 1].tolist() == ref["state"][-1, 1].tolist()


def test_seeding_reproducible():
    def starts(seed, resets=3):
        env = PendulumSwingUpEnv(
            batch_size=(4,), seed=seed, init_angle_noise=0.1, init_velocity_noise=0.2
        )
        return torch.stack([env.reset()["state"] for _ in range(resets)])

    a, b, c = starts(7), starts(7), starts(8)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.equal(a[0], a[1])  # every reset draws anew
    assert (wrap_angle(a[..., 0] - math.pi).abs() <= 0.1).all() and (a[..., 1].abs() <= 0.2).all()
    env = PendulumSwingUpEnv(batch_size=(4,), init_angle_noise=0.1, init_velocity_noise=0.2)
    env.set_seed(7)
    assert torch.equal(env.reset()["state"], a[0])
    # without noise the start is exactly hanging down at rest whatever the seed
    zero = PendulumSwingUpEnv(batch_size=(2,), seed=5).reset()["state"]
    assert zero.tolist() == [[math.pi, 0.0]] * 2


# ----- bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"mass": -1.0}, "mass"),
        ({"length": 0.0}, "length"),
        ({"gravity": -9.8}, "gravity"),
        ({"friction": -0.1}, "friction"),
        ({"max_torque": 0.0}, "max_torque"),
        ({"max_torque": float("nan")}, "max_torque"),
        ({"dt": 0.0}, "dt"),
        ({"dt": -0.02}, "dt"),
        ({"episode_seconds": 0.0}, "episode_seconds"),
        ({"episode_seconds": 1.005}, "episode_seconds"),
        ({"substeps": 0}, "substeps"),
        ({"substeps": 2.5}, "substeps"),
        ({"velocity_scale": 0.0}, "velocity_scale"),
        ({"init_angle_noise": -0.1}, "init_angle_noise"),
        ({"init_velocity_noise": float("inf")}, "init_velocity_noise"),
        ({"dtype": torch.int64}, "dtype"),
        ({"batch_size": (2, 0)}, "batch_size"),
    ],
)
def test_bad_arguments(kwargs, field):
    with pytest.raises(ValueError, match=rf"^{field}:"):
        PendulumSwingUpEnv(**kwargs)
    if field not in ("dtype", "batch_size"):
        with pytest.raises(ValueError, match=rf"^{field}:"):
            PendulumSwingUpGymEnv(**kwargs)


def test_bad_actions():
    env = PendulumSwingUpEnv(batch_size=(3,), seed=0)
    env.reset()
    for shape in [(3,), (3, 2), (1, 1)]:
        with pytest.raises(ValueError, match=r"^action:"):
            env._step(TensorDict({"action": torch.zeros(shape, dtype=DTYPE)}, batch_size=()))
    with pytest.raises(ValueError, match=r"^action:"):
        u = torch.tensor([[0.0], [float("nan")], [1.0]], dtype=DTYPE)
        env.step(TensorDict({"action": u}, batch_size=(3,)))
    with pytest.raises(RuntimeError, match="reset"):
        PendulumSwingUpEnv(seed=0).step(TensorDict({"action": torch.zeros(1)}, batch_size=()))
    # a float32 torque is accepted (converted to the env's dtype)
    env.step(TensorDict({"action": torch.ones(3, 1)}, batch_size=(3,)))


# ----- gymnasium ---------------------------------------------------------------------------------


def test_gym_env_matches_batched_env():
    """Same torques through torchrl's GymEnv wrapper and through PendulumSwingUpEnv: 1e-12."""
    gen = torch.Generator().manual_seed(3)
    torques = torch.randn(60, 1, generator=gen, dtype=DTYPE) * 6
    genv = GymEnv(PENDULUM_ID)
    # GymEnv reads gymnasium's Python-float reward as float32 by default; ask for float64
    genv.reward_spec = Unbounded(shape=(1,), dtype=DTYPE)
    td = genv.reset()
    torch.testing.assert_close(
        td["observation"], torch.tensor([0.0, math.sin(math.pi), -1.0], dtype=DTYPE)
    )
    env = PendulumSwingUpEnv(seed=0)
    env.reset()
    ours = run(env, torques)
    for t in range(len(torques)):
        td["action"] = torques[t]
        nxt = genv.step(td)["next"]
        torch.testing.assert_close(nxt["observation"], ours["observation"][t], rtol=0, atol=1e-12)
        torch.testing.assert_close(nxt["reward"], ours["reward"][t], rtol=0, atol=1e-12)
        assert not nxt["done"].item() and not nxt["truncated"].item()
        td = nxt


def test_gymnasium_episode_truncates():
    env = gymnasium.make(PENDULUM_ID, episode_seconds=2.0, init_angle_noise=0.05)
    assert env.spec.max_episode_steps is None and "TimeLimit" not in str(env)
    base = env.unwrapped
    assert isinstance(base, PendulumSwingUpGymEnv) and base.episode_steps == 100
    obs, info = env.reset(seed=0)
    obs2, _ = env.reset(seed=0)
    assert np.array_equal(obs, obs2) and math.pi - abs(info["state"][0]) <= 0.05
    for t in range(100):
        obs, r, terminated, truncated, info = env.step(np.array([5.0]))
        assert not terminated and truncated == (t == 99)
        assert env.observation_space.contains(obs)
        assert abs(r - (obs[2] - (obs[0] / (50 * math.pi)) ** 2)) < 1e-15
    assert info["step_count"] == 100
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0]))
    assert PENDULUM_ID in gymnasium.registry and PENDULUM_ID not in register_envs()


# ----- fused step kernel and the tensor fast path ------------------------------------------------


def previous_step(env: PendulumSwingUpEnv, x, v, k, rot, steps, u):
    """The env's step arithmetic as it was before the fused kernel (kept verbatim as the
    reference): out-of-place RK4 in Nyström form, rotation count, observation, reward."""
    p = env.params
    h, a_s, a_v = p.h, p.a_sin, p.a_vel
    hh, h22, h24, h26, h6 = h / 2, h * h / 2, h * h / 4, h * h / 6, h / 6
    avhh, avh = a_v * hh, a_v * h
    w = torch.clamp(u, -p.max_torque, p.max_torque) * p.a_u
    add, sin = torch.add, torch.sin
    for _ in range(p.substeps):
        c = add(w, v, alpha=-a_v)
        k1 = add(c, sin(x), alpha=a_s)
        x2 = add(x, v, alpha=hh)
        k2 = add(c, sin(x2), alpha=a_s).add_(k1, alpha=-avhh)
        k3 = add(c, sin(add(x2, k1, alpha=h24)), alpha=a_s).add_(k2, alpha=-avhh)
        xh = add(x, v, alpha=h)
        k4 = add(c, sin(add(xh, k2, alpha=h22)), alpha=a_s).add_(k3, alpha=-avh)
        s23 = k2 + k3
        v = add(v, add(k1, s23, alpha=2.0).add_(k4), alpha=h6)
        x = add(xh, s23.add_(k1), alpha=h26)
    b = (x - math.pi) * (1.0 / (2 * math.pi))
    k_new = torch.clamp(k, torch.floor(b), torch.ceil(b))
    rot = rot + (k_new - k).abs().to(torch.int64)
    c = torch.cos(x)
    obs = torch.cat((v, torch.sin(x), c), -1)
    reward = c - (v * (1.0 / p.velocity_scale)).square()
    return x, v, k_new, rot, steps + 1, obs, reward


COMPILE_TESTS = os.environ.get("TORCHRL_NSG_TEST_COMPILE") == "1"


@pytest.mark.parametrize(
    "compile",
    [
        False,
        pytest.param(
            True,
            marks=[
                pytest.mark.skipif(
                    not COMPILE_TESTS,
                    reason="compiles with inductor (~20 s): TORCHRL_NSG_TEST_COMPILE=1",
                ),
                # importing inductor triggers torch.jit's own deprecation warning
                pytest.mark.filterwarnings("ignore::DeprecationWarning:torch.*"),
            ],
        ),
    ],
    ids=["eager", "compiled"],
)
def test_fused_kernel_matches_previous_implementation(compile):
    """1000 steps of 7 pendulums (random starts, ~45% of the torques clipped, two of them
    spinning) through step_tensors against :func:`previous_step`. Tolerance 1e-12: the eager
    kernel evaluates the same ops in the same order (measured: identical bits); the compiled C++
    kernel rounds a few ops differently (gcc's contractions), which the spinning pendulums
    amplify to 2.8e-13 here (measured); a wrong constant or a lost substep is ≥ 1e-9."""
    n = 7
    env = PendulumSwingUpEnv(
        batch_size=(n,), seed=2, init_angle_noise=1.0, init_velocity_noise=2.0, compile=compile
    )
    env.reset_tensors()
    v0 = env.velocity.clone()
    v0[:2] = torch.tensor([[9.0], [-9.0]], dtype=DTYPE)  # spinning
    env.set_state(env.angle, v0)
    state = (env.angle, env.velocity, env._k, env._rot, env._steps)
    gen = torch.Generator().manual_seed(4)
    torques = torch.randn(1000, n, 1, generator=gen, dtype=DTYPE) * 8
    assert 0.4 < float((torques.abs() > 5).to(DTYPE).mean()) < 0.6
    err = 0.0
    for t in range(1000):
        obs, reward, done, terminated = env.step_tensors(torques[t])
        *state, obs_ref, reward_ref = previous_step(env, *state, torques[t])
        err = max(
            err,
            float((env.angle - state[0]).abs().max()),
            float((env.velocity - state[1]).abs().max()),
            float((obs - obs_ref).abs().max()),
            float((reward - reward_ref[:, 0]).abs().max()),
        )
        assert torch.equal(env._rot, state[3]) and torch.equal(env._steps, state[4])
        assert terminated is None and bool(done.any()) == (t == 999)
    print(f"max deviation from the previous implementation: {err:.1e}")
    assert err < 1e-12, err
    assert int(state[3][:2].min()) >= 10  # the spinning ones did turn (19 and 20)


def run_tensors_and_torchrl(n: int, steps: int, seed: int = 5):
    """The same torques and reset masks through (a) ``step_tensors``/``reset_tensors`` and
    (b) ``env.step`` + ``step_mdp`` + ``env.reset(td with _reset)``; yields both per step."""
    kw = dict(batch_size=(n,), seed=seed, init_angle_noise=0.2, init_velocity_noise=0.5)
    a, b = PendulumSwingUpEnv(**kw), PendulumSwingUpEnv(**kw)
    gen = torch.Generator().manual_seed(seed)
    obs_a = a.reset_tensors()
    td = b.reset()
    assert torch.equal(obs_a, td["observation"])
    for t in range(steps):
        u = torch.randn(n, 1, generator=gen, dtype=DTYPE) * 6
        # every 97 steps a random subset of pendulums 2.. restarts early (partial resets);
        # pendulums 0 and 1 only at their truncations
        early = (torch.rand(n, generator=gen) < 0.5) & (torch.arange(n) >= 2) & (t % 97 == 96)
        obs_a, r_a, done_a, _ = a.step_tensors(u if t % 2 else u[:, 0])  # both action shapes
        td["action"] = u
        td = b.step(td)
        nxt = td["next"]
        yield t, (obs_a, r_a, done_a), (nxt["observation"], nxt["reward"][:, 0], nxt["done"][:, 0])
        td = step_mdp(td)
        mask = done_a | early
        if bool(mask.any()):
            obs_a = a.reset_tensors(mask)
            td["_reset"] = mask.unsqueeze(-1)
            td = b.reset(td)
            assert torch.equal(obs_a, td["observation"])
        for name in ("_x", "_v", "_k", "_rot", "_steps"):
            assert torch.equal(getattr(a, name), getattr(b, name)), (t, name)


def test_step_tensors_equals_step_and_step_mdp_bit_for_bit():
    """2500 steps of 4 pendulums: pendulums 0, 1 truncate at steps 1000 and 2000, pendulums 2, 3
    also restart early at random (noisy starts: the reset draws must match too); every output
    and state tensor is identical."""
    done_at = []
    for t, (obs, r, done), (obs_b, r_b, done_b) in run_tensors_and_torchrl(4, 2500):
        assert torch.equal(obs, obs_b) and torch.equal(r, r_b) and torch.equal(done, done_b), t
        assert r.shape == (4,) and done.shape == (4,) and done.dtype == torch.bool
        done_at += [(t, i) for i in done.nonzero()[:, 0].tolist()]
    assert [(t, i) for t, i in done_at if i < 2] == [(999, 0), (999, 1), (1999, 0), (1999, 1)]


def test_step_tensors_shapes_and_checks():
    env = PendulumSwingUpEnv(batch_size=(2, 3), seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step_tensors(torch.zeros(2, 3))
    obs = env.reset_tensors()
    assert obs.shape == (2, 3, 3)
    obs, r, done, term = env.step_tensors(torch.ones(2, 3, dtype=torch.float32))
    assert obs.shape == (2, 3, 3) and r.shape == (2, 3) and done.shape == (2, 3) and term is None
    for shape in [(3,), (2, 3, 2), (6, 1)]:
        with pytest.raises(ValueError, match=r"^action:"):
            env.step_tensors(torch.zeros(shape, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"^action:"):
        env.step_tensors(torch.full((2, 3), float("nan"), dtype=DTYPE))
    for mask in [torch.ones(3, dtype=torch.bool), torch.ones(2, 3), [[True] * 3] * 2]:
        with pytest.raises(ValueError, match=r"^mask:"):
            env.reset_tensors(mask)
    # a partial reset keeps the others' state and counters
    x = env.angle.clone()
    mask = torch.tensor([[True, False, False], [False, False, True]])
    env.reset_tensors(mask)
    assert env.angle[mask].tolist() == [[math.pi]] * 2 and torch.equal(env.angle[~mask], x[~mask])
    assert env._steps[..., 0].tolist() == [[0, 1, 1], [1, 1, 0]]
    # past the episode end: refused with validate, as step()
    short = PendulumSwingUpEnv(episode_seconds=0.04, seed=0)
    short.reset_tensors()
    assert short.step_tensors(torch.zeros(1))[2].tolist() is False
    assert short.step_tensors(torch.zeros(1))[2].tolist() is True
    with pytest.raises(RuntimeError, match="reset"):
        short.step_tensors(torch.zeros(1))
    # compile=True (TorchRL's EnvBase keyword) swaps in the compiled kernel, eager() undoes it
    # (no step: that would compile)
    env = PendulumSwingUpEnv(compile=True)
    assert env.kernel_compiled and not env.eager().kernel_compiled
    assert not PendulumSwingUpEnv().kernel_compiled


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_velocity_scale_per_pendulum(dtype):
    """One velocity scale per pendulum (both readings, 50π and 5π, in one batch): each
    pendulum's trajectory and reward are bit for bit those of an env of its scale alone
    (torch.equal; the kernel holds the reciprocals as a tensor: the same products), and a
    sequence of the wrong length or with a bad value is refused naming the field."""
    scales = [50 * math.pi, 5 * math.pi, 5 * math.pi, 50 * math.pi]
    both = PendulumSwingUpEnv(batch_size=(4,), velocity_scale=scales, dtype=dtype, seed=0)
    alone = [
        PendulumSwingUpEnv(batch_size=(4,), velocity_scale=v, dtype=dtype, seed=0)
        for v in (50 * math.pi, 5 * math.pi)
    ]
    assert both.params.velocity_scale == tuple(scales)
    torques = 4.0 * torch.randn(300, 4, 1, generator=torch.Generator().manual_seed(0), dtype=dtype)
    for env in (both, *alone):
        env.reset_tensors()
    rewards = {id(e): [] for e in (both, *alone)}
    for u in torques:
        for env in (both, *alone):
            _obs, r, _done, _ = env.step_tensors(u)
            rewards[id(env)].append(r)
    r_both = torch.stack(rewards[id(both)])
    pick = torch.tensor([0, 1, 1, 0])
    r_alone = torch.stack([torch.stack(rewards[id(e)]) for e in alone])  # [2, T, 4]
    expect = r_alone[pick, :, torch.arange(4)].T  # pendulum i from the env of its scale
    assert torch.equal(r_both, expect)
    # the velocity penalty differs between the readings once the pendulums move
    assert not torch.equal(r_alone[0], r_alone[1])
    # one scale repeated is the scalar env
    same = PendulumSwingUpEnv(batch_size=(2,), velocity_scale=[5 * math.pi] * 2, seed=0)
    assert same.params.velocity_scale == 5 * math.pi
    with pytest.raises(ValueError, match=r"^velocity_scale:"):
        PendulumSwingUpEnv(batch_size=(3,), velocity_scale=scales)
    with pytest.raises(ValueError, match=r"^velocity_scale:"):
        PendulumSwingUpEnv(batch_size=(2,), velocity_scale=[1.0, -1.0])
