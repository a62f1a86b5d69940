"""Shared fixtures: seeded float64 random-MDP cases with per-MDP sigmoid policies, and a terminal
summary of the largest relative errors seen against finite differences."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from exact_helpers import ALL_CASES, FD_ERRORS, SMALL_CASES, Case, case_id, make_case


@pytest.fixture(scope="session", autouse=True)
def _single_thread():
    """The tests' tensors are tiny: intra-op threads only add synchronization, and on a loaded
    2-core machine they make a step-by-step simulation ~10x slower. Restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True)
def _seed_torch():
    """Every test starts from the same global RNG state (the actors sample from it)."""
    torch.manual_seed(0)


@pytest.fixture(params=SMALL_CASES, ids=case_id)
def small_case(request) -> Case:
    """3- and 7-state random MDPs, θ = generator θ0 or an independent random θ."""
    return make_case(*request.param)


@pytest.fixture(params=ALL_CASES, ids=case_id)
def any_case(request) -> Case:
    """The small cases plus two 20-state random MDPs."""
    return make_case(*request.param)


_SLOW_LIST = Path(__file__).with_name("slow_tests.txt")


def pytest_collection_modifyitems(config, items):
    """Mark the tests listed in ``slow_tests.txt`` (node ids) with ``slow``."""
    lines = _SLOW_LIST.read_text().splitlines()
    slow = {ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")}
    for item in items:
        if item.nodeid in slow:
            item.add_marker(pytest.mark.slow)


def pytest_terminal_summary(terminalreporter):
    if FD_ERRORS:
        terminalreporter.section("max relative errors against finite differences")
        for name, err in sorted(FD_ERRORS.items()):
            terminalreporter.write_line(f"{name:>40s}: {err:.2e}")
