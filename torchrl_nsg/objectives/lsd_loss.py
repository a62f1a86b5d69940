"""What the two losses on an LSD critic share (LSLSD-PG, ch. 4.3; model-free NSG, ch. 5.3).

Both feed every chain's transitions to their own
:class:`~torchrl_nsg.modules.lsd_critic.LSDCritic` learner (LSLSD(λ), ch. 4.2: population
``(*pop, *rest)``) and keep statistics of ψ_t, the critic's basis x(s_t) and r_{t+1} from which
their estimate is read with the critic's current Ω. :class:`LSDStreamingLoss` holds what is the
same in both: building the critic, the slice reader (the critic's input of the whole slice
mapped in one call), the per-step face (the input mapped per step by the critic's
``featurize_pair``), the fault containment and the exact reference. Each loss writes its own
recursion once, in ``_advance(x, x_next, psi, r)``, and its own estimate.

**Faults.** A transition with a non-finite basis, score or reward marks its learner
``faulted`` for good (:func:`flag_faults`): the critic is fed zeros for that chain (its batched
solves stay finite for the others), and the learner's estimate is NaN from then on (flagged
``diverged``: zero actor step; the runner stops it). The other learners are unaffected.

Shapes: ``[*pop]`` the learners, ``[*rest]`` the chains of one learner, ``d`` the number of
policy parameters, ``e`` the critic's number of features.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey

from torchrl_nsg._tracing import host_any, tracing
from torchrl_nsg._validation import check_slice, tensordict_entry
from torchrl_nsg.modules.actor_adapter import as_score_policy
from torchrl_nsg.modules.lsd_critic import LSDCritic, resolve_lsd_critic
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.objectives._exact_reference import ExactReferenceHooks, exact_reference_policy
from torchrl_nsg.objectives.common import StreamingLoss, Transition

__all__ = ["LSDStreamingLoss", "flag_faults", "read_lsd_slice"]


def read_lsd_slice(
    td: TensorDictBase,
    keys,
    names: Sequence[str],
    policy: ScorePolicy,
    critic: LSDCritic,
    dtype: torch.dtype,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The entries ``names`` of a slice ``[*pop, *rest, T]`` (checked against the critic's
    population ``(*pop, *rest)``, each refused by name when missing), the reward as ``[*pop,
    *rest, T]`` in ``dtype``, and ψ ``[*pop, *rest, T, d]`` from one ``policy.score`` call
    (also written into ``td`` under the critic's ``score_key``). The LSD losses' slice reader
    (``forward``'s face; the runner gives plain tensors)."""
    bs = check_slice(td, critic.population_shape, "*population, *chains")
    got = {name: tensordict_entry(td, getattr(keys, name), name) for name in names}
    rew = got["reward"].to(dtype)
    if rew.shape == (*bs, 1):
        rew = rew.squeeze(-1)
    if rew.shape != bs:
        raise ValueError(
            f"reward: expected shape {tuple(bs)} or {(*bs, 1)}, got {tuple(rew.shape)}"
        )
    got["reward"] = rew
    psi = policy.score(got["observation"], got["action"]).to(dtype)
    td.set(critic.score_key, psi)
    return got, psi


def flag_faults(
    faulted: torch.Tensor, npop: int, nrest: int, *tensors: torch.Tensor
) -> torch.Tensor | None:
    """The chains ``[*pop, *rest]`` with a non-finite entry in one of ``tensors`` (each
    ``[*pop, *rest]`` or ``[*pop, *rest, k]``), their learners marked in ``faulted [*pop]`` (in
    place); ``None`` when every entry is finite. The LSD losses' fault containment.

    Examples:
        >>> import math, torch
        >>> faulted = torch.zeros(2, dtype=torch.bool)
        >>> flag_faults(faulted, 1, 0, torch.tensor([[1.0], [math.nan]])).tolist(), faulted.tolist()
        ([False, True], [False, True])
    """
    bad = None
    for t in tensors:
        ok = torch.isfinite(t)
        if ok.ndim > npop + nrest:
            ok = ok.all(-1)
        bad = ~ok if bad is None else bad | ~ok
    if not host_any(bad):  # (traced: the mask, all False when every entry is finite)
        return None
    per_learner = bad.flatten(npop).any(-1) if nrest else bad
    faulted.logical_or_(per_learner.reshape(faulted.shape))
    return bad


def _forget_fault_summary(module: torch.nn.Module, incompatible_keys: object) -> None:
    """After a load, the Python-side fault summary is re-read from the ``faulted`` buffer."""
    module.__dict__.pop("_any_fault", None)


