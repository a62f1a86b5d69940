"""The normalized RBF features of the pendulum's critic (``torchrl_nsg.modules.rbf``): grid and
widths, normalization, periodicity in the angle, peaks, the observation helper, dtypes and
argument checks."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_nsg.modules.rbf import NormalizedRBF, state_from_observation

DTYPE = torch.float64


def _states(*batch, seed=0, v_max=20.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = (2 * torch.rand(batch, generator=g, dtype=DTYPE) - 1) * 3 * math.pi  # several turns
    v = (2 * torch.rand(batch, generator=g, dtype=DTYPE) - 1) * v_max
    return torch.stack([x, v], -1)


@pytest.mark.parametrize("grid", [(15, 15), (5, 5), (3, 3), (4, 2)])
def test_grid_shapes_and_normalization(grid):
    rbf = NormalizedRBF(grid)
    n_x, n_v = grid
    assert rbf.n_features == n_x * n_v and rbf.centers.shape == (n_x * n_v, 2)
    cx, cv = rbf.centers[:, 0].reshape(n_x, n_v), rbf.centers[:, 1].reshape(n_x, n_v)
    # angle-major order; angles in (−π, π] with spacing 2π/n_x and one at 0; ẋ from −15 to 15
    assert bool((cx[:, :1] == cx).all()) and bool((cv[:1] == cv).all())
    assert float(cx.min()) > -math.pi and float(cx.max()) <= math.pi + 1e-15
    assert bool((cx[:, 0] == 0).any())
    torch.testing.assert_close(
        cx[1:, 0] - cx[:-1, 0], torch.full((n_x - 1,), 2 * math.pi / n_x, dtype=DTYPE)
    )
    assert cv[0, 0] == -15 and cv[0, -1] == 15
    torch.testing.assert_close(
        rbf.widths, torch.tensor([2 * math.pi / n_x, 30 / (n_v - 1)], dtype=DTYPE)
    )
    s = _states(6, 7)
    b = rbf(s)
    assert b.shape == (6, 7, n_x * n_v) and b.dtype == DTYPE
    assert bool((b > 0).all())
    torch.testing.assert_close(b.sum(-1), torch.ones(6, 7, dtype=DTYPE), rtol=0, atol=1e-15)


def test_matches_doya_formula():
    rbf = NormalizedRBF((5, 4))
    s = _states(50, seed=1)
    d = s.unsqueeze(-2) - rbf.centers
    dx = torch.atan2(d[..., 0].sin(), d[..., 0].cos())  # wrapped angle difference
    a = torch.exp(-((dx / rbf.widths[0]) ** 2) - (d[..., 1] / rbf.widths[1]) ** 2)
    torch.testing.assert_close(rbf(s), a / a.sum(-1, keepdim=True), rtol=1e-13, atol=1e-15)


def test_periodic_in_the_angle():
    rbf = NormalizedRBF((15, 15))
    s = _states(200, seed=2)
    shifted = s + torch.tensor([2 * math.pi, 0.0], dtype=DTYPE)
    # 2π shifts of x up to 4π: rounding of x ± 2π is ~1e-15, features move by O(1) times that
    torch.testing.assert_close(rbf(shifted), rbf(s), rtol=0, atol=1e-12)
    v = torch.linspace(-15, 15, 31, dtype=DTYPE)
    at_pi = rbf(torch.stack([torch.full_like(v, math.pi), v], -1))
    for eps in (1e-6, 1e-9):
        near = rbf(torch.stack([torch.full_like(v, -math.pi + eps), v], -1))
        # |∂b_k/∂x| <= 2·max_j|∂ ln a_j/∂x| = 2·2π/w_x² < 72 for w_x = 2π/15: |Δb| < 72 eps
        assert float((near - at_pi).abs().max()) < 72 * eps


def test_peak_at_its_own_center():
    rbf = NormalizedRBF((5, 5))
    b = rbf(rbf.centers)  # [K, K]: row j is the features at center j
    K = rbf.n_features
    assert torch.equal(b.argmax(-1), torch.arange(K))  # at center k, feature k dominates
    assert torch.equal(b.argmax(0), torch.arange(K))  # feature k is largest at its own center
    # where the grid is symmetric about center k the feature has a local maximum there: in x for
    # every center (periodic grid), in ẋ only on the ẋ = 0 row (the ẋ grid ends at ±15)
    h = 1e-3 * rbf.widths
    k = torch.arange(K)
    for dirn in ([1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]):
        moved = rbf(rbf.centers + h * torch.tensor(dirn, dtype=DTYPE))
        sel = k if dirn[1] == 0 else k[rbf.centers[:, 1] == 0]
        assert bool((moved[sel, sel] < b[sel, sel]).all())


def test_far_states_and_float32():
    rbf = NormalizedRBF((3, 3))
    b = rbf(torch.tensor([[0.0, 1e4], [0.0, -1e4]], dtype=DTYPE))  # every a_k underflows
    assert bool(torch.isfinite(b).all())
    torch.testing.assert_close(b.sum(-1), torch.ones(2, dtype=DTYPE))
    # all the weight on the top (bottom) velocity row, most of it at the angle center x = 0
    top, bottom = b.reshape(2, 3, 3)[0, :, 2], b.reshape(2, 3, 3)[1, :, 0]
    torch.testing.assert_close(top.sum(), torch.tensor(1.0, dtype=DTYPE), rtol=0, atol=1e-15)
    torch.testing.assert_close(bottom.sum(), torch.tensor(1.0, dtype=DTYPE), rtol=0, atol=1e-15)
    assert int(top.argmax()) == 1 and int(bottom.argmax()) == 1
    r32 = NormalizedRBF((5, 5), dtype=torch.float32)
    s = _states(10, seed=3)
    out = r32(s.float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), NormalizedRBF((5, 5))(s), rtol=0, atol=1e-5)


def test_observation_helper():
    s = _states(4, 9, seed=4)
    obs = torch.stack([s[..., 1], s[..., 0].sin(), s[..., 0].cos()], -1)  # [ẋ, sin x, cos x]
    back = state_from_observation(obs)
    x = torch.atan2(s[..., 0].sin(), s[..., 0].cos())
    torch.testing.assert_close(back, torch.stack([x, s[..., 1]], -1), rtol=0, atol=1e-15)
    assert float(back[..., 0].min()) > -math.pi and float(back[..., 0].max()) <= math.pi
    rbf = NormalizedRBF((15, 15))
    torch.testing.assert_close(rbf.from_observation(obs), rbf(s), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "args,kwargs,field",
    [
        (((1, 5),), {}, "grid"),
        (((5, 1),), {}, "grid"),
        (((5,),), {}, "grid"),
        (((5, 5, 5),), {}, "grid"),
        (((5.5, 5),), {}, "grid"),
        (("ab",), {}, "grid"),
        (((5, 5),), {"v_max": 0.0}, "v_max"),
        (((5, 5),), {"dtype": torch.int32}, "dtype"),
    ],
)
def test_bad_arguments_raise(args, kwargs, field):
    with pytest.raises(ValueError, match=field):
        NormalizedRBF(*args, **kwargs)


def test_bad_inputs_raise():
    rbf = NormalizedRBF((3, 3))
    with pytest.raises(ValueError, match="state"):
        rbf(torch.zeros(4, 3, dtype=DTYPE))
    with pytest.raises(ValueError, match="observation"):
        state_from_observation(torch.zeros(4, 2, dtype=DTYPE))
    with pytest.raises(ValueError, match="observation"):
        rbf.from_observation(torch.zeros(4, 2, dtype=DTYPE))


@pytest.mark.parametrize("grid", [(15, 15), (3, 3), (5, 4)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_separable_evaluation_is_bit_for_bit_the_grid_formula(grid, dtype):
    """The exponent is computed per grid axis and combined by one broadcast: exactly
    (torch.equal) the element-wise formula on the whole grid, from the state and from the
    observation, for a float32 input too (converted as the grid formula converts it), and after
    the module is moved to another dtype (the axes follow ``centers``)."""

    def grid_formula(rbf, state):
        d = state.to(rbf.centers.dtype).unsqueeze(-2) - rbf.centers
        dx = torch.remainder(d[..., 0] + math.pi, 2 * math.pi) - math.pi
        la = -((dx / rbf.widths[0]) ** 2) - (d[..., 1] / rbf.widths[1]) ** 2
        return torch.softmax(la, -1)

    rbf = NormalizedRBF(grid)
    obs = 10 * torch.randn(30, 7, 3, generator=torch.Generator().manual_seed(1), dtype=dtype)
    s = state_from_observation(obs)
    assert torch.equal(rbf(s), grid_formula(rbf, s))
    assert torch.equal(rbf.from_observation(obs), grid_formula(rbf, s))
    rbf32 = NormalizedRBF(grid).to(torch.float32)
    assert rbf32.from_observation(obs).dtype == torch.float32
    assert torch.equal(rbf32(s), grid_formula(rbf32, s))
