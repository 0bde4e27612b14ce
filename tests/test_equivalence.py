"""The fast MADDPG update is the same algorithm as the TorchRL-generic one it replaced.

The reference below is the update as it was before the direct tensor path (commit 6cb2045):
TorchRL's own ``DDPGLoss`` (its TensorDict path: ``select``, ``to_module``, the TD(0)
estimator's ``step_mdp``), ``SoftUpdate``, fused Adam, the same clipping and regulariser,
over copies of the same networks. On CPU with deterministic algorithms, a few updates on a
fixed batch must give the same losses, gradients, parameters and target parameters.

"The same" is to float rounding: the direct path computes the critics' first layer as one
matrix product over every input (observations, actions, a bias column) where the reference
sums two batched products and a bias, so sums are rounded in another order. The comparison
runs in double precision (every tensor of both agents, the env and the batch). In float32 it
depends on the machine: a ReLU unit whose pre-activation is within rounding of zero switches
side in one update and not in the other, which moves that unit's gradient by one sample's
share and, through Adam's division by the gradient's running scale, its parameters by up to
a whole step. On one VM float32 agreed to ~1e-7 (losses), ~3e-8 (gradients) and ~1e-5
(parameters) over four updates; on another (AMD EPYC, AVX2 kernels) one unit of one agent's
critic switched at the second update (150 of 57,600 first-layer gradients off by 1.6e-4,
parameters by 1.7e-2 after Adam). In float64 both updates agree to ~1e-14 on that VM, so the
tolerances below are 1e-9 to 1e-10: far above double rounding, far below any algorithmic
difference (a wrong target, action or weighting moves losses and parameters by orders of
magnitude more: ``test_a_wrong_update_is_caught``).
"""

from __future__ import annotations

import copy
import pickle
import warnings

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from ace_torchrl.data import PackTransitions, ScreenedReplayBuffer
from ace_torchrl.envs import make_tag_env
from ace_torchrl.experiments.maddpg import MADDPG
from ace_torchrl.modules import JOINT, JointDDPGLoss, JointSoftUpdate
from ace_torchrl.objectives import AdaptiveWeightingLoss, TeamRewardBenchmarks

UPDATES = 4
LOSS_TOL = {"rtol": 1e-9, "atol": 1e-12}
GRAD_TOL = {"rtol": 1e-9, "atol": 1e-12}
PARAM_TOL = {"rtol": 0.0, "atol": 1e-10}


class Reference:
    """Today's ``MADDPG`` pieces, built the generic way from copies of ``agent``'s networks."""

    def __init__(self, agent: MADDPG, *, aw: dict | None, prioritized: bool) -> None:
        self.actor = copy.deepcopy(agent.actor)
        self.critic = copy.deepcopy(agent.critic)
        self.critic._cache.clear()
        module = TensorDictModule(
            self.actor, in_keys=[(JOINT, "observation")], out_keys=[(JOINT, "action")]
        )
        self.ddpg = DDPGLoss(
            module,
            self.critic,
            delay_actor=True,
            delay_value=True,
            use_prioritized_weights=prioritized,
        )
        self.ddpg.set_keys(
            state_action_value=(JOINT, "state_action_value"),
            reward=(JOINT, "reward"),
            done=(JOINT, "done"),
            terminated=(JOINT, "terminated"),
        )
        self.ddpg.make_value_estimator(ValueEstimators.TD0, gamma=0.95)
        self.updater = SoftUpdate(self.ddpg, tau=0.01)
        with torch.no_grad():  # targets as the agent's (equal to the online ones at start)
            for ours, theirs in (
                (self.ddpg.target_actor_network_params, agent.ddpg.target_actor_network_params),
                (self.ddpg.target_value_network_params, agent.ddpg.target_value_network_params),
            ):
                for key, value in theirs.items(True, True):
                    ours.get(key).data.copy_(value.data)
        self.loss = self.ddpg
        if aw is not None:
            self.loss = AdaptiveWeightingLoss(self.ddpg, benchmark=_benchmark(agent), **aw)
        self.optimizer = torch.optim.Adam(
            [
                {"params": list(self.actor.parameters()), "lr": 1e-2, "name": "actors"},
                {"params": list(self.critic.parameters()), "lr": 1e-2, "name": "critics"},
            ],
            fused=True,
        )

    def update(self, sample):
        """``MADDPG.update`` as of commit 6cb2045."""
        sample.set((JOINT, "behaviour_action"), sample.get((JOINT, "action")))
        out = self.loss(sample)
        loss = out["loss_actor"] + out["loss_value"]
        reg = self.actor.last_preactivation.pow(2).mean()
        out.set("actor_reg", reg.detach())
        loss = loss + 1e-3 * reg
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for group in self.optimizer.param_groups:
            params = group["params"]
            norm = torch.nn.utils.get_total_norm([p.grad for p in params], foreach=True)
            torch.nn.utils.clip_grads_with_norm_(params, 0.5, norm, foreach=True)
        self.optimizer.step()
        self.updater.step()
        return out


