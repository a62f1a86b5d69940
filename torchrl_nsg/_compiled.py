"""Compiled chunks of the per-step runner (``run_online(..., compile=True)``; docs/design.md,
layer 5, and issue 10 item 3).

One chunk is K consecutive steps of :func:`torchrl_nsg.training.run_online`, each the eager
loop's own step function ``training._learn_step`` — ``policy.sample_with_score`` →
``env.step_tensors`` → ``loss.step`` → ``loss.end_slice`` → ``loss.actor_direction`` →
θ := θ + α·direction for the learners whose direction is finite (the others take no step and
are flagged ``diverged`` at the end of the run) → the runner's ``step_hook``, if any — traced
by dynamo as one graph and compiled by inductor (C++ on CPU). The step is written once, for
both paths, and each recursion once, in its loss; nothing of the algorithm is restated here.

**Random numbers.** A graph cannot hold a ``torch.Generator`` draw per step without a graph
break, so a chunk's random numbers are drawn up front, one draw per chunk for the policy
(:meth:`~torchrl_nsg.modules.ScorePolicy.chunk_draws`: uniforms ``[K, *chains]`` for the
finite policies' inverse-CDF draws, standard normals for
:class:`~torchrl_nsg.modules.GaussianMLPPolicy`; from the runner's ``generator``, or torch's
global RNG) and one for the env (:meth:`~torchrl_nsg.envs.FiniteMDPEnv.step_uniforms`, from the
env's generator; ``None`` for the pendulum, whose dynamics draw nothing), and fed row by row as
the third argument of ``sample_with_score`` and to ``step_tensors(a, uniform=u[k])``, which use
them where they would otherwise draw themselves. The compiled path therefore does
not reproduce the eager path's bits: it is the same process with other (equally distributed,
independent) uniforms. Given the same uniforms it gives the eager loop's numbers to rounding
(tests/test_compiled.py). A checkpointed and resumed compiled run equals the uninterrupted one:
a chunk ends at every record and checkpoint step, so the chunks after a resume are those of the
uninterrupted run, and the generators' states are saved between chunks.

**Graphs and their cache.** The K-step graph is unrolled (static shapes, ``fullgraph=True``);
a stretch shorter than K (up to the next record or checkpoint step, or the end) runs as single
steps of a second, one-step graph, so at most two graphs are built per setting. Compiled
functions are cached for the process per key: the types of env, policy and loss, the chain and
observation shapes, dtype, device, K, and the plain (non-tensor) settings of env, policy, loss
and its submodules and of an ``nn.Module`` step hook (e.g. NTD's estimator, γ, ι; per-learner
tensors are graph inputs, not part of the key; a module lists memo attributes that are not
settings in ``_not_graph_settings``). Each key gets its own copy of the traced function's code
object, so dynamo's recompile limit (8 per code object) applies per key, and new
env/policy/loss objects of one key reuse its graphs (no recompilation). A key whose loss does
not trace into one graph (a graph break, e.g. a ``bool(tensor)`` in its ``step``) runs eagerly
with a warning, once per key. Building a graph is the first call of a key: on CPU, seconds for
the one-step graph and minutes for the 16-step one when inductor's on-disk cache is cold (≈4 min
measured on a busy 2-core machine; ≈10 s in a later process with the cache warm).
bench/bench_step.py ``--compile`` reports it apart from the per-step times.

**Losses that compile** (one graph, no break; ``torch._dynamo.explain`` over two steps): every
:class:`~torchrl_nsg.objectives.NTDLoss` setting — ``"gradient"`` (with ι, per-learner
hyper-parameters, ``normalize_step``) and ``"least_squares"`` —, with the TD(λ) or the LSTD(λ)
critic (either ``solve``), :class:`~torchrl_nsg.objectives.ExtendedNTDLoss`,
:class:`~torchrl_nsg.objectives.GPOMDPLoss` (either baseline),
:class:`~torchrl_nsg.objectives.KimuraACLoss`,
:class:`~torchrl_nsg.objectives.KondaActorCriticLoss`,
:class:`~torchrl_nsg.objectives.LSLSDPGLoss` (each baseline) and
:class:`~torchrl_nsg.objectives.NSGLoss` (either estimator), each for a population of any shape
and for one learner without a population dim (*0-d float64 state* below); on the
pendulum (:class:`~torchrl_nsg.modules.GaussianMLPPolicy`, the RBF TD(λ) critic, the figures'
step hook) NTD, extended NTD/NTD* and :class:`~torchrl_nsg.objectives.KimuraACLoss`. Traced
code skips its memo caches and host-read shortcuts through ``_tracing`` (``host_any``, ``tracing``;
the rules are in docs/design.md, *Rules for a compilable loss*); each skipped shortcut only avoided
work that changes nothing (e.g. multiplying traces by an all-ones mask; the per-slice solves of
NTD's least squares and of LSTD, which skip themselves before any step with an ``int(steps)`` read,
run after a step inside a chunk). The LSD critic of LSLSD-PG and NSG runs its phases
(accumulate-and-solve, subspace, rank-two) in their masked form while traced: every learner's
branches are formed and each keeps its own (torchrl_nsg/modules/lsd_critic.py, *Compiled
chunks*), so each learner switches at the steps it would eagerly.

**Host-side summaries.** Eager code may keep Python-side summaries of its buffers (the LSD
critic's "some learner tracked / all tracked / …", the LSD losses' "some learner faulted") to
skip work; traced code does not read them (it reads "maybe", above) and does not write them. A
module with such summaries names them in ``_not_graph_settings`` (they are not part of the key)
and defines ``_after_graph()``, which the chunk driver calls after every graph call to re-read
them from the buffers, so the eager code that runs between and after the chunks (records, the
end of the run, a later eager run) sees them right. The 0-d float64 swap below writes the
buffer dict with ``dict.__setitem__`` (a module whose ``_buffers`` counts its rebindings, the
LSD critic's, would otherwise make the count a guard that fails at every call).

**Host code between chunks.** run_online's ``on_chunk(t, n)`` runs eagerly after every graph
call (``n`` steps, ending at step ``t``), with the modules' buffers as the graph left them:
host decisions that need a whole number of steps, e.g. Algorithm 3's at the end of a block of
k steps (:func:`torchrl_nsg.episodic.run_episodes`; its step hook accumulates ĉ in the graph).
Whatever it changes in place (θ, a policy's ``n_active``) is read by the next graph call: the
graphs take buffers and parameters as inputs, guarded on shape, dtype and device, not on
values, so a hidden unit added between chunks builds no new graph.

**0-d float64 state.** torch 2.13's graph capture reads every 0-d float64 CPU input as a Python
float (its fake tensor carries an ``item()`` symbol, which the "tensorify python scalars" pass
specializes and then restarts the trace with the input as a constant), so an in-place update of
such an input is dropped: ``x.add_(1.0)`` on a 0-d float64 buffer neither changes it nor is seen
by later reads in the graph (0-d integer and 1-d float64 inputs are updated;
tests/test_compiled.py shows it). Such buffers are the 0-d state of one learner without a
population dim (``[*pop]`` buffers with ``pop = ()``: NTD's ``step_size`` and running ‖ψ‖ mean,
the LSTD critic's count) and GPOMDP's and Konda's forgetting weight n. A chunk therefore
receives, for each 0-d float64 buffer of the env, the loss (its submodules, the policy among
them) and a module step hook, a 1-d view ``[1]`` of its storage as the graph input, and the
traced step first puts the 0-d view of that input in the buffer's place
(``module._buffers[name]``, so the loss's code reads and updates it as before); after the call
the buffer objects are put back (the same tensors, holding the updated values). Nothing of the
loss changes and the eager path is untouched. A 0-d float64 *parameter* (none in the package)
is not swapped: its chunks run eagerly, with a warning that names it.

**Requirements.** An env with ``step_uniforms(k)`` and ``step_tensors(action, uniform=...)``
whose task is continuing (``done is None``, e.g. :class:`~torchrl_nsg.envs.FiniteMDPEnv`), or
episodic with runs that end where the episodes do (:class:`~torchrl_nsg.envs.PendulumSwingUpEnv`
in the pendulum figures: one run per episode; a chain done before the run's last step is
refused after its chunk), and a policy whose ``sample_with_score`` takes the chunk's draws as its
third argument (the finite policies, the Gaussian MLP policy). Inside a chunk the env's
per-step action check (``validate=True``, a host sync) is skipped: the actions are the policy's
own draws (in range by construction for the finite policies; the pendulum clips any torque).
"""

