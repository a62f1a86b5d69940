"""The thesis's finite MDPs as single-chain gymnasium environments.

For users outside TorchRL: :class:`FiniteMDPGymEnv` runs one chain of a finite MDP (no batch), and
:func:`register_envs` makes the thesis tasks available to ``gymnasium.make`` (and therefore to
``torchrl.envs.GymEnv``) under the ``torchrl_nsg/`` namespace. The tasks are continuing
(average reward, thesis eq 2.6): an episode never terminates and the ids are registered without a
time limit (``max_episode_steps=None``); pass ``max_episode_steps=T`` to ``gymnasium.make`` to cut
the stream into pieces of length T.
"""

from __future__ import annotations

import inspect
from typing import Any, ClassVar

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from torchrl_nsg._validation import check_action_index
from torchrl_nsg.envs.finite_mdp import check_mdp_tensors
from torchrl_nsg.envs.generators import GENERATORS, FiniteMDP, make_mdp

__all__ = [
    "ENV_IDS",
    "PENDULUM_ID",
    "FiniteMDPGymEnv",
    "UnknownKeywordError",
    "make_pendulum_gym_env",
    "register_envs",
]

#: registered id -> kwargs of :class:`FiniteMDPGymEnv` (the generic id needs the caller's kwargs).
ENV_IDS: dict[str, dict[str, Any]] = {
    "torchrl_nsg/FiniteMDP-v0": {},
    "torchrl_nsg/KakadeTwoState-v0": {"task": "kakade_two_state"},
    "torchrl_nsg/ThreeState-v0": {"task": "three_state"},
    # 7 states as the thesis's fig 4.1B/C; the MDP itself is drawn from ``mdp_seed``.
    "torchrl_nsg/Torus-v0": {"task": "torus", "n_states": 7, "mdp_seed": 0},
    # 20 states as the random-MDP study of ch. 5.5.1.
    "torchrl_nsg/RandomMDP-v0": {"task": "random_mdp", "n_states": 20, "mdp_seed": 0},
    "torchrl_nsg/GammaTrap-v0": {"task": "gamma_trap_three_state", "mdp_seed": 0},
}

_ENTRY_POINT = "torchrl_nsg.envs.gym:FiniteMDPGymEnv"

#: the pendulum swing-up of thesis §3.2.5 (an episodic task: the env itself truncates at 20 s).
PENDULUM_ID = "torchrl_nsg/PendulumSwingUp-v0"
_PENDULUM_ENTRY_POINT = "torchrl_nsg.envs.gym:make_pendulum_gym_env"


def _keyword_names(fn: Any) -> set[str] | None:
    """The keyword arguments ``fn`` accepts (``None``: any, it takes ``**kwargs``)."""
    params = inspect.signature(fn).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return {p.name for p in params if p.kind in kinds}


class UnknownKeywordError(ValueError, TypeError):
    """An unknown keyword argument of an environment constructor: a ValueError naming the
    keyword (the package's convention) that is also the TypeError Python raises for an
    unexpected keyword, and says so in its message, so that the tools that retry without a
    keyword they pass (``gymnasium.make``'s ``render_mode``, ``torchrl.envs.GymEnv``'s
    ``frameskip``) still do."""


def _refuse_unknown(kwargs: dict[str, Any], accepted: set[str], owner: str, what: str) -> None:
    """An :class:`UnknownKeywordError` naming the first keyword of ``kwargs`` not in
    ``accepted`` (``what`` introduces the accepted ones in the message, or, when none are,
    says why)."""
    unknown = [k for k in kwargs if k not in accepted]
    if unknown:
        k = unknown[0]
        note = f"{what}: {sorted(accepted)}" if accepted else what
        raise UnknownKeywordError(
            f"{k}: {owner}.__init__() got an unexpected keyword argument {k!r} ({note})"
        )


