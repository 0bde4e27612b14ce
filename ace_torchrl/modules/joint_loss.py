"""TorchRL's ``DDPGLoss`` and ``SoftUpdate`` for the joint layout, with a direct tensor path.

:class:`JointDDPGLoss` *is* a :class:`~torchrl.objectives.DDPGLoss` (same constructor options,
keys, parameters, targets, value estimator, ``loss_value``/``loss_actor``/``forward``
contracts and outputs, so ``SoftUpdate`` and :class:`~ace_torchrl.objectives.AdaptiveWeightingLoss`
work on it unchanged). Only the inside of ``loss_value`` and ``loss_actor`` differs: for a
:class:`~ace_torchrl.modules.JointActor` and :class:`~ace_torchrl.modules.JointCritic` with
TD(0) targets, they compute what ``DDPGLoss`` computes through its TensorDict machinery
(``select``, ``to_module`` parameter swaps, ``step_mdp``), on the joint tensors and the
parameter tensors directly: the same operations, except that the critic's first layer is
one matrix product, so the two agree up to float rounding (about 1e-7;
``tests/test_equivalence.py``). On top:

* inside ``forward`` (:meth:`JointDDPGLoss.share_first_layer`), the actor loss's critic
  pass reuses the value loss's first-layer pre-activations (the same sampled observations,
  stored actions and critic parameters give the same values; the actor loss's critic
  parameters are detached, so reuse is exact), adding only the own-action correction,
  instead of recomputing them;
* the TD(0) target is computed under ``no_grad`` (the targets have no gradient either way).

Anything else (another value estimator, standardised rewards, other networks) falls back to
``DDPGLoss``'s own code. With ``compile=True``, ``forward`` computes both losses in one
``torch.compile``-d function (:func:`~ace_torchrl.modules.joint_fused.joint_losses`: the same
losses, laid out for fusion) whenever the batch carries its stored actions as
``("joint", "behaviour_action")``, as ``MADDPG.update`` gives it; other calls stay eager. :class:`JointSoftUpdate` is TorchRL's ``SoftUpdate`` whose ``step``
applies the same ``lerp_`` to every target parameter in one ``torch._foreach_lerp_`` call.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from typing import Any, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictParams, dispatch
from torchrl.objectives import DDPGLoss, SoftUpdate
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value import TD0Estimator
from torchrl.objectives.value.functional import td0_return_estimate

from ace_torchrl.compat import expand_like
from ace_torchrl.modules.joint import JOINT, JointActor
from ace_torchrl.modules.joint_critic import JointCritic
from ace_torchrl.modules.joint_fused import joint_losses

__all__ = ["JointDDPGLoss", "JointSoftUpdate"]

_OBS, _ACT, _BEHAVIOUR = (JOINT, "observation"), (JOINT, "action"), (JOINT, "behaviour_action")


def _leaves(params: TensorDictBase, prefix: tuple[str, ...], count: int) -> list[torch.Tensor]:
    return [params.get((*prefix, str(k))) for k in range(count)]


class _ParamLists(NamedTuple):
    """The loss's parameter tensors, laid out as ``_actor_params``/``_critic_params`` give
    them; the first four are :func:`joint_losses`' parameter arguments, in its order."""

    actor: tuple[list, list]
    critic: tuple
    target_actor: tuple[list, list]
    target_critic: tuple
    critic_detached: tuple  # the actor loss's critic, which that loss does not train