from __future__ import annotations

import time
import types
import warnings
from collections.abc import Callable, Iterator

import torch

from torchrl_nsg.objectives.common import StreamingLoss, Transition
from torchrl_nsg.training import _learn_step

__all__ = ["check_compilable", "compile_times", "compiled_chunks", "compiled_losses"]

#: the compiled function of every key, for the process.
_CACHE: dict[tuple, _Graph] = {}
#: seconds spent in the first call of each key's K-step and one-step graphs (trace + compile).
_COMPILE_SECONDS: dict[tuple, float] = {}
#: the loss types of the keys that compiled (True) or fell back to eager (False).
_LOSS_COMPILED: dict[str, bool] = {}
#: eager ``torch.add(a, b, alpha=c)`` rounds once (fma); let gcc contract the same way
#: (the inductor option the pendulum kernel uses, torchrl_nsg/envs/pendulum.py).
_INDUCTOR_OPTIONS = {"cpp.enable_floating_point_contract_flag": "fast"}
_PLAIN = (bool, int, float, str, type(None), torch.dtype, torch.device, torch.Size)


def _steps(env, policy, loss, hook, theta, alpha, obs, u_pol, u_env, flat=()):
    """``u_pol.shape[0]`` steps of :func:`~torchrl_nsg.training._learn_step` (the eager loop's
    step) with the given draws ``u_pol [K, *chains]`` (the policy's,
    :meth:`~torchrl_nsg.modules.ScorePolicy.chunk_draws`) and ``u_env [K, *chains]``
    (``None``: deterministic dynamics); θ, α ``[*pop, 1...]`` and the modules' buffers in
    place. ``flat`` holds ``(module, name, x)`` for the 0-d float64 buffers, ``x [1]`` a view
    of the buffer's storage (module docstring, *0-d float64 state*): the buffer is replaced by
    the 0-d view of ``x`` before the first step (the caller puts the original back). Returns
    the last next-observation, the last step's ``done`` (``None`` for a continuing task) and
    whether some chain was done before the last step (a 0-d bool, ``None`` likewise)."""
    for module, name, x in flat:  # (dict's own setitem: no override of a module's _buffers
        dict.__setitem__(module._buffers, name, x.view(()))  # runs, e.g. a version count)
    early = None
    done = None
    for k in range(u_pol.shape[0]):
        if done is not None:
            early = done.any() if early is None else early | done.any()
        ue = None if u_env is None else u_env[k]
        tr = _learn_step(env, policy, loss, hook, theta, alpha, obs, None, u_pol[k], ue)
        obs, done = tr.next_observation, tr.done
    if done is not None and early is None:
        early = torch.zeros((), dtype=torch.bool, device=done.device)
    return obs, done, early


