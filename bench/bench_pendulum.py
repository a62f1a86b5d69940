"""Pendulum step cost (PendulumSwingUpEnv, thesis §3.2.5): the TorchRL path, the tensor fast path
eager and compiled, a bare-torch loop; and the fig 3.7 NTD learner's env + policy part.

Part 1, env steps (torques from a fixed random table, no policy; about a third clipped), per N:

* ``step+step_mdp`` — ``env.step(td)`` + ``torchrl.envs.utils.step_mdp`` (EnvBase bookkeeping, a
  TensorDict per step) with the fused eager kernel;
* ``step+step_mdp unfused`` — the same with the kernel without its workspace (every op allocates
  its result: the arithmetic the env ran before the fused kernel, same ops, same bits);
* ``step_tensors`` — ``env.step_tensors(u)`` eager (``validate=True``: one host sync per step);
* ``step_tensors novalid`` — the same with ``validate=False`` (what a runner that checks θ, not
  every torque, would use);
* ``step_tensors compiled`` — ``env.compile()`` (inductor; compile time reported separately);
* ``bare torch`` — the same math (clip, 5 RK4 substeps in Nyström form, rotation count,
  observation, reward) as a plain loop of torch ops written here: the floor of eager torch.

Part 2, fig 3.7's NTD learner (``conf/fig3_7.yaml``, population of ``--learners`` = 30, after
the warm-up, i.e. with policy updates), cost per step:

* ``learner run_online`` — the pendulum runner's step now (``run_online`` + the divergence
  hook of ``train_setting``);
* ``learner today`` — the step before the runner, kept in this file as the reference
  (``env.step(policy(td))``, ``NTDLoss``, SGD with per-learner α_θ, divergence checks,
  ``step_mdp``): the figure's cost today, episodes/s = 1 / (1000 · step);
* ``env+policy today`` — ``policy(td)`` + ``env.step`` + ``step_mdp`` + ``policy.score`` (the
  sampling, the env and the score the loss computes): the part the new pieces replace;
* ``env+policy fast`` — ``policy.sample_with_score(obs)`` + ``env.step_tensors(action)`` (and a
  ``reset_tensors`` at the episode end), eager and with the compiled env.

The projected learner step is ``learner today − env+policy today + env+policy fast``: it assumes
the estimator and θ update cost what they cost today (the fast runner replaces those too).
Loops and sizes are interleaved in every repeat; medians over repeats. Usage:
``OMP_NUM_THREADS=1 python bench/bench_pendulum.py --steps 300 --repeats 5 --threads 1``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable

import torch
from torchrl.envs.utils import step_mdp

from torchrl_nsg.envs.pendulum import PendulumParams, PendulumSwingUpEnv, pendulum_step_fn

DTYPE = torch.float64


def torque_table(n: int, seed: int = 0) -> torch.Tensor:
    """64 random torque vectors ``[64, n, 1]`` (about a third beyond ±u_max), reused in turn."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn((64, n, 1), generator=g, dtype=DTYPE) * 4.0


def make(n: int, episode_seconds: float, **kw) -> PendulumSwingUpEnv:
    return PendulumSwingUpEnv(batch_size=(n,), episode_seconds=episode_seconds, seed=0, **kw)


# ----- part 1: env loops ------------------------------------------------------------------------


def loop_step_mdp(env, torques, steps: int) -> None:
    td = env.reset()
    for t in range(steps):
        td["action"] = torques[t % 64]
        td = step_mdp(env.step(td))


def loop_step_tensors(env, torques, steps: int) -> None:
    env.reset_tensors()
    for t in range(steps):
        env.step_tensors(torques[t % 64])