class LSDStreamingLoss(ExactReferenceHooks, StreamingLoss):
    """Base of the streaming losses on an LSD critic (module docstring).

    A subclass calls :meth:`_build_lsd` in its constructor (after its own checks) and
    :meth:`_finish_lsd` at its end, names the buffer whose dtype its statistics have
    (:attr:`_stat_buffer`) and the accepted keys of the critic's input
    (:attr:`_critic_input_fields`), and implements ``_advance(x, x_next, psi, r)`` — its
    recursion on one transition of every chain: ``x``, ``x_next`` = x(s_t), x(s_{t+1})
    ``[*pop, *rest, e]`` (mapped, in the statistics' dtype), ``psi [*pop, *rest, d]``,
    ``r [*pop, *rest]`` — with :meth:`_contain` on its slow path, plus ``end_slice``,
    ``direction`` and ``_outputs``. It inherits the accepted keys, :meth:`prepare`,
    :meth:`step` (the per-step face), :meth:`consume` (the slice face),
    ``set_exact_reference`` / ``clear_exact_reference`` and the fault bookkeeping.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, torus
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import LSLSDPGLoss, NSGLoss
        >>> mdp = torus(3, generator=torch.Generator().manual_seed(0))
        >>> policy = SigmoidPolicy(3, theta0=mdp.theta0)
        >>> td = FiniteMDPEnv.from_mdp(mdp, seed=0).rollout(20, policy)  # a slice [T = 20]
        >>> for loss in (LSLSDPGLoss(policy), NSGLoss(policy)):
        ...     out = loss(td)
        ...     omega = loss.lsd_critic.omega
        ...     print(type(loss).__name__, tuple(omega.shape), bool(out["diverged"]))
        LSLSDPGLoss (3, 3) False
        NSGLoss (3, 3) False
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by ``forward``.

        Attributes:
            observation: φ(s_t), ``[*pop, *rest, T, e]``.
            action: a_t, ``[*pop, *rest, T]``.
            reward: r_{t+1}, ``[*pop, *rest, T, 1]`` or ``[*pop, *rest, T]``.
            next_observation: φ(s_{t+1}).
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        next_observation: NestedKey = ("next", "observation")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    #: the accepted keys holding the critic's input at s_t and s_{t+1} (slice face).
    _critic_input_fields: tuple[str, str] = ("observation", "next_observation")
    #: the accepted-key fields the slice face reads, in the order they are checked.
    _slice_fields: tuple[str, ...] = ("observation", "next_observation", "reward", "action")
    #: the buffer whose dtype the statistics have (each loss names one).
    _stat_buffer: str
    lsd_critic: LSDCritic
    #: host-side summaries, not settings of a compiled graph (torchrl_nsg._compiled's key).
    _not_graph_settings = ("_any_fault",)

    # ----- construction --------------------------------------------------------------------------
    @staticmethod
    def _score_policy(
        actor_network: ScorePolicy | ProbabilisticTensorDictSequential, has_reference: bool
    ) -> ScorePolicy:
        """The actor as a :class:`~torchrl_nsg.modules.ScorePolicy`; one that cannot tabulate π
        and ψ is refused naming ``P`` when an exact reference is given (before other checks)."""
        actor_network = as_score_policy(actor_network)
        if has_reference:
            exact_reference_policy(actor_network)
        return actor_network

    def _build_lsd(
        self,
        actor_network: ScorePolicy,
        lsd_critic: LSDCritic | None,
        chain_shape: Sequence[int],
        update: bool,
        **critic_options,
    ) -> dict:
        """Resolve the critic (:func:`~torchrl_nsg.modules.lsd_critic.resolve_lsd_critic`: the
        given one, checked, or a default one with ``critic_options``: ``lam``, ``beta``,
        ``sign``, ``feature_map``), set ``actor_network``, ``lsd_critic``, ``update_default``,
        ``chain_shape`` and register the ``steps`` count and the ``faulted [*pop]`` flags.
        Returns the keywords (dtype, device) of the statistics' buffers: the critic's."""
        lsd_critic = resolve_lsd_critic(actor_network, lsd_critic, chain_shape, **critic_options)
        self.actor_network = actor_network
        self.lsd_critic = lsd_critic
        self.update_default = bool(update)
        pop = actor_network.population_shape
        self.chain_shape = lsd_critic.population_shape[len(pop) :]
        kw = {"dtype": lsd_critic.omega.dtype, "device": lsd_critic.omega.device}
        self.register_buffer("steps", torch.zeros((), dtype=torch.long, device=kw["device"]))
        self.register_buffer("faulted", torch.zeros(pop, dtype=torch.bool, device=kw["device"]))
        return kw

    def _finish_lsd(
        self,
        P: torch.Tensor | None,
        R: torch.Tensor | None,
        features: torch.Tensor | None,
        max_fisher_norm: float | torch.Tensor | None,
        fisher_forgetting: float,
    ) -> None:
        """Attach the exact reference when given (all of ``P, R, features`` or none, refused
        naming ``P``), re-read the fault summary after a load, set the Fisher-length step."""
        if P is not None or R is not None or features is not None:
            if P is None or R is None or features is None:
                raise ValueError("P: P, R and features must be given together (or none)")
            self.set_exact_reference(P, R, features)
        self.register_load_state_dict_post_hook(_forget_fault_summary)
        self.configure_fisher_step(max_fisher_norm, fisher_forgetting)

    # ----- the recursion's frame (both faces) ----------------------------------------------------
    def prepare(self, chains: torch.Size) -> None:
        """Check the chains ``[*pop, *rest]`` against the critic's population and cache what
        the per-step path reads (once, not per step)."""
        cpop = self.lsd_critic.population_shape
        if tuple(chains) != tuple(cpop):
            raise ValueError(
                f"{self.tensor_keys.observation}: chain shape {tuple(chains)} differs from the "
                f"critic's population (*population, *chains) = {tuple(cpop)}"
            )
        c = self.__dict__
        # plain attributes: LossModule's __getattr__ costs more than a small tensor op per step
        c["_critic"] = self.lsd_critic
        c["_npop"] = len(self.actor_network.population_shape)
        c["_nrest"] = len(cpop) - c["_npop"]
        c["_beta_mul"] = None if self.beta == 1.0 else self.beta
        dt = self._buffers[self._stat_buffer].dtype
        c["_dt"] = dt
        c["_featurize"] = self.lsd_critic.featurize_pair
        c["_ones"] = torch.ones((*cpop, 1), dtype=dt, device=self.faulted.device)
        c["_any_fault"] = bool(self.faulted.any())

    def step(self, transition: Transition) -> None:
        """One transition of every chain (the per-step face): x(s_t), x(s_{t+1}) from the
        observations by the critic's ``featurize_pair``, then the loss's recursion. Call
        :meth:`prepare` first (``forward`` and the runner do)."""
        x, xn = self._featurize(transition.observation, transition.next_observation)
        self._advance(x, xn, transition.score, transition.reward)

    def _advance(
        self, x: torch.Tensor, xn: torch.Tensor, psi: torch.Tensor, r: torch.Tensor
    ) -> None:
        raise NotImplementedError

    def _contain(
        self, x: torch.Tensor, xn: torch.Tensor, psi: torch.Tensor, r: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Flag the learners with a non-finite entry in this transition and return the
        critic's inputs ``(x, xn, psi)`` with those chains zeroed (module docstring,
        *Faults*); unchanged when every entry is finite (an overflowing sum)."""
        bad = flag_faults(self._buffers["faulted"], self._npop, self._nrest, x, xn, psi, r)
        if bad is None:
            return x, xn, psi
        if not tracing():  # (traced: re-read after the chunk, _after_graph)
            self.__dict__["_any_fault"] = True
        m = bad.unsqueeze(-1)
        return torch.where(m, 0.0, x), torch.where(m, 0.0, xn), torch.where(m, 0.0, psi)

    def _after_graph(self) -> None:
        """After a compiled chunk (torchrl_nsg._compiled), whose traced steps leave the host's
        fault summary alone: re-read it from the ``faulted`` buffer at the next use."""
        self.__dict__.pop("_any_fault", None)

    def _any_faulted(self) -> bool:
        """Whether a learner is faulted (kept on the host, re-read after a load; ``True`` while
        tracing: the callers' masked form changes nothing for learners that are not)."""
        if tracing():
            return True
        c = self.__dict__
        any_fault = c.get("_any_fault")
        if any_fault is None:
            any_fault = c["_any_fault"] = bool(self._buffers["faulted"].any())
        return any_fault

    # ----- the TorchRL face ----------------------------------------------------------------------
    def consume(self, tensordict: TensorDictBase) -> list[None]:
        """Feed the slice ``[*pop, *rest, T]`` to the recursion in time order (then
        :meth:`end_slice`). The fields :attr:`_slice_fields` are read; the critic's input
        (:attr:`_critic_input_fields`) is mapped for the whole slice in one call; ψ is written
        into ``tensordict`` under the critic's ``score_key``."""
        names = self._slice_fields
        dtype = self._buffers[self._stat_buffer].dtype
        got, psi = read_lsd_slice(
            tensordict, self.tensor_keys, names, self.actor_network, self.lsd_critic, dtype
        )
        T = tensordict.batch_size[-1]
        if T == 0:
            return []
        self.prepare(psi.shape[:-2])
        critic, rew = self.lsd_critic, got["reward"]
        now, nxt = self._critic_input_fields
        with torch.no_grad():  # x of the whole slice in one call of the feature map
            x = critic.featurize(got[now]).to(dtype)
            xn = critic.featurize(got[nxt]).to(dtype)
            tdim = tensordict.batch_dims - 1
            for t in range(T):
                self._advance(x.select(tdim, t), xn.select(tdim, t), psi[..., t, :], rew[..., t])
            self.end_slice()
        self._keep_scores(psi.unbind(-2))
        return [None] * T
