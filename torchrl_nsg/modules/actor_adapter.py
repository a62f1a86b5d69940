"""Any TorchRL actor as a :class:`~torchrl_nsg.modules.ScorePolicy`: per-sample scores by
``torch.func`` (docs/design.md, *Population convention* and *Loss convention*).

The score-based losses need ψ = ∇θ ln πθ(a|s) of the taken action (the thesis's
ψ_t ≡ ∇θ ln π(a_t|s_t), on which every estimator of chapters 3–5 is built) and a way to put the
estimated direction on θ. :class:`ActorScorePolicy` provides both for an ordinary TorchRL
``ProbabilisticActor`` / ``ProbabilisticTensorDictSequential`` whose distribution is
``torch.distributions.Categorical``, TorchRL's ``OneHotCategorical``,
``torch.distributions.Normal``, TorchRL's ``IndependentNormal`` or ``TanhNormal`` (more
generally: a ``Categorical`` subclass, or a ``Normal`` under any ``Independent`` /
``TransformedDistribution`` wrappers whose transforms carry no learned parameters).

**θ and its order.** θ is the actor's parameters that require grad, in ``named_parameters()``
order (tied parameters once, under their first name), each flattened row-major; d is the sum of
their sizes. ψ ``[*batch, d]`` and every direction ``[*pop, d]`` use that order;
:meth:`~ActorScorePolicy.unflatten` maps a direction back to ``{name: tensor}``.

**The parameters stay the user's.** :attr:`~ActorScorePolicy.theta` is a read-only
concatenation (a snapshot, made in inference mode so that an in-place update raises instead of
silently changing a copy). The ``nn.Parameter`` objects an optimizer steps are the actor's own
(one learner) or the stacked population parameters (below); ``adapter.parameters()`` yields
exactly them.

**How ψ is computed.** ln π(a|s) of one sample is a function of the parameters,
``functional_call(actor → get_dist(td).log_prob(a))`` with a ``TensorDict`` of one observation;
``vmap(grad(·))`` over the samples gives all per-sample gradients in one call (no Python loop).
With one sample per learner (the per-step runner's case) a plain autograd pass through the same
function is cheaper and gives the same ψ (the learners of a population are independent, so the
gradient of their summed ln π is each learner's own).
For an elementwise distribution (``Normal``), ln π(a|s) is the sum over the action's components
(independent components; ``IndependentNormal`` does this itself).

**Populations.** ``population_shape=(N,)`` (any shape) holds N independent copies of every
parameter, stacked ``[*pop, *shape]`` as the parameters of a private copy of the actor (the
given actor is left untouched and is only the template); the learners are evaluated with a second
``vmap`` over the stack, so N deep learners are one program. Initial values: ``init="copy"``
starts every learner from the given actor's parameters, ``init="reset"`` from
``reset_parameters_recursive()`` of one deep copy per learner (torch's global RNG: seed it),
stacked by ``TensorDict.from_modules``; ``init_noise > 0`` then adds N(0, init_noise²) to every
entry, drawn from ``generator``. Parameters that do not require grad (and buffers) are not part
of θ and stay shared by all learners. With ``population_shape=()`` nothing is copied and any batch
shape works.

**Sampling.** :meth:`~ActorScorePolicy.sample` and :meth:`~ActorScorePolicy.sample_with_score`
draw the noise up front from ``generator`` (uniforms for categorical actions, inverted through
the CDF like :meth:`~torchrl_nsg.modules.FinitePolicy.sample`; standard normals for
Normal-based ones, mapped by ``loc + scale·ε`` and the distribution's transforms), so the draw is
reproducible with a ``torch.Generator`` (torch's distributions take none). ``sample_with_score``
runs one forward per sample for both: the action is made from the (detached) distribution
inside the differentiated function and ln π is taken at the exact pre-image, which keeps ψ
finite for a saturated ``TanhNormal`` action whose ``atanh`` would overflow.

**Use in a loss and in the runner.** A streaming loss calls ``policy.score(obs, act)`` for a
slice (or the runner ``policy.sample_with_score(obs, generator)`` per step), and instead of
``−Σ θ·direction`` returns ``loss_actor = policy.loss_actor(direction)`` = −Σ_params ⟨param,
direction_param⟩ with the direction detached, so ``loss_actor.backward()`` leaves −direction in
each parameter's ``.grad`` and ``torch.optim.SGD(policy.parameters(), lr=α)`` performs
θ := θ + α·direction on the actor's own parameters. The per-step runner calls
``policy.apply_direction_(direction, lr)`` (θ += lr·direction in place, no autograd; ``lr`` a
number or one per learner). :class:`~torchrl_nsg.modules.ScorePolicy` has both methods for the
flat-θ policies, so a loss need not know which kind of actor it holds.

Examples:
    >>> import torch
    >>> from torch import nn
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl.modules import MLP, ProbabilisticActor
    >>> from torchrl_nsg.modules import ActorScorePolicy
    >>> net = MLP(in_features=4, out_features=2, num_cells=[64, 64], activation_class=nn.Tanh)
    >>> actor = ProbabilisticActor(
    ...     TensorDictModule(net, in_keys=["observation"], out_keys=["logits"]),
    ...     in_keys=["logits"], distribution_class=torch.distributions.Categorical)
    >>> policy = ActorScorePolicy(actor)
    >>> obs = torch.randn(8, 4)
    >>> a, psi = policy.sample_with_score(obs, torch.Generator().manual_seed(0))
    >>> a.shape, psi.shape, policy.n_params
    (torch.Size([8]), torch.Size([8, 4610]), 4610)
    >>> policy.loss_actor(psi.mean(0)).backward()  # grads = −direction on the actor's params
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential
from torch import distributions as D
from torch import nn
from torch.distributions.utils import _sum_rightmost
from torch.func import functional_call, grad, vmap
from torchrl.modules.distributions import MaskedOneHotCategorical, OneHotCategorical

from torchrl_nsg.modules.score_policy import ScorePolicy

__all__ = ["ActorScorePolicy", "as_score_policy"]

_ONE_HOT = (OneHotCategorical, MaskedOneHotCategorical)


def _supported(dist: D.Distribution) -> str | None:
    """``"uniform"`` / ``"normal"``: the noise a draw from ``dist`` needs; ``None``: unsupported."""
    if isinstance(dist, D.Categorical):
        return "uniform"
    if isinstance(dist, D.Normal):
        return "normal"
    if isinstance(dist, (D.Independent, D.TransformedDistribution)):
        return _supported(dist.base_dist)
    return None


def _noise_shape(dist: D.Distribution) -> torch.Size:
    """Shape of the noise one draw from ``dist`` consumes."""
    while isinstance(dist, (D.Independent, D.TransformedDistribution)):
        dist = dist.base_dist
    if isinstance(dist, D.Categorical):
        return dist.batch_shape
    return dist.loc.shape


def _draw(dist: D.Distribution, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(a, ln π(a))``: the action made from ``noise`` (detached) and its log-density,
    differentiable in the distribution's parameters. ln π is not yet reduced over an
    elementwise distribution's action components."""
    if isinstance(dist, D.Categorical):
        probs = dist.probs.detach()
        idx = (noise.unsqueeze(-1) > probs.cumsum(-1)[..., :-1]).sum(-1)
        lp = D.Categorical.log_prob(dist, idx)
        if isinstance(dist, _ONE_HOT):
            k = torch.arange(probs.shape[-1], device=idx.device)
            return (idx.unsqueeze(-1) == k).long(), lp  # one_hot(): refused under vmap
        return idx, lp
    if isinstance(dist, D.Normal):
        x = dist.loc.detach() + dist.scale.detach() * noise
        return x, dist.log_prob(x)
    if isinstance(dist, D.Independent):
        x, lp = _draw(dist.base_dist, noise)
        return x, _sum_rightmost(lp, dist.reinterpreted_batch_ndims)
    # TransformedDistribution: TransformedDistribution.log_prob run forwards from the base draw,
    # so no transform is inverted (the transforms are taken to carry no learned parameters).
    x, lp = _draw(dist.base_dist, noise)
    event_dims = []
    ed = len(dist.event_shape)
    for t in reversed(dist.transforms):
        ed += t.domain.event_dim - t.codomain.event_dim
        event_dims.append(ed)
    event_dims.reverse()
    ed0 = event_dims[0] if event_dims else len(dist.event_shape)
    lp = _sum_rightmost(lp, ed0 - len(dist.base_dist.event_shape))
    with torch.no_grad():
        ys = [x]
        for t in dist.transforms:
            ys.append(t(ys[-1]))
    for t, e, y0, y1 in zip(dist.transforms, event_dims, ys[:-1], ys[1:], strict=True):
        lp = lp - _sum_rightmost(t.log_abs_det_jacobian(y0, y1), e - t.domain.event_dim)
    return ys[-1], lp