def _benchmark(agent: MADDPG) -> TeamRewardBenchmarks:
    return TeamRewardBenchmarks(agent.layout.sizes, m=2, reward="step")  # the step reward


def _activate_aw(loss: AdaptiveWeightingLoss) -> None:
    """AW on, with a benchmark per team (two episodes of known returns each)."""
    loss.on_change()
    for value, bench in zip((0.02, -0.3), loss.benchmark.benchmarks.values(), strict=True):
        episodes = [torch.full((25,), value), torch.full((25,), value + 0.04)]
        try:
            bench.add_episodes(episodes)  # one tensor of rew_i values per episode
        except TypeError:  # the earlier form: episode returns and their lengths
            bench.add_episodes(torch.stack([e.sum() for e in episodes]), 25)
    assert loss.benchmark.value is not None


def build(*, aw: bool, prioritized: bool, seed: int = 0, compile: bool = False):
    torch.manual_seed(seed)
    env = make_tag_env("vmas", num_envs=16, seed=seed)
    options = {"mode": "one_plus", "m": 2, "seed": seed} if aw else None
    agent = MADDPG(env, adaptive_weighting=options, prioritized=prioritized, compile=compile)
    if aw:
        _activate_aw(agent.aw)
    rb = ScreenedReplayBuffer(storage=LazyTensorStorage(2000), transform=PackTransitions())
    with torch.no_grad():
        rb.extend(agent.layout.joint_transitions(env.rollout(25, agent.policy)).reshape(-1))
    reference = Reference(
        agent, aw={"mode": "one_plus", "seed": seed} if aw else None, prioritized=prioritized
    )
    if aw:
        _activate_aw(reference.loss)
    batch = rb.sample(256)
    if prioritized:
        batch.set("priority_weight", torch.rand(256, generator=torch.Generator().manual_seed(1)))
    return agent, reference, batch


@pytest.fixture(autouse=True)
def deterministic():
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(previous)