def bare_loop(p: PendulumParams, torques: torch.Tensor, steps: int) -> None:
    """The env's step as a plain loop of torch ops (no env object, no checks)."""
    n = torques.shape[1]
    x = torch.full((n, 1), math.pi, dtype=DTYPE)
    v = torch.zeros(n, 1, dtype=DTYPE)
    k = torch.zeros(n, 1, dtype=DTYPE)
    rot = torch.zeros(n, 1, dtype=torch.int64)
    h, g, mu = p.h, p.a_sin, p.a_vel
    for t in range(steps):
        w = torques[t % 64].clamp(-p.max_torque, p.max_torque)
        for _ in range(p.substeps):
            c = w - mu * v
            k1 = c + g * torch.sin(x)
            x2 = x + h / 2 * v
            k2 = c + g * torch.sin(x2) - mu * h / 2 * k1
            k3 = c + g * torch.sin(x2 + h * h / 4 * k1) - mu * h / 2 * k2
            xh = x + h * v
            k4 = c + g * torch.sin(xh + h * h / 2 * k2) - mu * h * k3
            v = v + h / 6 * (k1 + 2 * (k2 + k3) + k4)
            x = xh + h * h / 6 * (k1 + k2 + k3)
        b = (x - math.pi) / (2 * math.pi)
        k_new = torch.minimum(torch.maximum(k, b.floor()), b.ceil())
        rot = rot + (k_new - k).abs().long()
        k = k_new
        cos = torch.cos(x)
        _obs = torch.cat((v, torch.sin(x), cos), -1)
        _reward = cos - (v / p.velocity_scale) ** 2


def env_part(args) -> None:
    long = 0.02 * (max(args.steps, 64) + 100)  # no episode end inside a timing
    setups: dict[tuple[str, int], tuple[Callable, object]] = {}
    compile_s: dict[int, float] = {}
    for n in args.sizes:
        torques = torque_table(n)
        env = make(n, max(20.0, long))
        setups[("step+step_mdp", n)] = (loop_step_mdp, (env, torques))
        unfused = make(n, max(20.0, long))
        unfused._set(_kernel=pendulum_step_fn(unfused.params))
        setups[("step+step_mdp unfused", n)] = (loop_step_mdp, (unfused, torques))
        setups[("step_tensors", n)] = (loop_step_tensors, (make(n, max(20.0, long)), torques))
        setups[("step_tensors novalid", n)] = (
            loop_step_tensors,
            (make(n, max(20.0, long), validate=False), torques),
        )
        if not args.no_compile:
            comp = make(n, max(20.0, long), validate=False).compile()
            comp.reset_tensors()
            t0 = time.perf_counter()
            comp.step_tensors(torques[0])
            compile_s[n] = time.perf_counter() - t0
            setups[("step_tensors compiled", n)] = (loop_step_tensors, (comp, torques))
        setups[("bare torch", n)] = (
            lambda p, tq, steps: bare_loop(p, tq, steps),
            (env.params, torques),
        )
    times = run_interleaved(setups, args)
    print(
        f"\nPart 1: env steps, float64, substeps=5, steps={args.steps}, "
        f"threads={torch.get_num_threads()}, median of {args.repeats} interleaved repeats"
    )
    if compile_s:
        print(
            "compile time (first step, inductor): "
            + ", ".join(f"N={n}: {s:.1f} s" for n, s in compile_s.items())
        )
    names = list(dict.fromkeys(k for k, _ in setups))
    head = f"{'loop':<24}" + "".join(f"{'N=' + str(n):>12}" for n in args.sizes)
    print(head + "   (µs per env step; in brackets: step+step_mdp unfused / this)")
    print("-" * (len(head) + 50))
    for name in names:
        cells = []
        for n in args.sizes:
            t = times[(name, n)] / args.steps * 1e6
            base = times[("step+step_mdp unfused", n)] / args.steps * 1e6
            cells.append(f"{t:>7.0f} [{base / t:>4.1f}x]")
        print(f"{name:<24}" + "".join(f"{c:>12}" for c in cells))


# ----- part 2: fig 3.7 NTD learner ---------------------------------------------------------------


