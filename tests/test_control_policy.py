"""The low-level policy: the head, the global encoder, plan-queried features, the policy object, behaviour cloning."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from embodiedgpt.control.bc import BCConfig, Demonstrations, train_policy
from embodiedgpt.control.features import FeatureExtractor
from embodiedgpt.control.policy import EmbodiedGPTPolicy, EmbodiedGPTPolicyConfig
from embodiedgpt.devices import usable_device
from embodiedgpt.inference import plan_prompt
from embodiedgpt.keys import ACTION, ACTIVE, OBS_STATE, TASK, image_key
from embodiedgpt.models.policy_networks import GlobalEncoder, NetworkConfig, PolicyHead
from embodiedgpt.processing.prompts import COT_PRETRAIN_PROMPT

TINY = NetworkConfig(resnet_layout="tiny", resnet_image_size=32)
PLAN_A = "Task: open the drawer Plan: grasp the handle and pull it. Actions: 1. grasp(handle) 2. pull(handle)"
PLAN_B = "Task: pick up the cup Plan: grasp the cup and lift it. Actions: 1. grasp(cup) 2. lift(cup)"


def _images(batch: int = 2, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (batch, 40, 40, 3), dtype=np.uint8)


def test_gaussian_loss_is_the_negative_log_likelihood_and_actions_are_clipped():
    torch.manual_seed(0)
    head = PolicyHead(6, 3, NetworkConfig(hidden_sizes=(8,)))
    inputs, actions = torch.randn(16, 6), torch.rand(16, 3) * 2 - 1
    mean, log_std = head(inputs)
    expected = -torch.distributions.Normal(mean, log_std.exp()).log_prob(actions).mean()
    torch.testing.assert_close(head.loss(inputs, actions), expected)
    assert mean.abs().max() < 0.05  # R3M's scaled last layer: small first actions
    with torch.no_grad():
        head.net[-1].bias.fill_(5.0)
    assert head.eval().act(inputs).max() == 1.0
    mse = PolicyHead(6, 3, NetworkConfig(loss="mse"))
    torch.testing.assert_close(mse.loss(inputs, actions), ((mse(inputs)[0] - actions) ** 2).mean())
    with pytest.raises(ValueError, match="loss must be one of 'gaussian', 'mse', got 'l1'"):
        NetworkConfig(loss="l1")


def test_block_input_norm_gives_each_block_a_total_variance_of_one():
    torch.manual_seed(0)
    blocks = (12, 5, 0, 3)  # z_instance, z_global, an empty block, proprio
    inputs = torch.randn(256, 20) * torch.linspace(0.1, 10.0, 20) + 3.0  # widely different scales and offsets
    head = PolicyHead(20, 2, NetworkConfig(hidden_sizes=(8,)), blocks).train()  # "block": the default
    normalised = head.net[1](head.net[0](inputs))  # BatchNorm, then the block scale
    totals = [normalised[:, a:b].var(0, unbiased=False).sum().item() for a, b in ((0, 12), (12, 17), (17, 20))]
    np.testing.assert_allclose(totals, [1.0, 1.0, 1.0], rtol=1e-3)
    plain = PolicyHead(20, 2, NetworkConfig(hidden_sizes=(8,), input_norm="batchnorm"), blocks)
    assert not any(type(m).__name__ == "BlockScale" for m in plain.net)  # R3M's BatchNorm alone
    assert not any("scale" in key for key in head.state_dict())  # it follows from the config, not the weights
    with pytest.raises(ValueError, match=r"blocks \(12, 5\) must be widths >= 0 adding up to input_dim 20"):
        PolicyHead(20, 2, NetworkConfig(input_norm="block"), (12, 5))
    with pytest.raises(ValueError, match="input_norm must be one of 'batchnorm', 'block', got 'pca'"):
        NetworkConfig(input_norm="pca")


def test_a_policys_head_is_told_its_input_blocks(model):
    encoder = GlobalEncoder(TINY)
    instance = model.config.former.num_query_tokens * model.config.former.hidden_size
    assert FeatureExtractor("embodiedgpt", encoder, model).blocks == (instance, encoder.dim)
    assert FeatureExtractor("embodiedgpt", encoder, model, pooling="mean").blocks == (
        model.config.former.hidden_size, encoder.dim)  # fmt: skip
    assert FeatureExtractor("r3m", encoder).blocks == (encoder.dim,)
    config = replace(_r3m(), networks=replace(TINY, input_norm="block"))
    scale = EmbodiedGPTPolicy(config).head.net[1].scale
    expected = [encoder.dim**-0.5] * encoder.dim + [config.state_dim**-0.5] * config.state_dim
    torch.testing.assert_close(scale, torch.tensor(expected))
    identity = NetworkConfig().encoder_identity()  # names the caches of z_global: the head's settings do not
    assert replace(NetworkConfig(), input_norm="block", hidden_sizes=(64,)).encoder_identity() == identity
    assert NetworkConfig(resnet_image_size=64).encoder_identity() != identity


def test_global_encoder_random_or_from_a_local_folder(tmp_path):
    torch.manual_seed(0)
    encoder = GlobalEncoder(TINY).eval()
    images = torch.from_numpy(_images()).permute(0, 3, 1, 2)
    features = encoder(images)
    assert features.shape == (2, encoder.dim) == (2, 32) and not encoder.pretrained
    encoder.resnet.save_pretrained(tmp_path / "resnet")
    loaded = GlobalEncoder(NetworkConfig(resnet_path=str(tmp_path / "resnet"), resnet_image_size=32)).eval()
    assert loaded.pretrained
    torch.testing.assert_close(loaded(images), features)
    with pytest.raises(FileNotFoundError, match="not a transformers ResNet folder"):
        GlobalEncoder(NetworkConfig(resnet_path=str(tmp_path / "missing")))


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


def _r3m(**changes) -> EmbodiedGPTPolicyConfig:
    changes.setdefault("networks", replace(TINY, loss="mse"))
    return EmbodiedGPTPolicyConfig("r3m", state_dim=3, action_dim=4, **changes)


def _demos(width: int, count: int = 256, seed: int = 0) -> Demonstrations:
    rng = torch.Generator().manual_seed(seed)
    features, state = torch.randn(count, width, generator=rng), torch.randn(count, 3, generator=rng)
    weights = torch.randn(width + 3, 4, generator=rng)
    action = torch.tanh(torch.cat([features, state], 1) @ weights / math.sqrt(width + 3))
    return Demonstrations(features, state, action, [None], torch.zeros(count, dtype=torch.long))


def _obs(batch: int = 2, state: int = 4) -> dict:
    return {image_key("left"): _images(batch), OBS_STATE: np.zeros((batch, state), np.float32),
            TASK: np.array(["t"] * batch)}  # fmt: skip


def test_behaviour_cloning_fits_and_returns_the_best_evaluated_policy(tmp_path):
    scores = iter([0.2, 0.6, 0.4])
    seen_heads: list[dict] = []

    def evaluate(policy: EmbodiedGPTPolicy) -> float:
        assert not policy.training and not policy.head.training
        seen_heads.append({k: v.clone() for k, v in policy.head.state_dict().items()})
        return next(scores)

    policy = EmbodiedGPTPolicy(_r3m())
    demos = _demos(policy.extractor.dim)
    result = train_policy(policy, demos, BCConfig(steps=600, eval_every=200, batch_size=32), evaluate, progress=False)
    losses = [row["loss"] for row in result.history if "loss" in row]
    assert losses[-1] < losses[0] / 3
    assert (result.best_success, result.best_step, result.final_success) == (0.6, 400, 0.4)
    for key, value in policy.head.state_dict().items():
        torch.testing.assert_close(value, seen_heads[1][key])
    assert not policy.global_encoder.training  # the frozen encoder never left eval mode
    policy.save_pretrained(tmp_path / "policy")
    loaded = EmbodiedGPTPolicy.from_pretrained(tmp_path / "policy")
    assert loaded.config == policy.config and loaded.config.networks.loss == "mse"
    batch = _demos(policy.extractor.dim, 8, seed=1).batch(torch.arange(8))
    torch.testing.assert_close(loaded(batch)[0], policy(batch)[0])
    torch.testing.assert_close(loaded.select_action(_obs(state=3)), policy.select_action(_obs(state=3)))


def test_training_starts_from_the_seeds_head_however_the_policy_was_built():
    demos, config = _demos(32, 64), BCConfig(steps=20, eval_every=20, batch_size=8, seed=3)
    torch.manual_seed(0)
    first = EmbodiedGPTPolicy(_r3m())
    torch.manual_seed(1)
    second = EmbodiedGPTPolicy(_r3m(), extractor=first.extractor)
    assert not torch.equal(first.head.net[-1].weight, second.head.net[-1].weight)
    for policy in (first, second):
        train_policy(policy, demos, config, None, progress=False)
    for key, value in first.head.state_dict().items():
        torch.testing.assert_close(second.head.state_dict()[key], value)
    torch.manual_seed(3)  # the seed's head is the one construction draws right after seeding
    fresh = EmbodiedGPTPolicy(_r3m(), extractor=first.extractor).head
    again = EmbodiedGPTPolicy(_r3m(), extractor=first.extractor).head
    torch.manual_seed(3)
    again.initialise()
    for key, value in fresh.state_dict().items():
        torch.testing.assert_close(again.state_dict()[key], value)


def test_forward_on_raw_observations_equals_forward_on_cached_features(model):
    policy = EmbodiedGPTPolicy(EmbodiedGPTPolicyConfig(state_dim=4, action_dim=3, networks=TINY), model).eval()
    images, state = _images(3), torch.randn(3, 4)
    actions = torch.rand(3, 3) * 2 - 1
    raw = {image_key("left"): images, "text": [PLAN_A] * 3, OBS_STATE: state, ACTION: actions}
    cached = {"observation.features": policy.extractor(images, [PLAN_A] * 3), OBS_STATE: state, ACTION: actions}
    loss, info = policy(raw)
    torch.testing.assert_close(loss, policy(cached)[0])
    assert info == {"loss": pytest.approx(loss.item())}
    expected = policy.head.act(policy.inputs(cached)).numpy()
    np.testing.assert_allclose(policy.act(images, [PLAN_A] * 3, state), expected, rtol=1e-6)
    with pytest.raises(ValueError, match=r"observation\.state has shape"):
        policy.select_action(_obs(state=2))


class CountingExtractor(FeatureExtractor):
    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.planned, self.calls = 0, []

    def texts_for(self, frames, tasks):
        self.calls.append(len(tasks))
        texts = []
        for task in tasks:
            self.planned += 1
            texts.append(f"plan {self.planned} for {task}")
        return texts


def test_the_policy_plans_once_per_episode_or_every_k_steps(model):
    extractor = CountingExtractor("embodiedgpt", GlobalEncoder(TINY), model)
    config = EmbodiedGPTPolicyConfig(state_dim=4, action_dim=4, networks=TINY)
    policy = EmbodiedGPTPolicy(config, extractor=extractor).eval()
    actions = [policy.select_action(_obs()) for _ in range(3)]
    assert (
        actions[0].shape == (2, 4) and extractor.planned == 2 == extractor.calls[0]
    )  # one plan per env, at the first step, together
    policy.reset()
    policy.select_action(_obs())
    assert extractor.planned == 4
    single = {key: value[0] for key, value in _obs().items()}
    assert EmbodiedGPTPolicy(config, extractor=extractor).select_action(single).shape == (4,)
    assert extractor.planned == 5
    replanning = EmbodiedGPTPolicy(replace(config, replan_every=2), extractor=extractor)
    for _ in range(5):
        replanning.select_action(_obs())
    assert extractor.planned == 5 + 2 * 3  # steps 0, 2, 4
    told = EmbodiedGPTPolicy(replace(config, task="open the drawer"), extractor=extractor)
    told.select_action({k: v for k, v in _obs().items() if k != TASK})
    assert told.texts == ["plan 12 for open the drawer", "plan 13 for open the drawer"]
    with pytest.raises(ValueError, match="carries no task text"):
        EmbodiedGPTPolicy(config, extractor=extractor).select_action({k: v for k, v in _obs().items() if k != TASK})
    with pytest.raises(ValueError, match="reads embodiedgpt features, not r3m"):
        EmbodiedGPTPolicy(replace(config, variant="r3m"), extractor=extractor)


def test_fine_tuning_trains_a_copy_of_the_queries_and_leaves_the_model_alone(model, make_model, tmp_path):
    def make_wider_model():
        return make_model(former={"num_query_tokens": 8})

    config = EmbodiedGPTPolicyConfig(state_dim=4, action_dim=4, networks=replace(TINY, loss="mse"), finetune="queries")
    policy = EmbodiedGPTPolicy(config, model)
    images = _images(16)
    observed = policy.extractor.observe(images, [PLAN_A] * 16)
    targets = torch.tanh(torch.randn(16, 4, generator=torch.Generator().manual_seed(0)))
    demos = Demonstrations(
        observed.global_features, torch.zeros(16, 4), targets, [PLAN_A, PLAN_B],
        torch.tensor([0] * 8 + [1] * 8), observed.tokens.half(),
    )  # fmt: skip
    before = model.former.query_tokens.detach().clone()
    assert [n for n, p in policy.instance.named_parameters() if p.requires_grad] == ["former.query_tokens"]
    train_policy(policy, demos, BCConfig(steps=200, eval_every=200, batch_size=8), None, progress=False)
    assert not torch.equal(policy.instance.former.query_tokens, before)
    assert not any(m.training for m in policy.instance.modules())  # the frozen former's dropout stays off
    torch.testing.assert_close(model.former.query_tokens, before)  # the shared model is untouched
    tuned = policy.select_action(_obs())
    frozen = EmbodiedGPTPolicy(replace(config, finetune="none"), extractor=policy.extractor)
    frozen.head.load_state_dict(policy.head.state_dict())
    assert tuned.shape == (2, 4) and not np.allclose(tuned, frozen.select_action(_obs()))
    policy.save_pretrained(tmp_path / "tuned")
    reloaded = EmbodiedGPTPolicy.from_pretrained(tmp_path / "tuned", model)
    np.testing.assert_allclose(reloaded.select_action(_obs()), tuned, rtol=1e-5)
    wider = make_wider_model()
    with pytest.raises(ValueError, match="inputs per step; with this model its inputs are"):
        EmbodiedGPTPolicy.from_pretrained(tmp_path / "tuned", wider)
    with pytest.raises(ValueError, match="has no Embodied-former to fine-tune"):
        EmbodiedGPTPolicy(replace(config, variant="r3m"))
    with_projection = policy.extractor.instance.trainable_copy("queries+projection")
    assert with_projection.projection is None  # this extractor reads z, not z'
    projected = FeatureExtractor("embodiedgpt", GlobalEncoder(TINY), model, projected=True)
    assert projected.dim == model.config.former.num_query_tokens * model.config.language.hidden_size + 32
    trainable = {n for n, p in projected.instance.trainable_copy("queries+projection").named_parameters()
                 if p.requires_grad}  # fmt: skip
    assert trainable == {"former.query_tokens", "projection.weight", "projection.bias"}
    with pytest.raises(ValueError, match="fine-tuning needs a policy with `finetune` set"):
        train_policy(frozen, demos, BCConfig(steps=1), None, progress=False)


def test_a_policy_on_a_random_global_encoder_reloads_with_that_encoder(tmp_path):
    torch.manual_seed(0)
    policy = EmbodiedGPTPolicy(_r3m()).eval()
    policy.save_pretrained(tmp_path / "p")
    expected = policy.select_action(_obs(state=3))
    torch.manual_seed(1)  # another random ResNet: loading must replace its weights with the saved ones
    np.testing.assert_allclose(EmbodiedGPTPolicy.from_pretrained(tmp_path / "p").select_action(_obs(state=3)),
                               expected, rtol=1e-5)  # fmt: skip
    (tmp_path / "without").mkdir()
    (tmp_path / "without" / "config.json").write_text((tmp_path / "p" / "config.json").read_text())
    head_only = {k: v for k, v in load_file(str(tmp_path / "p" / "model.safetensors")).items() if k.startswith("head.")}
    save_file(head_only, str(tmp_path / "without" / "model.safetensors"))
    with pytest.raises(ValueError, match="random global encoder was not saved"):
        EmbodiedGPTPolicy.from_pretrained(tmp_path / "without")
    with pytest.raises(FileNotFoundError, match=r"is not a saved policy: config\.json is missing"):
        EmbodiedGPTPolicy.from_pretrained(tmp_path)
    with pytest.raises(ValueError, match="needs an EmbodiedGPT model folder"):
        EmbodiedGPTPolicy(EmbodiedGPTPolicyConfig())


def test_a_policy_saved_before_input_norm_existed_loads_with_r3ms_batchnorm(tmp_path):
    torch.manual_seed(0)
    policy = EmbodiedGPTPolicy(_r3m(networks=replace(TINY, loss="mse", input_norm="batchnorm"))).eval()
    policy.save_pretrained(tmp_path / "p")
    config = json.loads((tmp_path / "p" / "config.json").read_text())
    del config["networks"]["input_norm"]  # as policies were saved before the setting
    (tmp_path / "p" / "config.json").write_text(json.dumps(config))
    loaded = EmbodiedGPTPolicy.from_pretrained(tmp_path / "p")
    assert loaded.config.networks.input_norm == "batchnorm"
    np.testing.assert_allclose(loaded.select_action(_obs(state=3)), policy.select_action(_obs(state=3)), rtol=1e-5)


def test_a_reset_planned_again_reuses_its_greedy_plan(model, monkeypatch):
    import embodiedgpt.control.features as features
    from embodiedgpt.inference import Reply

    replies: list[str] = []
    questions: list[str] = []
    batches: list[int] = []
    prepare = features.prepare_inputs

    def prepare_inputs(processor, conversation, visual):
        questions.append(conversation[-1].content)
        return prepare(processor, conversation, visual)

    def generate_batch(model, prepared, options):
        batches.append(len(prepared))
        replies.extend([f"plan {len(replies) + i}" for i in range(len(prepared))])
        return [Reply(text, 1, 1, False) for text in replies[-len(prepared) :]]

    monkeypatch.setattr(features, "prepare_inputs", prepare_inputs)
    monkeypatch.setattr(features, "generate_batch", generate_batch)
    extractor = FeatureExtractor("embodiedgpt", GlobalEncoder(TINY), model)
    frame, other = _obs()[image_key("left")]
    assert extractor.plan(frame, "open the drawer") == "plan 0"
    assert extractor.plan(frame.copy(), "open the drawer") == "plan 0"  # same pixels: remembered
    assert extractor.plan(other, "open the drawer") == "plan 1"
    assert extractor.plan(frame, "press the button") == "plan 2"  # the task is part of the key
    assert len(replies) == 3 and batches == [1, 1, 1]
    assert questions[0] == plan_prompt("open the drawer") and questions[0].startswith(COT_PRETRAIN_PROMPT)
    assert questions[0].endswith("\nTask: open the drawer")  # Listing 1, then the task an image does not show
    frames = [np.full_like(frame, i) for i in range(features.PLAN_BATCH + 2)]
    plans = extractor.plans([*frames, frames[0], frame], ["open the drawer"] * (len(frames) + 2))
    assert batches[3:] == [features.PLAN_BATCH, 2]  # the new ones together, each once, PLAN_BATCH at a time
    assert plans == [f"plan {3 + i}" for i in range(len(frames))] + ["plan 3", "plan 0"]
    with pytest.raises(ValueError, match="2 observations for 1 tasks"):
        extractor.plans([frame, other], ["open the drawer"])


def test_plans_generated_together_equal_plans_generated_one_at_a_time(model, open_gates):
    open_gates(model)  # the visual prompts reach the LLM through the adapter too: plans differ by image
    images = _images(5, seed=3)
    tasks = ["open the drawer", "open the drawer", "press the button", "open the drawer", "press the button"]
    together = FeatureExtractor("embodiedgpt", GlobalEncoder(TINY), model, plan_tokens=12).plans(list(images), tasks)
    alone = FeatureExtractor("embodiedgpt", GlobalEncoder(TINY), model, plan_tokens=12)
    assert together == [alone.plan(image, task) for image, task in zip(images, tasks, strict=True)]
    assert len(set(together)) > 1  # the random model's plans differ by image and task: the rows were not mixed up


def test_rows_marked_inactive_are_neither_planned_nor_encoded_and_the_others_act_as_alone(model):
    extractor = CountingExtractor("embodiedgpt", GlobalEncoder(TINY), model)
    config = EmbodiedGPTPolicyConfig(state_dim=4, action_dim=4, networks=TINY)
    policy = EmbodiedGPTPolicy(config, extractor=extractor).eval()
    obs = _obs(batch=3)
    masked = policy.select_action(obs | {ACTIVE: np.array([True, False, True])})
    assert extractor.planned == 2 and policy.texts[1] is None  # no plan for the row out of its episode
    np.testing.assert_array_equal(masked[1], np.zeros(4))
    alone = policy.act(obs[image_key("left")][[0, 2]], [policy.texts[0], policy.texts[2]], torch.zeros(2, 4))
    np.testing.assert_allclose(masked[[0, 2]], alone, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"active has shape \(2,\); expected \(3,\), one flag per row"):
        policy.select_action(obs | {ACTIVE: np.array([True, False])})


def test_a_policys_device_is_checked_where_it_is_named_and_where_it_runs(tmp_path):
    with pytest.raises(ValueError, match="device must be 'cpu', 'cuda' or 'cuda:N', got 'gpu'"):
        _r3m(device="gpu")
    assert _r3m(device="cuda:1").device == "cuda:1"  # a config may be written for another machine
    with pytest.raises(ValueError, match="policy device 'mps': expected 'cpu', 'cuda' or 'cuda:N'"):
        usable_device("mps", "policy device")
    assert usable_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="policy device 'cuda': torch sees no CUDA device on this machine"):
            EmbodiedGPTPolicy(_r3m(device="cuda"))
    torch.manual_seed(0)
    policy = EmbodiedGPTPolicy(_r3m()).eval()
    policy.save_pretrained(tmp_path / "p")
    saved = json.loads((tmp_path / "p" / "config.json").read_text())
    (tmp_path / "p" / "config.json").write_text(json.dumps(saved | {"device": "cuda:7"}))  # trained on a GPU box
    here = EmbodiedGPTPolicy.from_pretrained(tmp_path / "p", device="cpu")
    assert here.config.device == "cpu" and here.device == torch.device("cpu")
    np.testing.assert_allclose(here.select_action(_obs(state=3)), policy.select_action(_obs(state=3)), rtol=1e-5)
    policy.extractor.device = torch.device("cuda", 0)  # as if built for a GPU (nothing is moved by this)
    with pytest.raises(ValueError, match="the extractor runs on cuda:0, the policy on cpu: one device"):
        EmbodiedGPTPolicy(_r3m(), extractor=policy.extractor)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (benchmarks/gpu_check.sh runs it)")
def test_a_policy_on_a_gpu_acts_and_trains_as_on_the_cpu(model, make_model):
    config = EmbodiedGPTPolicyConfig(state_dim=4, action_dim=4, networks=replace(TINY, loss="mse"), finetune="queries")
    torch.manual_seed(0)
    on_cpu = EmbodiedGPTPolicy(config, model)
    on_gpu = EmbodiedGPTPolicy(replace(config, device="cuda"), make_model())
    on_gpu.head.load_state_dict(on_cpu.head.state_dict())
    on_gpu.global_encoder.load_state_dict(on_cpu.global_encoder.state_dict())
    assert {p.device.type for p in on_gpu.parameters()} == {"cuda"}
    actions = on_gpu.select_action(_obs())
    assert isinstance(actions, np.ndarray)
    np.testing.assert_allclose(actions, on_cpu.select_action(_obs()), atol=2e-3)
    observed = on_cpu.extractor.observe(_images(16), [PLAN_A] * 16)  # on the CPU, as cached demonstrations are
    targets = torch.tanh(torch.randn(16, 4, generator=torch.Generator().manual_seed(0)))
    demos = Demonstrations(observed.global_features, torch.zeros(16, 4), targets, [PLAN_A, PLAN_B],
                           torch.tensor([0] * 8 + [1] * 8), observed.tokens.half())  # fmt: skip
    result = train_policy(on_gpu, demos, BCConfig(steps=50, eval_every=50, batch_size=8), None, progress=False)
    losses = [row["loss"] for row in result.history if "loss" in row]
    assert losses[-1] < losses[0]