class JointDDPGLoss(DDPGLoss):
    """``DDPGLoss`` over a :class:`JointActor` and a :class:`JointCritic` (MADDPG for all agents).

    Args:
        actor: the joint actor; it is wrapped in a ``TensorDictModule`` reading
            ``("joint", "observation")`` and writing ``("joint", "action")``.
        critic: the joint critic.

    Keyword Args:
        compile: compute ``forward``'s two losses with ``torch.compile`` (inductor) when the
            batch allows it (default ``False``). The first call compiles (tens of seconds on
            CPU); a change of batch shape compiles again.
        **kwargs: ``DDPGLoss``'s keyword options (``delay_actor``, ``delay_value``,
            ``loss_function``, ``reduction``, ``use_prioritized_weights``, ...).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import ValueEstimators
        >>> from ace_torchrl.modules import JointActor, JointCritic, JointLayout
        >>> layout = JointLayout({"adversary": (3, 24, 2), "agent": (3, 22, 2)}, -1.0, 1.0)
        >>> loss = JointDDPGLoss(JointActor(layout), JointCritic(layout), delay_actor=True)
        >>> loss.set_keys(reward=("joint", "reward"), done=("joint", "done"),
        ...               terminated=("joint", "terminated"),
        ...               state_action_value=("joint", "state_action_value"))
        >>> loss.make_value_estimator(ValueEstimators.TD0, gamma=0.95)
        >>> flags = torch.zeros(8, 6, 1, dtype=torch.bool)
        >>> td = TensorDict({"joint": {"observation": torch.randn(8, 6, 24),
        ...                            "action": torch.zeros(8, 6, 2)},
        ...                  "next": {"joint": {"observation": torch.randn(8, 6, 24),
        ...                                     "reward": torch.ones(8, 6, 1),
        ...                                     "done": flags, "terminated": flags}}}, [8])
        >>> updater = JointSoftUpdate(loss, tau=0.01)
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_value']
        >>> updater.step()
    """

    # DDPGLoss's networks, declared again: torchrl 0.11's ``convert_to_functional`` warns
    # about every module name missing from the loss class's *own* annotations
    actor_network: TensorDictModule
    value_network: TensorDictModule
    actor_network_params: TensorDictParams
    value_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self, actor: JointActor, critic: JointCritic, *, compile: bool = False, **kwargs: Any
    ) -> None:
        if not isinstance(compile, bool):
            raise TypeError(f"compile must be a bool, got {compile!r}")
        if not isinstance(actor, JointActor) or not isinstance(critic, JointCritic):
            raise TypeError(
                "JointDDPGLoss needs a JointActor and a JointCritic, got "
                f"{type(actor).__name__} and {type(critic).__name__}; use DDPGLoss for others"
            )
        module = TensorDictModule(actor, in_keys=[_OBS], out_keys=[_ACT])
        super().__init__(module, critic, **kwargs)
        self._first_cache: tuple[tuple, torch.Tensor, tuple] | None = None
        self._sharing = False  # inside share_first_layer
        self.compile = compile

    # ------------------------------------------------------------------ parameters
    @property
    def _joint_actor(self) -> JointActor:
        return self.actor_network.module

    @property
    def _joint_critic(self) -> JointCritic:
        return self.value_network

    def _leaf_lists(self) -> _ParamLists:
        """The online and target actor and critic parameters as tensor lists, and the
        critic's detached (:class:`_ParamLists`).

        Read from the ``TensorDictParams`` once, then reused: the optimiser and
        ``SoftUpdate`` change these tensors in place, and ``load_state_dict`` copies into
        them. The entry is named ``_cache_*``, so ``LossModule._apply`` (``.to()``, ...)
        erases it, as it erases TorchRL's own caches; so do ``load_state_dict`` (whose
        ``assign=True`` replaces the parameters) and ``__getstate__``.
        """
        lists = self.__dict__.get("_cache_leaf_lists")
        if lists is None:
            w, b, rest_w, rest_b = critic = self._critic_params(self.value_network_params)
            detached = (
                w.detach(),
                b.detach(),
                [p.detach() for p in rest_w],
                [p.detach() for p in rest_b],
            )
            lists = self.__dict__["_cache_leaf_lists"] = _ParamLists(
                self._actor_params(self.actor_network_params),
                critic,
                self._actor_params(self.target_actor_network_params),
                self._critic_params(self.target_value_network_params),
                detached,
            )
        return lists

    def _load_from_state_dict(self, *args: Any, **kwargs: Any) -> None:
        self._erase_cache()  # ``assign=True`` replaces the parameters the lists hold
        super()._load_from_state_dict(*args, **kwargs)

    def _actor_params(self, params: TensorDictBase) -> tuple[list, list]:
        n = len(self._joint_actor.mlp.weights)
        return (
            _leaves(params, ("module", "mlp", "weights"), n),
            _leaves(params, ("module", "mlp", "biases"), n),
        )

    def _critic_params(
        self, params: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, list, list]:
        n = len(self._joint_critic.rest.weights)
        return (
            params.get(("first", "weights", "0")),
            params.get(("first", "biases", "0")),
            _leaves(params, ("rest", "weights"), n),
            _leaves(params, ("rest", "biases"), n),
        )

    def _direct(self) -> bool:
        """Whether the direct tensor path computes exactly what ``DDPGLoss`` would."""
        estimator = self._value_estimator
        return (
            type(estimator) is TD0Estimator
            and not estimator.average_rewards
            and self.delay_actor
            and self.delay_value
            and self.tensor_keys.state_action_value == (JOINT, "state_action_value")
        )

    # ---------------------------------------------------------------------- losses
    def _gamma_on(self, device: torch.device) -> torch.Tensor:
        """The TD(0) estimator's discount, moved (once) to ``device``."""
        estimator = self.value_estimator
        if estimator.gamma.device != device:
            estimator.gamma = estimator.gamma.to(device)
        return estimator.gamma

    def _target_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """TD(0) targets ``r + gamma * (1 - terminated) * Q'(o', mu'(o'))``, ``[B, N, 1]``."""
        estimator = self.value_estimator
        nxt = tensordict.get("next")
        reward = nxt.get(self.tensor_keys.reward)
        if tensordict.get(estimator.tensor_keys.steps_to_next_obs, None) is not None:
            return self.value_estimator.value_estimate(  # n-step data: TorchRL's own path
                tensordict, target_params=self._cached_target_params
            )
        gamma = self._gamma_on(reward.device)
        actor, critic = self._joint_actor, self._joint_critic
        with torch.no_grad():
            next_obs = nxt.get(_OBS)
            params = self._leaf_lists()
            next_act = actor.functional(next_obs, *params.target_actor)
            w, b, rest_w, rest_b = params.target_critic
            h = critic.first_layer(next_obs, next_act, w, b)
            next_value = critic.head(h, rest_w, rest_b, inplace=True)
            next_value = next_value.reshape(*next_obs.shape[:-1], 1)
        done = nxt.get(self.tensor_keys.done)
        terminated = nxt.get(self.tensor_keys.terminated, default=done)
        return td0_return_estimate(
            gamma=gamma, next_state_value=next_value, reward=reward, terminated=terminated
        )

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``DDPGLoss.forward``; the compiled path when ``compile`` is on and the batch fits."""
        if self.compile and self._fusable(tensordict):
            return self._fused_forward(tensordict)
        with self.share_first_layer():
            return super().forward(tensordict)

    @contextlib.contextmanager
    def share_first_layer(self) -> Iterator[None]:
        """Within it, ``loss_actor`` reuses the critics' first layer that ``loss_value``
        computed on the same batch, and the critic's own calls reuse their observation
        product (:meth:`JointCritic.share_observation_part`).

        ``forward`` opens it around its ``loss_value`` and ``loss_actor``, and so does
        :class:`~ace_torchrl.objectives.AdaptiveWeightingLoss`. Open it only around calls
        between which no parameter changes: the reuse is keyed on the tensors' storage and
        version counters, and a fused optimiser (``fused=True``) or a write through ``.data``
        changes parameters without bumping them. Outside it every call computes afresh. The
        flag is the loss's, not a thread's: one loss is not for two threads at once.
        """
        # the flag in __dict__ directly: nn.Module's __setattr__ costs microseconds a call,
        # and this runs every update
        mine, critic = self.__dict__, self._joint_critic
        outer, mine["_sharing"] = mine.get("_sharing", False), True
        critic_outer = critic._open_sharing()
        try:
            yield
        finally:
            mine["_sharing"] = outer
            if not outer:
                mine["_first_cache"] = None
            critic._close_sharing(critic_outer)

    def _fusable(self, tensordict: TensorDictBase) -> bool:
        """Whether :func:`joint_losses` computes exactly this batch's ``DDPGLoss`` losses."""
        act = tensordict.get(_ACT, None)
        behaviour = tensordict.get(_BEHAVIOUR, None)
        if act is None or behaviour is None or not torch.is_grad_enabled():
            return False
        if act.dim() != 3:  # joint_losses reads [B, N, A]: other batch shapes stay eager
            return False
        same = (behaviour.data_ptr(), behaviour.shape, behaviour.stride()) == (
            act.data_ptr(),
            act.shape,
            act.stride(),
        )
        masks = self._loss_mask_keys() if hasattr(self, "_loss_mask_keys") else ()
        return (
            same
            and self._direct()
            and self.loss_function == "l2"
            and self.reduction == "mean"
            and self._maybe_get_priority_weight(tensordict) is None
            and tensordict.get(self.value_estimator.tensor_keys.steps_to_next_obs, None) is None
            and all(tensordict.get(k, None) is None for k in masks)
            and self._joint_actor.mlp._relu
            and self._joint_critic.rest._relu
        )

    def _compiled(self):
        fn = self.__dict__.get("_compiled_losses")
        if fn is None:
            losses = functools.partial(joint_losses, self._joint_actor, self._joint_critic)
            fn = self.__dict__["_compiled_losses"] = torch.compile(
                losses, dynamic=False, fullgraph=True
            )
        return fn

    def __getstate__(self) -> dict:
        state = super().__getstate__()
        state.pop("_compiled_losses", None)  # compiled again after unpickling
        state.pop("_cache_leaf_lists", None)  # the copy's own tensors, read again
        state["_first_cache"] = None  # a batch's activations and inputs: not the loss's state
        state["_sharing"] = False
        return state

    def _fused_forward(self, tensordict: TensorDictBase) -> TensorDict:
        nxt = tensordict.get("next")
        reward = nxt.get(self.tensor_keys.reward)
        done = nxt.get(self.tensor_keys.done)
        terminated = nxt.get(self.tensor_keys.terminated, default=done)
        gamma = self._gamma_on(reward.device)
        loss_value, loss_actor, pre, pred, target = self._compiled()(
            gamma,
            tensordict.get(_OBS).detach(),
            tensordict.get(_ACT).detach(),
            nxt.get(_OBS),
            reward,
            terminated,
            *self._leaf_lists()[:4],  # actor, critic, target actor, target critic
        )
        self._joint_actor.last_preactivation = pre  # [N, A, B]: MADDPG's regulariser reads it
        td_error = (pred - target).pow(2)
        if tensordict.device is not None:
            td_error = td_error.to(tensordict.device)
        tensordict.set(self.tensor_keys.priority, td_error, inplace=True)
        out = TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_value": loss_value,
                "td_error": td_error,
                "pred_value": pred,
                "target_value": target,
                "target_value_max": target.max(),
                "pred_value_max": pred.max(),
            },
            batch_size=[],
        )
        self._clear_weakrefs(
            tensordict,
            out,
            "value_network_params",
            "target_value_network_params",
            "target_actor_network_params",
            "actor_network_params",
        )
        return out

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``DDPGLoss.loss_value``: the critics' TD(0) regression (same outputs and side effects)."""
        if not self._direct():
            return super().loss_value(tensordict)
        weights = self._maybe_get_priority_weight(tensordict)
        critic = self._joint_critic
        obs, act = tensordict.get(_OBS), tensordict.get(_ACT)
        behaviour = tensordict.get(_BEHAVIOUR, None)
        stored = act if behaviour is None else behaviour
        w, b, rest_w, rest_b = self._leaf_lists().critic
        first = critic.first_layer(obs.detach(), stored.detach(), w, b)
        if self.__dict__.get("_sharing", False):  # for this batch's loss_actor
            # the inputs are held with their key: their memory cannot be freed and reused
            # by another batch's tensors, which would then match the key
            key = self._cache_key(obs, stored, w, b)
            self._first_cache = (key, first.detach(), (obs, stored))
        h = critic.own_action_correction(first, act.detach(), stored.detach(), w)
        q = critic.head(h, rest_w, rest_b, inplace=False)  # `first` stays for loss_actor
        pred_val = q.reshape(*obs.shape[:-1], 1).squeeze(-1)
        target_value = self._target_value(tensordict).squeeze(-1)
        loss_value = distance_loss(pred_val, target_value, loss_function=self.loss_function)
        td_error = (pred_val - target_value).pow(2).detach()
        if tensordict.device is not None:
            td_error = td_error.to(tensordict.device)
        tensordict.set(self.tensor_keys.priority, td_error, inplace=True)
        with torch.no_grad():
            metadata = {
                "td_error": td_error,
                "pred_value": pred_val,
                "target_value": target_value,
                "target_value_max": target_value.max(),
                "pred_value_max": pred_val.max(),
            }
        loss_value = self._reduce(loss_value, tensordict, weights)
        return loss_value, metadata

    def _reduce(
        self, loss: torch.Tensor, tensordict: TensorDictBase, weights: torch.Tensor | None
    ) -> torch.Tensor:
        """The loss reduced as ``DDPGLoss`` reduces it (torchrl >= 0.14 has ``_reduce_loss``,
        which also honours loss masks; older releases reduce with ``utils._reduce``).

        On older releases a sample's priority weight (``[B]``) is spread over its agents'
        losses (``[B, N]``) as ``_reduce_loss`` spreads it; their ``_reduce`` refuses the shapes.
        """
        if hasattr(type(self), "_reduce_loss"):
            return self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        from torchrl.objectives.utils import _reduce

        if weights is not None and weights.shape != loss.shape:
            weights = expand_like(weights, loss.shape)
        return _reduce(loss, self.reduction, weights=weights)

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``DDPGLoss.loss_actor``: ``-Q_i(o, a_1, .., mu_i(o_i), .., a_N)`` per agent."""
        if not self._direct():
            return super().loss_actor(tensordict)
        weights = self._maybe_get_priority_weight(tensordict)
        actor, critic = self._joint_actor, self._joint_critic
        obs = tensordict.get(_OBS).detach()
        behaviour = tensordict.get(_BEHAVIOUR, None)
        params = self._leaf_lists()
        act = actor.functional(obs, *params.actor)
        w, b, rest_w, rest_b = params.critic_detached  # this loss does not train the critic
        cached, self._first_cache = self._first_cache, None
        if behaviour is None:  # every agent's action from the current actors
            h = critic.first_layer(obs, act, w, b)
        else:  # the others' actions as stored, the own from the current actor
            stored = behaviour.detach()
            if cached is not None and cached[0] == self._cache_key(obs, stored, w, b):
                first = cached[1]  # the value loss's: the same inputs and parameter versions
            else:
                first = critic.first_layer(obs, stored, w, b)
            h = critic.own_action_correction(first, act, stored, w)
        q = critic.head(h, rest_w, rest_b, inplace=True)
        loss_actor = -q.reshape(*obs.shape[:-1], 1).squeeze(-1)
        loss_actor = self._reduce(loss_actor, tensordict, weights)
        return loss_actor, {}

    @staticmethod
    def _cache_key(
        obs: torch.Tensor, stored: torch.Tensor, w: torch.Tensor, b: torch.Tensor
    ) -> tuple:
        """Storage, layout and version counter of every input of the first layer."""
        return tuple((t.data_ptr(), t._version, t.shape, t.stride()) for t in (obs, stored, w, b))


class JointSoftUpdate(SoftUpdate):
    """TorchRL's ``SoftUpdate``; ``step`` lerps every target in one ``_foreach_lerp_``.

    Each target ``p'`` becomes ``p'.lerp_(p, tau)``, exactly ``SoftUpdate._step``'s update,
    for the same (source, target) pairs ``SoftUpdate`` selected in ``init_``.

    Examples:
        >>> from ace_torchrl.modules import JointActor, JointCritic, JointLayout
        >>> layout = JointLayout({"adversary": (3, 24, 2), "agent": (3, 22, 2)}, -1.0, 1.0)
        >>> loss = JointDDPGLoss(JointActor(layout), JointCritic(layout), delay_actor=True)
        >>> updater = JointSoftUpdate(loss, tau=0.1)  # the targets start as the online copies
        >>> online = loss.actor_network_params.get(("module", "mlp", "weights", "0"))
        >>> target = loss.target_actor_network_params.get(("module", "mlp", "weights", "0"))
        >>> with torch.no_grad():
        ...     _ = online.add_(1.0)  # the online actor moves away from its target
        >>> updater.step()  # the target moves a tenth of the way towards it
        >>> bool(torch.allclose(online - target, torch.full_like(online, 0.9)))
        True
    """

    def step(self) -> None:
        if not self.initialized:
            super().step()  # TorchRL's error
        pairs = self.__dict__.get("_pairs")
        if pairs is None:
            # the parameters themselves, not their ``.data``: ``loss.to(...)`` swaps a
            # parameter's data and keeps the parameter, as TorchRL's step finds it
            sources, targets = [], []
            for key, source in self._sources.items(True, True):
                key = key if isinstance(key, tuple) else (key,)
                sources.append(source)
                targets.append(self._targets.get(("target_" + key[0], *key[1:])))
            pairs = self.__dict__["_pairs"] = (sources, targets)
        with torch.no_grad():
            torch._foreach_lerp_(pairs[1], pairs[0], 1 - self.eps)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_pairs", None)  # found again in the copy's own parameters
        return state