def build_fig37_ntd(runs: int):
    from torchrl_nsg.experiments.swing_up import PendulumAlgoConfig, PendulumConfig, _build

    algo = PendulumAlgoConfig(
        algo="ntd", rbf=[15, 15], gamma=0.98, beta=0.99997, alpha_theta=0.001,
        alpha_w=0.005, alpha_v=0.05, lam_w=0.0, lam_v=0.95,
    )  # fmt: skip
    cfg = PendulumConfig(figure="bench", algos={"NTD": algo}, runs=runs, progress=False)
    return cfg, _build(cfg, [algo])


def loop_learner_today(state, steps: int) -> None:
    """The pendulum runner's step before the per-step runner: the TorchRL face per step
    (``env.step(policy(td))``, ``NTDLoss`` on a T = 1 slice, SGD on ``loss_actor`` with the
    gradient scaled per learner by α_θ, the divergence checks), as it stood in
    ``train_setting``; kept here as the reference of the speed-up."""
    cfg, (env, policy, loss, _adjuster, alpha_theta) = state
    opt = torch.optim.SGD(policy.parameters(), lr=1.0)
    R = alpha_theta.shape[0]
    alive = torch.ones(R, dtype=torch.bool)
    good = policy.theta.detach().clone()
    reward_sum = torch.zeros(R, dtype=DTYPE)
    td = env.reset()
    for _ in range(steps):
        with torch.no_grad():
            td = env.step(policy(td))
        out = loss(td.unsqueeze(-1))
        reward_sum += td["next", "reward"].squeeze(-1)
        bad = out["diverged"].clone()
        opt.zero_grad(set_to_none=False)
        out["loss_actor"].backward()
        with torch.no_grad():
            policy.theta.grad.mul_((alpha_theta * alive).unsqueeze(-1))
        opt.step()
        bad |= ~torch.isfinite(policy.theta.detach()).all(-1)
        bad |= policy.theta.detach().abs().amax(-1) > cfg.theta_limit
        new = bad & alive
        with torch.no_grad():
            if bool(new.any()):
                policy.theta[new] = good[new]
                alive &= ~new
            good = torch.where(alive.unsqueeze(-1), policy.theta.detach(), good)
        td = step_mdp(td, keep_other=True)


def loop_learner_runner(state, steps: int) -> None:
    """The pendulum runner's step now: :func:`torchrl_nsg.training.run_online` with the same
    per-step divergence checks in its ``on_step`` hook (as ``train_setting`` does)."""
    from torchrl_nsg.training import run_online

    cfg, (env, policy, loss, _adjuster, alpha_theta) = state
    R = alpha_theta.shape[0]
    alive = torch.ones(R, dtype=torch.bool)
    good = policy.theta.detach().clone()
    reward_sum = torch.zeros(R, dtype=DTYPE)
    theta = policy.theta

    def on_step(t, tr):
        nonlocal good
        reward_sum.add_(tr.reward)
        bad = ~torch.isfinite(loss.direction()).all(-1)
        bad |= ~torch.isfinite(theta).all(-1)
        bad |= theta.abs().amax(-1) > cfg.theta_limit
        new = bad & alive
        if bool(new.any()):
            theta[new] = good[new]
            alive.logical_and_(~new)
        good = torch.where(alive.unsqueeze(-1), theta, good)
        return new

    run_online(env, loss, steps=steps, lr=alpha_theta, on_step=on_step)


def loop_env_policy_today(state, steps: int) -> None:
    _cfg, (env, policy, *_rest) = state
    td = env.reset()
    with torch.no_grad():
        for _ in range(steps):
            td = env.step(policy(td))
            policy.score(td["observation"], td["action"])
            td = step_mdp(td, keep_other=True)


def loop_env_policy_fast(state, steps: int) -> None:
    _cfg, (env, policy, *_rest) = state
    obs = env.reset_tensors()
    with torch.no_grad():
        for _ in range(steps):
            action, _psi = policy.sample_with_score(obs)
            obs, _r, done, _ = env.step_tensors(action)
            if done.any():
                obs = env.reset_tensors(done)