def _zero_dim_float64(*objects: torch.nn.Module) -> list[tuple[torch.nn.Module, str, bool]]:
    """The 0-d float64 buffers and parameters of ``objects`` and their submodules (module
    docstring, *0-d float64 state*), as ``(module, name, is_parameter)``, each once."""
    out, seen = [], set()
    for top in objects:
        for _, m in top.named_modules():
            if id(m) in seen:
                continue
            seen.add(id(m))
            for kind, tensors in ((False, m._buffers), (True, m._parameters)):
                for k, v in tensors.items():
                    if v is not None and v.ndim == 0 and v.dtype == torch.float64:
                        out.append((m, k, kind))
    return out


def _with_after_graph(*objects: torch.nn.Module) -> tuple[torch.nn.Module, ...]:
    """The modules of ``objects`` (and their submodules) with an ``_after_graph()`` method, each
    once (module docstring, *Host-side summaries*)."""
    out, seen = [], set()
    for top in objects:
        for _, m in top.named_modules():
            if id(m) not in seen and callable(getattr(type(m), "_after_graph", None)):
                seen.add(id(m))
                out.append(m)
    return tuple(out)


def _settings(*objects: torch.nn.Module) -> tuple:
    """The plain (non-tensor) attributes of ``objects`` and their submodules: what a traced
    graph bakes in as constants."""
    out = []
    for top in objects:
        for name, m in top.named_modules():
            items = []
            skip = getattr(type(m), "_not_graph_settings", ())  # e.g. a checked-shape memo
            for k, v in vars(m).items():
                if k.startswith("_is_") or k in ("is_closed", "training") or k in skip:
                    continue
                if isinstance(v, _PLAIN) or (
                    isinstance(v, tuple) and all(isinstance(x, _PLAIN) for x in v)
                ):
                    items.append((k, v))
            out.append((type(m).__qualname__, name, tuple(sorted(items, key=lambda kv: kv[0]))))
    return tuple(out)


