"""Goal-conditioned networks: shapes, layer layout of MBOLD's image networks, keys."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_goalplan.modules import (
    GCConvEncoder,
    GCImageActor,
    GCImageQValue,
    GCStateActor,
    GCStateQValue,
    make_gc_actor,
    make_gc_qvalue,
)


def images(*batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (*batch, 64, 64, 3), dtype=torch.uint8, generator=g)


def count(module, kind):
    return sum(isinstance(m, kind) for m in module.modules())


def test_encoder_layout_and_shapes():
    enc = GCConvEncoder()
    convs = [m for m in enc.modules() if isinstance(m, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [8, 16, 32, 64]
    assert convs[0].in_channels == 6
    assert all(c.kernel_size == (4, 4) and c.stride == (2, 2) for c in convs)
    assert count(enc, nn.LeakyReLU) == 3 and count(enc, nn.BatchNorm2d) == 2
    # batch-norm after the 2nd and 3rd LeakyReLU
    kinds = [type(m).__name__ for m in enc.net]
    assert kinds == [
        "Conv2d", "LeakyReLU", "Conv2d", "LeakyReLU", "BatchNorm2d",
        "Conv2d", "LeakyReLU", "BatchNorm2d", "Conv2d",
    ]  # fmt: skip
    assert enc(images(2), images(2, seed=1)).shape == (2, 1024) and enc.output_dim == 1024
    # the original code's shapes: last conv stride 1, unpadded -> 64 x 5 x 5
    code = GCConvEncoder(strides=(2, 2, 2, 1), paddings=(1, 1, 1, 0))
    assert code(images(2), images(2)).shape == (2, 1600) and code.output_dim == 1600


def test_convolutions_get_channels_last_inputs():
    """The HWC images reach the encoders' convolutions channels-last, without a copy to NCHW
    (oneDNN's CPU convolutions are 1.3x faster that way, ``benchmarks/bench_mbold_images.py``).
    """
    from torchrl_goalplan.modules import ConvLatentActionPredictor

    layouts = []

    def record(module, args):
        layouts.append(args[0].is_contiguous(memory_format=torch.channels_last))

    enc = GCConvEncoder()
    predictor = ConvLatentActionPredictor(4, image_size=64, filters=(8, 16, 32))
    convs = [m for m in enc.modules() if isinstance(m, nn.Conv2d)]
    convs += [layer[0] for layer in predictor.enc]  # the predictor's frame encoder
    hooks = [m.register_forward_pre_hook(record) for m in convs]
    enc(images(3), images(3, seed=1))
    predictor(images(2), torch.zeros(2, 3, 4))
    for h in hooks:
        h.remove()
    assert len(layouts) == 4 + 3 and all(layouts)


def test_encoder_scales_uint8_to_unit_interval():
    enc = GCConvEncoder().eval()
    white = torch.full((1, 64, 64, 3), 255, dtype=torch.uint8)
    torch.testing.assert_close(enc(white, white), enc(white.float() / 255 * 255, white.float()))
    first = enc.net[0]
    seen = {}

    def hook(module, inputs, output):
        seen["x"] = inputs[0]

    first.register_forward_hook(hook)
    enc(white, torch.zeros_like(white))
    assert seen["x"].shape == (1, 6, 64, 64)
    assert seen["x"][:, :3].eq(1).all() and seen["x"][:, 3:].eq(0).all()


def test_encoder_rejects_bad_config():
    with pytest.raises(ValueError):
        GCConvEncoder(filters=(8, 16), strides=(2, 2, 2))
    with pytest.raises(ValueError):
        GCConvEncoder(image_size=8)


def test_image_qvalue_forward_backward(device, on_device):
    q = GCImageQValue(4)
    assert count(q, nn.Linear) == 6 and count(q, nn.BatchNorm1d) == 5
    assert [layer[0].in_features for layer in q.layers][:2] == [1024, 128 + 4]
    q.to(device)
    action = (torch.rand(2, 4) * 2 - 1).to(device)
    out = q(images(2).to(device), images(2, seed=1).to(device), action)
    on_device(out)
    assert out.shape == (2, 1) and out.dtype == torch.float32
    out.sum().backward()
    assert all(p.grad is not None for p in q.parameters())
    on_device(*(p.grad for p in q.parameters()))
    q0 = GCImageQValue(4, action_layer=0, num_layers=3, width=8)
    assert q0.layers[0][0].in_features == 1024 + 4
    with pytest.raises(ValueError):
        GCImageQValue(4, action_layer=6)


def test_image_actor_forward_backward():
    pi = GCImageActor(4)
    assert count(pi, nn.Linear) == 10 and count(pi, nn.BatchNorm1d) == 9
    a = pi(images(2), images(2, seed=1))
    assert a.shape == (2, 4) and a.abs().max() <= 1
    a.sum().backward()
    assert all(p.grad is not None for p in pi.parameters())


def test_image_networks_accept_leading_batch_dims():
    q = GCImageQValue(4, num_layers=2, width=8).eval()
    pi = GCImageActor(4, num_layers=2, width=8).eval()
    img, goal = images(3, 2), images(3, 2, seed=1)
    act = torch.zeros(3, 2, 4)
    assert q(img, goal, act).shape == (3, 2, 1)
    assert pi(img, goal).shape == (3, 2, 4)
    torch.testing.assert_close(q(img, goal, act)[1], q(img[1], goal[1], act[1]))


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_state_networks_shapes(batch):
    q = GCStateQValue(3, 2, 4, num_cells=(8, 8))
    pi = GCStateActor(3, 2, 4, num_cells=(8, 8), batch_norm=False)
    s, g = torch.randn(*batch, 3), torch.randn(*batch, 2)
    a = pi(s, g)
    assert a.shape == (*batch, 4) and a.abs().max() <= 1
    assert q(s, g, a).shape == (*batch, 1)


def test_state_networks_widths_and_batch_norm():
    q = GCStateQValue(3, 2, 4, num_cells=(32, 16, 8), batch_norm=True)
    widths = [m.out_features for m in q.modules() if isinstance(m, nn.Linear)]
    assert widths == [32, 16, 8, 1] and count(q, nn.BatchNorm1d) == 3
    assert q(torch.randn(4, 3), torch.randn(4, 2), torch.randn(4, 4)).shape == (4, 1)


def test_tensordict_wrappers_keys():
    q = make_gc_qvalue(GCStateQValue(3, 2, 4, num_cells=(8,)))
    pi = make_gc_actor(GCStateActor(3, 2, 4, num_cells=(8,)))
    assert q.in_keys == ["observation", "desired_goal", "action"]
    assert q.out_keys == ["state_action_value"]
    assert pi.in_keys == ["observation", "desired_goal"] and pi.out_keys == ["action"]
    qi = make_gc_qvalue(GCImageQValue(4, num_layers=2, width=8))
    pii = make_gc_actor(GCImageActor(4, num_layers=2, width=8), out_key=("agent", "action"))
    assert qi.in_keys == ["pixels", "goal_pixels", "action"]
    assert pii.in_keys == ["pixels", "goal_pixels"] and pii.out_keys == [("agent", "action")]
    custom = make_gc_qvalue(
        GCStateQValue(3, 2, 4, num_cells=(8,)), goal_key="achieved_goal", action_key="act"
    )
    assert custom.in_keys == ["observation", "achieved_goal", "act"]
    td = TensorDict(pixels=images(2), goal_pixels=images(2, seed=1), batch_size=[2])
    pii(td)
    qi(td.set("action", td["agent", "action"]))
    assert td["state_action_value"].shape == (2, 1)


def test_no_stored_device():
    for net in (GCStateQValue(3, 2, 4), GCImageQValue(4, num_layers=2), GCConvEncoder()):
        assert not hasattr(net, "device")
        assert all(not isinstance(v, torch.device) for v in vars(net).values())