def learner_part(args) -> None:
    R = args.learners
    setups = {
        ("learner today", R): (loop_learner_today, (build_fig37_ntd(R),)),
        ("learner run_online", R): (loop_learner_runner, (build_fig37_ntd(R),)),
        ("env+policy today", R): (loop_env_policy_today, (build_fig37_ntd(R),)),
        ("env+policy fast", R): (loop_env_policy_fast, (build_fig37_ntd(R),)),
    }
    fast_state = build_fig37_ntd(R)
    fast_state[1][0]._set(validate=False)
    setups[("env+policy fast novalid", R)] = (loop_env_policy_fast, (fast_state,))
    compile_s = None
    if not args.no_compile:
        comp_state = build_fig37_ntd(R)
        env = comp_state[1][0]
        env._set(validate=False)
        env.compile()
        env.reset_tensors()
        t0 = time.perf_counter()
        env.step_tensors(torch.zeros(R, 1, dtype=DTYPE))
        compile_s = time.perf_counter() - t0
        setups[("env+policy fast compiled", R)] = (loop_env_policy_fast, (comp_state,))
        run_state = build_fig37_ntd(R)
        run_state[1][0]._set(validate=False)
        run_state[1][0].compile()  # the same cached kernel as above (same parameters, shape)
        setups[("learner run_online compiled", R)] = (loop_learner_runner, (run_state,))
    times = run_interleaved(setups, args)
    per = {k: times[(k, R)] / args.steps for k, _ in setups}
    today, part = per["learner today"], per["env+policy today"]
    print(
        f"\nPart 2: fig 3.7 NTD learner (15x15 RBF critic, 62 policy parameters), population "
        f"N={R}, steps={args.steps}, median of {args.repeats} interleaved repeats"
    )
    if compile_s is not None:
        note = " (cached by part 1: same parameters and shape)" if compile_s < 1.0 else ""
        print(f"compile time of the env kernel (N={R}): {compile_s:.1f} s{note}")
    print(f"{'loop':<28}{'µs/step':>10}{'vs env+policy today':>22}{'projected learner':>20}")
    print("-" * 80)
    for k, t in per.items():
        ratio = f"{part / t:.1f}x" if k.startswith("env+policy") else "-"
        proj = ""
        if k.startswith("env+policy fast"):
            p = today - part + t
            proj = f"{p * 1e6:>8.0f} ({today / p:.2f}x)"
        print(f"{k:<28}{t * 1e6:>10.0f}{ratio:>22}{proj:>20}")
    runner = per["learner run_online"]
    print(
        f"today: {1 / (1000 * today):.3f} episodes/s for the population of {R} "
        f"(1000 steps per episode); env+policy is {part / today:.0%} of the step"
    )
    print(
        f"run_online: {1 / (1000 * runner):.3f} episodes/s: {today / runner:.2f}x the "
        "episodes per second of the TorchRL-face loop (same env, policy, loss and checks)"
    )
    if "learner run_online compiled" in per:
        comp = per["learner run_online compiled"]
        print(
            f"run_online, compiled env kernel: {1 / (1000 * comp):.3f} episodes/s: "
            f"{today / comp:.2f}x the TorchRL-face loop"
        )


def run_interleaved(setups, args) -> dict:
    times: dict = {key: [] for key in setups}
    for fn, a in setups.values():  # warm-up
        fn(*a, 20)
    for _ in range(args.repeats):
        for key, (fn, a) in setups.items():
            t0 = time.perf_counter()
            fn(*a, args.steps)
            times[key].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=300, help="steps per timing")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 30, 1000])
    parser.add_argument("--learners", type=int, default=30, help="part 2 population")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats (median)")
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled loops")
    parser.add_argument("--part", choices=["env", "learner", "both"], default="both")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.part in ("env", "both"):
        env_part(args)
    if args.part in ("learner", "both"):
        learner_part(args)


if __name__ == "__main__":
    main()
