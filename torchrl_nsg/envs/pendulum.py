"""The pendulum swing-up task of thesis §3.2.5 (fig 3.6a), batched, and as a gymnasium env.

Dynamics (thesis §3.2.5, Doya 2000)::

    ẍ = (−μ ẋ + m g l sin x + ũ) / (m l²),     ũ = clip(u, −u_max, u_max)

with x = 0 upright and x = π hanging down; m = 1 kg, l = 1 m, g = 9.8 m/s², μ = 0.01 N·m·s,
u_max = 5 N·m; the torque is chosen every Δt = 0.02 s and held constant in between (zero-order
hold); an episode lasts 20 s (1000 control steps) and starts hanging down at rest.

Reward (thesis, printed as ``r_{t+1} = cos(x_{t+1}) − (ẋ_{t+1}/50π)²``)::

    r_{t+1} = cos(x_{t+1}) − (ẋ_{t+1} / velocity_scale)²,   velocity_scale = 50π by default.

Reading taken: the printed "50π" is kept as the default because it is what the thesis prints. It may
be a garbled "5π": with 50π the speed penalty is below 0.01 over the ẋ ∈ [−15, 15] range that the
thesis's critic RBFs cover (so it hardly "makes the problem more challenging", the reason the thesis
gives for it), whereas with 5π it is ≈ 0.9 at 15 rad/s. ``velocity_scale`` is a constructor
argument so that either reading can be run.

Integrator: the classical fourth-order Runge–Kutta method on y = (x, ẋ), ``substeps`` steps of
h = Δt/substeps per control period with ũ held constant. Because x' = ẋ is linear in the velocity,
the four stages collapse to their equivalent Runge–Kutta–Nyström form (the same method, identical
in exact arithmetic, fewer tensor ops)::

    k1 = f(x, v)
    k2 = f(x + h/2 v,               v + h/2 k1)
    k3 = f(x + h/2 v + h²/4 k1,     v + h/2 k2)
    k4 = f(x + h v + h²/2 k2,       v + h k3)
    x' = x + h v + h²/6 (k1 + k2 + k3),     v' = v + h/6 (k1 + 2 k2 + 2 k3 + k4)

where f(x, v) = (g/l) sin x − μ/(m l²) v + ũ/(m l²). Its energy error without friction and
torque is O(h⁴) per unit time (for small swings RK4 loses a fraction (ωh)⁶/72 of the energy per
step, ω = √(g/l)). Measured relative drift of E = ½ m l² ẋ² + m g l cos x over one 20 s episode
(μ = 0, u = 0; largest over small and large swings, near the separatrix, rotating at 20 rad/s;
relative to max(|E₀|, m g l); the fast rotation is the worst case): 8.8e-6 with 1 substep, 3.0e-7
with 2, 3.9e-9 with 5, 1.6e-10 with 10. The default ``substeps=5`` (h = 4 ms) keeps it below 1e-8
at half the cost of 10 (tests/test_pendulum_env.py).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_nsg._validation import check_float_dtype, check_int, check_positive, check_shape
from torchrl_nsg.envs.finite_mdp import env_generator

__all__ = [
    "PendulumParams",
    "PendulumSwingUpEnv",
    "PendulumSwingUpGymEnv",
    "check_pendulum_params",
    "compiled_pendulum_step",
    "pendulum_step_fn",
    "rk4_pendulum",
    "wrap_angle",
]

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class PendulumParams:
    """Checked physical and task parameters (made by :func:`check_pendulum_params`).

    The first eleven fields are the constructor arguments; the rest are derived: the number of
    control steps per episode, the RK4 substep ``h`` = Δt/substeps and the coefficients of
    ẍ = a_sin sin x − a_vel ẋ + a_u ũ: ``a_sin`` = g/l, ``a_vel`` = μ/(m l²), ``a_u`` = 1/(m l²).
    """

    mass: float
    length: float
    gravity: float
    friction: float
    max_torque: float
    dt: float
    episode_seconds: float
    substeps: int
    #: one v_s for every pendulum, or one per pendulum (a tuple, the batch flattened row-major;
    #: only :class:`PendulumSwingUpEnv` takes one)
    velocity_scale: float | tuple[float, ...]
    init_angle_noise: float
    init_velocity_noise: float
    episode_steps: int
    h: float
    a_sin: float
    a_vel: float
    a_u: float


def check_pendulum_params(
    *,
    mass: float = 1.0,
    length: float = 1.0,
    gravity: float = 9.8,
    friction: float = 0.01,
    max_torque: float = 5.0,
    dt: float = 0.02,
    episode_seconds: float = 20.0,
    substeps: int = 5,
    velocity_scale: float = 50.0 * math.pi,
    init_angle_noise: float = 0.0,
    init_velocity_noise: float = 0.0,
) -> PendulumParams:
    """Validate the pendulum's parameters (ValueError naming the field) and derive constants.

    ``mass``, ``length``, ``dt``, ``velocity_scale`` must be positive and finite; ``gravity``,
    ``friction``, ``init_*_noise`` non-negative and finite; ``max_torque`` positive (``inf``
    allowed: no clipping); ``substeps`` a positive integer; ``episode_seconds`` a positive multiple
    of ``dt`` (to 1e-9 relative), ``episode_steps = round(episode_seconds / dt)``.
    """
    mass = check_positive("mass", mass)
    length = check_positive("length", length)
    gravity = check_positive("gravity", gravity, allow_zero=True)
    friction = check_positive("friction", friction, allow_zero=True)
    try:
        max_torque = float(max_torque)
    except (TypeError, ValueError):
        raise ValueError(f"max_torque: expected a number, got {max_torque!r}") from None
    if not max_torque > 0:  # also refuses NaN
        raise ValueError(f"max_torque: must lie in (0, inf], got {max_torque!r}")
    dt = check_positive("dt", dt)
    episode_seconds = check_positive("episode_seconds", episode_seconds)
    velocity_scale = check_positive("velocity_scale", velocity_scale)
    init_angle_noise = check_positive("init_angle_noise", init_angle_noise, allow_zero=True)
    init_velocity_noise = check_positive(
        "init_velocity_noise", init_velocity_noise, allow_zero=True
    )
    substeps = check_int("substeps", substeps, 1, strict=False)
    ratio = episode_seconds / dt
    episode_steps = round(ratio)
    if episode_steps < 1 or abs(ratio - episode_steps) > 1e-9 * max(1.0, ratio):
        raise ValueError(
            f"episode_seconds: must be a positive multiple of dt={dt}, got {episode_seconds}"
        )
    h = dt / substeps
    inertia = mass * length * length
    return PendulumParams(
        mass=mass,
        length=length,
        gravity=gravity,
        friction=friction,
        max_torque=max_torque,
        dt=dt,
        episode_seconds=episode_seconds,
        substeps=substeps,
        velocity_scale=velocity_scale,
        init_angle_noise=init_angle_noise,
        init_velocity_noise=init_velocity_noise,
        episode_steps=int(episode_steps),
        h=h,
        a_sin=gravity / length,
        a_vel=friction / inertia,
        a_u=1.0 / inertia,
    )


def wrap_angle(x: torch.Tensor) -> torch.Tensor:
    """The angle ``x`` (any shape) wrapped to (−π, π]: π − ((π − x) mod 2π)."""
    return math.pi - torch.remainder(math.pi - x, _TWO_PI)


class PendulumSwingUpEnv(EnvBase):
    """A batch of independent pendulums with limited torque (thesis §3.2.5, fig 3.6a).

    Keyword Args:
        batch_size: shape of the population of pendulums (``()`` = one pendulum).
        mass, length, gravity, friction, max_torque: m [kg], l [m], g [m/s²], μ [N·m·s],
            u_max [N·m] of ẍ = (−μẋ + m g l sin x + ũ)/(m l²), ũ = clip(u, ±u_max); defaults
            1, 1, 9.8, 0.01, 5 as the thesis.
        dt: control period Δt [s] (default 0.02).
        episode_seconds: episode length [s] (default 20); ``episode_steps = episode_seconds/dt``
            (1000 by default).
        substeps: RK4 steps per control period (default 5, h = 4 ms; see the module docstring).
        velocity_scale: v_s of the reward cos x − (ẋ/v_s)² (default 50π as printed; see the module
            docstring for the "5π" reading): one number, or one per pendulum (a sequence or
            tensor with ``batch_size``'s number of elements, e.g. both readings in one
            population); each positive and finite.
        init_angle_noise, init_velocity_noise: half-widths of the uniform perturbation of the start
            x₀ = π + U(−a, a), ẋ₀ = U(−b, b) (default 0: exactly hanging down at rest), drawn from
            the environment's own generator.
        dtype: floating dtype of every float entry (default float64).
        seed: seed of the environment's own ``torch.Generator`` (``None``: one drawn from torch's
            global RNG, so that ``torch.manual_seed`` makes construction reproducible).
        device: device of every tensor.
        validate: refuse non-finite torques (NaN, ±inf) and steps past the episode end (one
            host sync per step). Clipping to ±``max_torque`` applies to finite torques; with
            ``validate=False`` nothing is checked (±inf is then clipped to ±``max_torque`` and a
            NaN torque propagates into the state).
        compile: TorchRL's ``EnvBase`` keyword (``True`` or a dict of ``torch.compile``
            keyword arguments), handled by its metaclass, which calls :meth:`compile` after
            construction: here that runs the step kernel as one compiled graph. Default: eager.

    Keys (``*batch`` = ``batch_size``):
        ``observation`` ``[*batch, 3]`` = [ẋ, sin x, cos x] (the policy input of fig 3.6b);
        ``state`` ``[*batch, 2]`` = [x wrapped to (−π, π], ẋ] (the critic's RBF input);
        ``rotations`` ``[*batch, 1]`` int64 (below); ``step_count`` ``[*batch, 1]`` int64 control
        steps since the episode start; input ``action`` ``[*batch, 1]`` = torque u (Unbounded, the
        raw Gaussian sample; the env clips it); ``("next", "reward")`` ``[*batch, 1]``;
        ``done``/``terminated``/``truncated`` ``[*batch, 1]`` bool: the episode end is a time limit,
        so at ``step_count == episode_steps`` ``truncated = done = True`` and ``terminated`` is
        always ``False``.

    Rotations (fig 3.7b's "number of rotations in an episode"): with the unwrapped angle x (not
    reduced mod 2π) the bottom dead centres are the lines x = π + 2πk, k ∈ ℤ. The env remembers
    k*, the line last reached (at the reset the nearest one, k* = 0 for the default start). When,
    at a control instant, the angle has reached another line k ≠ k*, the pendulum has gone all the
    way round over the top |k − k*| times since it was last at the bottom: ``rotations`` grows by
    |k − k*| and k* := k. Formally k*_{t+1} = clamp(k*_t, ⌊b⌋, ⌈b⌉) with b = (x_{t+1} − π)/2π.
    So a pendulum spinning continuously counts one per turn (in either direction, also after a
    reversal: over the top one way and back over the top the other way is 2), while a swing-up
    that goes over the top and is caught (or swings back) before falling down the far side counts
    0 — it never reaches another bottom line; one that falls down the far side counts 1. Only the
    control instants are examined; several lines passed within one Δt all count (fast spinning),
    and a turn is missed only if the pendulum reached a new bottom line and turned back within
    the same Δt (its velocity would have to reverse at the bottom right after falling over the
    top).

    The environment is stateful: :meth:`step` moves each pendulum from its internal state, whatever
    ``state`` the input holds. ``_reset`` (``[*batch, 1]`` bool) in the reset tensordict resets
    only the flagged pendulums. One step costs about 22·``substeps`` + 20 elementwise tensor ops
    whatever the batch size, in place on a preallocated workspace (bench/bench_pendulum.py).

    **Fast tensor path** (for an online runner, docs/design.md, "One training loop"):
    :meth:`reset_tensors` and :meth:`step_tensors` move the same state with the same kernel, RNG
    draws, rotation and step counting as :meth:`reset`/:meth:`step` but take and return plain
    tensors (no TensorDict, no spec bookkeeping); :meth:`_step` and :meth:`_reset` call the same
    code, so the two paths agree bit for bit (tests/test_pendulum_env.py).

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import PendulumSwingUpEnv
        >>> env = PendulumSwingUpEnv(batch_size=(2,), seed=0)  # hanging down at rest
        >>> push = torch.full((2, 1), 5.0, dtype=torch.float64)  # the full torque u_max
        >>> td = env.rollout(3, lambda td: td.set("action", push))
        >>> td.shape, td["observation"].shape, td["next", "step_count"][:, -1].tolist()
        (torch.Size([2, 3]), torch.Size([2, 3, 3]), [[3], [3]])
        >>> [round(v, 4) for v in td["next", "state"][0, -1].tolist()]  # [x ∈ (−π, π], ẋ] at 0.06 s
        [-3.1326, 0.2981]
    """

    batch_locked = True

    def __init__(
        self,
        *,
        batch_size: Sequence[int] | int | torch.Size = (),
        mass: float = 1.0,
        length: float = 1.0,
        gravity: float = 9.8,
        friction: float = 0.01,
        max_torque: float = 5.0,
        dt: float = 0.02,
        episode_seconds: float = 20.0,
        substeps: int = 5,
        velocity_scale: float = 50.0 * math.pi,
        init_angle_noise: float = 0.0,
        init_velocity_noise: float = 0.0,
        dtype: torch.dtype = torch.float64,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        validate: bool = True,
    ) -> None:
        device = torch.device(device)
        check_float_dtype("dtype", dtype)
        batch_size = check_shape("batch_size", batch_size, allow_int=True)
        scales = None
        if torch.is_tensor(velocity_scale) or isinstance(velocity_scale, (list, tuple)):
            try:
                flat = torch.as_tensor(velocity_scale, dtype=torch.float64).flatten().tolist()
            except (TypeError, ValueError, RuntimeError):
                raise ValueError(
                    f"velocity_scale: expected a number or one per pendulum, got {velocity_scale!r}"
                ) from None
            n = math.prod(batch_size)
            if len(flat) != n:
                raise ValueError(
                    f"velocity_scale: expected one value per pendulum ({n} for batch_size "
                    f"{tuple(batch_size)}), got {len(flat)}"
                )
            scales = tuple(check_positive("velocity_scale", v) for v in flat)
            velocity_scale = scales[0]
        p = check_pendulum_params(
            mass=mass,
            length=length,
            gravity=gravity,
            friction=friction,
            max_torque=max_torque,
            dt=dt,
            episode_seconds=episode_seconds,
            substeps=substeps,
            velocity_scale=velocity_scale,
            init_angle_noise=init_angle_noise,
            init_velocity_noise=init_velocity_noise,
        )
        if scales is not None and len(set(scales)) > 1:
            p = dataclasses.replace(p, velocity_scale=scales)
        super().__init__(device=device, batch_size=batch_size)
        self.params = p
        self.episode_steps = p.episode_steps
        self.validate = bool(validate)
        self._dtype = dtype
        self._x: torch.Tensor | None = None  # [*batch, 1] unwrapped angle
        self._v: torch.Tensor | None = None  # [*batch, 1] angular velocity
        self._k: torch.Tensor | None = None  # [*batch, 1] bottom line last reached (float)
        self._rot: torch.Tensor | None = None  # [*batch, 1] int64 rotations
        self._steps: torch.Tensor | None = None  # [*batch, 1] int64 step count

        shape1 = (*batch_size, 1)
        self._shape1 = torch.Size(shape1)
        self._kernel = pendulum_step_fn(
            p,
            _workspace(self._shape1, dtype, device),
            shape=self._shape1,
            dtype=dtype,
            device=device,
        )
        self.kernel_compiled = False
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*batch_size, 3), dtype=dtype, device=device),
            state=Unbounded(shape=(*batch_size, 2), dtype=dtype, device=device),
            rotations=Unbounded(shape=shape1, dtype=torch.int64, device=device),
            step_count=Bounded(
                low=0, high=p.episode_steps, shape=shape1, dtype=torch.int64, device=device
            ),
            shape=batch_size,
            device=device,
        )
        self.action_spec = Unbounded(shape=shape1, dtype=dtype, device=device)
        self.reward_spec = Unbounded(shape=shape1, dtype=dtype, device=device)
        self.done_spec = Composite(
            done=Categorical(2, shape=shape1, dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=shape1, dtype=torch.bool, device=device),
            truncated=Categorical(2, shape=shape1, dtype=torch.bool, device=device),
            shape=batch_size,
            device=device,
        )
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.set_seed(seed)

    # ----- EnvBase API ---------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        """Seed the env's own generator (:func:`~torchrl_nsg.envs.finite_mdp.env_generator`, so
        that ``seed=k`` next to ``torch.manual_seed(k)`` draws other numbers than the policy)."""
        self._rng = env_generator(seed, self.device)

    def _set(self, **state: torch.Tensor) -> None:
        # plain attribute writes: nn.Module.__setattr__ costs more than a tensor op
        for k, v in state.items():
            self.__dict__[k] = v

    def _observe(self) -> torch.Tensor:
        """``observation [*batch, 3]`` = [ẋ, sin x, cos x] of the current state (the step
        kernel computes the same expression)."""
        x = self._x
        return torch.cat((self._v, torch.sin(x), torch.cos(x)), -1)

    def _output(self, observation: torch.Tensor, **extra: torch.Tensor) -> TensorDict:
        """``observation``, the state, rotations and step count of the current state, and
        ``extra`` (reward, done flags) as a TensorDict."""
        source = {
            "observation": observation,
            "state": torch.cat((wrap_angle(self._x), self._v), -1),
            "rotations": self._rot,
            "step_count": self._steps,
            **extra,
        }
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)

    def _reset_state(self, mask: torch.Tensor | None) -> None:
        """Hang every pendulum (or those where ``mask [*batch, 1]`` is true) down: x₀ = π
        (+ noise), ẋ₀ = 0 (+ noise), rotations and step count 0. The noise is drawn for the whole
        batch whatever the mask (one draw per perturbed coordinate and reset)."""
        p = self.params
        shape1 = self._shape1
        kw = {"dtype": self._dtype, "device": self.device}
        x0 = torch.full(shape1, math.pi, **kw)
        v0 = torch.zeros(shape1, **kw)
        if p.init_angle_noise > 0:
            u = torch.rand(shape1, generator=self._rng, **kw)
            x0 = x0 + (2.0 * u - 1.0) * p.init_angle_noise
        if p.init_velocity_noise > 0:
            u = torch.rand(shape1, generator=self._rng, **kw)
            v0 = v0 + (2.0 * u - 1.0) * p.init_velocity_noise
        k0 = torch.round((x0 - math.pi) * (1.0 / _TWO_PI))
        zero = torch.zeros(shape1, dtype=torch.int64, device=self.device)
        if mask is not None and self._x is not None:
            m = mask.reshape(shape1)
            x0 = torch.where(m, x0, self._x)
            v0 = torch.where(m, v0, self._v)
            k0 = torch.where(m, k0, self._k)
            rot0 = torch.where(m, zero, self._rot)
            steps0 = torch.where(m, zero, self._steps)
        else:
            rot0, steps0 = zero, zero.clone()
        self._set(_x=x0, _v=v0, _k=k0, _rot=rot0, _steps=steps0)

    def _advance(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One control period from the internal state with the torque ``u [*batch, 1]`` (the
        env's dtype; clipped here): RK4 with the clipped torque held, rotation and step count.
        Returns ``(observation [*batch, 3], reward [*batch, 1], done [*batch, 1])`` at the new
        state."""
        x, v, k, rot, steps, obs, reward, done = self._kernel(
            self._x, self._v, self._k, self._rot, self._steps, u
        )
        self._set(_x=x, _v=v, _k=k, _rot=rot, _steps=steps)
        return obs, reward, done

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        """Hang every pendulum (or those flagged by ``_reset``) down: x₀ = π (+ noise), ẋ₀ = 0
        (+ noise), rotations and step count 0."""
        self._reset_state(None if tensordict is None else tensordict.get("_reset", None))
        done = self._steps >= self.episode_steps
        return self._output(
            self._observe(), done=done, terminated=torch.zeros_like(done), truncated=done.clone()
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One control period: RK4 with the clipped torque held, reward at the new state."""
        if self._x is None:
            raise RuntimeError("PendulumSwingUpEnv: call reset() before step()")
        shape1 = (*self.batch_size, 1)
        u = tensordict.get("action")
        if u.shape != shape1:
            raise ValueError(
                f"action: expected shape {tuple(shape1)} (a torque per pendulum), got "
                f"{tuple(u.shape)}"
            )
        if u.dtype != self._dtype:
            u = u.to(self._dtype)
        if self.validate:
            self._check_torque(u, "e.g. step_and_maybe_reset")
        obs, reward, done = self._advance(u)
        return self._output(
            obs, reward=reward, done=done, terminated=torch.zeros_like(done), truncated=done.clone()
        )

    # ----- compiled kernel -----------------------------------------------------------------------
    def compile(self, *, warmup: int | None = None, **kwargs: Any) -> PendulumSwingUpEnv:
        """Run the step kernel (RK4, rotation count, observation, reward, done) as one
        ``torch.compile``d graph (:func:`compiled_pendulum_step`: inductor on CPU, static shapes,
        built on the first step and cached per parameters, batch shape, dtype, device and
        ``kwargs``); returns ``self``. ``PendulumSwingUpEnv(compile=True)`` (or
        ``compile={...}``) calls it after construction.

        This overrides TorchRL's ``EnvBase.compile``, which would compile
        ``step_and_maybe_reset`` with its TensorDict bookkeeping; here only the env's own
        arithmetic is compiled (no graph breaks), and :meth:`step`, :meth:`step_and_maybe_reset`
        and :meth:`step_tensors` all use it. ``warmup`` is accepted for that signature and
        unused (the kernel's inputs have one layout); ``kwargs`` go to ``torch.compile``. The
        compiled kernel agrees with the eager one to rounding (see
        :func:`compiled_pendulum_step`)."""
        del warmup
        self._set(
            _kernel=compiled_pendulum_step(
                self.params, self._shape1, self._dtype, self.device, **kwargs
            ),
            kernel_compiled=True,
        )
        return self

    def eager(self) -> PendulumSwingUpEnv:
        """Back to the eager kernel (undoes :meth:`compile`); returns ``self``."""
        super().eager()
        self._set(
            _kernel=pendulum_step_fn(
                self.params,
                _workspace(self._shape1, self._dtype, self.device),
                shape=self._shape1,
                dtype=self._dtype,
                device=self.device,
            ),
            kernel_compiled=False,
        )
        return self

    # ----- fast tensor path ----------------------------------------------------------------------
    def reset_tensors(self, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Reset every pendulum (``mask=None``) or those where ``mask [*batch]`` (bool) is true,
        exactly as :meth:`reset` with ``_reset`` = ``mask[..., None]`` (same state, same draws
        from the env's generator; ``[*batch, 1]`` masks are accepted too; with ``validate`` the
        mask's dtype and shape are checked). Returns the observation of the whole batch
        ``[*batch, 3]``."""
        if mask is not None and self.validate:
            shapes = (self.batch_size, self._shape1)
            if not torch.is_tensor(mask) or mask.dtype != torch.bool or mask.shape not in shapes:
                shape = tuple(mask.shape) if torch.is_tensor(mask) else type(mask).__name__
                raise ValueError(
                    f"mask: expected a bool tensor of shape {tuple(self.batch_size)}, got {shape}"
                )
        self._reset_state(mask)
        return self._observe()

    def step_tensors(
        self, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, None]:
        """One control period on plain tensors, the same arithmetic as :meth:`step`.

        ``action``: torque ``[*batch, 1]`` or ``[*batch]``. Returns ``(next_observation
        [*batch, 3], reward [*batch], done [*batch] bool, None)``: ``done`` is the 20 s
        truncation (``step_count == episode_steps``); the last entry stands for ``terminated``,
        which this task never is. There is no auto-reset: call :meth:`reset_tensors` with
        ``done`` as the mask. With ``validate`` the NaN-torque and episode-over checks of
        :meth:`step` run (one host sync); without it nothing is checked but the shape.
        """
        if self._x is None:
            raise RuntimeError("PendulumSwingUpEnv: call reset() before step_tensors()")
        u = action
        if u.shape != self._shape1:
            if u.shape != self.batch_size:
                raise ValueError(
                    f"action: expected shape {tuple(self._shape1)} or {tuple(self.batch_size)}, "
                    f"got {tuple(u.shape)}"
                )
            u = u.unsqueeze(-1)
        if u.dtype != self._dtype:
            u = u.to(self._dtype)
        if self.validate:
            self._check_torque(u, "reset_tensors(done)")
        obs, reward, done = self._advance(u)
        return obs, reward.squeeze(-1), done.squeeze(-1), None

    def step_uniforms(self, k: int) -> None:
        """``None``: a step draws nothing (the dynamics are deterministic; the env's generator
        is used by resets only). The hook by which compiled chunks
        (:func:`torchrl_nsg.training.run_online` with ``compile=True``) draw an env's random
        numbers up front; ``k`` is unused."""
        del k

    _RUN_STATE = ("_x", "_v", "_k", "_rot", "_steps")

    def get_run_state(self) -> dict[str, torch.Tensor | None]:
        """The pendulums' state (angles, velocities, turn counters, rotations, step counts) and
        the env generator's state, for checkpoints of :func:`torchrl_nsg.training.run_online`."""
        state = {k: getattr(self, k, None) for k in self._RUN_STATE}
        state = {k: None if v is None else v.clone() for k, v in state.items()}
        return {**state, "rng": self._rng.get_state()}

    def set_run_state(self, run_state: dict[str, torch.Tensor | None]) -> None:
        """Restore what :meth:`get_run_state` returned (the batch shape must match)."""
        x = run_state["_x"]
        if x is not None and tuple(x.shape) != tuple(self._shape1):
            raise ValueError(
                f"run_state: saved batch shape {tuple(x.shape)} differs from the env's "
                f"{tuple(self._shape1)}"
            )
        self._set(**{k: run_state[k] for k in self._RUN_STATE})
        self._rng.set_state(run_state["rng"])

    def _check_torque(self, u: torch.Tensor, how_to_reset: str) -> None:
        """``validate``'s checks of a step (one host sync): finite torques, episodes not over."""
        bad = torch.stack((~torch.isfinite(u).all(), (self._steps >= self.episode_steps).any()))
        bad_u, over = bad.tolist()
        if bad_u:
            raise ValueError(
                "action: contains non-finite torques (NaN or ±inf); only finite torques are "
                "clipped to ±max_torque"
            )
        if over:
            raise RuntimeError(
                "PendulumSwingUpEnv: a pendulum's episode is over (step_count == "
                f"{self.episode_steps}); reset it ({how_to_reset}) before stepping"
            )

    # ----- helpers -------------------------------------------------------------------------------
    @property
    def angle(self) -> torch.Tensor | None:
        """Unwrapped angles x ``[*batch, 1]`` (``None`` before the first reset)."""
        return self._x

    @property
    def velocity(self) -> torch.Tensor | None:
        """Angular velocities ẋ ``[*batch, 1]`` (``None`` before the first reset)."""
        return self._v

    @property
    def rotations(self) -> torch.Tensor | None:
        """Full turns of the current episode ``[*batch, 1]`` (int64, the ``rotations`` entry;
        ``None`` before the first reset)."""
        return self._rot

    def set_state(self, angle: torch.Tensor | float, velocity: torch.Tensor | float) -> None:
        """Put every pendulum at ``angle`` (unwrapped, broadcast to ``[*batch, 1]``) with
        ``velocity``, e.g. to test from constructed states. Keeps step counts and rotations; the
        bottom line last reached becomes the nearest one."""
        if self._x is None:
            raise RuntimeError("PendulumSwingUpEnv: call reset() before set_state()")
        shape1 = (*self.batch_size, 1)
        kw = {"dtype": self._dtype, "device": self.device}
        x = torch.as_tensor(angle, **kw).expand(shape1).clone()
        v = torch.as_tensor(velocity, **kw).expand(shape1).clone()
        self._set(_x=x, _v=v, _k=torch.round((x - math.pi) * (1.0 / _TWO_PI)))


_N_BUFFERS = 10  # intermediates of one RK4 substep (see _rk4_fn)


def _workspace(
    shape: torch.Size, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, ...]:
    """Preallocated intermediates of the eager RK4 kernel, each ``shape``."""
    return tuple(torch.empty(shape, dtype=dtype, device=device) for _ in range(_N_BUFFERS))


def _rk4_fn(p: PendulumParams, buffers: tuple[torch.Tensor, ...] | None = None) -> Callable:
    """``rk4(x, v, w) -> (x', v')``: ``p.substeps`` RK4 steps (Nyström form, module docstring)
    on tensors with ``w = ũ/(m l²)`` held; the constants are folded here, once.

    With ``buffers`` (:func:`_workspace` of the state's shape) every intermediate is written in
    place into them (``out=``), so a call allocates only the two returned tensors; without, each
    op allocates its result (the form ``torch.compile`` traces). Both evaluate the same ops in
    the same order, bit for bit what this module computed before the workspace existed: since
    f is affine in the velocity, f(x', v + δ) = c + (g/l) sin x' − μ/(m l²) δ with
    c = ũ/(m l²) − μ/(m l²) v once per substep, 22 tensor ops per substep.
    """
    n_sub, h, a_s, a_v = p.substeps, p.h, p.a_sin, p.a_vel
    hh, h22, h24, h26, h6 = h / 2, h * h / 2, h * h / 4, h * h / 6, h / 6
    avhh, avh = a_v * hh, a_v * h
    c, s, k1, k2, k3, k4, x2, xh, s23, q = buffers if buffers is not None else (None,) * 10
    add, sin = torch.add, torch.sin

    def rk4(x: torch.Tensor, v: torch.Tensor, w: torch.Tensor):
        for i in range(n_sub):
            cc = add(w, v, alpha=-a_v, out=c)
            kk1 = add(cc, sin(x, out=s), alpha=a_s, out=k1)
            xx2 = add(x, v, alpha=hh, out=x2)
            kk2 = add(cc, sin(xx2, out=s), alpha=a_s, out=k2).add_(kk1, alpha=-avhh)
            t = add(xx2, kk1, alpha=h24, out=s).sin_()
            kk3 = add(cc, t, alpha=a_s, out=k3).add_(kk2, alpha=-avhh)
            xxh = add(x, v, alpha=h, out=xh)
            t = add(xxh, kk2, alpha=h22, out=s).sin_()
            kk4 = add(cc, t, alpha=a_s, out=k4).add_(kk3, alpha=-avh)
            ss23 = add(kk2, kk3, out=s23)
            qq = add(kk1, ss23, alpha=2.0, out=q).add_(kk4)
            ss23.add_(kk1)
            if i == 0:  # fresh results: the inputs are the caller's (the env's state)
                v = add(v, qq, alpha=h6)
                x = add(xxh, ss23, alpha=h26)
            else:
                v.add_(qq, alpha=h6)
                x = add(xxh, ss23, alpha=h26, out=x)
        return x, v

    return rk4


def pendulum_step_fn(
    p: PendulumParams,
    buffers: tuple[torch.Tensor, ...] | None = None,
    *,
    shape: Sequence[int] | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
):
    """The pendulum's step kernel ``step(x, v, k, rot, steps, u) -> (x, v, k, rot, steps,
    observation, reward, done)``: one control period of :class:`PendulumSwingUpEnv`.

    Inputs (each ``[*batch, 1]``): unwrapped angle ``x``, velocity ``v``, bottom line last
    reached ``k`` (float), ``rot`` and ``steps`` (int64), torque ``u`` (not yet clipped). The
    torque is clipped to ±u_max and held through :func:`_rk4_fn`'s substeps; then
    k := clamp(k, ⌊b⌋, ⌈b⌉), b = (x − π)/2π, ``rot`` += |Δk|, ``steps`` += 1, the observation
    ``[*batch, 3]`` = [ẋ, sin x, cos x], the reward cos x − (ẋ/v_s)² and ``done`` = ``steps >=
    episode_steps`` at the new state. The inputs are not modified (every returned state tensor is
    new), so tensors handed out earlier (TensorDict entries) stay valid. ``buffers``: the eager
    workspace (:func:`_workspace`), ``None`` for the functional form that
    :func:`compiled_pendulum_step` compiles. With one velocity scale per pendulum (a tuple in
    ``p``) the kernel holds their reciprocals as a tensor of ``shape`` (``[*batch, 1]``),
    ``dtype`` and ``device``: the same products as with one scale, so a pendulum's reward is
    bit for bit what an env of its scale alone computes.
    """
    rk4 = _rk4_fn(p, buffers)
    umax, a_u, n_ep = p.max_torque, p.a_u, p.episode_steps
    inv_two_pi = 1.0 / _TWO_PI
    if isinstance(p.velocity_scale, tuple):
        inv = [1.0 / v for v in p.velocity_scale]
        inv_vs = torch.tensor(inv, dtype=dtype, device=device).reshape(shape or (-1, 1))
    else:
        inv_vs = 1.0 / p.velocity_scale

    def step(x, v, k, rot, steps, u):
        x, v = rk4(x, v, torch.clamp(u, -umax, umax) * a_u)
        b = (x - math.pi) * inv_two_pi
        k_new = torch.clamp(k, torch.floor(b), torch.ceil(b))
        rot = rot + (k_new - k).abs().to(torch.int64)
        steps = steps + 1
        cos = torch.cos(x)
        obs = torch.cat((v, torch.sin(x), cos), -1)
        reward = cos - (v * inv_vs).square()
        return x, v, k_new, rot, steps, obs, reward, steps >= n_ep

    return step


_COMPILED: dict[tuple, Callable] = {}
#: eager ``torch.add(a, b, alpha=c)`` rounds once, as fma(b, c, a) (ATen's kernel, scalar and
#: vectorised); inductor's C++ is built with ``-ffp-contract=off`` by default and rounds
#: a + b·c twice. Letting gcc contract makes the compiled step round as the eager one: one step
#: is then bit for bit identical (measured), without it 1 ulp differs per step in a few entries.
_INDUCTOR_OPTIONS = {"cpp.enable_floating_point_contract_flag": "fast"}


def compiled_pendulum_step(
    p: PendulumParams,
    shape: torch.Size,
    dtype: torch.dtype,
    device: torch.device,
    **compile_kwargs: Any,
) -> Callable:
    """:func:`pendulum_step_fn` under ``torch.compile`` (inductor, ``fullgraph``, static shapes),
    one compiled function per ``(p, shape, dtype, device, compile_kwargs)``, cached for the
    process (``compile_kwargs`` override the defaults ``dynamic=False, fullgraph=True`` and
    ``options`` = :data:`_INDUCTOR_OPTIONS`, fused multiply-adds as eager's). The graph is built
    on the first call (tens of seconds on CPU; bench/bench_pendulum.py reports it). The C++
    kernel agrees with the eager one to rounding (a step is bit for bit the same in the cases
    measured; over 1000 steps of spinning pendulums 2.8e-13, tests/test_pendulum_env.py), not
    bit for bit in general: gcc may contract other products too. Dynamo's recompile limit (8 per
    code object) bounds the distinct keys one process can compile."""
    kwargs = {"dynamic": False, "fullgraph": True, "options": dict(_INDUCTOR_OPTIONS)}
    kwargs.update(compile_kwargs)
    key = (p, torch.Size(shape), dtype, torch.device(device), repr(sorted(kwargs.items())))
    fn = _COMPILED.get(key)
    if fn is None:
        step = pendulum_step_fn(p, shape=shape, dtype=dtype, device=device)
        fn = torch.compile(step, **kwargs)
        _COMPILED[key] = fn
    return fn


def rk4_pendulum(x, v, u_clipped, p: PendulumParams, *, sin=torch.sin):
    """``p.substeps`` classical RK4 steps of h = ``p.h`` with the torque held (zero-order hold).

    ``x``, ``v``, ``u_clipped``: angle, velocity and clipped torque ũ (torch tensors of one
    shape, or Python floats with ``sin=math.sin``). Returns (x, v) after one control period; the
    stages are the Runge–Kutta–Nyström form of RK4 given in the module docstring. Tensors go
    through :func:`_rk4_fn` (the env's kernel, here without a workspace; ``sin`` is then
    ``torch.sin`` whatever is passed); the float path does the same arithmetic in the same order.
    """
    h, a_s, a_v = p.h, p.a_sin, p.a_vel
    hh, h22, h24, h26, h6 = h / 2, h * h / 2, h * h / 4, h * h / 6, h / 6
    avhh, avh = a_v * hh, a_v * h
    w = u_clipped * p.a_u  # ũ/(m l²), held for the whole period
    if torch.is_tensor(x):
        return _rk4_fn(p)(x, v, w)
    for _ in range(p.substeps):
        c = w + -a_v * v
        k1 = c + a_s * sin(x)
        x2 = x + hh * v
        k2 = c + a_s * sin(x2) + -avhh * k1
        k3 = c + a_s * sin(x2 + h24 * k1) + -avhh * k2
        xh = x + h * v
        k4 = c + a_s * sin(xh + h22 * k2) + -avh * k3
        s23 = k2 + k3
        v = v + h6 * (k1 + 2.0 * s23 + k4)
        x = xh + h26 * (s23 + k1)
    return x, v


class PendulumSwingUpGymEnv(gymnasium.Env):
    """One pendulum of :class:`PendulumSwingUpEnv` as a gymnasium environment (numpy API).

    Same keyword arguments as :class:`PendulumSwingUpEnv` (no batch, dtype, device, seed):
    observation ``Box(3,)`` float64 [ẋ, sin x, cos x]; action ``Box(1,)`` unbounded torque u
    (clipped to ±``max_torque`` by the dynamics; NaN and ±inf are refused); reward
    cos x − (ẋ/velocity_scale)²; ``terminated`` always ``False``, ``truncated`` ``True`` at the
    episode end (step ``episode_steps``), so it is registered without a ``TimeLimit``. ``info``
    holds ``state`` ([x wrapped to (−π, π], ẋ]), ``rotations`` and ``step_count`` as the batched
    env defines them. ``reset(seed=...)`` seeds ``self.np_random``, which draws the start
    perturbation (if any). The dynamics are :func:`rk4_pendulum` on Python floats: the same
    arithmetic as the batched env.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, **params: Any) -> None:
        self.params = check_pendulum_params(**params)
        self.episode_steps = self.params.episode_steps
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
        self.action_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float64)
        self._x: float | None = None
        self._v = 0.0
        self._k = 0.0
        self._rot = 0
        self._steps = 0

    def _obs(self) -> np.ndarray:
        return np.array([self._v, math.sin(self._x), math.cos(self._x)], dtype=np.float64)

    def _info(self) -> dict[str, Any]:
        wrapped = math.pi - (math.pi - self._x) % _TWO_PI
        return {
            "state": np.array([wrapped, self._v], dtype=np.float64),
            "rotations": np.int64(self._rot),
            "step_count": np.int64(self._steps),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """x₀ = π (+ U(±init_angle_noise)), ẋ₀ = 0 (+ U(±init_velocity_noise))."""
        super().reset(seed=seed)
        p = self.params
        x, v = math.pi, 0.0
        if p.init_angle_noise > 0:
            x += (2.0 * float(self.np_random.random()) - 1.0) * p.init_angle_noise
        if p.init_velocity_noise > 0:
            v += (2.0 * float(self.np_random.random()) - 1.0) * p.init_velocity_noise
        self._x, self._v = x, v
        self._k = float(round((x - math.pi) * (1.0 / _TWO_PI)))
        self._rot, self._steps = 0, 0
        return self._obs(), self._info()

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One control period with the torque ``action`` (shape ``(1,)`` or a scalar)."""
        if self._x is None:
            raise RuntimeError("PendulumSwingUpGymEnv: call reset() before step()")
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action: expected one torque (a number), got {action!r}") from None
        if a.size != 1:
            raise ValueError(f"action: expected one torque, got shape {a.shape}")
        u = float(a.reshape(()))
        if not math.isfinite(u):
            raise ValueError(
                f"action: torque must be finite, got {u!r} (only finite torques are clipped)"
            )
        if self._steps >= self.episode_steps:
            raise RuntimeError("PendulumSwingUpGymEnv: the episode is over; call reset()")
        p = self.params
        u = min(max(u, -p.max_torque), p.max_torque)
        x, v = rk4_pendulum(self._x, self._v, u, p, sin=math.sin)
        b = (x - math.pi) * (1.0 / _TWO_PI)
        k = min(max(self._k, float(math.floor(b))), float(math.ceil(b)))
        self._rot += int(abs(k - self._k))
        self._x, self._v, self._k = x, v, k
        self._steps += 1
        reward = math.cos(x) - (v * (1.0 / p.velocity_scale)) ** 2
        truncated = self._steps >= self.episode_steps
        return self._obs(), reward, False, truncated, self._info()
