"""MBOLD's image pipeline end to end at tiny scale on the CPU, and the image predictor.

Render 64x64 Meta-World frames -> conv CQL-TD3 distance (GCDistanceLoss with the image critic
and actor) -> action-conditioned conv frame predictor (Eq. 1) -> CEM on predicted frames scored
by the learned distance to the goal image -> an env step with the planned action.
"""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from torchrl_goalplan.data import ExactMatchSuccess, FutureGeometricGoals, GoalRelabelReplayBuffer
from torchrl_goalplan.envs import make_env
from torchrl_goalplan.modules import GCImageActor, GCImageQValue, make_gc_actor, make_gc_qvalue
from torchrl_goalplan.modules.image_predictor import (
    ConvActionConditionedPredictor,
    ConvLatentActionPredictor,
)
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.planners import CallableCost, GoalConditionedCEMPlanner

PREDICTORS = pytest.mark.parametrize(
    "predictor_cls", [ConvActionConditionedPredictor, ConvLatentActionPredictor]
)


@PREDICTORS
def test_image_predictor_shapes_range_and_causality(predictor_cls, device, on_device, tol):
    torch.manual_seed(0)
    model = predictor_cls(4, image_size=16, filters=(4, 8)).to(device)
    frames = torch.randint(0, 256, (3, 16, 16, 3), dtype=torch.uint8).to(device)
    actions = (torch.rand(3, 5, 4) * 2 - 1).to(device)
    pred = model(frames, actions)
    on_device(pred)
    assert pred.shape == (3, 5, 16, 16, 3) and pred.dtype == torch.float32
    assert pred.min() >= 0 and pred.max() <= 255
    # frame k depends on actions[:, :k + 1] only
    changed = actions.clone()
    changed[:, 3:] = -changed[:, 3:]
    pred2 = model(frames, changed)
    torch.testing.assert_close(pred[:, :3], pred2[:, :3], **tol)
    assert not torch.allclose(pred[:, 3:], pred2[:, 3:])
    # leading batch dims; bad shapes raise with the expected layout in the message
    assert model(frames[None], actions[None]).shape == (1, 3, 5, 16, 16, 3)
    with pytest.raises(ValueError, match=r"\(\*B, 16, 16, 3\)"):
        model(frames.permute(0, 3, 1, 2), actions)
    with pytest.raises(ValueError, match="actions"):
        model(frames, actions[..., :2])
    with pytest.raises(ValueError, match="divisible"):
        predictor_cls(4, image_size=18, filters=(4, 8))


@PREDICTORS
def test_bottleneck_norm_makes_the_predictions_independent_of_the_feature_scale(predictor_cls):
    # The failure of the first reach-v3 seed: the encoder's bottleneck grew to ~10x the
    # projected action, the conv GRU saturated at exactly +-1 and every action sequence gave
    # the same frames. With the bottleneck layer-normalised, scaling the last encoder layer
    # (LeakyReLU is positively homogeneous, so its map scales with it) changes nothing.
    torch.manual_seed(0)
    frames = torch.randint(0, 256, (4, 16, 16, 3), dtype=torch.uint8)
    actions = torch.rand(4, 6, 4) * 2 - 1
    for norm in (True, False):
        torch.manual_seed(1)
        model = predictor_cls(4, image_size=16, filters=(4, 8), bottleneck_norm=norm)
        with torch.no_grad():
            before = model(frames, actions)
            model.enc[-1][0].weight.mul_(200.0)
            model.enc[-1][0].bias.mul_(200.0)
            after = model(frames, actions)
        if norm:
            torch.testing.assert_close(after, before, atol=1e-3, rtol=0)
            assert isinstance(model.bottleneck_norm, torch.nn.GroupNorm)
        else:  # the former model: the scale leaks into the GRU
            assert (after - before).abs().max() > 0.1


@PREDICTORS
def test_image_predictor_learns_with_the_multistep_loss(predictor_cls, device, on_device):
    # Eq. 1 on image windows [B, h + 1]: a few Adam steps lower the loss on a fixed batch and
    # every parameter gets a gradient; the input tensordict is not modified.
    torch.manual_seed(0)
    model = predictor_cls(2, image_size=16, filters=(4, 8)).to(device)
    loss = MultiStepPredictionLoss(model, horizon=3, error_scale=torch.tensor(255.0)).to(device)
    on_device(loss.error_scale)  # a buffer: it moves with the loss
    # a static scene: the next frames equal the first one (learnable through the mask)
    frames = torch.randint(0, 256, (4, 1, 16, 16, 3), dtype=torch.uint8).expand(4, 4, 16, 16, 3)
    td = TensorDict(observation=frames, action=torch.randn(4, 4, 2), batch_size=[4, 4])
    td = td.to(device)
    before = td.clone()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        out = loss(td)
        opt.zero_grad()
        out["loss_prediction"].backward()
        if first is None:
            on_device(out)
            first = float(out["loss_prediction"].detach())
            assert all(p.grad is not None for p in model.parameters())
            on_device(*(p.grad for p in model.parameters()))
        opt.step()
    assert float(loss(td)["loss_prediction"].detach()) < 0.5 * first
    assert (td == before).all()


