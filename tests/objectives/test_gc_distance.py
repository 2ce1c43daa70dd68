"""GCDistanceLoss (MBOLD's TD3 + Lagrangian CQL distance) and the Q -> steps conversion."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import SoftUpdate, TD3Loss

from torchrl_goalplan.modules import (
    GCImageActor,
    GCImageQValue,
    GCStateActor,
    GCStateQValue,
    make_gc_actor,
    make_gc_qvalue,
)
from torchrl_goalplan.objectives import GCDistanceLoss, qvalue_to_distance

OBS, GOAL, ACT = 3, 2, 2

pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


def make_nets(seed=0, *, action_key="action", obs_key="observation", goal_key="desired_goal"):
    torch.manual_seed(seed)
    actor = make_gc_actor(
        GCStateActor(OBS, GOAL, ACT, num_cells=(16,)),
        observation_key=obs_key,
        goal_key=goal_key,
        out_key=action_key,
    )
    qvalue = make_gc_qvalue(
        GCStateQValue(OBS, GOAL, ACT, num_cells=(16,)),
        observation_key=obs_key,
        goal_key=goal_key,
        action_key=action_key,
    )
    return actor, qvalue


def make_data(n=16, seed=0, *, keys=None):
    keys = {"observation": "observation", "desired_goal": "desired_goal", "action": "action"}
    keys |= {"reward": "reward", "success": "success", "terminated": "terminated", "done": "done"}
    g = torch.Generator().manual_seed(seed)
    success = torch.rand(n, 1, generator=g) < 0.3
    return TensorDict(
        {
            keys["observation"]: torch.randn(n, OBS, generator=g),
            keys["desired_goal"]: torch.randn(n, GOAL, generator=g),
            keys["action"]: torch.rand(n, ACT, generator=g) * 2 - 1,
            ("next", keys["observation"]): torch.randn(n, OBS, generator=g),
            ("next", keys["desired_goal"]): torch.randn(n, GOAL, generator=g),
            ("next", keys["reward"]): success.float(),
            ("next", keys["success"]): success,
            ("next", keys["terminated"]): success.clone(),
            ("next", keys["done"]): success.clone(),
        },
        [n],
    )


def make_loss(seed=0, device="cpu", **kwargs):
    actor, qvalue = make_nets(seed)
    return GCDistanceLoss(actor.to(device), qvalue.to(device), **kwargs).to(device)


LOSS_TERMS = ("loss_qvalue", "loss_cql", "loss_actor", "loss_alpha")


# ---------------------------------------------------------------- defaults and keys
def test_defaults_match_mbold():
    loss = make_loss()
    assert loss.policy_noise == 0.1 and loss.noise_clip == 0.2
    assert loss.value_estimator.gamma.item() == pytest.approx(0.8)
    assert loss.reward_scheme == GCDistanceLoss.CODE_REWARDS == (1.0, 10.0)
    assert loss.cql_tau == 3.0 and loss.num_random_actions == 10 and loss.cql_weight == 1.0
    assert loss.num_qvalue_nets == 2 and loss.loss_function == "l2"
    assert loss.log_alpha.item() == 0.0
    assert torch.equal(loss.min_action, torch.tensor(-1.0))


def test_out_keys():
    loss = make_loss()
    out = loss(make_data())
    assert set(out.keys()) == set(loss.out_keys)
    for key in LOSS_TERMS:
        assert out[key].shape == ()


def test_set_keys_renames_everything():
    names = {"action": "act", "reward": "rew", "success": "reached", "terminated": "term"}
    names["done"] = "fin"
    actor, qvalue = make_nets(action_key="act")
    loss = GCDistanceLoss(actor, qvalue)
    loss.set_keys(**names)
    data = make_data()
    renamed = data.clone()
    renamed.rename_key_("action", "act")
    for old, new in [("reward", "rew"), ("success", "reached"), ("terminated", "term")]:
        renamed.rename_key_(("next", old), ("next", new))
    renamed.rename_key_(("next", "done"), ("next", "fin"))
    assert ("next", "reached") in loss.in_keys and "act" in loss.in_keys
    reference = GCDistanceLoss(*make_nets())
    torch.manual_seed(0)
    out_renamed = loss(renamed)
    torch.manual_seed(0)
    out = reference(data)
    for key in LOSS_TERMS:
        torch.testing.assert_close(out[key], out_renamed[key])


def test_unknown_key_raises():
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        make_loss().set_keys(goal_reached="x")


def test_missing_success_raises():
    data = make_data()
    del data["next", "success"]
    with pytest.raises(KeyError, match="success"):
        make_loss()(data)
    # reading the data as given does not need it
    out = make_loss(reward_scheme=None, terminate_on_success=False)(data)
    assert torch.isfinite(out["loss_qvalue"])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"gamma": 0.9},  # (1, 10) rewards: r_goal == r_step / (1 - gamma)
        {"gamma": 0.95},
        {"gamma": 1.0, "reward_scheme": (0.0, 1.0)},
        {"cql_weight": -1.0},
        {"num_random_actions": 0},
        {"alpha_init": 0.0},
    ],
)
def test_invalid_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        make_loss(**kwargs)


# ---------------------------------------------------------------- invariants
@pytest.mark.parametrize("term", LOSS_TERMS)
def test_each_term_sends_gradients_only_to_its_own_parameters(term, device, on_device):
    loss = make_loss(device=device)
    out = loss(make_data().to(device))
    on_device(out)
    loss.zero_grad(set_to_none=True)
    out[term].backward()
    owner = {
        "loss_qvalue": "qvalue_network_params",
        "loss_cql": "qvalue_network_params",
        "loss_actor": "actor_network_params",
        "loss_alpha": "log_alpha",
    }[term]
    seen = set()
    for name, p in loss.named_parameters():
        has_grad = p.grad is not None and bool(p.grad.abs().sum() > 0)
        group = name.split(".")[0]
        seen.add(group)
        if group == owner:
            assert p.grad is not None, name
            on_device(p, p.grad)
        else:
            assert not has_grad, f"{term} sent a gradient to {name}"
    assert {"qvalue_network_params", "actor_network_params", "log_alpha"} <= seen


def test_target_parameters_get_no_gradient():
    loss = make_loss()
    out = loss(make_data())
    sum(out[k] for k in LOSS_TERMS).backward()
    for name in ("target_actor_network_params", "target_qvalue_network_params"):
        for p in getattr(loss, name).values(True, True):
            assert p.grad is None and not p.requires_grad, name
    target_names = {n for n, _ in loss.named_parameters() if n.startswith("target_")}
    assert not target_names


def test_input_tensordict_unchanged():
    data = make_data()
    before = data.clone()
    make_loss()(data)
    assert set(data.keys(True, True)) == set(before.keys(True, True))
    for key in before.keys(True, True):
        assert torch.equal(data[key], before[key]), key


def test_state_dict_round_trip():
    loss = make_loss(seed=0)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    updater = SoftUpdate(loss, eps=0.995)
    for step in range(2):
        out = loss(make_data(seed=step))
        opt.zero_grad()
        sum(out[k] for k in LOSS_TERMS).backward()
        opt.step()
        updater.step()
    other = make_loss(seed=1)
    other.load_state_dict(loss.state_dict())
    data = make_data(seed=5)
    torch.manual_seed(0)
    out = loss(data)
    torch.manual_seed(0)
    out_other = other(data)
    for key in out.keys():
        torch.testing.assert_close(out[key], out_other[key])
    assert other.log_alpha.item() == pytest.approx(loss.log_alpha.item())


def test_soft_update_polyak():
    loss = make_loss()
    updater = SoftUpdate(loss, eps=0.995)
    with torch.no_grad():
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(1.0)
    before = loss.target_qvalue_network_params.clone()
    online = loss.qvalue_network_params.detach().clone()
    updater.step()
    after = loss.target_qvalue_network_params
    for key in before.keys(True, True):
        expected = 0.995 * before[key] + 0.005 * online[key]
        torch.testing.assert_close(after[key], expected)


# ---------------------------------------------------------------- TD3 equality
@pytest.mark.parametrize("scheme", [(0.0, 1.0), (1.0, 10.0)])
def test_equals_td3_loss_when_cql_is_off(scheme):
    actor, _ = make_nets(0)
    torch.manual_seed(1)
    q1 = make_gc_qvalue(GCStateQValue(OBS, GOAL, ACT, num_cells=(16,)))
    q2 = make_gc_qvalue(GCStateQValue(OBS, GOAL, ACT, num_cells=(16,)))
    ours = GCDistanceLoss(
        copy.deepcopy(actor),
        [copy.deepcopy(q1), copy.deepcopy(q2)],
        cql_weight=0.0,
        reward_scheme=scheme,
    )
    td3 = TD3Loss(
        copy.deepcopy(actor),
        [copy.deepcopy(q1), copy.deepcopy(q2)],
        bounds=(-1.0, 1.0),
        policy_noise=0.1,
        noise_clip=0.2,
        loss_function="l2",
    )
    td3.make_value_estimator(gamma=0.8)
    data = make_data(32)
    td3_data = data.clone()
    r_step, r_goal = scheme
    td3_data["next", "reward"] = r_step + (r_goal - r_step) * data["next", "success"].float()
    torch.manual_seed(3)
    out = ours(data)
    torch.manual_seed(3)
    ref = td3(td3_data)
    for key in ("loss_actor", "loss_qvalue", "pred_value", "target_value", "next_state_value"):
        torch.testing.assert_close(out[key], ref[key], rtol=0, atol=0)
    torch.testing.assert_close(out["td_error"], ref_td_error(td3_data))
    assert out["loss_cql"] == 0 and out["loss_alpha"] == 0
    # gradients agree too
    sum(out[k] for k in LOSS_TERMS).backward()
    (ref["loss_actor"] + ref["loss_qvalue"]).backward()
    for name in ("actor_network_params", "qvalue_network_params"):
        g_ours, g_ref = getattr(ours, name), getattr(td3, name)
        for key in g_ours.keys(True, True):
            torch.testing.assert_close(g_ours[key].grad, g_ref[key].grad)


def ref_td_error(td3_data):
    return td3_data["td_error"]  # TD3Loss writes its priority into the input


# ---------------------------------------------------------------- CQL
class QuadraticCritic(nn.Module):
    """Q(s, a, g) = -k * ||a - a0||^2: the dataset action a0 is the best one when k > 0."""

    def __init__(self, k, a0):
        super().__init__()
        self.k = nn.Parameter(torch.tensor(float(k)))
        self.register_buffer("a0", a0)

    def forward(self, observation, goal, action):
        return -self.k * (action - self.a0).pow(2).sum(-1, keepdim=True)


def test_cql_penalty_decreases_as_dataset_action_value_rises():
    a0 = torch.full((ACT,), 0.5)
    data = make_data(64)
    data["action"] = a0.expand(64, ACT).clone()
    penalties = []
    for k in (0.0, 1.0, 5.0):
        actor, _ = make_nets()
        critic = make_gc_qvalue(QuadraticCritic(k, a0))
        loss = GCDistanceLoss(actor, [critic, copy.deepcopy(critic)], num_random_actions=256)
        torch.manual_seed(0)
        _, md = loss.cql_loss(data)
        penalties.append(md["cql_penalty"].item())
    # constant Q: the penalty is the log-density correction alone, ACT * log 2
    assert penalties[0] == pytest.approx(ACT * math.log(2.0), abs=1e-5)
    assert penalties[0] > penalties[1] > penalties[2]


def test_cql_gradient_steps_lower_the_penalty():
    loss = make_loss(cql_tau=None)
    data = make_data(64)
    opt = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=3e-2)

    def penalty():
        torch.manual_seed(0)
        return loss.cql_loss(data)

    p0 = penalty()[1]["cql_penalty"]
    for _ in range(20):
        opt.zero_grad()
        penalty()[0].backward()
        opt.step()
    assert penalty()[1]["cql_penalty"] < p0 - 0.1


@pytest.mark.parametrize("tau, alpha_moves", [(100.0, "down"), (-100.0, "up")])
def test_lagrange_multiplier_tracks_the_slack(tau, alpha_moves):
    loss = make_loss(cql_tau=tau)
    opt = torch.optim.SGD([loss.log_alpha], lr=1e-3)
    out = loss(make_data())
    out["loss_alpha"].backward()
    opt.step()
    assert (loss.log_alpha.item() < 0) == (alpha_moves == "down")
    assert out["alpha"] >= 0
    expected = out["alpha"] * (out["cql_penalty"] - tau)
    torch.testing.assert_close(out["loss_cql"], expected)


def test_fixed_weight_cql():
    loss = make_loss(cql_tau=None, cql_weight=2.0)
    out = loss(make_data())
    torch.testing.assert_close(out["loss_cql"], 2.0 * out["cql_penalty"])
    assert out["loss_alpha"] == 0


# ---------------------------------------------------------------- Q -> steps
def chain_qvalues(n_states, goal, gamma, scheme):
    """Value iteration on a deterministic chain (actions left/right, clipped at the ends)."""
    r_step, r_goal = scheme
    states = torch.arange(n_states)
    nxt = torch.stack([(states - 1).clamp(0, n_states - 1), (states + 1).clamp(0, n_states - 1)], 1)
    reached = nxt == goal
    reward = torch.where(reached, r_goal, r_step).double()
    q = torch.zeros(n_states, 2, dtype=torch.float64)
    for _ in range(2 * n_states):  # exact after n_states sweeps (deterministic, finite)
        v = q.max(1).values
        q = reward + gamma * (~reached).double() * v[nxt]
    true_steps = (nxt - goal).abs() + 1
    return q, true_steps


@pytest.mark.parametrize(
    "gamma, scheme",
    [(0.8, (0.0, 1.0)), (0.8, (1.0, 10.0)), (0.95, (0.0, 1.0)), (0.5, (1.0, 10.0)), (0.8, (-1, 0))],
)
def test_qvalue_to_distance_on_chain_mdp(gamma, scheme):
    q, true_steps = chain_qvalues(12, goal=4, gamma=gamma, scheme=scheme)
    steps = qvalue_to_distance(q, gamma, scheme)
    torch.testing.assert_close(steps, true_steps.double(), rtol=0, atol=1e-6)


def test_qvalue_to_distance_reference_formula_and_loss_method():
    q = torch.tensor([1.0, 0.5, 0.1, 1e-3])
    torch.testing.assert_close(qvalue_to_distance(q, 0.8), torch.log(q) / math.log(0.8) + 1)
    loss = make_loss()  # (1, 10) rewards, gamma 0.8: d = log((q - 5) / 5) / log(0.8) + 1
    q = torch.tensor([10.0, 9.0, 6.0])
    torch.testing.assert_close(
        loss.qvalue_to_distance(q), torch.log((q - 5) / 5) / math.log(0.8) + 1
    )
    # at or below the never-reached value: large, finite
    far = loss.qvalue_to_distance(torch.tensor([5.0, 4.0]))
    assert torch.isfinite(far).all() and (far > 100).all()
    with pytest.raises(ValueError, match="reward_scheme"):
        make_loss(reward_scheme=None).qvalue_to_distance(q)
    with pytest.raises(ValueError, match="r_goal"):
        qvalue_to_distance(q, 0.9, (1.0, 10.0))


@pytest.mark.parametrize(("gamma", "scheme"), [(0.99, (0.0, 1.0)), (0.8, (1.0, 10.0))])
def test_qvalue_to_distance_ranks_as_minus_q_below_the_never_reached_value(gamma, scheme):
    """CQL drives Q below r_step / (1 - gamma): those Q-values keep their order (the code's
    CEM cost is -Q) instead of tying at one clamped distance; the map is continuous there."""
    floor = scheme[0] / (1 - gamma)
    q = floor + torch.linspace(-30.0, 1.0, 2001, dtype=torch.float64) * (scheme[1] - floor) / 10
    d = qvalue_to_distance(q, gamma, scheme)
    assert torch.isfinite(d).all()
    assert (d[1:] < d[:-1]).all()  # strictly decreasing in Q: the ranking of -Q
    # both sides of ratio 1e-12, where the continuation starts, meet (within 0.05 steps)
    ratio = torch.tensor([0.9999e-12, 1.0001e-12], dtype=torch.float64)
    edge = qvalue_to_distance(floor + ratio * (scheme[1] - floor), gamma, scheme)
    assert float((edge[0] - edge[1]).abs()) < 0.05


def test_distance_uses_min_of_twin_critics():
    loss = make_loss()
    data = make_data(8)
    with torch.no_grad():
        value = loss.state_value(data)
        with loss.actor_network_params.to_module(loss.actor_network, preserve_module_state=False):
            td = loss.actor_network(data.select("observation", "desired_goal"))
        qs = []
        for params in loss.qvalue_network_params.unbind(0):
            with params.to_module(loss.qvalue_network, preserve_module_state=False):
                qs.append(loss.qvalue_network(td.clone())["state_action_value"].squeeze(-1))
        qs = torch.stack(qs)
        assert not torch.allclose(qs[0], qs[1])
        torch.testing.assert_close(value, qs.min(0).values)
        torch.testing.assert_close(loss.distance(data), loss.qvalue_to_distance(value))
        assert loss.distance(data, target=True).shape == (8,)


def test_action_value_is_min_of_twin_critics_on_the_given_action():
    loss = make_loss()
    data = make_data(8)
    with torch.no_grad():
        qs = []
        for params in loss.qvalue_network_params.unbind(0):
            with params.to_module(loss.qvalue_network, preserve_module_state=False):
                sel = data.select("observation", "desired_goal", "action")
                qs.append(loss.qvalue_network(sel)["state_action_value"].squeeze(-1))
        torch.testing.assert_close(loss.action_value(data), torch.stack(qs).min(0).values)
        # the actor is not called: a different action gives a different value
        other = data.clone()
        other["action"] = -other["action"]
        assert not torch.allclose(loss.action_value(other), loss.action_value(data))
        assert loss.action_value(data, target=True).shape == (8,)
        # leading batch dims (the shooting baseline scores (B, N) candidates at once)
        wide = data.unsqueeze(1).expand(8, 5).clone()
        torch.testing.assert_close(
            loss.action_value(wide), loss.action_value(data).unsqueeze(1).expand(8, 5)
        )
    with pytest.raises(KeyError, match="action"):
        loss.action_value(data.exclude("action"))


# ---------------------------------------------------------------- images
def test_image_networks_in_the_loss(device, on_device):
    torch.manual_seed(0)
    actor = make_gc_actor(GCImageActor(4, num_layers=2, width=16)).to(device)
    qvalue = make_gc_qvalue(GCImageQValue(4, num_layers=2, width=16)).to(device)
    loss = GCDistanceLoss(actor, qvalue, num_random_actions=3).to(device)
    n = 2
    img = lambda: torch.randint(0, 256, (n, 64, 64, 3), dtype=torch.uint8)  # noqa: E731
    success = torch.tensor([[True], [False]])
    data = TensorDict(
        {
            "pixels": img(),
            "goal_pixels": img(),
            "action": torch.rand(n, 4) * 2 - 1,
            ("next", "pixels"): img(),
            ("next", "goal_pixels"): img(),
            ("next", "reward"): success.float(),
            ("next", "success"): success,
            ("next", "terminated"): success,
            ("next", "done"): success,
        },
        [n],
    ).to(device)
    out = loss(data)
    on_device(out)
    sum(out[k] for k in LOSS_TERMS).backward()
    grads = [p.grad for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
    assert all(g is not None for g in grads)
    on_device(*grads)
    loss.eval()
    with torch.no_grad():
        distance = loss.distance(data)
        on_device(distance)
        assert distance.shape == (n,)


def _image_batch(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    img = lambda: torch.randint(0, 256, (n, 64, 64, 3), dtype=torch.uint8, generator=g)  # noqa: E731
    return TensorDict(
        {"pixels": img(), "goal_pixels": img(), "action": torch.rand(n, 4, generator=g) * 2 - 1},
        [n],
    )


def _running_stats(loss):
    params = (loss.qvalue_network_params, loss.actor_network_params)
    return [
        (key, value.clone())
        for p in params
        for key, value in p.items(True, True)
        if isinstance(key, tuple) and key[-1] in ("running_mean", "running_var")
    ]


def test_eval_reaches_the_functional_batchnorm_networks():
    # convert_to_functional keeps the networks outside _modules: eval() must still reach them,
    # or BatchNorm normalises with the batch's statistics and overwrites the trained ones
    torch.manual_seed(0)
    actor = make_gc_actor(GCImageActor(4, num_layers=2, width=8))
    qvalue = make_gc_qvalue(GCImageQValue(4, num_layers=2, width=8))
    loss = GCDistanceLoss(actor, qvalue, num_random_actions=3)
    data = _image_batch(6)
    with torch.no_grad():
        loss.state_value(data)  # a train-mode call moves the running statistics off their init
    stats = _running_stats(loss)
    assert stats, "the image networks have BatchNorm running statistics"
    assert loss.eval() is loss
    assert not loss.qvalue_network.training and not loss.actor_network.training
    assert not any(m.training for m in loss.qvalue_network.modules())
    with torch.no_grad():
        value, action_value = loss.state_value(data), loss.action_value(data)
        one_by_one = torch.cat([loss.state_value(data[i : i + 1]) for i in range(6)])
        first_half = loss.action_value(data[:3])
    # batch-independent values: each pair scores the same alone or among others
    # (a batch-size-dependent convolution algorithm may round differently: loose tolerances,
    # far below what batch statistics change)
    torch.testing.assert_close(value, one_by_one, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(action_value[:3], first_half, rtol=1e-4, atol=1e-4)
    for (key, before), (_, after) in zip(stats, _running_stats(loss), strict=True):
        torch.testing.assert_close(after, before, rtol=0, atol=0, msg=f"{key} changed in eval")
    loss.train()
    assert loss.qvalue_network.training and loss.actor_network.training
    with torch.no_grad():
        loss.state_value(data)
    changed = [
        not torch.equal(b, a) for (_, b), (_, a) in zip(stats, _running_stats(loss), strict=True)
    ]
    assert any(changed), "train mode updates the running statistics again"


# ---------------------------------------------------------------- end to end
def test_learned_distance_is_monotone_on_a_line():
    """A 1-d line of 6 cells, goal at cell 0, a step right or left by the sign of the action.

    60 full-batch updates recover the true distances (1..5 steps) to within 0.75 step.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks: one thread is several times faster
    try:
        torch.manual_seed(0)
        n_cells, n_actions = 6, 8
        actor = make_gc_actor(GCStateActor(1, 1, 1, num_cells=(32, 32)))
        qvalue = make_gc_qvalue(GCStateQValue(1, 1, 1, num_cells=(32, 32)))
        loss = GCDistanceLoss(
            actor, qvalue, reward_scheme=(0.0, 1.0), cql_weight=0.0, policy_noise=0.0
        )
        opt = torch.optim.Adam(loss.parameters(), lr=3e-2)
        updater = SoftUpdate(loss, eps=0.7)
        cells = torch.arange(n_cells).repeat_interleave(n_actions)
        action = torch.linspace(-1, 1, n_actions).repeat(n_cells)
        nxt = (cells + torch.where(action > 0, 1, -1)).clamp(0, n_cells - 1)
        success = (nxt == 0).unsqueeze(-1)

        def pos(c):
            return (c.float() / n_cells).unsqueeze(-1)

        n = cells.numel()
        data = TensorDict(
            {
                "observation": pos(cells),
                "desired_goal": torch.zeros(n, 1),
                "action": action.unsqueeze(-1),
                ("next", "observation"): pos(nxt),
                ("next", "desired_goal"): torch.zeros(n, 1),
                ("next", "reward"): success.float(),
                ("next", "success"): success,
                ("next", "terminated"): success,
                ("next", "done"): success,
            },
            [n],
        )
        for _ in range(60):
            out = loss(data)
            opt.zero_grad()
            (out["loss_qvalue"] + out["loss_actor"]).backward()
            opt.step()
            updater.step()
        states = TensorDict(
            observation=pos(torch.arange(1, n_cells)),
            desired_goal=torch.zeros(n_cells - 1, 1),
            batch_size=[n_cells - 1],
        )
        with torch.no_grad():
            dist = loss.distance(states)
    finally:
        torch.set_num_threads(threads)
    assert (dist[1:] > dist[:-1]).all(), dist
    torch.testing.assert_close(dist, torch.arange(1, n_cells).float(), atol=0.75, rtol=0)


@pytest.mark.parametrize("scheme", [(0.0, 1.0), (1.0, 10.0)])
def test_goal_reaching_targets(scheme):
    """Reaching the goal ends the episode: the target there is r_goal, elsewhere a backup."""
    loss = make_loss(reward_scheme=scheme)
    data = make_data(32)
    data["next", "terminated"].zero_()  # termination comes from success alone
    data["next", "reward"].fill_(123.0)  # ignored: rebuilt from success
    out = loss(data)
    success = data["next", "success"].squeeze(-1)
    r_step, r_goal = scheme
    target = out["target_value"]
    torch.testing.assert_close(target[success], torch.full_like(target[success], r_goal))
    expected = r_step + 0.8 * out["next_state_value"][~success]
    torch.testing.assert_close(target[~success], expected)


def test_reduction_none_keeps_the_batch():
    loss = make_loss(reduction="none")
    out = loss(make_data(16))
    for key in LOSS_TERMS:
        assert out[key].shape == (16,), key