class _DistHead(nn.Module):
    """``td -> actor.get_dist(td)`` as a forward, for ``functional_call``."""

    def __init__(self, actor: ProbabilisticTensorDictSequential) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, td: TensorDictBase) -> D.Distribution:
        return self.actor.get_dist(td)


class ActorScorePolicy(ScorePolicy):
    """A TorchRL probabilistic actor with per-sample scores ψ = ∇θ ln π(a|s) (module docstring).

    Args:
        actor: a ``ProbabilisticActor`` / ``ProbabilisticTensorDictSequential`` reading one
            observation key and building one supported distribution.
        population_shape: leading dims of independent learners (``()``: the actor itself).
        feature_shape: the observation's trailing shape (per sample). ``None``: taken from
            ``observation_spec`` when given, else ``(in_features,)`` of the first module with
            parameters in ``actor.modules()`` order when it is an initialised ``nn.Linear`` (the
            layer that reads the observation in an MLP actor); refused otherwise (e.g. a lazy or
            convolutional first layer).
        observation_spec: an env's ``observation_spec`` (a ``Composite``: the entry of the
            actor's observation key, its leading ``Composite.shape`` dims dropped) or the leaf
            spec itself (its whole shape), used only to infer ``feature_shape``.
        init: ``"copy"`` or ``"reset"``: the learners' initial parameters (population only).
        init_noise: std of the Gaussian noise added to every learner's initial parameters.
        generator: draws ``init_noise`` (``None``: torch's global RNG).

    Shapes: ``observation [*pop, *rest, *feature_shape]`` (cast to the parameters' dtype),
    ``action [*pop, *rest, *action_shape]`` (``action_shape`` is one sample's shape: ``()`` for
    ``Categorical``, ``(A,)`` one-hot, ``(k,)`` for a k-dim Normal-based actor), ψ
    ``[*pop, *rest, d]``, θ and directions ``[*pop, d]``.
    """

    def __init__(
        self,
        actor: ProbabilisticTensorDictSequential,
        population_shape: Sequence[int] = (),
        *,
        feature_shape: Sequence[int] | None = None,
        observation_spec=None,
        init: str = "copy",
        init_noise: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(actor, ProbabilisticTensorDictSequential):
            raise ValueError(
                "actor: expected a ProbabilisticActor / ProbabilisticTensorDictSequential, "
                f"got {type(actor).__name__}"
            )
        if getattr(actor, "return_composite", False):
            raise ValueError("actor: composite distributions (return_composite=True) are refused")
        if len(actor.in_keys) != 1:
            raise ValueError(
                f"actor: must read exactly one observation key, reads {list(actor.in_keys)}"
            )
        try:
            pop = torch.Size(int(p) for p in population_shape)
        except (TypeError, ValueError):
            raise ValueError(
                f"population_shape: expected a sequence of ints, got {population_shape!r}"
            ) from None
        if any(p < 1 for p in pop):
            raise ValueError(f"population_shape: sizes must be positive, got {tuple(pop)}")
        if init not in ("copy", "reset"):
            raise ValueError(f"init: expected 'copy' or 'reset', got {init!r}")
        try:
            init_noise = float(init_noise)
        except (TypeError, ValueError):
            raise ValueError(f"init_noise: expected a number, got {init_noise!r}") from None
        if not math.isfinite(init_noise) or init_noise < 0:
            raise ValueError(f"init_noise: must be finite and >= 0, got {init_noise!r}")
        self.observation_key = actor.in_keys[0]
        self.feature_shape = self._infer_feature_shape(actor, feature_shape, observation_spec)
        named = [(n, p) for n, p in actor.named_parameters() if p.requires_grad]
        if not named:
            raise ValueError("actor: has no parameter that requires grad")
        if any(isinstance(p, nn.parameter.UninitializedParameter) for _, p in named):
            raise ValueError("actor: has uninitialised (lazy) parameters: run one forward first")
        self.population_shape = pop
        names = [n for n, _ in named]
        self._names = names
        self._shapes = [p.shape for _, p in named]
        self._numels = [p.numel() for _, p in named]
        self._d = sum(self._numels)
        if len(pop) > 0:
            actor = self._stack(actor, named, pop, init, init_noise, generator)
        self.actor = actor
        params = [actor.get_parameter(n) for n in names]
        # hot-path state kept out of nn.Module's __getattr__
        self.__dict__["_params"] = params
        self.__dict__["_head"] = _DistHead(actor)
        self.__dict__["_head_keys"] = ["actor." + n for n in names]
        self._dtype_ = params[0].dtype
        self._npop = len(pop)
        self._P = int(math.prod(pop))
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)
        self._probe()

    # ----- construction ---------------------------------------------------------------------------
    @staticmethod
    def _infer_feature_shape(actor, feature_shape, spec) -> tuple[int, ...]:
        if feature_shape is not None:
            try:
                fs = tuple(int(s) for s in feature_shape)
            except (TypeError, ValueError):
                raise ValueError(
                    f"feature_shape: expected a sequence of ints, got {feature_shape!r}"
                ) from None
            if any(s < 1 for s in fs):
                raise ValueError(f"feature_shape: sizes must be positive, got {fs}")
            return fs
        key = actor.in_keys[0]
        if spec is not None:
            leaf = spec
            lead = 0
            if hasattr(spec, "keys") and key in spec.keys(True):
                leaf = spec[key]
                lead = len(spec.shape)
            return tuple(int(s) for s in leaf.shape[lead:])
        first = next((m for m in actor.modules() if any(True for _ in m.parameters(False))), None)
        if isinstance(first, nn.Linear) and not isinstance(first, nn.modules.lazy.LazyModuleMixin):
            return (int(first.in_features),)
        raise ValueError(
            "feature_shape: cannot be inferred from the actor (its first layer with parameters "
            f"is {type(first).__name__}, not an initialised nn.Linear); pass feature_shape= or "
            "observation_spec="
        )

    @staticmethod
    def _stack(actor, named, pop, init, init_noise, generator):
        """A deep copy of ``actor`` whose learned parameters are stacked ``[*pop, *shape]``."""
        template = copy.deepcopy(actor)
        n_learners = int(math.prod(pop))
        if init == "reset":
            copies = [copy.deepcopy(actor) for _ in range(n_learners)]
            for c in copies:
                c.reset_parameters_recursive()
            stacked = TensorDict.from_modules(*copies).flatten_keys(".")
            values = [stacked.get(n).detach().reshape(*pop, *p.shape) for n, p in named]
        else:
            values = [p.detach().expand(*pop, *p.shape) for _, p in named]
        out = []
        for v in values:
            v = v.clone()
            if init_noise > 0:
                v.add_(
                    torch.randn(v.shape, dtype=v.dtype, device=v.device, generator=generator),
                    alpha=init_noise,
                )
            out.append(v)
        for (name, _), v in zip(named, out, strict=True):
            owner, _, leaf = name.rpartition(".")
            mod = template.get_submodule(owner) if owner else template
            setattr(mod, leaf, nn.Parameter(v))
        return template

    def _per_sample(self, fn, obs, other, has_aux: bool = False):
        """``(grads, aux)``: ∇ of ``fn(params, obs_i, other_i)`` (scalar; with an aux output when
        ``has_aux``) for every sample of ``obs, other [B, ...]`` (one learner) or
        ``[P, R, ...]``; grads ``[B, *param_shape]`` / ``[P, R, *param_shape]`` in θ's order.

        One sample per learner (B = 1, or R = 1: the per-step runner's case) is one plain
        autograd pass (the learners are independent, so the gradient of their sum is each
        learner's own), cheaper than the function transform; otherwise ``vmap(grad(fn))``,
        nested over the learners for a population. The transforms are built per call (cheap
        wrappers): cached closures would survive a deepcopy of the module bound to the original.
        """
        npop = self._npop
        d = 1 if npop else 0
        if obs.shape[d] == 1:
            o, x = obs.select(d, 0), other.select(d, 0)
            with torch.enable_grad():
                if npop:
                    ps = tuple(p.requires_grad_() for p in self._detached())
                    out = vmap(fn, in_dims=(0, 0, 0))(ps, o, x)
                else:  # the actor's own parameters, no functional_call
                    ps = tuple(self._params)
                    out = fn(None, o, x)
                lp, aux = out if has_aux else (out, None)
                grads = torch.autograd.grad(lp.sum(), ps, allow_unused=True, materialize_grads=True)
            return tuple(g.unsqueeze(d) for g in grads), None if aux is None else aux.unsqueeze(d)
        f = vmap(grad(fn, has_aux=has_aux), in_dims=(None, 0, 0))
        if npop:
            f = vmap(f, in_dims=(0, 0, 0))
        out = f(self._detached(), obs, other)
        return out if has_aux else (out, None)

    def _probe(self) -> None:
        """One sample at a zero observation: checks the distribution, fixes the action's and the
        noise's per-sample shapes."""
        params = tuple(p.detach() for p in self._params)
        if self._npop:
            params = tuple(
                p.reshape(self._P, *s)[0] for p, s in zip(params, self._shapes, strict=True)
            )
        obs = torch.zeros(self.feature_shape, dtype=self._dtype_, device=params[0].device)
        with torch.no_grad():
            dist = self._dist(params, obs)
            kind = _supported(dist)
            if kind is None:
                raise ValueError(
                    f"actor: distribution {type(dist).__name__} is not supported (Categorical, "
                    "OneHotCategorical, Normal, IndependentNormal, TanhNormal)"
                )
            self._noise_kind = kind
            self._noise_shape = tuple(_noise_shape(dist))
            noise = torch.zeros(self._noise_shape, dtype=self._dtype_, device=obs.device)
            a, _ = _draw(dist, noise + (0.5 if kind == "uniform" else 0.0))
        self.action_shape = tuple(a.shape)

    # ----- the functions torch.func transforms ----------------------------------------------------
    def _dist(self, params: tuple[torch.Tensor, ...] | None, obs: torch.Tensor) -> D.Distribution:
        """π(·|obs) with ``params`` in θ's order swapped in (``None``: the module's own)."""
        nb = obs.ndim - len(self.feature_shape)
        td = TensorDict({self.observation_key: obs}, batch_size=obs.shape[:nb])
        if params is None:
            return self._head(td)
        return functional_call(self._head, dict(zip(self._head_keys, params, strict=True)), (td,))

    def _lp_one(self, params, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """ln π(a|s) of one sample (a scalar)."""
        return self._dist(params, obs).log_prob(action).sum()

    def _lp_draw_one(self, params, obs: torch.Tensor, noise: torch.Tensor):
        """``(ln π(a|s), a)`` of one sample, a made from ``noise``."""
        a, lp = _draw(self._dist(params, obs), noise)
        return lp.sum(), a

    def _lp_batch(self, params, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """ln π ``[R]`` for ``obs [R, *feature_shape]`` (one learner)."""
        lp = self._dist(params, obs).log_prob(action)
        return lp.reshape(obs.shape[0], -1).sum(-1)

    def _sample_batch(self, params, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return _draw(self._dist(params, obs), noise)[0]

    # ----- shapes ---------------------------------------------------------------------------------
    def _observation(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        """``(observation in the parameters' dtype, batch shape)``; refuses a wrong shape."""
        nf = len(self.feature_shape)
        nb = observation.ndim - nf
        if nb < 0 or tuple(observation.shape[nb:]) != self.feature_shape:
            raise ValueError(
                f"{self.observation_key}: expected trailing shape {self.feature_shape}, "
                f"got {tuple(observation.shape)}"
            )
        batch = observation.shape[:nb]
        if batch[: self._npop] != self.population_shape:
            raise ValueError(
                f"{self.observation_key}: batch shape {tuple(batch)} must start with the "
                f"population shape {tuple(self.population_shape)}"
            )
        if observation.is_floating_point() and observation.dtype != self._dtype_:
            observation = observation.to(self._dtype_)
        return observation, batch

    def _action(self, action: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        want = (*batch, *self.action_shape)
        if tuple(action.shape) == want:
            return action
        if self.action_shape == () and tuple(action.shape) == (*batch, 1):
            return action.squeeze(-1)
        raise ValueError(f"action: expected shape {want}, got {tuple(action.shape)}")

    def _lead(self, batch: torch.Size) -> tuple[int, ...]:
        """The flat leading dims the transforms run over: ``(B,)`` or ``(P, R)``."""
        if self._npop:
            return (self._P, int(math.prod(batch[self._npop :])))
        return (int(math.prod(batch)),)

    def _detached(self) -> tuple[torch.Tensor, ...]:
        if self._npop:
            return tuple(
                p.detach().reshape(self._P, *s)
                for p, s in zip(self._params, self._shapes, strict=True)
            )
        return tuple(p.detach() for p in self._params)

    def _noise(self, batch: torch.Size, generator: torch.Generator | None) -> torch.Tensor:
        shape = (*batch, *self._noise_shape)
        draw = torch.rand if self._noise_kind == "uniform" else torch.randn
        p = self._params[0]
        return draw(shape, dtype=p.dtype, device=p.device, generator=generator)

    def _flat_score(self, grads: Sequence[torch.Tensor], batch: torch.Size) -> torch.Tensor:
        lead = grads[0].shape[: 1 + (self._npop > 0)]
        psi = torch.cat([g.reshape(*lead, -1) for g in grads], -1)
        return psi.reshape((*batch, self._d))

    # ----- ScorePolicy ----------------------------------------------------------------------------
    @property
    def n_params(self) -> int:
        """d, the number of learned parameters of one learner (the length of ψ)."""
        return self._d

    @property
    def parameter_names(self) -> list[str]:
        """The names of θ's blocks, in θ's order (``named_parameters`` order)."""
        return list(self._names)

    @property
    def theta(self) -> torch.Tensor:
        """θ ``[*pop, d]``: a read-only snapshot (in-place updates raise; step the parameters
        with an optimizer, :meth:`loss_actor` or :meth:`apply_direction_`)."""
        with torch.inference_mode():
            return torch.cat([p.reshape((*self.population_shape, -1)) for p in self._params], -1)

    def unflatten(self, direction: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{name: direction block [*pop, *param_shape]}`` of a direction ``[*pop, d]``
        (views, in θ's order)."""
        want = (*self.population_shape, self._d)
        if not isinstance(direction, torch.Tensor) or tuple(direction.shape) != want:
            got = tuple(direction.shape) if isinstance(direction, torch.Tensor) else direction
            raise ValueError(f"direction: expected shape {want}, got {got}")
        parts = torch.split(direction, self._numels, -1)
        pop = self.population_shape
        return {
            n: w.reshape((*pop, *s))
            for n, w, s in zip(self._names, parts, self._shapes, strict=True)
        }

    def loss_actor(self, direction: torch.Tensor) -> torch.Tensor:
        """−Σ_params ⟨param, direction_param⟩ with ``direction [*pop, d]`` detached: its
        backward leaves −direction in every parameter's ``.grad``, so ``SGD(lr=α)`` is
        θ := θ + α·direction on the actor's own parameters."""
        parts = self.unflatten(direction.detach())
        return -sum((p * w).sum() for p, w in zip(self._params, parts.values(), strict=True))

    def apply_direction_(self, direction: torch.Tensor, lr: float | torch.Tensor) -> None:
        """θ += lr·direction in place on the parameters (no autograd). ``direction [*pop, d]``
        (callers zero a diverged learner's entries first), ``lr`` a number or one per learner
        ``[*pop]``."""
        pop = self.population_shape
        per_learner = isinstance(lr, torch.Tensor) and lr.ndim > 0
        with torch.no_grad():
            parts = torch.split(direction, self._numels, -1)
            for p, w, s in zip(self._params, parts, self._shapes, strict=True):
                w = w.reshape((*pop, *s))
                if per_learner:
                    p.addcmul_(lr.reshape((*pop, *([1] * len(s)))), w)
                else:
                    p.add_(w, alpha=float(lr))

    def score(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """ψ = ∇θ ln π(a|s) ``[*batch, d]`` for ``observation [*batch, *feature_shape]`` and
        ``action [*batch, *action_shape]`` (no graph to the parameters)."""
        obs, batch = self._observation(observation)
        act = self._action(action, batch)
        lead = self._lead(batch)
        grads, _ = self._per_sample(
            self._lp_one,
            obs.reshape(*lead, *self.feature_shape),
            act.reshape(*lead, *self.action_shape),
        )
        return self._flat_score(grads, batch)

    def log_prob(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """ln π(a|s) ``[*batch]``, differentiable in the parameters."""
        obs, batch = self._observation(observation)
        act = self._action(action, batch)
        if not self._npop:
            td = TensorDict({self.observation_key: obs}, batch_size=batch)
            lp = self.actor.get_dist(td).log_prob(act)
            return lp.reshape((*batch, -1)).sum(-1)
        lead = self._lead(batch)
        params = tuple(
            p.reshape(self._P, *s) for p, s in zip(self._params, self._shapes, strict=True)
        )
        lp = vmap(self._lp_batch, in_dims=(0, 0, 0))(
            params,
            obs.reshape(*lead, *self.feature_shape),
            act.reshape(*lead, *self.action_shape),
        )
        return lp.reshape(batch)

    def sample(
        self, observation: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """a ~ π(·|s) ``[*batch, *action_shape]`` from noise drawn with ``generator``
        (``None``: torch's global RNG); one batched forward, no autograd."""
        obs, batch = self._observation(observation)
        noise = self._noise(batch, generator)
        with torch.no_grad():
            if not self._npop:
                td = TensorDict({self.observation_key: obs}, batch_size=batch)
                return _draw(self.actor.get_dist(td), noise)[0]
            lead = self._lead(batch)
            a = vmap(self._sample_batch, in_dims=(0, 0, 0))(
                self._detached(),
                obs.reshape(*lead, *self.feature_shape),
                noise.reshape(*lead, *self._noise_shape),
            )
        return a.reshape((*batch, *self.action_shape))

    def sample_with_score(
        self, observation: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(a, ψ)`` with one forward per sample for both (the noise of :meth:`sample`, so the
        same generator state gives the same action); ψ is taken at the draw's exact pre-image."""
        obs, batch = self._observation(observation)
        noise = self._noise(batch, generator)
        lead = self._lead(batch)
        grads, a = self._per_sample(
            self._lp_draw_one,
            obs.reshape(*lead, *self.feature_shape),
            noise.reshape(*lead, *self._noise_shape),
            has_aux=True,
        )
        return a.reshape((*batch, *self.action_shape)), self._flat_score(grads, batch)

    # ----- the TorchRL face -----------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The actor's own forward (its keys, interaction type and sampling); for a population,
        vmapped over the learners (the tensordict's leading dims) with independent randomness."""
        if not self._npop:
            return self.actor(tensordict)
        batch = tensordict.batch_size
        if batch[: self._npop] != self.population_shape:
            raise ValueError(
                f"tensordict: batch shape {tuple(batch)} must start with the population shape "
                f"{tuple(self.population_shape)}"
            )
        names, actor = self._names, self.actor
        params = tuple(
            p.reshape(self._P, *s) for p, s in zip(self._params, self._shapes, strict=True)
        )

        def one(ps, td):
            return functional_call(actor, dict(zip(names, ps, strict=True)), (td,))

        flat = tensordict.reshape(self._P, *batch[self._npop :])
        out = vmap(one, in_dims=(0, 0), randomness="different")(params, flat)
        tensordict.update(out.reshape(batch))
        return tensordict


def as_score_policy(actor_network: object, name: str = "actor_network") -> ScorePolicy:
    """The policy a score-based loss works with: a :class:`ScorePolicy` as it is (the flat-θ
    fast path), a TorchRL ``ProbabilisticTensorDictSequential`` (e.g. a ``ProbabilisticActor``)
    wrapped in an :class:`ActorScorePolicy` (population of one; ψ by ``torch.func``), anything
    else refused with a ValueError naming ``name``."""
    from tensordict.nn import ProbabilisticTensorDictSequential

    if isinstance(actor_network, ScorePolicy):
        return actor_network
    if isinstance(actor_network, ProbabilisticTensorDictSequential):
        return ActorScorePolicy(actor_network)
    raise ValueError(
        f"{name}: expected a ScorePolicy or a TorchRL probabilistic actor "
        f"(ProbabilisticTensorDictSequential), got {type(actor_network).__name__}"
    )
