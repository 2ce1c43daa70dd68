"""The image pipeline's shortcuts give what the plain computations give, with less work.

* CQL scores its ``1 + N`` actions on one encoding of each image pair per critic
  (``GCImageQValue.scores_action_candidates``): same losses, same gradients, ``N`` fewer
  encoder passes per critic.
* ``ConvLatentActionPredictor`` decodes only the last frame for a last-frame cost and encodes
  each env's frame once for all the planner's candidates: same frames, same CEM plans.
"""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_goalplan.modules import (
    ConvLatentActionPredictor,
    GCImageActor,
    GCImageQValue,
    make_gc_actor,
    make_gc_qvalue,
)
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.planners import CallableCost, GoalConditionedCEMPlanner, LastStateMSECost

SIZE = 16  # the encoder's 4 stride-2 convs take 16x16 down to 1x1


def frames(*shape: int) -> torch.Tensor:
    return torch.randint(0, 256, (*shape, SIZE, SIZE, 3), dtype=torch.uint8)


def count_rows(module: torch.nn.Module) -> list[int]:
    """Records the number of images (HWC or CHW) each call of ``module`` gets."""
    rows: list[int] = []
    module.register_forward_hook(lambda m, args, out: rows.append(args[0].shape[:-3].numel()))
    return rows


def image_loss(num_random_actions: int) -> GCDistanceLoss:
    from torchrl_goalplan.modules import GCConvEncoder

    actor = GCImageActor(4, encoder=GCConvEncoder(SIZE), num_layers=3, width=16)
    qvalue = GCImageQValue(4, encoder=GCConvEncoder(SIZE), num_layers=3, width=16)
    return GCDistanceLoss(
        make_gc_actor(actor), make_gc_qvalue(qvalue), num_random_actions=num_random_actions
    )


def transitions(b: int) -> TensorDict:
    success = torch.rand(b, 1) < 0.3
    return TensorDict(
        {
            "pixels": frames(b),
            "goal_pixels": frames(b),
            "action": torch.rand(b, 4) * 2 - 1,
            ("next", "pixels"): frames(b),
            ("next", "goal_pixels"): frames(b),
            ("next", "reward"): success.float(),
            ("next", "success"): success,
            ("next", "terminated"): success,
            ("next", "done"): success,
        },
        [b],
    )


def test_cql_encodes_each_image_pair_once_per_critic_with_the_same_losses_and_gradients():
    torch.manual_seed(0)
    b, n = 6, 5
    loss, data = image_loss(n), transitions(b)
    net = loss.qvalue_network.module
    rows = count_rows(net.encoder)  # under vmap: one call for both critics, per-critic shapes
    results = {}
    for cached in (False, True):
        net.scores_action_candidates = cached
        rows.clear()
        loss.zero_grad()
        torch.manual_seed(1)  # the same target noise and uniform actions on both paths
        out = loss(data)
        total = out["loss_qvalue"] + out["loss_cql"] + out["loss_actor"] + out["loss_alpha"]
        total.backward()
        grads = {k: p.grad.clone() for k, p in loss.named_parameters() if p.grad is not None}
        results[cached] = (out.detach(), grads, sum(rows))
    (out0, grads0, rows0), (out1, grads1, rows1) = results[False], results[True]
    for key in ("loss_qvalue", "loss_cql", "loss_actor", "loss_alpha", "cql_penalty"):
        torch.testing.assert_close(out1[key], out0[key], rtol=1e-5, atol=1e-6)
    assert grads1.keys() == grads0.keys() and len(grads0) > 10
    for key in grads0:
        torch.testing.assert_close(grads1[key], grads0[key], rtol=1e-4, atol=1e-5)
    # the critic's encoder: actor loss, Bellman loss (current and target) and CQL, b pairs each;
    # CQL's 1 + n actions cost one encoding instead of 1 + n
    assert rows0 == 3 * b + (1 + n) * b and rows1 == 4 * b


def test_image_qvalue_scores_candidate_actions_like_repeated_images_in_training_mode():
    torch.manual_seed(0)
    from torchrl_goalplan.modules import GCConvEncoder

    # float64: with batch-norm over 3 pairs, float32 rounding differs by up to 1e-3 relative
    q = GCImageQValue(4, encoder=GCConvEncoder(SIZE), num_layers=3, width=16).double()
    pixels, goals, k = frames(3), frames(3), 4
    actions = torch.rand(3, k, 4, dtype=torch.float64) * 2 - 1
    many = q(pixels, goals, actions)
    grads = torch.autograd.grad(many.square().sum(), list(q.parameters()))
    rep = (pixels[:, None].expand(3, k, SIZE, SIZE, 3), goals[:, None].expand(3, k, SIZE, SIZE, 3))
    repeated = q(*rep, actions)  # (3, k) batch: every pair encoded k times
    grads_rep = torch.autograd.grad(repeated.square().sum(), list(q.parameters()))
    assert many.shape == (3, k, 1)
    torch.testing.assert_close(many, repeated, rtol=1e-10, atol=1e-10)
    for g, g_rep in zip(grads, grads_rep, strict=True):
        torch.testing.assert_close(g, g_rep, rtol=1e-9, atol=1e-10)
    with pytest.raises(ValueError, match=r"action must be \(\*B, action_dim\) or"):
        q(pixels, goals, torch.zeros(3, k, 2, 4))
    with pytest.raises(ValueError, match="the images' batch"):
        q(pixels, goals, torch.zeros(2, 4))