def make_pendulum_gym_env(**params: Any) -> gymnasium.Env:
    """The entry point of :data:`PENDULUM_ID`: a
    :class:`~torchrl_nsg.envs.PendulumSwingUpGymEnv` with the physical parameters ``params``
    (those of :func:`~torchrl_nsg.envs.check_pendulum_params`); an unknown keyword is refused
    with a ValueError naming it (``gymnasium.make(PENDULUM_ID, bogus=1)``)."""
    from torchrl_nsg.envs.pendulum import PendulumSwingUpGymEnv, check_pendulum_params

    accepted = _keyword_names(check_pendulum_params)
    if accepted is not None:
        _refuse_unknown(params, accepted, "PendulumSwingUpGymEnv", "its parameters")
    return PendulumSwingUpGymEnv(**params)


class FiniteMDPGymEnv(gymnasium.Env):
    """One chain of a finite MDP as a gymnasium environment (continuing task).

    Give the MDP either as tensors (``P[S, A, S]``, ``R[S, A, S]``,
    ``features[S, *feature_shape]``), as a :class:`~torchrl_nsg.envs.FiniteMDP` (``mdp=``), or
    by generator name (``task=``, one of :func:`~torchrl_nsg.envs.make_mdp`'s names) with the
    generator's keyword arguments (``n_states=...`` etc.); ``mdp_seed`` seeds the
    ``torch.Generator`` of random generators (the registered random tasks use ``mdp_seed=0``).
    A keyword that is neither an argument of this class nor of the task's generator (e.g.
    ``gymnasium.make("torchrl_nsg/KakadeTwoState-v0", bogus=1)``) is refused with an
    :class:`UnknownKeywordError` naming that keyword (a ValueError, and the TypeError of an
    unexpected keyword that gymnasium and ``torchrl.envs.GymEnv`` expect).

    Observation: the feature vector φ(s) (a ``Box`` of shape ``feature_shape`` whose bounds are
    the smallest and largest entry of the feature table). Action:
    ``Discrete(A)``. ``info["state"]`` holds the integer state (``np.int64``; through
    ``torchrl.envs.GymEnv`` read it with ``default_info_dict_reader(["state"],
    spec={"state": Categorical(S)})``). ``terminated`` and ``truncated``
    are always ``False``. ``reset(seed=...)`` seeds ``self.np_random``, which draws s₀ from
    ``initial_distribution`` (default uniform) and every next state, so trajectories are
    reproducible.

    Attributes:
        mdp: the :class:`~torchrl_nsg.envs.FiniteMDP` (float64 torch tensors, incl. ``theta0``).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        P: torch.Tensor | np.ndarray | None = None,
        R: torch.Tensor | np.ndarray | None = None,
        features: torch.Tensor | np.ndarray | None = None,
        *,
        mdp: FiniteMDP | None = None,
        task: str | None = None,
        mdp_seed: int | None = None,
        initial_distribution: torch.Tensor | np.ndarray | None = None,
        feature_ndim: int = 1,
        dtype: type | np.dtype = np.float64,
        validate: bool = True,
        **task_kwargs: Any,
    ) -> None:
        given = [
            P is not None or R is not None or features is not None,
            mdp is not None,
            task is not None,
        ]
        if sum(given) != 1:
            raise ValueError(
                "task: give exactly one of (P, R, features), mdp= or task= (a generator name: "
                "kakade_two_state, three_state, torus, random_mdp, gamma_trap_three_state)"
            )
        if task_kwargs and task is None:
            _refuse_unknown(
                task_kwargs, set(), "FiniteMDPGymEnv", "a generator's keywords need task="
            )
        if task is not None:
            fn = GENERATORS.get(task) if isinstance(task, str) else None
            accepted = None if fn is None else _keyword_names(fn)  # unknown task: make_mdp's
            if accepted is not None:
                _refuse_unknown(
                    task_kwargs, accepted, "FiniteMDPGymEnv",
                    f"the keywords of task {task!r}" if accepted else f"task {task!r} takes none",
                )  # fmt: skip
            if mdp_seed is not None:
                if fn is not None and "generator" not in inspect.signature(fn).parameters:
                    raise ValueError(f"mdp_seed: task {task!r} is deterministic (takes no seed)")
                task_kwargs["generator"] = torch.Generator().manual_seed(int(mdp_seed))
            mdp = make_mdp(task, **task_kwargs)
        if mdp is not None:
            P, R, features = mdp.P, mdp.R, mdp.features
        if P is None or R is None or features is None:
            missing = [n for n, v in (("P", P), ("R", R), ("features", features)) if v is None]
            raise ValueError(f"{missing[0]}: required (with P, R and features)")
        m = check_mdp_tensors(
            P,
            R,
            features,
            initial_distribution=initial_distribution,
            feature_ndim=feature_ndim,
            validate=validate,
        )
        if mdp is None:
            mdp = FiniteMDP(m.P, m.R, m.features)
        self.mdp = mdp
        self.n_states, self.n_actions = m.n_states, m.n_actions
        self._dtype = np.dtype(dtype)
        P_np = m.P.detach().to(torch.float64).cpu().numpy()
        cdf = np.cumsum(P_np, -1)
        self._cdf = cdf / cdf[..., -1:]  # [S, A, S]; exact 1 at the end (see FiniteMDPEnv)
        self._R = m.R.detach().to(torch.float64).cpu().numpy()
        self._features = m.features.detach().cpu().numpy().astype(self._dtype)  # [S, *fs]
        cdf0 = np.cumsum(m.d0.detach().to(torch.float64).cpu().numpy())
        self._cdf0 = cdf0 / cdf0[-1]
        self.observation_space = spaces.Box(
            low=self._features.min(),
            high=self._features.max(),
            shape=tuple(m.feature_shape),
            dtype=self._dtype,
        )
        self.action_space = spaces.Discrete(self.n_actions)
        self._state: int | None = None

    def _draw(self, cdf: np.ndarray) -> int:
        """Inverse-CDF draw from a cumulative row ``cdf[S]`` (last entry exactly 1)."""
        return int(np.count_nonzero(cdf[:-1] <= self.np_random.random()))

    def _obs(self) -> np.ndarray:
        return self._features[self._state].copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw s₀ ~ ``initial_distribution``; ``options={"state": s}`` starts at ``s`` instead."""
        super().reset(seed=seed)
        if options is not None and "state" in options:
            s = int(options["state"])
            if not 0 <= s < self.n_states:
                raise ValueError(f"options['state']: must lie in [0, {self.n_states}), got {s}")
            self._state = s
        else:
            self._state = self._draw(self._cdf0)
        return self._obs(), {"state": np.int64(self._state)}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """s' ~ p(·|s, a), reward r(s, a, s'); never terminates.

        ``action``: one integer in ``[0, A)`` (Python or numpy integer, 0-dim array or tensor;
        an integral float such as ``1.0`` is accepted, ``0.9`` and arrays with dims are refused
        with a ValueError naming ``action``)."""
        if self._state is None:
            raise RuntimeError("FiniteMDPGymEnv: call reset() before step()")
        a = check_action_index("action", action, self.n_actions)
        s = self._state
        s_next = self._draw(self._cdf[s, a])
        reward = float(self._R[s, a, s_next])
        self._state = s_next
        return self._obs(), reward, False, False, {"state": np.int64(s_next)}


def register_envs() -> list[str]:
    """Register the thesis tasks with gymnasium (ids in :data:`ENV_IDS` and
    :data:`PENDULUM_ID`); idempotent.

    Ids already in ``gymnasium.registry`` are left alone. Returns the ids registered by this call.
    All ids have ``max_episode_steps=None``: no ``TimeLimit`` wrapper (the finite MDPs are
    continuing tasks; the pendulum sets ``truncated`` itself at the end of its 20 s episode).
    """
    new = []
    for env_id, kwargs in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id, entry_point=_ENTRY_POINT, max_episode_steps=None, kwargs=dict(kwargs)
        )
        new.append(env_id)
    if PENDULUM_ID not in gymnasium.registry:
        gymnasium.register(
            id=PENDULUM_ID, entry_point=_PENDULUM_ENTRY_POINT, max_episode_steps=None, kwargs={}
        )
        new.append(PENDULUM_ID)
    return new
