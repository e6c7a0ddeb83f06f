"""The low-level policy: the head, the global encoder, plan-queried features, behaviour cloning, the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from embodiedgpt.control.bc import (
    BCConfig,
    ClosedLoopPolicy,
    Demonstrations,
    load_policy,
    load_policy_head,
    save_policy,
    train_policy,
)
from embodiedgpt.control.features import FeatureExtractor
from embodiedgpt.keys import OBS_STATE, image_key
from embodiedgpt.models.policy import GlobalEncoder, PolicyConfig, PolicyHead

TINY = PolicyConfig(resnet_layout="tiny", resnet_image_size=32)
PLAN_A = "Task: open the drawer Plan: grasp the handle and pull it. Actions: 1. grasp(handle) 2. pull(handle)"
PLAN_B = "Task: pick up the cup Plan: grasp the cup and lift it. Actions: 1. grasp(cup) 2. lift(cup)"


def _images(batch: int = 2, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (batch, 40, 40, 3), dtype=np.uint8)


def test_gaussian_loss_is_the_negative_log_likelihood_and_actions_are_clipped():
    torch.manual_seed(0)
    head = PolicyHead(6, 3, PolicyConfig(hidden_sizes=(8,)))
    inputs, actions = torch.randn(16, 6), torch.rand(16, 3) * 2 - 1
    mean, log_std = head(inputs)
    expected = -torch.distributions.Normal(mean, log_std.exp()).log_prob(actions).mean()
    torch.testing.assert_close(head.loss(inputs, actions), expected)
    assert mean.abs().max() < 0.05  # R3M's scaled last layer: small first actions
    with torch.no_grad():
        head.net[-1].bias.fill_(5.0)
    assert head.eval().act(inputs).max() == 1.0
    mse = PolicyHead(6, 3, PolicyConfig(loss="mse"))
    torch.testing.assert_close(mse.loss(inputs, actions), ((mse(inputs)[0] - actions) ** 2).mean())
    with pytest.raises(ValueError, match="policy loss 'l1'"):
        PolicyConfig(loss="l1")


def test_global_encoder_random_or_from_a_local_folder(tmp_path):
    torch.manual_seed(0)
    encoder = GlobalEncoder(TINY).eval()
    images = torch.from_numpy(_images()).permute(0, 3, 1, 2)
    features = encoder(images)
    assert features.shape == (2, encoder.dim) == (2, 32) and not encoder.pretrained
    encoder.resnet.save_pretrained(tmp_path / "resnet")
    loaded = GlobalEncoder(PolicyConfig(resnet_path=str(tmp_path / "resnet"), resnet_image_size=32)).eval()
    assert loaded.pretrained
    torch.testing.assert_close(loaded(images), features)
    with pytest.raises(FileNotFoundError, match="not a transformers ResNet folder"):
        GlobalEncoder(PolicyConfig(resnet_path=str(tmp_path / "missing")))


def test_the_plan_changes_z_instance_and_the_open_loop_variant_ignores_it(model):
    encoder = GlobalEncoder(TINY)
    closed = FeatureExtractor("embodiedgpt", encoder, model)
    images = _images()
    a, b = closed(images, [PLAN_A] * 2), closed(images, [PLAN_B] * 2)
    instance = model.config.former.num_query_tokens * model.config.former.hidden_size
    assert a.shape == (2, closed.dim) == (2, instance + encoder.dim)
    assert not torch.allclose(a[:, :instance], b[:, :instance])  # the plan steers the queries
    torch.testing.assert_close(a[:, instance:], b[:, instance:])  # z_global does not read text
    open_loop = FeatureExtractor("no-closed-loop", encoder, model)
    assert open_loop.text_for(images[0], "open the drawer") is None
    torch.testing.assert_close(open_loop(images, [PLAN_A] * 2), open_loop(images, [PLAN_B] * 2))
    assert FeatureExtractor("blip2", encoder, model).text_for(images[0], "open the drawer") == "open the drawer"
    r3m = FeatureExtractor("r3m", encoder)
    assert r3m(images, [None, None]).shape == (2, encoder.dim)
    assert isinstance(closed.text_for(images[0], "open the drawer"), str)  # the model's own (random) plan
    with pytest.raises(ValueError, match="needs an EmbodiedGPT model folder"):
        FeatureExtractor("embodiedgpt", encoder)
    with pytest.raises(ValueError, match="variant 'oracle'"):
        FeatureExtractor("oracle", encoder, model)


def _demos(count: int = 256, seed: int = 0) -> Demonstrations:
    rng = torch.Generator().manual_seed(seed)
    features, state = torch.randn(count, 10, generator=rng), torch.randn(count, 3, generator=rng)
    weights = torch.randn(13, 4, generator=rng)
    action = torch.tanh(torch.cat([features, state], 1) @ weights / math.sqrt(13))
    return Demonstrations(features, state, action, [None], torch.zeros(count, dtype=torch.long))


def test_behaviour_cloning_fits_and_returns_the_best_evaluated_head(tmp_path):
    scores = iter([0.2, 0.6, 0.4])
    seen_heads: list[dict] = []

    def evaluate(head: PolicyHead) -> float:
        assert not head.training
        seen_heads.append({k: v.clone() for k, v in head.state_dict().items()})
        return next(scores)

    config = BCConfig(steps=600, eval_every=200, batch_size=32)
    head, result = train_policy(_demos(), config, PolicyConfig(loss="mse"), evaluate, progress=False)
    losses = [row["loss"] for row in result.history if "loss" in row]
    assert losses[-1] < losses[0] / 3
    assert (result.best_success, result.best_step, result.final_success) == (0.6, 400, 0.4)
    for key, value in head.state_dict().items():
        torch.testing.assert_close(value, seen_heads[1][key])
    save_policy(tmp_path / "policy", head, {"variant": "r3m"})
    loaded, info = load_policy_head(tmp_path / "policy")
    inputs = _demos(8, seed=1).inputs
    torch.testing.assert_close(loaded.act(inputs), head.act(inputs))
    assert info["variant"] == "r3m" and info["policy"]["loss"] == "mse"


class CountingExtractor(FeatureExtractor):
    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.plans = 0

    def text_for(self, frames, task):
        self.plans += 1
        return f"plan {self.plans} for {task}"


def test_closed_loop_policy_plans_once_per_episode_or_every_k_steps(model):
    extractor = CountingExtractor("embodiedgpt", GlobalEncoder(TINY), model)
    head = PolicyHead(extractor.dim + 4, 4, PolicyConfig()).eval()
    obs = {image_key("left"): _images(2), OBS_STATE: np.zeros((2, 4), np.float32), "task": np.array(["t", "t"])}
    policy = ClosedLoopPolicy(extractor, head, "left")
    actions = [policy.select_action(obs) for _ in range(3)]
    assert actions[0].shape == (2, 4) and extractor.plans == 2  # one plan per env, at the first step
    policy.reset()
    policy.select_action(obs)
    assert extractor.plans == 4
    single = {key: value[0] for key, value in obs.items()}
    assert ClosedLoopPolicy(extractor, head, "left").select_action(single).shape == (4,)
    assert extractor.plans == 5
    replanning = ClosedLoopPolicy(extractor, head, "left", replan_every=2)
    for _ in range(5):
        replanning.select_action(obs)
    assert extractor.plans == 5 + 2 * 3  # steps 0, 2, 4


def test_fine_tuning_trains_a_copy_of_the_queries_and_leaves_the_model_alone(model, tmp_path):
    extractor = FeatureExtractor("embodiedgpt", GlobalEncoder(TINY), model)
    images = _images(16)
    observed = extractor.observe(images, [PLAN_A] * 16)
    targets = torch.tanh(torch.randn(16, 4, generator=torch.Generator().manual_seed(0)))
    demos = Demonstrations(
        observed.global_features, torch.zeros(16, 4), targets, [PLAN_A, PLAN_B],
        torch.tensor([0] * 8 + [1] * 8), observed.tokens.half(),
    )  # fmt: skip
    before = model.former.query_tokens.detach().clone()
    instance = extractor.instance.trainable_copy("queries")
    assert [n for n, p in instance.named_parameters() if p.requires_grad] == ["former.query_tokens"]
    config = BCConfig(steps=200, eval_every=200, batch_size=8)
    head, _ = train_policy(demos, config, PolicyConfig(loss="mse"), None, instance=instance, extractor=extractor,
                           progress=False)  # fmt: skip
    assert not torch.equal(instance.former.query_tokens, before)
    torch.testing.assert_close(model.former.query_tokens, before)  # the shared model is untouched
    obs = {image_key("left"): images[:2], OBS_STATE: np.zeros((2, 4), np.float32), "task": np.array(["t", "t"])}
    tuned = ClosedLoopPolicy(extractor, head, "left", instance=instance).select_action(obs)
    frozen = ClosedLoopPolicy(extractor, head, "left").select_action(obs)
    assert tuned.shape == (2, 4) and not np.allclose(tuned, frozen)
    info = {"variant": "embodiedgpt", "camera": "left", "finetune": "queries"}
    save_policy(tmp_path / "tuned", head, info, instance, extractor.global_encoder)
    np.testing.assert_allclose(load_policy(tmp_path / "tuned", extractor).select_action(obs), tuned, rtol=1e-5)
    with pytest.raises(ValueError, match="trained on embodiedgpt features, not r3m"):
        load_policy(tmp_path / "tuned", FeatureExtractor("r3m", GlobalEncoder(TINY)))
    with_projection = extractor.instance.trainable_copy("queries+projection")
    assert with_projection.projection is None  # this extractor reads z, not z'
    projected = FeatureExtractor("embodiedgpt", GlobalEncoder(TINY), model, projected=True)
    assert projected.dim == model.config.former.num_query_tokens * model.config.language.hidden_size + 32
    trainable = {n for n, p in projected.instance.trainable_copy("queries+projection").named_parameters()
                 if p.requires_grad}  # fmt: skip
    assert trainable == {"former.query_tokens", "projection.weight", "projection.bias"}
    with pytest.raises(ValueError, match="fine-tuning needs the demonstrations' visual tokens"):
        train_policy(demos, config, PolicyConfig(), None, progress=False)


def test_a_policy_on_a_random_global_encoder_reloads_with_that_encoder(tmp_path):
    torch.manual_seed(0)
    extractor = FeatureExtractor("r3m", GlobalEncoder(TINY))
    head = PolicyHead(extractor.dim + 4, 3, PolicyConfig(hidden_sizes=(8,)))
    save_policy(tmp_path / "p", head, {"variant": "r3m", "camera": "left"}, global_encoder=extractor.global_encoder)
    obs = {image_key("left"): _images(), OBS_STATE: np.zeros((2, 4), np.float32), "task": np.array(["t", "t"])}
    expected = ClosedLoopPolicy(extractor, head, "left").select_action(obs)
    torch.manual_seed(1)  # another random ResNet: loading must replace its weights with the saved ones
    elsewhere = FeatureExtractor("r3m", GlobalEncoder(TINY))
    np.testing.assert_allclose(load_policy(tmp_path / "p", elsewhere).select_action(obs), expected, rtol=1e-5)
    save_policy(tmp_path / "without", head, {"variant": "r3m", "camera": "left"})
    with pytest.raises(ValueError, match="random global encoder was not saved"):
        load_policy(tmp_path / "without", elsewhere)