class _Graph:
    """The compiled function of one key (its own copy of :func:`_steps`' code object, so that
    dynamo's cache and recompile limit are per key), run eagerly after a failed trace."""

    def __init__(self, key: tuple, loss_name: str, modules: tuple[torch.nn.Module, ...]) -> None:
        fn = types.FunctionType(_steps.__code__.replace(), _steps.__globals__, "_steps")
        self.fn = torch.compile(fn, fullgraph=True, dynamic=False, options=dict(_INDUCTOR_OPTIONS))
        self.key, self.loss_name, self.first = key, loss_name, True
        # once per key (the key fixes the modules' layout): 0-d float64 parameters, not swapped
        zero_dim = _zero_dim_float64(*modules)
        self.zero_dim = [f"{type(m).__name__}.{k}" for m, k, param in zero_dim if param]

    def _eager(self, why: str) -> None:
        self.fn, self.first = _steps, False
        _LOSS_COMPILED[self.loss_name] = False
        msg = f"loss: {self.loss_name} {why}; running its chunks eagerly"
        warnings.warn(msg, RuntimeWarning, stacklevel=5)

    def __call__(self, *args, flat: tuple = (), after: tuple = ()) -> tuple:
        """Run the steps; ``flat`` lists ``(module, name)`` of the 0-d float64 buffers, fed to
        the graph as 1-d views and put back after it; ``after`` the modules whose
        ``_after_graph()`` re-reads their host-side summaries after a graph ran (module
        docstring)."""
        if self.fn is _steps:
            return _steps(*args)
        if self.first and self.zero_dim:
            self._eager(
                f"holds 0-d float64 parameters ({', '.join(self.zero_dim)}), whose in-place "
                "updates a compiled graph would drop"
            )
            return _steps(*args)
        saved = [(m, k, m._buffers[k]) for m, k in flat]
        views = tuple((m, k, x.view(1)) for m, k, x in saved)
        t0 = time.perf_counter()
        try:
            out = self.fn(*args, views)
        except Exception as err:  # any trace/compile failure: eager from now on, warned
            if not self.first:
                raise
            self._eager(
                f"does not compile into one graph "
                f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
            )
            out = None
        finally:
            for m, k, x in saved:  # the buffer objects themselves, updated through the views
                m._buffers[k] = x
        if out is None:
            return _steps(*args)
        for m in after:
            m._after_graph()
        if self.first:
            _COMPILE_SECONDS[self.key] = time.perf_counter() - t0
            _LOSS_COMPILED.setdefault(self.loss_name, True)
            self.first = False
        return out


def _graph(key: tuple, loss_name: str, modules: tuple[torch.nn.Module, ...]) -> _Graph:
    graph = _CACHE.get(key)
    if graph is None:
        graph = _CACHE[key] = _Graph(key, loss_name, modules)
    return graph


def compiled_chunks(
    env,
    loss: StreamingLoss,
    alpha: torch.Tensor,
    obs: torch.Tensor,
    start: int,
    steps: int,
    generator: torch.Generator | None,
    chunk: int,
    stop: Callable[[int], bool],
    bar=None,
    hook: Callable[[Transition], torch.Tensor | None] | None = None,
    on_chunk: Callable[[int, int], None] | None = None,
) -> Iterator[tuple[int, torch.Tensor, torch.Tensor | None]]:
    """Run steps ``start … steps − 1`` in compiled chunks (the caller has run
    ``loss.prepare`` for the env's chains); yields ``(t, observation, done)``
    at ``t = start``, at every ``t`` with ``stop(t)`` (a record or checkpoint step: the chunk
    ends there) and at ``t = steps``, with the steps before ``t`` done; ``done`` is the last
    step's (``None`` before any step and for a continuing task).

    ``alpha [*pop, 1...]`` is the runner's, updated in place (a record step may zero a
    learner's α between chunks); ``obs`` is the current observation
    ``[*chains, *obs_shape]``; ``hook`` is run_online's ``step_hook``, traced into the graph;
    ``on_chunk(t, n)``, if given, runs eagerly after every graph call (a K-step chunk, or one
    step of a shorter stretch) with ``n`` its steps and ``t`` the steps done (run_online's
    ``on_chunk``).
    An env that reports ``done`` (an episodic task) is accepted when no chain is done before the
    run's last step (e.g. the pendulum figures, one run per episode): a chain done earlier
    raises ValueError after its chunk.
    """
    check_compilable(env)
    return _chunks(env, loss, alpha, obs, start, steps, generator, chunk, stop, bar, hook, on_chunk)