@PREDICTORS
def test_residual_predictor_starts_as_a_copy_and_learns_what_the_actions_do(predictor_cls):
    torch.manual_seed(0)
    model = predictor_cls(2, image_size=16, filters=(4, 8), composite="residual")
    first = torch.randint(50, 200, (8, 16, 16, 3), dtype=torch.uint8)
    sign = torch.tensor([1.0, -1.0]).repeat(4)  # half the windows brighten, half darken
    actions = (sign[:, None, None] * torch.ones(8, 4, 2)).clone()
    with torch.no_grad():  # zero-initialised head: a copy of the first frame, in both modes
        assert torch.equal(
            model.eval()(first, actions[:, :3]), first[:, None].float().expand(8, 3, 16, 16, 3)
        )
    model.train()
    target = (first.float() + 30 * sign[:, None, None, None]).to(torch.uint8)
    frames = torch.stack([first, target, target, target], 1)
    td = TensorDict(observation=frames, action=actions, batch_size=[8, 4])
    loss = MultiStepPredictionLoss(model, error_scale=torch.tensor(255.0))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    start = float(loss(td)["loss_prediction"].detach())
    assert float(loss.action_sensitivity(td)["action_effect_last"]) == 0.0
    for _ in range(60):
        out = loss(td)
        opt.zero_grad()
        out["loss_prediction"].backward()
        opt.step()
    assert float(loss(td)["loss_prediction"].detach()) < 0.2 * start
    # the rolled actions have the other sign: the prediction moves by most of the 60 levels
    assert float(loss.action_sensitivity(td)["action_effect_last"]) > 20.0
    with torch.no_grad():  # training mode is unclamped, eval mode stays in [0, 255]
        model.head.bias.fill_(5.0)
        assert model.train()(first, actions[:, :3]).max() > 255
        pred = model.eval()(first, actions[:, :3])
        assert pred.max() <= 255 and pred.min() >= 0
    with pytest.raises(ValueError, match="composite must be 'mask' or 'residual'"):
        predictor_cls(2, image_size=16, filters=(4, 8), composite="flow")


@pytest.mark.timeout(120)
def test_image_pipeline_end_to_end_on_reach():
    torch.manual_seed(0)
    steps, episodes = 10, 2
    env = make_env("reach-v3", from_pixels=True, seed=0, max_episode_steps=steps)
    rollouts = []
    for e in range(episodes):
        ro = env.rollout(steps, break_when_any_done=False)
        ro["episode"] = torch.full((steps,), e)
        rollouts.append(ro)
    data = torch.cat(rollouts)
    assert data["pixels"].shape == (episodes * steps, 64, 64, 3)
    assert data["pixels"].dtype == torch.uint8

    # conv distance (MBOLD appendix A.1 networks, small heads), image goals from the buffer
    rb = GoalRelabelReplayBuffer(
        {FutureGeometricGoals(0.3): 1.0},
        goal_keys={"desired_goal": "achieved_goal", "goal_pixels": "pixels"},
        success_fn=ExactMatchSuccess(achieved_key=("next", "pixels"), goal_key="goal_pixels"),
        terminate_on_success=True,
        storage=LazyTensorStorage(data.shape[0]),
        batch_size=8,
    )
    rb.extend(data)
    actor = make_gc_actor(GCImageActor(4, num_layers=2, width=16))
    qvalue = make_gc_qvalue(GCImageQValue(4, num_layers=2, width=16))
    dist_loss = GCDistanceLoss(actor, qvalue, num_random_actions=3)
    updater = SoftUpdate(dist_loss, eps=0.995)
    opt = torch.optim.Adam(dist_loss.parameters(), lr=3e-4)
    for _ in range(2):
        batch = rb.sample()
        assert batch["goal_pixels"].shape == (8, 64, 64, 3)
        out = dist_loss(batch)
        total = out["loss_qvalue"] + out["loss_cql"] + out["loss_actor"] + out["loss_alpha"]
        opt.zero_grad()
        total.backward()
        opt.step()
        updater.step()

    # frame predictor on [B, h + 1] windows (Eq. 1)
    h = 3
    predictor = ConvActionConditionedPredictor(4, filters=(8, 16, 32))
    pred_loss = MultiStepPredictionLoss(predictor, horizon=h, error_scale=torch.tensor(255.0))
    windows = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.shape[0]),
        sampler=SliceSampler(slice_len=h + 1, traj_key="episode", strict_length=True),
        batch_size=2 * (h + 1),
    )
    windows.extend(data.select("pixels", "action", "episode"))
    popt = torch.optim.Adam(predictor.parameters(), lr=1e-3)
    pred_loss.set_keys(observation="pixels")
    for _ in range(2):
        pout = pred_loss(windows.sample())
        popt.zero_grad()
        pout["loss_prediction"].backward()
        popt.step()
    assert torch.isfinite(pout["loss_prediction"])

    # CEM on predicted frames, scored by the learned distance to the goal image
    dist_loss.eval()

    def distance(frame, goal):
        td = TensorDict(pixels=frame, goal_pixels=goal, batch_size=frame.shape[:1])
        return dist_loss.distance(td)

    planner = GoalConditionedCEMPlanner(
        predictor,
        CallableCost(distance),
        env=env,
        num_candidates=8,
        num_elites=2,
        num_iterations=2,
        horizon=h,
        replan_every=2,
        observation_key="pixels",
        goal_key="goal_pixels",
    )
    with torch.no_grad():
        td = env.reset()
        td = planner(td)
        assert env.action_spec.is_in(td["action"])
        res = planner.last_result
        assert res.actions.shape == (1, h, 4) and torch.isfinite(res.best_cost).all()
        assert (res.best_cost_history[:, 1:] <= res.best_cost_history[:, :-1]).all()
        nxt = env.step(td)
    assert nxt["next", "pixels"].shape == (64, 64, 3)
    assert not torch.equal(nxt["next", "pixels"], td["pixels"])  # the arm moved
