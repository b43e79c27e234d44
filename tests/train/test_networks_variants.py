"""Networks, the variant registry, masked action selection and the two update paths."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from dqjl_marl import core
from dqjl_marl.train.central_dqn import explore, greedy_actions, random_valid_actions
from dqjl_marl.train.config import load_config
from dqjl_marl.train.networks import DuelingQNetwork, QNetwork, feature_scales
from dqjl_marl.train.updaters import FastUpdater, TorchRLUpdater, make_qvalue_actor
from dqjl_marl.train.variants import VARIANTS, get_variant

PARAMS = core.make_params("paper")


def _states(n=32, seed=0):
    return core.sample(PARAMS, core.keys_from_seeds(np.arange(seed, seed + n)))


def test_registry():
    assert set(VARIANTS) == {"dqn", "ddqn", "dueling", "d3qn"}
    assert get_variant("ddqn").double and not get_variant("dqn").double
    assert get_variant("dueling").network is DuelingQNetwork
    assert get_variant("d3qn").double and get_variant("d3qn").network is DuelingQNetwork
    with pytest.raises(ValueError, match="valid: dqn"):
        get_variant("rainbow")


@pytest.mark.parametrize("cls", [QNetwork, DuelingQNetwork])
def test_network_shapes_and_paper_sizes(cls):
    net = cls(PARAMS)
    obs = torch.from_numpy(core.observation.central(_states(5)))
    assert net(obs).shape == (5, PARAMS.n_actions)
    assert net(obs[0]).shape == (PARAMS.n_actions,)
    first = net.trunk[0]
    assert (first.in_features, first.out_features) == (6 * PARAMS.K, 128)
    assert net.trunk[2].out_features == 256


def test_normalisation_inside_model():
    net = QNetwork(PARAMS)
    scale = feature_scales(PARAMS)
    assert scale[0] == PARAMS.road_length
    obs = torch.from_numpy(core.observation.central(_states(4)))
    x = (obs / scale).flatten(-2)
    assert torch.allclose(net.head(net.trunk(x)), net(obs))
    assert (obs / scale).abs().max() <= 1.5


def test_dueling_advantage_mean_subtracted():
    net = DuelingQNetwork(PARAMS)
    obs = torch.from_numpy(core.observation.central(_states(3)))
    h = net.features(obs)
    q = net(obs)
    assert torch.allclose(q.mean(-1, keepdim=True), net.value(h), atol=1e-5)


def test_masked_actions_never_chosen_ours():
    s = _states(64)
    obs, mask = core.observation.central(s), core.observation.action_mask(s)
    net = QNetwork(PARAMS)
    with torch.no_grad():  # make masked actions the most attractive
        net.head.bias.copy_(torch.arange(PARAMS.n_actions, dtype=torch.float32) * 1e3)
    rng = np.random.default_rng(0)
    for eps in (0.0, 0.5, 1.0):
        for _ in range(20):
            a = explore(net, obs, mask, eps, rng)
            assert mask[np.arange(64), a].all()
    assert mask[np.arange(64), greedy_actions(net, obs, mask)].all()
    # uniform over valid actions
    one = mask[:1]
    picks = np.array([random_valid_actions(rng, one)[0] for _ in range(2000)])
    assert set(picks) == set(np.flatnonzero(one[0]))


def test_masked_actions_never_chosen_torchrl_modules():
    from tensordict import TensorDict
    from torchrl.data import Categorical
    from torchrl.modules import EGreedyModule

    s = _states(64)
    obs = torch.from_numpy(core.observation.central(s))
    mask = torch.from_numpy(core.observation.action_mask(s))
    net = QNetwork(PARAMS)
    with torch.no_grad():
        net.head.bias.copy_(torch.arange(PARAMS.n_actions, dtype=torch.float32) * 1e3)
    actor = make_qvalue_actor(net, PARAMS.n_actions)
    explorer = EGreedyModule(
        Categorical(PARAMS.n_actions, shape=(64,)), eps_init=1.0, eps_end=1.0,
        action_mask_key="action_mask",
    )
    for _ in range(10):
        td = actor(TensorDict({"observation": obs, "action_mask": mask}, [64]))
        assert mask[torch.arange(64), td["action"]].all()
        td = explorer(td)
        assert mask[torch.arange(64), td["action"]].all()


def _batch(n=64, seed=0):
    s = _states(n, seed)
    s2, res = core.step(s, core.central_instructions(s, np.zeros(n, dtype=int)), PARAMS)
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.from_numpy(core.observation.central(s)),
        "action": torch.randint(PARAMS.n_actions, (n,), generator=g),
        "reward": torch.from_numpy(res.reward.astype(np.float32)),
        "next_obs": torch.from_numpy(core.observation.central(s2)),
        "next_mask": torch.from_numpy(core.observation.action_mask(s2)),
        "terminated": torch.from_numpy(res.terminated.astype(np.float32)),
    }


def _twins(cls, cfg, seed, other=TorchRLUpdater):
    """Two equal networks of ``cls``, a FastUpdater on the first and ``other`` on the second."""
    torch.manual_seed(seed)
    m1, m2 = cls(PARAMS), cls(PARAMS)
    m2.load_state_dict(m1.state_dict())
    return (m1, FastUpdater(m1, cfg)), (m2, other(m2, cfg))


def _same_params(m1, m2, exact=False):
    for p1, p2 in zip(m1.parameters(), m2.parameters(), strict=True):
        assert torch.equal(p1, p2) if exact else torch.allclose(p1, p2, atol=1e-6)


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("loss", ["l2", "smooth_l1"])
def test_fast_update_equals_torchrl_dqnloss(variant, loss):
    cfg = dataclasses.replace(load_config("paper_ddqn"), variant=variant, loss=loss,
                              target_update=2)
    (m1, u1), (m2, u2) = _twins(get_variant(variant).network, cfg, seed=0)
    for step in range(4):  # crosses a target update
        b = _batch(seed=step)
        assert u1.update(b) == pytest.approx(u2.update(b), rel=1e-5, abs=1e-6)
    _same_params(m1, m2)


@pytest.mark.parametrize("variant", ["ddqn", "d3qn"])
def test_fast_update_with_grad_clip_equals_torchrl(variant):
    cfg = dataclasses.replace(load_config("paper_ddqn"), variant=variant, grad_clip=0.5,
                              target_update=3)
    cls = get_variant(variant).network
    (m1, u1), (m2, u2) = _twins(cls, cfg, seed=1)
    for step in range(6):
        b = _batch(seed=10 + step)
        assert u1.update(b) == pytest.approx(u2.update(b), rel=1e-5, abs=1e-6)
    _same_params(m1, m2)
    # after a checkpoint round trip the fast path goes on with the same numbers
    m3 = cls(PARAMS)
    m3.load_state_dict(m1.state_dict())
    u3 = FastUpdater(m3, cfg)
    u3.load_state_dict(copy.deepcopy(u1.state_dict()))  # as through a checkpoint file
    b = _batch(seed=30)
    assert u3.update(b) == u1.update(b)
    _same_params(m1, m3, exact=True)


def test_fast_update_adam_kernel_equals_the_optimizer_step():
    """The direct fused-Adam call gives exactly Adam.step()'s parameters and state."""
    cfg = dataclasses.replace(load_config("paper_ddqn"), target_update=2)
    (m1, u1), (m2, u2) = _twins(QNetwork, cfg, seed=2, other=FastUpdater)
    for step in range(5):
        b = _batch(seed=40 + step)
        u2._adam = None  # forces optimizer.step()
        assert u1.update(b) == u2.update(b)
    _same_params(m1, m2, exact=True)
    s1, s2 = u1.optimizer.state_dict()["state"], u2.optimizer.state_dict()["state"]
    for k in s1:
        for f in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(s1[k][f], s2[k][f])