def check_compilable(env) -> None:
    """Refuse (ValueError naming ``env``) an env without the uniform-fed tensor face."""
    if not callable(getattr(env, "step_uniforms", None)):
        raise ValueError(
            f"env: {type(env).__name__} has no step_uniforms(k) (and step_tensors(action, "
            "uniform)) for compile=True"
        )


def _chunks(env, loss, alpha, obs, start, steps, generator, chunk, stop, bar, hook, on_chunk):
    policy = loss.actor_network
    theta = policy.theta
    chains = torch.Size(env.batch_size)  # the runner prepared the loss for them
    hooks = () if not isinstance(hook, torch.nn.Module) else (hook,)
    modules = (env, loss, *hooks)
    settings = _settings(*modules)
    base = (
        type(env).__qualname__,
        type(policy).__qualname__,
        type(loss).__qualname__,
        None if hook is None else getattr(hook, "__qualname__", type(hook).__qualname__),
        chains,
        tuple(obs.shape),
        theta.dtype,
        theta.device,
        settings,
    )
    name = type(loss).__name__
    # the 0-d float64 buffers, seen by the graphs through 1-d views (module docstring)
    flat = tuple((m, k) for m, k, param in _zero_dim_float64(*modules) if not param)
    after = _with_after_graph(*modules)
    graphs = {}  # chunk length -> its graph, resolved once per run (the key's hash is not free)
    validate = getattr(env, "validate", False)
    yield start, obs, None
    t = start
    while t < steps:
        n = 1
        while n < chunk and t + n < steps and not stop(t + n):
            n += 1
        u_pol = policy.chunk_draws(n, chains, generator)
        u_env = env.step_uniforms(n)
        length = chunk if n == chunk else 1
        graph = graphs.get(length)
        if graph is None:
            graph = graphs[length] = _graph((*base, length), name, modules)
        if validate:
            env.validate = False  # the policy's draws are in range (module docstring)
        try:
            if n == chunk:
                args = (env, policy, loss, hook, theta, alpha, obs, u_pol, u_env)
                obs, done, early = graph(*args, flat=flat, after=after)
                _check_done(done, early, t + n, steps)
                if on_chunk is not None:
                    on_chunk(t + n, n)
            else:
                for k in range(n):
                    args = (env, policy, loss, hook, theta, alpha, obs)
                    ue = None if u_env is None else u_env[k : k + 1]
                    obs, done, _ = graph(*args, u_pol[k : k + 1], ue, flat=flat, after=after)
                    _check_done(done, None, t + k + 1, steps)
                    if on_chunk is not None:
                        on_chunk(t + k + 1, 1)
        finally:
            if validate:
                env.validate = True
        t += n
        if bar is not None:
            bar.update(n)
        if t == steps or stop(t):
            yield t, obs, done


def _check_done(done: torch.Tensor | None, early: torch.Tensor | None, t: int, steps: int) -> None:
    """Refuse an episode that ended inside a compiled run: some chain done before the graph
    call's last step (``early``), or at that step (step ``t``) before the run's end."""
    if done is not None and (
        (early is not None and bool(early)) or (t < steps and bool(done.any()))
    ):
        raise ValueError(
            f"env: an episode ended before step {t} of a compiled run of {steps} steps; "
            "compiled chunks need a continuing task or a run that ends where its episodes "
            "do (steps = the episode's length)"
        )


def compile_times() -> dict[tuple, float]:
    """Seconds of the first call (trace + compile + one run) of every compiled key so far."""
    return dict(_COMPILE_SECONDS)


def compiled_losses() -> dict[str, bool]:
    """Per loss type used with ``compile=True`` so far: compiled into one graph (True) or run
    eagerly after a graph break (False)."""
    return dict(_LOSS_COMPILED)
