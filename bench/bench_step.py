"""Per-step cost of a full learning step: the package's runner vs the same math in bare torch.

One learning step of N independent learners, each on its own ``random_mdp(S)`` (ch. 5.5.1, S = 20
states unless ``--states``) with a sigmoid policy: sample a ~ π(·|s) and its score ψ, env
transition s' ~ p(·|s, a) and reward, the estimator's update, θ := θ + α·direction (no step for a
learner whose direction is not finite). ``N = 0`` in ``--sizes`` is one learner as a user writes
it, without a population dim (``population_shape=()``: its per-learner state is 0-d); its bare
loop is the one-learner loop of N = 1.

Loops timed side by side in one run (sizes and loops interleaved in every repeat, median):

* ``package`` — :func:`torchrl_nsg.training.run_online` with the package's env, policy and loss;
  the env is wrapped in :class:`~torchrl_nsg.training.ContinuingChains`, so the repeated timed
  calls continue one chain per learner, as the bare loops do (unwrapped, every call would
  restart the chains from s₀: the LSD critic then sees a jump per call and spends most of its
  time in the accumulate phase — at N = 1000, 422 of 1000 LSLSD-PG learners after 6 calls of
  50 steps against 5 after one call of 300);
* ``bare`` — the same math written below as a few bare torch ops per step (eager): the reference
  for the package's per-step overhead;
* ``numpy`` (NTD, N = 1 only) — the same NTD step as a plain numpy loop, one learner;
* ``max_gain``, ``fisher``, ``both`` — the package's NTD with the stability options
  (``max_gain=1``, ``max_fisher_norm=0.05``, both): their cost per step against ``package``;
* ``compiled`` (``--compile``; NTD, GPOMDP, Kimura's AC, Konda's AC, LSLSD-PG:b*, NSG) —
  ``run_online(..., compile=True)``: chunks of 16 steps per ``torch.compile``d call (inductor),
  the chunk's uniforms drawn up front; its compile time (the first call of the 16-step graph)
  is printed apart, and before timing, each compiled loop's run of 32 steps is checked against
  the same run with ``torch.compile`` replaced by the identity (the eager step fed the same
  draws): the largest difference of θ and of the loss's state (relative to each tensor's
  scale, at least 1) is printed, and the bench stops if it exceeds 1e-10 (Konda's AC, whose
  ridge solves amplify rounding, LSLSD-PG:b*, whose baseline weight υ does, and NSG, whose
  eigenvalue cutoff 1e-12 does: 1e-2) or if the loss fell back to eager chunks. The LSD
  critic of LSLSD-PG:b* and NSG runs every learner's phase branches in a compiled chunk
  (lsd_critic.py, *Compiled chunks*): their compiled step pays an inverse per check and per
  solve and an SVD per solve at every step.

Estimators: ``ntd`` (NTD's gradient estimator, Table 3.1, TD(0) critic), ``gpomdp`` (no
baseline), ``kimura`` (TD(0) critic, policy trace λ), ``konda`` (LSTD(0) baseline solved every
step, the compatible least-squares fit ŵ solved every step, ĝ = F̂ŵ), ``lslsd_bstar``, ``nsg``.
Printed: ms per step, learner-steps per second, and the ratios package / bare and NTD(N) /
numpy(1) in learner-steps/s.

Usage: ``python bench/bench_step.py --steps 1600 --sizes 0 1 10 100 1000 --threads 1 [--compile]``
(with ``--compile``, a ``--steps`` that is a multiple of 16 times only the 16-step graph; a
cold inductor cache compiles each algorithm and size for a minute or more; LSLSD-PG:b* and NSG,
whose traced critic is large, for ten minutes or more on a busy 2-core machine: ``--chunk 4``
builds a 4-step graph instead).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import (
    GPOMDPLoss,
    KimuraACLoss,
    KondaActorCriticLoss,
    LSLSDPGLoss,
    NSGLoss,
    NTDLoss,
)
from torchrl_nsg.training import ContinuingChains, run_online

S = 20  # states of the random MDPs (--states)
GAMMA, LAM_W, BETA, ALPHA_W, ALPHA_V, ALPHA = 0.9, 0.5, 0.99, 0.05, 0.05, 0.05


def pop(n: int) -> tuple[int, ...]:
    """The population shape of size ``n`` (0: one learner without a population dim)."""
    return () if n == 0 else (n,)


def make_mdp(n: int):
    return random_mdp(S, batch_shape=pop(n), generator=torch.Generator().manual_seed(0))


# ----- package ------------------------------------------------------------------------------------
def setup(n: int, make_loss: Callable, *, continuing: bool = True):
    """``(env, policy, loss)`` of a package loop on :func:`make_mdp` (``continuing``: the env in
    ``ContinuingChains``, so repeated timed calls continue one chain); ``make_loss(policy)``."""
    mdp = make_mdp(n)
    env = FiniteMDPEnv.from_mdp(mdp, seed=0, validate=False)
    if continuing:
        env = ContinuingChains(env)
    policy = SigmoidPolicy(S, population_shape=pop(n), theta0=mdp.theta0)
    return env, policy, make_loss(policy)


def package(make_loss: Callable) -> Callable[[int], Callable[[int], None]]:
    """The package loop of ``make_loss``: ``run_online`` on its env and loss, one generator."""

    def build(n: int) -> Callable[[int], None]:
        env, _, loss = setup(n, make_loss)
        gen = torch.Generator().manual_seed(1)
        return lambda steps: run_online(env, loss, steps=steps, lr=ALPHA, generator=gen)

    return build


def ntd_loss(policy, **options) -> NTDLoss:
    return NTDLoss(
        policy, gamma=GAMMA, lam_w=LAM_W, beta=BETA, alpha_w=ALPHA_W, alpha_v=ALPHA_V, **options
    )


#: each package loop's loss on a policy (the compiled loops build the same); the constants of
#: the non-NTD losses are set in their sections below.
LOSS_OF: dict[str, Callable] = {
    "ntd": ntd_loss,
    "gpomdp": lambda p: GPOMDPLoss(p, gamma=BETA_G, baseline=None),
    "kimura": lambda p: KimuraACLoss(p, gamma=GAMMA, lam=LAM_K, alpha_v=ALPHA_V),
    "lslsd_bstar": lambda p: LSLSDPGLoss(p, baseline="b_star", beta=BETA),
    "nsg": lambda p: NSGLoss(p, estimator="least_squares", iota=1.0, beta=BETA),
    "konda": lambda p: KondaActorCriticLoss(p, gamma=GAMMA, beta=BETA),
}
package_ntd = package(ntd_loss)


#: the stability options (docs/design.md, *Stability options*) on the same NTD step.
OPTIONS = {
    "ntd/max_gain": {"max_gain": 1.0},
    "ntd/fisher": {"max_fisher_norm": 0.05},
    "ntd/both": {"max_gain": 1.0, "max_fisher_norm": 0.05},
}


# ----- bare torch -------------------------------------------------------------------------------
def bare_ntd(n: int) -> Callable[[int], None]:
    n = max(n, 1)  # N = 0 (no population dim): the one-learner loop
    mdp = make_mdp(n)
    feat = mdp.features.reshape(n * S, S)  # φ rows of every learner's states
    cdf = mdp.P.cumsum(-1)
    cdf = (cdf / cdf[..., -1:]).reshape(n * S * 2, S)[:, :-1].contiguous()
    rew = mdp.R.reshape(-1)
    base = torch.arange(n) * S
    theta = mdp.theta0.clone()
    v = torch.zeros(n, S, dtype=torch.float64)
    w = torch.zeros(n, S, dtype=torch.float64)
    z = torch.zeros(n, S, dtype=torch.float64)
    gen_env = torch.Generator().manual_seed(0)
    gen_pol = torch.Generator().manual_seed(1)
    s = torch.zeros(n, dtype=torch.long)

    def loop(steps: int) -> None:
        nonlocal s
        for _ in range(steps):
            phi = feat[base + s]
            u = (phi * theta).sum(-1)
            a = torch.rand(n, dtype=torch.float64, generator=gen_pol) > torch.sigmoid(u)
            psi = torch.where(a, -torch.sigmoid(u), torch.sigmoid(-u)).unsqueeze(-1) * phi
            sa = (base + s) * 2 + a
            un = torch.rand(n, 1, dtype=torch.float64, generator=gen_env)
            s2 = torch.searchsorted(cdf[sa], un, right=True).squeeze(-1)
            r = rew[sa * S + s2]
            phin = feat[base + s2]
            dv = r + GAMMA * (v * phin).sum(-1) - (v * phi).sum(-1)
            v.add_(ALPHA_V * dv.unsqueeze(-1) * phi)
            w.mul_(BETA)
            dw = dv - (psi * w).sum(-1)
            z.mul_(GAMMA * LAM_W).add_(psi)
            w.add_(ALPHA_W * dw.unsqueeze(-1) * z)
            ok = torch.isfinite(w).all(-1, keepdim=True)
            theta.add_(ALPHA * torch.where(ok, w, 0.0))
            s = s2

    return loop


# ----- numpy, one learner -----------------------------------------------------------------------
def numpy_ntd(n: int) -> Callable[[int], None]:
    mdp = make_mdp(1)
    feat = mdp.features[0].numpy()
    cdf = mdp.P[0].cumsum(-1).numpy()
    R = mdp.R[0].numpy()
    theta = mdp.theta0[0].numpy().copy()
    v, w, z = np.zeros(S), np.zeros(S), np.zeros(S)
    rng = np.random.default_rng(0)
    state = {"s": 0}

    def loop(steps: int) -> None:
        s = state["s"]
        for _ in range(steps):
            phi = feat[s]
            p0 = 1.0 / (1.0 + np.exp(-phi @ theta))
            a = int(rng.random() > p0)
            psi = ((1.0 - p0) if a == 0 else -p0) * phi
            s2 = min(int(np.searchsorted(cdf[s, a], rng.random(), side="right")), S - 1)
            r = R[s, a, s2]
            phin = feat[s2]
            dv = r + GAMMA * (v @ phin) - v @ phi
            v[:] += ALPHA_V * dv * phi
            w[:] *= BETA
            dw = dv - psi @ w
            z[:] = GAMMA * LAM_W * z + psi
            w[:] += ALPHA_W * dw * z
            if np.isfinite(w).all():
                theta[:] += ALPHA * w
            s = s2
        state["s"] = s

    return loop


LOOPS: dict[str, Callable[[int], Callable[[int], None]]] = {
    "ntd/package": package_ntd,
    "ntd/bare": bare_ntd,
    "ntd/numpy": numpy_ntd,
    **{k: package(lambda p, o=o: ntd_loss(p, **o)) for k, o in OPTIONS.items()},
}


# ----- GPOMDP (no baseline) and Kimura's AC: package vs bare torch ------------------------------
# GPOMDP (ch. 4.4.2's comparator, gpomdp.py): z := βz + ψ, n := n + 1, Δ := Δ + (z r − Δ)/n,
# θ := θ + αΔ. Kimura's AC (kimura_ac.py): TD(0) critic δ_v, z := γλz + ψ, g = δ_v z (and its
# running sum), θ := θ + αg. Same env, policy and draws as the NTD loops.
BETA_G, LAM_K = 0.9, 0.5


package_gpomdp = package(LOSS_OF["gpomdp"])


package_kimura = package(LOSS_OF["kimura"])


def _bare_sampler(n: int):
    """θ and ``transition(s) -> (s', φ(s), φ(s'), ψ, r)``: the bare NTD loop's env and policy
    (N = 0: one learner)."""
    n = max(n, 1)
    mdp = make_mdp(n)
    feat = mdp.features.reshape(n * S, S)
    cdf = mdp.P.cumsum(-1)
    cdf = (cdf / cdf[..., -1:]).reshape(n * S * 2, S)[:, :-1].contiguous()
    rew = mdp.R.reshape(-1)
    base = torch.arange(n) * S
    theta = mdp.theta0.clone()
    gen_env = torch.Generator().manual_seed(0)
    gen_pol = torch.Generator().manual_seed(1)

    def transition(s: torch.Tensor):
        phi = feat[base + s]
        u = (phi * theta).sum(-1)
        a = torch.rand(n, dtype=torch.float64, generator=gen_pol) > torch.sigmoid(u)
        psi = torch.where(a, -torch.sigmoid(u), torch.sigmoid(-u)).unsqueeze(-1) * phi
        sa = (base + s) * 2 + a
        un = torch.rand(n, 1, dtype=torch.float64, generator=gen_env)
        s2 = torch.searchsorted(cdf[sa], un, right=True).squeeze(-1)
        return s2, phi, feat[base + s2], psi, rew[sa * S + s2]

    return theta, transition


def bare_gpomdp(n: int) -> Callable[[int], None]:
    n = max(n, 1)
    theta, transition = _bare_sampler(n)
    z = torch.zeros(n, S, dtype=torch.float64)
    est = torch.zeros(n, S, dtype=torch.float64)
    state = {"s": torch.zeros(n, dtype=torch.long), "k": 0.0}

    def loop(steps: int) -> None:
        s, k = state["s"], state["k"]
        for _ in range(steps):
            s, _phi, _phin, psi, r = transition(s)
            z.mul_(BETA_G).add_(psi)
            k += 1.0
            est.add_((z * r.unsqueeze(-1) - est) / k)
            ok = torch.isfinite(est).all(-1, keepdim=True)
            theta.add_(ALPHA * torch.where(ok, est, 0.0))
        state["s"], state["k"] = s, k

    return loop


def bare_kimura(n: int) -> Callable[[int], None]:
    n = max(n, 1)
    theta, transition = _bare_sampler(n)
    v = torch.zeros(n, S, dtype=torch.float64)
    z = torch.zeros(n, S, dtype=torch.float64)
    g_sum = torch.zeros(n, S, dtype=torch.float64)
    state = {"s": torch.zeros(n, dtype=torch.long)}

    def loop(steps: int) -> None:
        s = state["s"]
        for _ in range(steps):
            s, phi, phin, psi, r = transition(s)
            dv = r + GAMMA * (v * phin).sum(-1) - (v * phi).sum(-1)
            v.add_(ALPHA_V * dv.unsqueeze(-1) * phi)
            z.mul_(GAMMA * LAM_K).add_(psi)
            g = dv.unsqueeze(-1) * z
            g_sum.add_(g)
            ok = torch.isfinite(g).all(-1, keepdim=True)
            theta.add_(ALPHA * torch.where(ok, g, 0.0))
        state["s"] = s

    return loop


LOOPS.update(
    {
        "gpomdp/package": package_gpomdp,
        "gpomdp/bare": bare_gpomdp,
        "kimura/package": package_kimura,
        "kimura/bare": bare_kimura,
    }
)


# ----- LSLSD-PG:b* and model-free NSG (least squares, ι = 1): package vs bare torch --------------
# Both on the LSD critic (lsd_critic.py, λ = 0, forgetting β): the bare loops do its rank-two
# (Woodbury) update of M = (A + ccᵀ/n)⁻¹ and Ω every step (the package's critic picks its phase
# itself: accumulate-and-solve, subspace or rank-two), then LSLSD-PG:b*'s statistics (eq 4.20 with
# the weights w = ‖ψ + Ωᵀφ‖², lslsd_pg.py), the baseline solve υ = (X + ϱI)⁻¹y and the estimate,
# or NSG's moment matrix Σuuᵀ (u = [ψ; x; 1; r], nsg.py) and its Jacobi-scaled eigh solve.
RIDGE, RCOND = 1e-8, 1e-12


package_lslsd_bstar = package(LOSS_OF["lslsd_bstar"])


package_nsg = package(LOSS_OF["nsg"])


def _bare_lsd(n: int):
    """The LSD critic's state (G = I to start, so M = G⁻¹ exactly) and its rank-two step
    ``(x, x', ψ) -> Ω [n, e, d]`` (λ = 0, sign "plus", β = BETA)."""
    e = d = S
    eye = torch.eye(e, dtype=torch.float64)
    st = {
        "A": eye.expand(n, e, e).clone(),
        "B": torch.zeros(n, e, d, dtype=torch.float64),
        "c": torch.zeros(n, e, dtype=torch.float64),
        "n": torch.ones(n, dtype=torch.float64),
        "M": eye.expand(n, e, e).clone(),
        "om": torch.zeros(n, e, d, dtype=torch.float64),
    }
    i2 = torch.eye(2, dtype=torch.float64)

    def step(x: torch.Tensor, xn: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
        c, cnt, M, om = st["c"], st["n"], st["M"], st["om"]
        m = c / cnt.unsqueeze(-1)
        w = (BETA * cnt / (BETA * cnt + 1.0)).unsqueeze(-1)
        c.mul_(BETA).add_(xn)
        cnt.mul_(BETA).add_(1.0)
        xcol = xn.unsqueeze(-1)
        st["A"].baddbmm_(xcol, (xn - x).unsqueeze(-2), beta=BETA)
        st["B"].baddbmm_(xcol, psi.unsqueeze(-2), beta=BETA)
        xm = xn - m
        U = torch.stack([xn, xm], -1)
        Vt = torch.stack([2.0 * xn - x, -w * xm], -2)
        MU = (M @ U) / BETA
        VM = (Vt @ M) / BETA
        Kinv = torch.linalg.inv(i2 + Vt @ MU)
        Mn = torch.baddbmm(M, MU, Kinv @ VM, beta=1.0 / BETA, alpha=-1.0)
        om = torch.baddbmm(om, MU, Kinv @ (Vt @ om), alpha=-1.0)
        om = torch.baddbmm(om, Mn @ xcol, psi.unsqueeze(-2))
        st["M"], st["om"] = Mn, om
        return om

    return step


def bare_lslsd_bstar(n: int) -> Callable[[int], None]:
    n = max(n, 1)
    theta, transition = _bare_sampler(n)
    lsd = _bare_lsd(n)
    e = d = S
    K = torch.zeros(n, d + e, e + 2, dtype=torch.float64)
    XY = torch.zeros(n, e + 1, e + 2, dtype=torch.float64)
    cnt = torch.zeros(n, dtype=torch.float64)
    ones = torch.ones(n, 1, dtype=torch.float64)
    ridge = RIDGE * torch.eye(e + 1, dtype=torch.float64)
    state = {"s": torch.zeros(n, dtype=torch.long)}

    def loop(steps: int) -> None:
        s = state["s"]
        for _ in range(steps):
            s, phi, phin, psi, r = transition(s)
            om = lsd(phi, phin, psi)
            v = torch.cat([phi - phin, ones, r.unsqueeze(-1)], -1)  # [x; r]
            K.mul_(BETA).add_(torch.cat([psi, phi], -1).unsqueeze(-1) * v.unsqueeze(-2))
            cnt.mul_(BETA).add_(1.0)
            g = psi + (phi.unsqueeze(-2) @ om).squeeze(-2)
            wx = g.pow(2).sum(-1, keepdim=True) * v[:, :-1]
            XY.mul_(BETA).add_(wx.unsqueeze(-1) * v.unsqueeze(-2))
            u = torch.linalg.solve(XY[..., :-1] + ridge, XY[..., -1:])  # υ [n, e+1, 1]
            t = K[..., -1] - (K[..., :-1] @ u).squeeze(-1)
            est = (t[:, :d] + (t[:, d:].unsqueeze(-2) @ om).squeeze(-2)) / cnt.unsqueeze(-1)
            ok = torch.isfinite(est).all(-1, keepdim=True)
            theta.add_(ALPHA * torch.where(ok, est, 0.0))
        state["s"] = s

    return loop


def bare_nsg(n: int) -> Callable[[int], None]:
    n = max(n, 1)
    theta, transition = _bare_sampler(n)
    lsd = _bare_lsd(n)
    e = d = S
    D = d + e + 2
    Mom = torch.zeros(n, D, D, dtype=torch.float64)
    ones = torch.ones(n, 1, dtype=torch.float64)
    state = {"s": torch.zeros(n, dtype=torch.long)}

    def loop(steps: int) -> None:
        s = state["s"]
        for _ in range(steps):
            s, phi, phin, psi, r = transition(s)
            om = lsd(phi, phin, psi)
            u = torch.cat([psi, phi, ones, r.unsqueeze(-1)], -1)
            Mom.mul_(BETA).add_(u.unsqueeze(-1) * u.unsqueeze(-2))
            cnt, s_r = Mom[:, d + e, d + e], Mom[:, d + e, -1]
            rh = (s_r / cnt).unsqueeze(-1)
            omt = om.transpose(-1, -2)
            b_psi = Mom[:, :d, -1] - rh * Mom[:, :d, d + e]
            b_x = Mom[:, d : d + e, -1] - rh * Mom[:, d : d + e, d + e]
            b = b_psi + (omt @ b_x.unsqueeze(-1)).squeeze(-1)
            C = omt @ Mom[:, d : d + e, :d]
            A = Mom[:, :d, :d] + C + C.transpose(-1, -2) + omt @ Mom[:, d : d + e, d : d + e] @ om
            A, b = A / cnt[:, None, None], b / cnt[:, None]
            diag = torch.diagonal(A, dim1=-2, dim2=-1)
            sc = torch.where(diag > 0, diag.clamp_min(1e-300).rsqrt(), 1.0)
            As = sc.unsqueeze(-1) * A * sc.unsqueeze(-2)
            evals, evecs = torch.linalg.eigh(0.5 * (As + As.transpose(-1, -2)))
            keep = evals > RCOND * evals[:, -1:].clamp_min(1e-300)
            inv = torch.where(keep, 1.0 / torch.where(keep, evals, 1.0), 0.0)
            y = (
                evecs
                @ (inv * (evecs.transpose(-1, -2) @ (sc * b).unsqueeze(-1)).squeeze(-1))[..., None]
            )
            w = sc * y.squeeze(-1)
            ok = torch.isfinite(w).all(-1, keepdim=True)
            theta.add_(ALPHA * torch.where(ok, w, 0.0))
        state["s"] = s

    return loop


LOOPS.update(
    {
        "lslsd_bstar/package": package_lslsd_bstar,
        "lslsd_bstar/bare": bare_lslsd_bstar,
        "nsg/package": package_nsg,
        "nsg/bare": bare_nsg,
    }
)

# ----- Konda's AC: package vs bare torch ---------------------------------------------------------
# Konda's AC (konda_ac.py, forgetting BETA): the LSTD(0) baseline (A_v := A_v + φ(φ − γφ')ᵀ,
# b_v := b_v + φr, v = (A_v + ϱI)⁻¹b_v every step, δ with the v before it), NTD's least-squares
# compatible fit at λ_w = 0 (A := βA + ψψᵀ, b := βb + ψδ, ŵ = (A + ϱI)⁻¹b every step), the
# Fisher estimate F := βF + ψψᵀ, n := βn + 1 and ĝ = (F/n)ŵ; θ := θ + αĝ.
RIDGE_K = 1e-8


package_konda = package(LOSS_OF["konda"])


def _ridge_solve(A: torch.Tensor, b: torch.Tensor, old: torch.Tensor):
    """(A + ϱI)⁻¹b per learner, keeping ``old`` where the solve fails; and the failures."""
    eye = torch.eye(A.shape[-1], dtype=A.dtype)
    x, info = torch.linalg.solve_ex(A + RIDGE_K * eye, b.unsqueeze(-1))
    x = x.squeeze(-1)
    ok = (info == 0) & torch.isfinite(x).all(-1)
    return torch.where(ok.unsqueeze(-1), x, old), ~ok


def bare_konda(n: int) -> Callable[[int], None]:
    n = max(n, 1)
    theta, transition = _bare_sampler(n)
    e = d = S
    st = {
        "v": torch.zeros(n, e, dtype=torch.float64),
        "w": torch.zeros(n, d, dtype=torch.float64),
        "s": torch.zeros(n, dtype=torch.long),
    }
    Av, bv = torch.zeros(n, e, e, dtype=torch.float64), torch.zeros(n, e, dtype=torch.float64)
    A, b = torch.zeros(n, d, d, dtype=torch.float64), torch.zeros(n, d, dtype=torch.float64)
    F, cnt = torch.zeros(n, d, d, dtype=torch.float64), torch.zeros(n, 1, dtype=torch.float64)

    def loop(steps: int) -> None:
        s, v, w = st["s"], st["v"], st["w"]
        for _ in range(steps):
            s, phi, phin, psi, r = transition(s)
            dv = r + GAMMA * (v * phin).sum(-1) - (v * phi).sum(-1)
            Av.add_(phi.unsqueeze(-1) * (phi - GAMMA * phin).unsqueeze(-2))
            bv.add_(phi * r.unsqueeze(-1))
            v, _ = _ridge_solve(Av, bv, v)
            outer = psi.unsqueeze(-1) * psi.unsqueeze(-2)
            A.mul_(BETA).add_(outer)
            b.mul_(BETA).add_(psi * dv.unsqueeze(-1))
            w, failed = _ridge_solve(A, b, w)
            F.mul_(BETA).add_(outer)
            cnt.mul_(BETA).add_(1.0)
            g = torch.matmul(F / cnt.unsqueeze(-1), w.unsqueeze(-1)).squeeze(-1)
            g = g.masked_fill_(failed.unsqueeze(-1), torch.nan)
            ok = torch.isfinite(g).all(-1, keepdim=True)
            theta.add_(ALPHA * torch.where(ok, g, 0.0))
        st["s"], st["v"], st["w"] = s, v, w

    return loop


LOOPS.update({"konda/package": package_konda, "konda/bare": bare_konda})


# ----- package, compiled chunks (--compile) ------------------------------------------------
CHUNK = 16
#: the check of a compiled loop against the chunk path with torch.compile as the identity, on
#: each tensor's largest |difference| relative to its scale max(1, max|x|): the graph rounds
#: products and sums differently from eager (≈1e-16 per operation); Konda's two solves
#: (A + ϱI)⁻¹b per step, ϱ = 1e-8, on the rank-deficient statistics of the first steps amplify
#: such a difference by up to 1/ϱ (measured on random_mdp(5): the LSTD critic's A differs by
#: 7e-15 after 4 steps, its v by 6e-7; ŵ reaches 7e3), hence its tolerance 1e-10/ϱ.
CHECK_STEPS = 2 * CHUNK
#: LSLSD-PG:b*'s baseline weight υ = (X + ϱI)⁻¹y, X singular, amplifies X's rounding by up to
#: 1/ϱ (ϱ = RIDGE) in X's null space, which no observed pair sees: 1e-10/ϱ as Konda's. NSG's
#: early ŵ = Ā⁺b̄ on rank-deficient statistics keeps eigenvalues down to RCOND = 1e-12 of the
#: largest, which amplify the graph's rounding (itself amplified by the critic's solves) by up
#: to 1/RCOND (measured with --chunk 4 after 8 steps, d = 20: at N = 10 the critic's Ω differs
#: by 1e-10, ŵ ≈ 1e5 by 2e-7 and θ by 7e-7; at N = 100 ŵ by 2.4e-4, relative): 1e-2, where
#: an action drawn otherwise moves ŵ by O(1) of its scale.
CHECK_ATOL = {"ntd": 1e-10, "gpomdp": 1e-10, "kimura": 1e-10, "konda": 1e-10 / RIDGE_K}
CHECK_ATOL.update({"lslsd_bstar": 1e-10 / RIDGE, "nsg": 1e-2})
#: (loop, N) -> seconds of the first call of the K-step graph (trace + inductor compile).
COMPILE_SECONDS: dict[tuple[str, int], float] = {}
#: (loop, N) -> the largest relative difference of θ and the loss's state against the chunk path.
CHECKS: dict[tuple[str, int], float] = {}


def _check_compiled(algo: str, n: int) -> float:
    """A run of CHECK_STEPS steps compiled and the same run with ``torch.compile`` replaced by
    the identity (the chunk path run eagerly: the eager step fed the same draws); returns the
    largest relative difference of θ and of the loss's state, and stops the bench (SystemExit)
    above ``CHECK_ATOL[algo]`` or when the loss's chunks fell back to eager."""
    from unittest import mock

    import torchrl_nsg._compiled as compiled

    runs = []
    for identity in (False, True):
        with contextlib.ExitStack() as stack:
            if identity:
                stack.enter_context(mock.patch.object(compiled, "_CACHE", {}))
                stack.enter_context(
                    mock.patch.object(compiled.torch, "compile", lambda fn, **kwargs: fn)
                )
            env, policy, loss = setup(n, LOSS_OF[algo], continuing=False)
            with torch.no_grad():
                run_online(env, loss, steps=CHECK_STEPS, lr=ALPHA, compile=True, chunk=CHUNK,
                           generator=torch.Generator().manual_seed(2))  # fmt: skip
            runs.append((policy.theta.clone(), loss.state_dict()))
        if not identity and not compiled.compiled_losses().get(type(loss).__name__):
            raise SystemExit(f"{algo}/compiled N={n}: {type(loss).__name__} ran eagerly")
    (th, sd), (th_ref, sd_ref) = runs
    diff, worst = 0.0, "theta"
    for k, ref in {"theta": th_ref, **sd_ref}.items():
        got = th if k == "theta" else sd[k]
        if ref.is_floating_point() and ref.numel():  # relative to the tensor's scale (≥ 1)
            scale = max(1.0, ref.abs().max().item())
            d = (got - ref).abs().max().item() / scale
        else:
            d = 0.0 if torch.equal(got, ref) else math.inf
        if not d <= diff:
            diff, worst = d, k
    if not diff <= CHECK_ATOL[algo]:
        raise SystemExit(f"{algo}/compiled N={n}: differs from eager by {diff:.3g} ({worst})")
    return diff


def compiled_loop(algo: str) -> Callable[[int], Callable[[int], None]]:
    """``run_online(..., compile=True, chunk=CHUNK)`` for ``algo``; its first call (one K-step
    chunk) builds the graph and is timed apart, then the run is checked against eager."""

    def build(n: int) -> Callable[[int], None]:
        env, _, loss = setup(n, LOSS_OF[algo], continuing=False)
        gen = torch.Generator().manual_seed(1)

        def loop(steps: int) -> None:
            run_online(env, loss, steps=steps, lr=ALPHA, generator=gen, compile=True, chunk=CHUNK)

        t0 = time.perf_counter()
        with torch.no_grad():
            loop(CHUNK)
        COMPILE_SECONDS[(algo, n)] = time.perf_counter() - t0
        CHECKS[(algo, n)] = _check_compiled(algo, n)
        return loop

    return build


COMPILED = ("ntd", "gpomdp", "kimura", "konda", "lslsd_bstar", "nsg")
LOOPS.update({f"{a}/compiled": compiled_loop(a) for a in COMPILED})
#: loops run only when asked for (``--compile``)
OPT_IN = {f"{a}/compiled": "compile" for a in COMPILED}


def main() -> None:
    global S, CHUNK, CHECK_STEPS
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=[1, 10, 100, 1000],
        help="population sizes N (0: one learner without a population dim)",
    )  # fmt: skip
    parser.add_argument("--states", type=int, default=S, help="states of the random MDPs")
    parser.add_argument(
        "--chunk", type=int, default=CHUNK,
        help="steps per compiled graph (a smaller one compiles faster; it pays the graph call's "
        "overhead over fewer steps)",
    )  # fmt: skip
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--loops", nargs="+", default=None, choices=list(LOOPS))
    parser.add_argument(
        "--compile", action="store_true", help="add the */compiled loops (run_online compile=True)"
    )
    args = parser.parse_args()
    S = args.states
    CHUNK, CHECK_STEPS = args.chunk, 2 * args.chunk
    if args.loops is None:
        args.loops = [k for k in LOOPS if k not in OPT_IN or getattr(args, OPT_IN[k])]
    torch.set_num_threads(args.threads)

    cases = [(k, n) for n in args.sizes for k in args.loops if not (k.endswith("numpy") and n != 1)]
    runs = {c: LOOPS[c[0]](c[1]) for c in cases}
    times: dict[tuple[str, int], list[float]] = {c: [] for c in cases}
    with torch.no_grad():
        for c in cases:
            runs[c](CHUNK)  # warm-up (one compiled chunk: no 1-step graph)
        for _ in range(args.repeats):
            for c in cases:
                t0 = time.perf_counter()
                runs[c](args.steps)
                times[c].append((time.perf_counter() - t0) / args.steps)
    med = {c: statistics.median(t) for c, t in times.items()}
    print(
        f"random_mdp S={S}, steps={args.steps}, threads={torch.get_num_threads()}, "
        f"median of {args.repeats} interleaved repeats; N = 0: no population dim"
    )
    header = f"{'loop':<18}{'N':>6}{'ms/step':>10}{'learner-steps/s':>18}{'vs bare':>9}"
    print(header)
    print("-" * len(header))
    for k, n in cases:
        t = med[(k, n)]
        algo = k.split("/")[0]
        bare = med.get((f"{algo}/bare", n))
        ratio = f"{t / bare:>8.2f}x" if bare else f"{'':>9}"
        print(f"{k:<18}{n:>6}{t * 1e3:>10.3f}{max(n, 1) / t:>18.0f}{ratio}")
    for (algo, n), sec in COMPILE_SECONDS.items():
        print(
            f"{algo}/compiled N={n}: first call (trace + compile) {sec:.1f} s for the "
            f"{CHUNK}-step graph (not in the times above); {CHECK_STEPS} steps equal the "
            f"eager chunk path to {CHECKS[(algo, n)]:.1e} (relative, θ and the loss state)"
        )
    for n in args.sizes:
        base = med.get(("ntd/package", n))
        for k in OPTIONS:
            if base and (k, n) in med:
                print(f"{k} N={n}: {med[(k, n)] / base:.3f}x the ntd/package step (option cost)")
    npy = med.get(("ntd/numpy", 1))
    if npy:
        print()
        for n in args.sizes:
            for loop in ("ntd/package", "ntd/compiled"):
                if (loop, n) not in med:
                    continue
                print(
                    f"{loop} N={n}: {max(n, 1) / med[(loop, n)] / (1 / npy):.1f}x the "
                    "learner-steps/s of the numpy single-learner loop"
                )


if __name__ == "__main__":
    main()
