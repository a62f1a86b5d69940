"""Layer 2: the thesis tasks as batched TorchRL environments and as gymnasium environments.

Importing this package registers the gymnasium ids of :data:`ENV_IDS` and :data:`PENDULUM_ID`
(see :func:`register_envs`),
so that ``gymnasium.make("torchrl_nsg/KakadeTwoState-v0")`` and
``torchrl.envs.GymEnv("torchrl_nsg/KakadeTwoState-v0")`` work after ``import torchrl_nsg.envs``.
"""

from torchrl_nsg.envs.finite_mdp import FiniteMDPEnv, MDPTensors, check_mdp_tensors
from torchrl_nsg.envs.generators import (
    FiniteMDP,
    gamma_trap_three_state,
    kakade_two_state,
    make_mdp,
    random_mdp,
    three_state,
    torus,
)
from torchrl_nsg.envs.gym import ENV_IDS, PENDULUM_ID, FiniteMDPGymEnv, register_envs
from torchrl_nsg.envs.pendulum import (
    PendulumSwingUpEnv,
    PendulumSwingUpGymEnv,
    check_pendulum_params,
    wrap_angle,
)

register_envs()

__all__ = [
    "ENV_IDS",
    "PENDULUM_ID",
    "FiniteMDP",
    "FiniteMDPEnv",
    "FiniteMDPGymEnv",
    "MDPTensors",
    "PendulumSwingUpEnv",
    "PendulumSwingUpGymEnv",
    "check_mdp_tensors",
    "check_pendulum_params",
    "gamma_trap_three_state",
    "kakade_two_state",
    "make_mdp",
    "random_mdp",
    "register_envs",
    "three_state",
    "torus",
    "wrap_angle",
]
