"""The ``Examples:`` blocks of the public losses, critics, policies, modules and envs run.

One test per module: ``doctest`` over the module's docstrings (module, classes, functions),
which must all pass, and at least one example must have run (a module whose examples vanished
fails). The global torch RNG, which some examples seed, is restored after each module.
"""

from __future__ import annotations

import doctest
import importlib

import pytest
import torch

MODULES = [
    "torchrl_nsg.objectives.common",
    "torchrl_nsg.objectives.ntd",
    "torchrl_nsg.objectives.extended_ntd",
    "torchrl_nsg.objectives.kimura_ac",
    "torchrl_nsg.objectives.gpomdp",
    "torchrl_nsg.objectives.konda_ac",
    "torchrl_nsg.objectives.nac",
    "torchrl_nsg.objectives.lslsd_pg",
    "torchrl_nsg.objectives.nsg",
    "torchrl_nsg.objectives.exact_metric",
    "torchrl_nsg.objectives.lsd_loss",
    "torchrl_nsg.objectives.registry",
    "torchrl_nsg.objectives.exact_lsd",
    "torchrl_nsg.objectives.logit_box",
    "torchrl_nsg.objectives.recording",
    "torchrl_nsg.objectives.split_half_iota",
    "torchrl_nsg.objectives.continuing_chain",
    "torchrl_nsg.modules.random_features",
    "torchrl_nsg.modules.value_critic",
    "torchrl_nsg.modules.lsd_critic",
    "torchrl_nsg.modules.finite_policies",
    "torchrl_nsg.modules.gaussian_mlp",
    "torchrl_nsg.modules.rbf",
    "torchrl_nsg.modules.hidden_unit_adjustment",
    "torchrl_nsg.modules.actor_adapter",
    "torchrl_nsg.envs.finite_mdp",
    "torchrl_nsg.envs.pendulum",
    "torchrl_nsg.training",
    "torchrl_nsg.populations",
    "torchrl_nsg.gym_learners",
    "torchrl_nsg._lms",
    "torchrl_nsg._tracing",
]


def test_every_public_library_module_is_listed() -> None:
    """Each public module of objectives/ and modules/ carries examples, so it is listed above."""
    import pkgutil

    import torchrl_nsg.modules
    import torchrl_nsg.objectives

    found = {
        f"{pkg.__name__}.{m.name}"
        for pkg in (torchrl_nsg.objectives, torchrl_nsg.modules)
        for m in pkgutil.iter_modules(pkg.__path__)
        if not m.name.startswith("_") and m.name != "score_policy"  # an interface only
    }
    assert found - set(MODULES) == set()


@pytest.mark.parametrize("name", MODULES)
def test_module_examples_run(name: str) -> None:
    module = importlib.import_module(name)
    with torch.random.fork_rng(devices=[]):
        result = doctest.testmod(
            module,
            optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
            report=False,
        )
    assert result.attempted > 0, f"{name}: no examples found"
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed"
