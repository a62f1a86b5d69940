"""Pendulum step cost (PendulumSwingUpEnv, thesis §3.2.5): the TorchRL path, the tensor fast path
eager and compiled, a bare-torch loop; and the fig 3.7 NTD learner, before and after.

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
the warm-up, i.e. with policy updates), cost per step, each loop in a worker process importing
the package from the working tree ("after") and, with ``--before REF``, from the git revision
REF ("before"), timed interleaved in one run:

* ``TorchRL face`` — the figure's step before the per-step runner, kept in this file as the
  reference (``env.step(policy(td))``, ``NTDLoss`` on a T = 1 slice, SGD with per-learner α_θ,
  divergence checks, ``step_mdp``): issue 10's "today";
* ``driver`` — the figure driver itself, ``swing_up.train_setting`` for one episode of
  ``--steps`` steps (``run_online`` + its per-step hook), the env eager;
* ``driver compiled`` — the same with the env's RK4 kernel compiled (``env.compile()``);
* ``driver chunks`` — the driver with ``compile=True``: each episode as run_online's compiled
  chunks (policy, env, NTD, θ update and the step hook in one inductor graph per 8 steps;
  compile time reported apart); a revision without the option shows "—".

The acceptance ratio (issue 10: ≥ 5× the episodes per second of today) is the driver's
episodes/s over the "before" TorchRL-face loop's. Part 2 times the workers' CPU time by default
(``--clock cpu``; every loop runs on one thread): on a shared machine the wall time also counts
the waits for a core, which vary between repeats by more than the differences measured.
Loops and sizes are interleaved in every repeat; medians over repeats. Usage:
``OMP_NUM_THREADS=1 python bench/bench_pendulum.py --steps 300 --repeats 5 --threads 1``;
part 2 before/after: ``python bench/bench_pendulum.py --part learner --before main``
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
#
# Each loop runs in a worker process (this file with ``--worker``) that imports the package from
# a given source tree: the working tree ("after") and, with ``--before REF``, the package of the
# git revision REF extracted to a temporary directory ("before"). The parent sends the workers
# "loop steps" lines in turn and reads back the seconds, so before and after are timed
# interleaved in one run on the same machine load.


def build_fig37_ntd(runs: int, **cfg_kw):
    from torchrl_nsg.experiments.swing_up import (
        PendulumAlgoConfig,
        PendulumConfig,
        build_population,
    )

    algo = PendulumAlgoConfig(
        algo="ntd", rbf=[15, 15], gamma=0.98, beta=0.99997, alpha_theta=0.001,
        alpha_w=0.005, alpha_v=0.05, lam_w=0.0, lam_v=0.95,
    )  # fmt: skip
    cfg = PendulumConfig(figure="bench", algos={"NTD": algo}, runs=runs, progress=False, **cfg_kw)
    return cfg, algo, build_population(cfg, [algo])


def loop_torchrl_face(state, steps: int) -> None:
    """The pendulum runner's step before the per-step runner: the TorchRL face per step
    (``env.step(policy(td))``, ``NTDLoss`` on a T = 1 slice, SGD on ``loss_actor`` with the
    gradient scaled per learner by α_θ, the divergence checks, ``step_mdp``), as it stood in
    ``train_setting``: the reference of the speed-up (issue 10's "today")."""
    cfg, _algo, (env, policy, loss, _adjuster, alpha_theta) = state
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


def driver_loop(compile_env: bool, chunks: bool = False) -> Callable:
    """The figure driver itself: ``train_setting`` for one episode of ``steps`` control steps
    after the warm-up (policy updates on), with the env's RK4 kernel eager or compiled. The
    compiled env is switched on after ``build_population`` (``env.compile()``) so that the same loop
    runs on a package without the ``compile_env`` option."""

    def loop(state, steps: int) -> None:
        from torchrl_nsg.experiments import swing_up

        runs = state
        extra = {"compile": True} if chunks else {}
        cfg, algo, _ = build_fig37_ntd(
            runs, episodes=1, warmup_episodes=0, episode_seconds=0.02 * steps, plot=False, **extra
        )
        if compile_env:
            build = swing_up.build_population

            def compiled_build(c, settings):
                out = build(c, settings)
                out[0].compile()
                return out

            swing_up.build_population = compiled_build
            try:
                swing_up.train_setting(cfg, algo)
            finally:
                swing_up.build_population = build
        else:
            swing_up.train_setting(cfg, algo)

    return loop


LEARNER_LOOPS = ("TorchRL face", "driver", "driver compiled", "driver chunks")
COMPILED_LOOPS = ("driver compiled", "driver chunks")


def worker(args) -> None:
    """``--worker``: build the loops, answer "loop steps" lines with the seconds taken."""
    import json
    import sys

    import torchrl_nsg
    from torchrl_nsg.experiments.swing_up import PendulumConfig

    R = args.learners
    loops = {
        "TorchRL face": (loop_torchrl_face, lambda: build_fig37_ntd(R)),
        "driver": (driver_loop(False), lambda: R),
        "driver compiled": (driver_loop(True), lambda: R),
        "driver chunks": (driver_loop(False, chunks=True), lambda: R),
    }
    if "compile" not in PendulumConfig.__dataclass_fields__:  # a revision before the option
        loops.pop("driver chunks")
    states = {}
    compile_s = {}
    for name, (fn, make_state) in loops.items():
        if name in COMPILED_LOOPS and args.no_compile:
            continue
        states[name] = make_state()
        t0 = time.perf_counter()
        # warm-up at the timed length (the env's parameters, hence its compiled kernel, depend
        # on the episode length; the compiled env's first call compiles it)
        fn(states[name], args.steps)
        if name in COMPILED_LOOPS:
            compile_s[name] = time.perf_counter() - t0
    ready = {"ready": torchrl_nsg.__file__, "compile_s": compile_s, "loops": list(states)}
    print(json.dumps(ready), flush=True)
    for line in sys.stdin:
        name, steps = line.rsplit(" ", 1)
        t0, c0 = time.perf_counter(), time.process_time()
        loops[name][0](states[name], int(steps))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        print(json.dumps({"seconds": wall, "cpu": cpu}), flush=True)


def learner_part(args) -> None:
    import json
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    here = Path(__file__).resolve()
    root = here.parents[1]
    sources = {"after": root}
    tmp = None
    if args.before:
        tmp = tempfile.TemporaryDirectory(prefix="bench_pendulum_")
        archive = subprocess.run(
            ["git", "-C", str(root), "archive", args.before, "torchrl_nsg"],
            check=True,
            capture_output=True,
        ).stdout
        subprocess.run(["tar", "-x", "-C", tmp.name], input=archive, check=True)
        sources = {"before": Path(tmp.name), "after": root}
    cmd = [sys.executable, str(here), "--worker", "--learners", str(args.learners)]
    cmd += ["--steps", str(args.steps)]
    cmd += ["--threads", str(args.threads)] + (["--no-compile"] if args.no_compile else [])
    workers, info = {}, {}
    for version, src in sources.items():
        env = {**__import__("os").environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1"}
        w = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=src
        )
        info[version] = json.loads(w.stdout.readline())
        workers[version] = w
    names = [n for n in LEARNER_LOOPS if not (args.no_compile and n in COMPILED_LOOPS)]
    # CPU time of the worker process (time.process_time; the loops run on one thread): on a
    # shared machine the wall time also counts the time spent waiting for a core
    clock = "cpu" if args.clock == "cpu" else "seconds"
    times: dict = {(v, n): [] for v in workers for n in names if n in info[v]["loops"]}
    for _ in range(args.repeats):
        for n in names:
            for v, w in workers.items():
                if (v, n) not in times:
                    continue
                w.stdin.write(f"{n} {args.steps}\n")
                w.stdin.flush()
                times[(v, n)].append(json.loads(w.stdout.readline())[clock])
    for w in workers.values():
        w.stdin.close()
        w.wait()
    if tmp is not None:
        tmp.cleanup()
    per = {k: statistics.median(v) / args.steps for k, v in times.items()}
    R = args.learners
    print(
        f"\nPart 2: fig 3.7 NTD learner (15x15 RBF critic, 62 policy parameters), population "
        f"N={R}, {args.steps} steps per timing after the warm-up (policy updates on), "
        f"median of {args.repeats} interleaved repeats, threads={args.threads}, "
        f"{'CPU' if clock == 'cpu' else 'wall'} time"
    )
    for v, i in info.items():
        rev = f" ({args.before})" if v == "before" else " (working tree)"
        comp = "".join(f", {n}: first call {t:.1f} s" for n, t in i["compile_s"].items())
        print(f"  {v}{rev}: {i['ready']}{comp}")
    ref_key = ("before", "TorchRL face") if "before" in workers else ("after", "TorchRL face")
    ref = per[ref_key]
    head = f"{'loop':<18}" + "".join(f"{v + ' µs/step':>18}{'eps/s':>8}" for v in workers)
    print(head + f"{'after/before':>14}{'vs ' + ref_key[0] + ' TorchRL face':>26}")
    print("-" * len(head + " " * 40))
    for n in names:
        row = f"{n:<18}"
        for v in workers:
            t = per.get((v, n))
            row += f"{'—':>18}{'—':>8}" if t is None else f"{t * 1e6:>18.0f}{1 / (1000 * t):>8.3f}"
        if "before" in workers:
            both = ("before", n) in per and ("after", n) in per
            row += f"{per[('before', n)] / per[('after', n)]:>13.2f}x" if both else f"{'—':>14}"
        row += f"{ref / per[('after', n)]:>25.2f}x"
        print(row)
    print(
        "eps/s: episodes per second of the population (1000 steps per episode); the last column"
        " is the acceptance ratio of issue 10 (the driver's episodes/s over the TorchRL-face "
        "loop's)"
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
    parser.add_argument(
        "--before",
        default=None,
        help="part 2: also time the package of this git revision (e.g. main), side by side",
    )
    parser.add_argument(
        "--clock",
        choices=["cpu", "wall"],
        default="cpu",
        help="part 2: time the workers' CPU (default; robust to a shared machine) or wall time",
    )
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.worker:
        worker(args)
        return
    if args.part in ("env", "both"):
        env_part(args)
    if args.part in ("learner", "both"):
        learner_part(args)


if __name__ == "__main__":
    main()