@pytest.fixture(autouse=True)
def double_precision():
    """Every tensor both updates make, in float64 (see the module's docstring)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def test_the_agent_uses_the_direct_path():
    agent, _, _ = build(aw=False, prioritized=False)
    assert isinstance(agent.ddpg, JointDDPGLoss) and agent.ddpg._direct()
    assert isinstance(agent.updater, JointSoftUpdate)


def test_the_loss_declares_ddpglosss_networks_without_warnings():
    # torchrl 0.11 warns "The name actor_network wasn't part of the annotations" for every
    # network name missing from the loss class's own annotations, once per agent built
    networks = {n for n in DDPGLoss.__annotations__ if n.endswith(("_network", "_params"))}
    assert len(networks) == 6 and networks <= set(JointDDPGLoss.__annotations__)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        build(aw=False, prioritized=False)
    assert not [w for w in caught if "annotations" in str(w.message)]


def test_a_samples_priority_weight_weights_each_of_its_agents_losses():
    # as torchrl >= 0.14's _reduce_loss spreads a [B] weight over a [B, N] loss; torchrl
    # 0.11's _reduce refused the shapes (ValueError), so a prioritized agent could not update
    agent, _, batch = build(aw=False, prioritized=True)
    loss = agent.ddpg
    loss.reduction = "none"
    per_agent = loss(batch.clone().exclude("priority_weight"))
    loss.reduction = "mean"
    weighted = loss(batch.clone())
    w = batch.get("priority_weight")[:, None].expand(256, 6)
    for key in ("loss_value", "loss_actor"):
        assert per_agent[key].shape == (256, 6)
        expected = (per_agent[key] * w).sum() / w.sum()
        torch.testing.assert_close(weighted[key], expected, **LOSS_TOL)
        assert not torch.allclose(weighted[key], per_agent[key].mean(), rtol=1e-3)


@pytest.mark.parametrize(
    "aw, prioritized", [(False, False), (True, False), (False, True)], ids=["ddpg", "aw", "per"]
)
def test_losses_gradients_and_parameters_match_the_generic_update(aw, prioritized):
    agent, reference, batch = build(aw=aw, prioritized=prioritized)
    for step in range(UPDATES):
        ours = agent.update(batch.clone())
        theirs = reference.update(batch.clone())
        for key in ("loss_value", "loss_actor", "actor_reg", "td_error", "target_value"):
            torch.testing.assert_close(
                ours[key], theirs[key], **LOSS_TOL, msg=f"{key} at update {step}"
            )
        if aw:
            assert ours["aw_active"] and theirs["aw_active"]
            torch.testing.assert_close(ours["weight_mean"], theirs["weight_mean"], **LOSS_TOL)
        for name, a, b in (
            ("actor", agent.actor, reference.actor),
            ("critic", agent.critic, reference.critic),
        ):
            for (pname, p), q in zip(a.named_parameters(), b.parameters(), strict=True):
                where = f"{name}.{pname} at update {step}"
                torch.testing.assert_close(p.grad, q.grad, **GRAD_TOL, msg=f"gradient of {where}")
                torch.testing.assert_close(p, q, **PARAM_TOL, msg=where)
        for ours_t, theirs_t in (
            (agent.ddpg.target_actor_network_params, reference.ddpg.target_actor_network_params),
            (agent.ddpg.target_value_network_params, reference.ddpg.target_value_network_params),
        ):
            for key, value in theirs_t.items(True, True):
                if value.is_floating_point():
                    torch.testing.assert_close(
                        ours_t.get(key), value, **PARAM_TOL, msg=f"target {key}"
                    )


def _actor_critic_params(agent) -> list[tuple[str, torch.Tensor]]:
    return [*agent.actor.named_parameters(), *agent.critic.named_parameters()]


def test_the_compiled_update_matches_the_generic_update():
    """``compile=True`` (``joint_fused.joint_losses`` under inductor) against the same generic
    update, every update to the tolerances above. Its products run in another layout
    (``W^T x`` for ``x W``), so pre-activations differ by rounding; in float32 (~1e-7) a ReLU
    unit within rounding of zero switched side by the fourth update (3e-3 relative on one
    agent's gradient), which float64 leaves far out of reach."""
    agent, reference, batch = build(aw=False, prioritized=False, compile=True)
    for step in range(UPDATES):
        ours = agent.update(batch.clone())
        theirs = reference.update(batch.clone())
        for key in ("loss_value", "loss_actor", "actor_reg", "td_error", "target_value"):
            torch.testing.assert_close(
                ours[key], theirs[key], **LOSS_TOL, msg=f"{key} at update {step}"
            )
        mine = _actor_critic_params(agent)
        for (name, p), (_, q) in zip(mine, _actor_critic_params(reference), strict=True):
            where = f"{name} at update {step}"
            torch.testing.assert_close(p.grad, q.grad, **GRAD_TOL, msg=f"gradient of {where}")
            torch.testing.assert_close(p, q, **PARAM_TOL, msg=where)
    assert "_compiled_losses" in agent.ddpg.__dict__  # the compiled path was the one tested


def test_the_compiled_path_runs_only_where_it_computes_the_same_losses():
    agent, _, batch = build(aw=False, prioritized=False, compile=True)
    agent.ddpg(batch.clone())  # no ("joint", "behaviour_action"): DDPGLoss's own semantics
    assert "_compiled_losses" not in agent.ddpg.__dict__
    agent.update(batch.clone())
    assert "_compiled_losses" in agent.ddpg.__dict__
    with pytest.raises(TypeError, match="compile must be a bool"):
        JointDDPGLoss(agent.actor, agent.critic, compile="yes")


def test_a_wrong_update_is_caught():
    """The tolerances are tight enough to see a real difference: the same update on a
    batch whose stored actions differ (halved) moves the critics far beyond them."""
    agent, reference, batch = build(aw=False, prioritized=False)
    agent.update(batch.clone())
    wrong = batch.clone()
    wrong.set((JOINT, "action"), wrong.get((JOINT, "action")) * 0.5)  # other stored actions
    reference.update(wrong)
    diffs = [
        (p - q).abs().max()
        for p, q in zip(agent.critic.parameters(), reference.critic.parameters(), strict=True)
    ]
    assert max(diffs) > 1e-3  # 1e7 times the tolerance


def test_other_value_estimators_fall_back_to_torchrls_code():
    agent, _, batch = build(aw=False, prioritized=False)
    agent.ddpg.make_value_estimator(ValueEstimators.TD0, gamma=0.95, average_rewards=True)
    assert not agent.ddpg._direct()
    out = agent.update(batch.clone())
    assert torch.isfinite(out["loss_value"])


def test_the_first_layer_cache_never_serves_changed_inputs():
    agent, _, batch = build(aw=False, prioritized=False)
    batch.set((JOINT, "behaviour_action"), batch.get((JOINT, "action")))
    loss = agent.ddpg
    with loss.share_first_layer():
        loss.loss_value(batch)
        fresh = loss.loss_actor(batch)[0]
        loss.loss_value(batch)
        with torch.no_grad():
            agent.critic.first.weights[0].add_(0.1)  # a new parameter version: must recompute
        changed = loss.loss_actor(batch)[0]
    recomputed = loss.loss_actor(batch)[0]  # outside: always computed afresh
    torch.testing.assert_close(changed, recomputed)
    assert not torch.allclose(changed, fresh)


def test_the_first_layer_cache_keeps_its_inputs_memory_from_reuse():
    """The cache's key is the inputs' addresses and versions: a later batch allocated where
    a freed one lay would match it. The cache holds its inputs, so that cannot happen."""
    agent, _, batch = build(aw=False, prioritized=False)
    batch.set((JOINT, "behaviour_action"), batch.get((JOINT, "action")))
    loss = agent.ddpg
    first = batch.clone()
    with loss.share_first_layer():  # where the cache lives
        loss.loss_value(first)
        key = loss._first_cache[0]
        ptrs = {entry[0] for entry in key[:2]}
        del first
        for _ in range(20):  # same-size allocations, where the allocator reuses freed memory
            other = batch.clone()
            assert not ptrs & {other.get(k).data_ptr() for k in other.keys(True, True)}
            del other
    assert loss._first_cache is None  # dropped on leaving, with its inputs


def test_a_compiled_loss_pickles_without_its_compiled_function():
    agent, _, _ = build(aw=False, prioritized=False, compile=True)
    agent.ddpg.__dict__["_compiled_losses"] = object()  # stands in for torch.compile's
    loaded = pickle.loads(pickle.dumps(agent.ddpg))
    assert loaded.compile and "_compiled_losses" not in loaded.__dict__


def test_a_fused_critic_step_between_the_two_losses_is_seen_by_the_actor_loss():
    """A fused optimiser changes parameters without bumping their version counters, which
    the first-layer reuse is keyed on: outside ``forward`` (``share_first_layer``) the actor
    loss computes its own, and equals TorchRL's ``DDPGLoss.loss_actor`` after the step."""
    agent, _, batch = build(aw=False, prioritized=False)
    batch.set((JOINT, "behaviour_action"), batch.get((JOINT, "action")))
    loss = agent.ddpg
    critic_params = list(agent.critic.parameters())
    opt = torch.optim.Adam(critic_params, lr=0.1, fused=True)
    opt.zero_grad()
    loss.loss_value(batch)[0].backward()  # the critics trained first (openai/maddpg's order)
    versions = [p._version for p in critic_params]
    opt.step()
    assert [p._version for p in critic_params] == versions  # the step bumped nothing
    ours = loss.loss_actor(batch)[0]
    torch.testing.assert_close(ours, DDPGLoss.loss_actor(loss, batch)[0], **LOSS_TOL)


@pytest.mark.parametrize("aw", [False, True])
def test_forward_reuses_the_value_losss_first_layer_in_the_actor_loss(aw, monkeypatch):
    """The update's saving stays: inside ``forward`` (the loss's, and AW's around it) the
    critics' first layer runs for the value loss and the target only."""
    from ace_torchrl.modules import JointCritic

    agent, _, batch = build(aw=aw, prioritized=False)
    batch.set((JOINT, "behaviour_action"), batch.get((JOINT, "action")))
    calls = []
    first_layer = JointCritic.first_layer
    monkeypatch.setattr(
        JointCritic, "first_layer", lambda self, *a: calls.append(1) or first_layer(self, *a)
    )
    agent.loss(batch)
    assert len(calls) == 2  # loss_value's online critic and its TD(0) target
    calls.clear()
    agent.ddpg.loss_value(batch)
    agent.ddpg.loss_actor(batch)  # called alone: computes its own
    assert len(calls) == 3


def test_the_soft_update_follows_the_loss_to_another_dtype_and_through_pickle():
    agent, _, _ = build(aw=False, prioritized=False)
    agent.updater.step()  # its pairs are found
    key = ("module", "mlp", "weights", "0")
    for loss, updater in [
        (agent.ddpg.float(), agent.updater),  # the parameters stay, their data is new
        pickle.loads(pickle.dumps((agent.ddpg, agent.updater))),
    ]:
        online = loss.actor_network_params.get(key)
        target = loss.target_actor_network_params.get(key)
        with torch.no_grad():
            target.copy_(online - 1.0)
        updater.step()
        eps = updater.eps
        torch.testing.assert_close(online - target, torch.full_like(online, eps))
        assert not target.requires_grad


def test_the_compiled_loss_keeps_other_batch_shapes_eager():
    agent, _, batch = build(aw=False, prioritized=False, compile=True)
    batch.set((JOINT, "behaviour_action"), batch.get((JOINT, "action")))
    two_dims = batch.reshape(16, 16)
    assert agent.ddpg._fusable(batch) and not agent.ddpg._fusable(two_dims)
    out = agent.ddpg(two_dims)  # eager: DDPGLoss's semantics on a [16, 16] batch
    assert "_compiled_losses" not in agent.ddpg.__dict__
    agent.ddpg.compile = False  # the eager losses of the same samples as one dimension
    torch.testing.assert_close(out["loss_value"], agent.ddpg(batch)["loss_value"])


def test_the_td_target_bootstraps_truncations_and_not_terminations(double_precision):
    """Against the formula, not TorchRL (which both paths read ``terminated`` the way of):
    ``r + gamma * (1 - terminated) * Q'(o', mu'(o'))`` with both target networks, on a batch
    with terminated rows, time-limit truncations (done, not terminated) and running rows, for
    the direct path, TorchRL's ``DDPGLoss.loss_value`` and the fused losses."""
    from tensordict import TensorDict

    from ace_torchrl.modules import JointActor, JointCritic, JointLayout
    from ace_torchrl.modules.joint_fused import joint_losses

    torch.manual_seed(0)
    layout = JointLayout({"adversary": (3, 12, 2), "agent": (2, 10, 2)}, -1.0, 1.0)
    actor = JointActor(layout, num_cells=(16, 16))
    critic = JointCritic(layout, num_cells=(16, 16))
    loss = JointDDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    loss.set_keys(
        state_action_value=(JOINT, "state_action_value"),
        reward=(JOINT, "reward"),
        done=(JOINT, "done"),
        terminated=(JOINT, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    with torch.no_grad():  # the target weights away from the online ones: a mix-up shows
        # (not the actor's action bounds, buffers the target actor holds a copy of)
        leaves = loss._leaf_lists()
        for p in [*leaves.target_actor, *leaves.target_critic]:
            for t in p if isinstance(p, (list, tuple)) else [p]:
                t.add_(0.05 * torch.randn_like(t))
    b, n = 32, layout.n_agents
    terminated = torch.zeros(b, 1, 1, dtype=torch.bool)
    terminated[:8] = True
    truncated = torch.zeros(b, 1, 1, dtype=torch.bool)
    truncated[8:16] = True
    obs = torch.randn(b, n, layout.obs_dim) * layout.obs_mask
    next_obs = torch.randn(b, n, layout.obs_dim) * layout.obs_mask
    reward = torch.randn(b, n, 1)
    act = torch.rand(b, n, layout.action_dim) * 2 - 1
    batch = TensorDict(
        {
            JOINT: {"observation": obs, "action": act, "behaviour_action": act},
            "next": {
                JOINT: {
                    "observation": next_obs,
                    "reward": reward,
                    "done": (terminated | truncated).expand(b, n, 1).clone(),
                    "terminated": terminated.expand(b, n, 1).clone(),
                }
            },
        },
        [b],
    )
    with torch.no_grad():
        target = loss._leaf_lists()
        next_act = actor.functional(next_obs, *target.target_actor)
        w, bias, rest_w, rest_b = target.target_critic
        first = critic.first_layer(next_obs, next_act, w, bias)
        q_next = critic.head(first, rest_w, rest_b, inplace=False).reshape(b, n)
    expected = reward.squeeze(-1) + 0.9 * (~terminated.reshape(b, 1)) * q_next
    assert torch.equal(expected[:8], reward.squeeze(-1)[:8])  # the batch tests both branches
    assert not torch.isclose(expected[8:], reward.squeeze(-1)[8:]).any()
    direct = loss.loss_value(batch.clone())[1]["target_value"]
    torchrl = DDPGLoss.loss_value(loss, batch.clone())[1]["target_value"]
    fused = joint_losses(
        actor,
        critic,
        loss._gamma_on(torch.device("cpu")),
        obs,
        act,
        next_obs,
        reward,
        batch["next", JOINT, "terminated"],
        *loss._leaf_lists()[:4],
    )[4]
    for got in (direct, torchrl, fused):
        torch.testing.assert_close(got.reshape(b, n), expected, rtol=1e-12, atol=1e-12)