def test_image_q_shooting_encodes_each_env_once_and_picks_the_repeated_images_argmax():
    from torchrl_goalplan.recipes.mbold_images import ImageQShootingPolicy

    torch.manual_seed(0)
    b, n = 3, 7
    loss = image_loss(2).double()
    with torch.no_grad():
        loss.state_value(transitions(8))  # running statistics off their init (train mode)
    loss.eval()
    net = loss.qvalue_network.module
    rows = count_rows(net.encoder)
    policy = ImageQShootingPolicy(loss, Bounded(-1, 1, shape=(b, 4), dtype=torch.float64), n)
    obs = transitions(b).select("pixels", "goal_pixels")
    chosen = {}
    for cached in (False, True):
        net.scores_action_candidates = cached
        rows.clear()
        torch.manual_seed(1)  # the same uniform candidates on both paths
        with torch.no_grad():
            chosen[cached] = policy(obs.clone())["action"]
        chosen[cached, "rows"] = sum(rows)
    torch.testing.assert_close(chosen[True], chosen[False], rtol=0, atol=0)
    assert chosen[True].shape == (b, 4) and chosen[True].abs().max() <= 1
    assert chosen[False, "rows"] == b * n and chosen[True, "rows"] == b  # one encoding per env
    # the choice is the argmax of the critics' min over the same candidates, scored one by one
    torch.manual_seed(1)
    cand = -1.0 + 2.0 * torch.rand(b, n, 4).double()  # as the policy draws them
    pairs = obs[:, None].expand(b, n).clone(False)
    pairs["action"] = cand
    with torch.no_grad():
        values = torch.stack([loss.action_value(pairs[:, j]) for j in range(n)], 1)
    torch.testing.assert_close(chosen[True], cand[torch.arange(b), values.argmax(1)])


def test_latent_predictor_last_only_and_candidates_equal_the_full_rollout():
    torch.manual_seed(0)
    model = ConvLatentActionPredictor(4, image_size=SIZE, filters=(4, 8))
    first, n, h = frames(2), 3, 5
    actions = torch.rand(2, n, h, 4) * 2 - 1
    repeated = first[:, None].expand(2, n, SIZE, SIZE, 3)
    full = model(repeated, actions)  # (2, n) batch: each frame encoded n times, h decodings
    assert full.shape == (2, n, h, SIZE, SIZE, 3)
    torch.testing.assert_close(model(first, actions), full, rtol=1e-5, atol=1e-4)
    last = model(first, actions, last_only=True)
    assert last.shape == (2, n, 1, SIZE, SIZE, 3)
    torch.testing.assert_close(last, full[:, :, -1:], rtol=1e-5, atol=1e-4)
    # one encoding per first frame, one decoding (of the last frame) per candidate
    enc_rows, dec_rows = count_rows(model.enc[0]), count_rows(model.head)
    model(first, actions, last_only=True)
    assert enc_rows == [2] and dec_rows == [2 * n]
    with pytest.raises(ValueError, match=r"\(\*B, N, h, 4\)"):
        model(first, actions[None])


def test_cem_with_the_latent_predictor_plans_as_without_the_shortcuts():
    """The same noise gives the same plans whether the planner uses the shortcuts or not."""

    class Plain(torch.nn.Module):  # the model without its declared shortcuts
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, obs, actions):
            return self.model(obs, actions)

    torch.manual_seed(0)
    model = ConvLatentActionPredictor(4, image_size=SIZE, filters=(4, 8)).eval()
    spec = Bounded(-1.0, 1.0, shape=(4,))
    obs, goal = frames(2), frames(2).float()
    kw = dict(num_candidates=8, num_iterations=2, num_elites=3, horizon=4, replan_every=2)
    noise = torch.randn(2, 2, 8, 4, 4)
    dec_rows = count_rows(model.head)
    for cost in (LastStateMSECost(), CallableCost(lambda s, g: (s - g).abs().flatten(1).mean(1))):
        plans = []
        for m in (model, Plain(model)):
            dec_rows.clear()
            planner = GoalConditionedCEMPlanner(m, cost, spec, **kw)
            with torch.no_grad():
                plans.append(planner.plan(obs, goal, noise=noise))
            # shortcuts: one decoded frame per candidate; plain: all 4 of them
            assert dec_rows == [2 * 8] * 2 if m is model else [2 * 8 * 4] * 2
        torch.testing.assert_close(plans[0].actions, plans[1].actions)
        torch.testing.assert_close(plans[0].best_cost, plans[1].best_cost, rtol=1e-5, atol=1e-4)
    # a cost that reads every predicted frame gets every frame
    every = CallableCost(lambda s, g: s.float().mean((1, 2, 3, 4)), last_only=False)
    dec_rows.clear()
    with torch.no_grad():
        GoalConditionedCEMPlanner(model, every, spec, **kw).plan(obs, goal, noise=noise)
    assert dec_rows == [2 * 8 * 4] * 2
