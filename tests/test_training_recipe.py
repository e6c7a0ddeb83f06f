"""Stage freezing rules and the paper's optimiser / schedule."""

from __future__ import annotations

import math

import pytest
import torch

from embodiedgpt.training.optim import OptimConfig, build_optimizer, build_schedule, decays, warmup_steps
from embodiedgpt.training.stages import apply_stage, stage_delta, trainable_parameter_names


def prefixes(names):
    return {".".join(n.split(".")[:2]) if n.startswith("vision.") else n.split(".")[0] for n in names}


@pytest.mark.parametrize(
    ("stage", "expected"),
    [
        (0, {"language_model"}),
        (1, {"former", "language_projection"}),
        (2, {"language_projection", "adapter"}),
        (3, {"vision.video_patch_embedding", "language_projection", "adapter"}),
    ],
)
def test_each_stage_trains_exactly_its_modules(make_model, stage, expected):
    model = make_model()
    names = apply_stage(model, stage)
    assert prefixes(names) == expected
    trained = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trained == set(names)
    if stage == 1:
        assert "former.query_tokens" in trained
    if stage == 3:
        assert {
            "vision.video_patch_embedding.proj.weight",
            "vision.video_patch_embedding.temporal_embedding",
        } <= trained
        assert not any(n.startswith("vision.vit.") for n in trained)  # the 2D ViT stays frozen


def test_stage_delta_holds_only_the_trained_tensors(make_model):
    model = make_model()
    delta = stage_delta(model.state_dict(), 2)
    assert (
        set(delta)
        == set(trainable_parameter_names(model, 2))
        == {
            "language_projection.weight",
            "language_projection.bias",
            "adapter.prompts",
            "adapter.gates",
        }
    )
    assert torch.equal(delta["adapter.gates"], model.adapter.gates)
    with pytest.raises(ValueError, match="stage 7"):
        apply_stage(model, 7)


def test_no_weight_decay_on_norms_biases_and_gates(make_model):
    model = make_model()
    apply_stage(model, 1)
    optimizer = build_optimizer(model, OptimConfig())
    decayed, plain = optimizer.param_groups
    assert (decayed["weight_decay"], plain["weight_decay"]) == (0.05, 0.0)
    assert optimizer.defaults["betas"] == (0.9, 0.98) and optimizer.defaults["lr"] == 2e-5
    names = {id(p): n for n, p in model.named_parameters()}
    assert all(p.ndim >= 2 for p in decayed["params"])
    plain_names = {names[id(p)] for p in plain["params"]}
    assert any("layernorm" in n for n in plain_names) and any(n.endswith("bias") for n in plain_names)
    assert not decays("adapter.gates", torch.zeros(2, 2)) and decays("former.qformer.x.weight", torch.zeros(2, 2))
    apply_stage(model, 2)
    groups = build_optimizer(model, OptimConfig()).param_groups
    assert any(p is model.adapter.gates for p in groups[1]["params"])
    assert any(p is model.adapter.prompts for p in groups[0]["params"])


def test_schedule_warms_up_over_five_percent_then_cosine(make_model):
    model = make_model()
    apply_stage(model, 2)
    optimizer = build_optimizer(model, OptimConfig(lr=1e-3))
    schedule = build_schedule(optimizer, 200, OptimConfig(lr=1e-3))
    lrs = []
    for _ in range(200):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        schedule.step()
    warm = warmup_steps(200, 0.05)
    assert warm == 10 and lrs[0] == 0.0 and lrs[5] == pytest.approx(5e-4)
    assert lrs[warm] == pytest.approx(1e-3)
    middle = warm + (200 - warm) // 2
    expected = 1e-3 * 0.5 * (1 + math.cos(math.pi * (middle - warm) / (200 - warm)))
    assert lrs[middle] == pytest.approx(expected) and lrs[-1] < 1e-6


def test_recipe_errors(make_model):
    with pytest.raises(ValueError, match="warmup_fraction"):
        OptimConfig(warmup_fraction=1.5)
    model = make_model()
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable parameters"):
        build_optimizer(model, OptimConfig())


def test_extra_trainable_modules_join_the_stage(make_model):
    model = make_model()
    names = apply_stage(model, 1, ["vision", "language_model"])
    assert any(n.startswith("vision.vit.") for n in names) and any(n.startswith("language_model.") for n in names)
    assert "language_projection.weight" in names and not any(n.startswith("adapter.") for n in names)
    assert set(stage_delta(model.state_dict(), 1, ["vision"])) >= {"vision.vit.embeddings.class_embedding"}
    with pytest.raises(ValueError, match=r"extra trainable modules \['visoin'\] are not in the model"):
        apply_stage(model, 1, ["visoin"])


def test_gradient_clipping_measures_and_scales_like_torchs_own():
    from embodiedgpt.training.distributed import Distributed

    torch.manual_seed(0)
    ours = [torch.nn.Parameter(torch.randn(shape)) for shape in ((3, 4), (7,), (2, 2, 2))]
    theirs = [torch.nn.Parameter(p.detach().clone()) for p in ours]
    for a, b in zip(ours, theirs, strict=True):
        a.grad = torch.randn(a.shape) * 3
        b.grad = a.grad.clone()
    ours.append(torch.nn.Parameter(torch.zeros(2)))  # no gradient: left out
    norm = Distributed(0, 1, torch.device("cpu")).clip_grad_norm(ours, 1.0)
    expected = torch.nn.utils.clip_grad_norm_(theirs, 1.0)
    assert norm == pytest.approx(float(expected), rel=1e-6)
    for a, b in zip(ours, theirs, strict=False):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-7)
    assert Distributed(0, 1, torch.device("cpu")).clip_grad_norm([], 1.0) == 0.0
    measured = Distributed(0, 1, torch.device("cpu")).clip_grad_norm(theirs, 0.0)  # 0: measure only
    assert measured == pytest.approx(1.0, rel=1e-5)
