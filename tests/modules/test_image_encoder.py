"""The convolutional encoder of camera images (encoder="conv"): uint8 in, float features out,
shapes, gradients into the convolutions, and the value/policy/discriminator networks on a
tiny batch of uint8 images next to the low-dimensional observation."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_vfo.modules import make_actor, make_discriminator, make_value_network
from torchrl_vfo.modules.encoders import ImageEncoder, ImageObservationEncoder

SHAPE = (16, 16, 3)
CONV = {"num_cells": (4, 4), "kernel_sizes": (3, 3), "strides": (2, 2), "out_features": 8}
KEYS = ("agentview_image", "robot0_eye_in_hand_image")


def images(*batch):
    return torch.randint(0, 256, (*batch, *SHAPE), dtype=torch.uint8)


def batch(n=5, obs_dim=4):
    return TensorDict({"observation": torch.randn(n, obs_dim), **{k: images(n) for k in KEYS}}, batch_size=[n])


def test_image_encoder_takes_uint8_and_any_batch_dims():
    enc = ImageEncoder(SHAPE, **CONV)
    out = enc(images(2, 3))
    assert out.shape == (2, 3, 8) and out.dtype == torch.float32 and out.abs().max() <= 1
    x = images(4)
    assert torch.allclose(enc(x), enc(x.float() / 255), atol=1e-6)  # bytes are scaled in the network
    with pytest.raises(ValueError, match="Expected images of shape"):
        enc(torch.zeros(2, 3, 16, 16, dtype=torch.uint8))  # CHW is refused, not silently misread


def test_gradients_reach_every_convolution():
    enc = ImageObservationEncoder(4, 2, SHAPE, **CONV)
    td = batch()
    enc(td["observation"], *(td[k] for k in KEYS)).square().sum().backward()
    convs = [m for m in enc.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 4
    assert all(c.weight.grad is not None and c.weight.grad.abs().sum() > 0 for c in convs)


@pytest.mark.parametrize("head", ["discrete", "tanh_normal"])
def test_networks_read_observation_and_images(head):
    spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
    kw = {"encoder": "conv", "image_keys": KEYS, "image_shape": SHAPE, "conv_kwargs": CONV}
    actor = make_actor(head, 4, spec, (8,), **kw)
    value = make_value_network(4, (8,), **kw)
    disc = make_discriminator(4, (8,), **kw)
    td = batch()
    assert actor(td.clone())["action"].shape == (5, 2)
    assert value(td.clone())["state_value"].shape == (5, 1) and disc(td.clone())["logits"].shape == (5, 1)
    assert value.in_keys == ["observation", *KEYS] and td[KEYS[0]].dtype == torch.uint8
    value(td.clone())["state_value"].sum().backward()
    first_conv = next(m for m in value.modules() if isinstance(m, torch.nn.Conv2d))
    assert first_conv.weight.grad.abs().sum() > 0


def test_a_vfo_update_trains_through_the_images():
    from torchrl_vfo.trainers import VfOUpdater

    spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
    kw = {"encoder": "conv", "image_keys": KEYS, "image_shape": SHAPE, "conv_kwargs": CONV}
    actor, value = make_actor("discrete", 4, spec, (8,), **kw), make_value_network(4, (8,), **kw)
    upd = VfOUpdater(actor, value, weight_decay=0.1)
    n = 6
    td = batch(n)
    td["next"] = batch(n).exclude("next")
    td["next", "reward"] = torch.rand(n, 1)
    td["next", "terminated"] = torch.zeros(n, 1, dtype=torch.bool)
    td["next", "done"] = td["next", "terminated"].clone()
    td["next", "truncated"] = td["next", "terminated"].clone()
    td["action"] = spec.rand((n,))
    before = [p.clone() for p in value.parameters()]
    for _ in range(2):
        upd.update(td.clone())
    assert any(not torch.equal(a, b) for a, b in zip(before, value.parameters()))


def test_image_keys_without_an_image_encoder_are_refused():
    spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
    with pytest.raises(ValueError, match="needs an image encoder"):
        make_value_network(4, (8,), encoder="multiscale", image_keys=KEYS)
    with pytest.raises(ValueError, match="needs image_keys"):
        make_actor("discrete", 4, spec, (8,), encoder="conv")


def test_the_inverse_model_reads_both_steps_cameras():
    from torchrl_vfo.modules import make_inverse_dynamics_model

    spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
    kw = {"encoder": "conv", "image_keys": KEYS, "image_shape": SHAPE, "conv_kwargs": CONV}
    model = make_inverse_dynamics_model("discrete", 4, spec, (8,), **kw)
    assert model.in_keys == ["observation", ("next", "observation"), *KEYS, *(("next", k) for k in KEYS)]
    td = batch()
    td["next"] = batch().exclude("next")
    model(td.clone())["logits"].sum().backward()
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 2 * 2 * len(KEYS)  # two layers per camera and step
    assert all(c.weight.grad.abs().sum() > 0 for c in convs)
    # the two observations are concatenated before the multi-scale encoder, not taken for an image
    net = model.module[0].module
    assert net.low_dim_inputs == 2 and net.encoder.obs_dim == 8


def test_a_convolution_stack_too_large_for_the_images_is_refused():
    with pytest.raises(ValueError, match=r"leaves no output for 32x32 images: use smaller kernels or strides"):
        ImageEncoder((32, 32, 3))  # the Nature-DQN stack needs 36x36
    assert ImageEncoder((36, 36, 3)).out_features == 64
