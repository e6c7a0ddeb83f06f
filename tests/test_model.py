import pytest
import torch

from embodiedgpt import EmbodiedGPTForConditionalGeneration

PROMPTS = ["Describe this image.", "What is on the table?"]


def image_inputs(processor, batch=2, seed=0):
    generator = torch.Generator().manual_seed(seed)
    images = [torch.rand(3, 40, 40, generator=generator) for _ in range(batch)]
    return processor(PROMPTS[:batch], images=images)


def training_inputs(processor, modality="image"):
    conversation = [
        {"role": "human", "content": "Watch this and plan."},
        {"role": "assistant", "content": "Plan: grasp the handle Actions: 1. grasp(handle)"},
    ]
    visual = torch.rand(8, 3, 32, 32) if modality == "video" else torch.rand(3, 32, 32)
    key = "videos" if modality == "video" else "images"
    return processor([conversation], add_generation_prompt=False, **{key: [visual]})


@pytest.mark.parametrize("modality", ["image", "video"])
def test_forward_shapes_and_loss(model, processor, modality):
    inputs = training_inputs(processor, modality)
    expected_tokens = 17 if modality == "image" else 68
    assert model.encode_visual(inputs["pixel_values"]).shape == (1, expected_tokens, 32)
    assert model.visual_prompts(inputs["pixel_values"]).shape == (1, 4, 32)
    out = model(**inputs)
    assert out.logits.shape == (*inputs["input_ids"].shape, 512)
    assert torch.isfinite(out.loss) and out.loss > 0


def test_gradients_reach_only_the_trainable_parameters(model, processor, open_gates):
    open_gates(model)
    model.train()
    model(**training_inputs(processor)).loss.backward()
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    with_grad = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert with_grad <= trainable
    assert any(n.startswith("former.") for n in with_grad)
    assert {"former.query_tokens", "language_projection.weight", "adapter.prompts", "adapter.gates"} <= with_grad
    assert not any(n.startswith(("vision.", "language_model.")) for n in trainable)


def test_visual_prompts_are_scattered_into_the_placeholders(model, processor):
    inputs = image_inputs(processor)
    prompts = model.visual_prompts(inputs["pixel_values"], inputs["former_input_ids"], inputs["former_attention_mask"])
    embeds = model.embed_inputs(inputs["input_ids"], prompts)
    mask = inputs["input_ids"] == model.config.image_token_id
    torch.testing.assert_close(embeds[mask].view(2, 4, -1), prompts)
    text_embeds = model.language_model.get_input_embeddings()(inputs["input_ids"])
    torch.testing.assert_close(embeds[~mask], text_embeds[~mask])


def test_prompts_of_some_rows_go_to_their_rows_in_order(model, processor):
    """`rows` names each prompt's row (here out of batch order), a text-only row keeps its embeddings, and each
    prompt's gradient is the gradient at its own placeholders."""
    ids = image_inputs(processor)["input_ids"]
    mask = ids == model.config.image_token_id
    text_only = ids[0].masked_fill(mask[0], 7)
    batch = torch.stack([ids[0], text_only, ids[1]])
    prompts = torch.randn(2, 4, model.config.language.hidden_size, requires_grad=True)
    embeds = model.embed_inputs(batch, prompts, rows=torch.tensor([2, 0]))
    placed = batch == model.config.image_token_id
    torch.testing.assert_close(embeds[2][placed[2]], prompts[0].detach())
    torch.testing.assert_close(embeds[0][placed[0]], prompts[1].detach())
    text_embeds = model.language_model.get_input_embeddings()(batch)
    torch.testing.assert_close(embeds[~placed], text_embeds[~placed])
    weights = torch.randn_like(embeds)
    (embeds * weights).sum().backward()
    torch.testing.assert_close(prompts.grad, torch.stack([weights[2][placed[2]], weights[0][placed[0]]]))


def test_placeholder_count_mismatch_raises(model, processor):
    inputs = image_inputs(processor)
    ids = inputs["input_ids"].clone()
    ids[0, ids[0].tolist().index(model.config.image_token_id)] = 7
    with pytest.raises(ValueError, match="sample 0 has 3 visual placeholder tokens but 4 were expected"):
        model(input_ids=ids, pixel_values=inputs["pixel_values"])
    with pytest.raises(ValueError, match="no pixel_values given"):
        model(input_ids=inputs["input_ids"])
    with pytest.raises(ValueError, match="2 visual inputs for a batch of 1"):
        model(input_ids=inputs["input_ids"][:1], pixel_values=inputs["pixel_values"])
    with pytest.raises(ValueError, match=r"input_ids must lie in \[0, 512\)"):
        model(input_ids=torch.tensor([[600]]))


def test_labels_at_placeholders_never_count(model, processor):
    inputs = training_inputs(processor)
    out = model(**inputs)
    leaky = inputs["labels"].clone()
    mask = inputs["input_ids"] == model.config.image_token_id
    leaky[mask] = inputs["input_ids"][mask]  # pretend the placeholders were labelled
    assert torch.equal(model(**{**inputs, "labels": leaky}).loss, out.loss)


def test_greedy_generation_is_deterministic_and_equal_with_and_without_cache(model, processor, open_gates):
    open_gates(model)
    inputs = image_inputs(processor)
    first = model.generate(**inputs, max_new_tokens=12)
    again = model.generate(**inputs, max_new_tokens=12)
    uncached = model.generate(**inputs, max_new_tokens=12, use_cache=False)
    assert first.shape[0] == 2 and 1 <= first.shape[1] <= 12
    assert torch.equal(first, again)
    assert torch.equal(first, uncached)


def test_batched_generation_matches_single_generation(model, processor, open_gates):
    open_gates(model)
    batched = model.generate(**image_inputs(processor), max_new_tokens=8)
    single = model.generate(**image_inputs(processor, batch=1), max_new_tokens=8)
    assert torch.equal(batched[0, : single.shape[1]], single[0])


def test_sampling_is_reproducible_under_a_seed(model, processor, open_gates):
    open_gates(model)
    inputs = image_inputs(processor)
    kwargs = {"max_new_tokens": 10, "do_sample": True, "temperature": 1.5, "top_p": 0.95}
    a = model.generate(**inputs, seed=3, **kwargs)
    b = model.generate(**inputs, seed=3, **kwargs)
    others = [model.generate(**inputs, seed=s, **kwargs) for s in range(4, 8)]
    assert torch.equal(a, b)
    assert any(o.shape != a.shape or not torch.equal(o, a) for o in others)
    with pytest.raises(ValueError, match="temperature must be > 0"):
        model.generate(**inputs, do_sample=True, temperature=0.0)


def test_stop_strings_end_generation(model, processor):
    inputs = image_inputs(processor, batch=1)
    free = model.generate(**inputs, max_new_tokens=20)
    text = processor.tokenizer.decode(free[0])
    assert len(text) > 2
    stop = text[1:3]
    stopped = model.generate(**inputs, max_new_tokens=20, stop_strings=[stop])
    assert stopped.shape[1] <= free.shape[1]
    assert stop in processor.tokenizer.decode(stopped[0])


def test_save_and_load_round_trip_gives_identical_outputs(model, processor, open_gates, tmp_path):
    open_gates(model)
    inputs = image_inputs(processor)
    model.save_pretrained(tmp_path)
    loaded = EmbodiedGPTForConditionalGeneration.from_pretrained(tmp_path)
    assert loaded.config == model.config
    assert set(loaded.state_dict()) == set(model.state_dict())
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    assert torch.equal(loaded(**inputs).logits, model(**inputs).logits)
    assert torch.equal(loaded.generate(**inputs, max_new_tokens=6), model.generate(**inputs, max_new_tokens=6))
    assert loaded.processor is not None
    assert loaded.processor.tokenizer.get_vocab() == processor.tokenizer.get_vocab()


def test_from_pretrained_errors(model, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"config\.json is missing"):
        EmbodiedGPTForConditionalGeneration.from_pretrained(tmp_path)
    model.save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"truncated")
    with pytest.raises(ValueError, match="cannot read"):
        EmbodiedGPTForConditionalGeneration.from_pretrained(tmp_path)


def test_load_state_reports_missing_and_mismatched_tensors(model):
    state = model.state_dict()
    state.pop("language_projection.bias")
    state["former.query_tokens"] = torch.zeros(1, 5, 32)
    with pytest.raises(ValueError, match=r"language_projection.bias.*former.query_tokens: \(1, 5, 32\)"):
        model.load_state(state, source="test")


def test_instance_features_depend_on_the_plan(model):
    pixels = torch.randn(2, 8, 3, 32, 32)
    tokens = model.encode_visual(pixels)
    a = model.instance_features(tokens, ["open the drawer", "open the drawer"])
    b = model.instance_features(tokens, ["press the button", "press the button"])
    assert a.shape == (2, 4, 32)
    assert not torch.allclose(a, b)
    torch.testing.assert_close(model.instance_features(pixels, "open the drawer")[:1], a[:1])
    torch.testing.assert_close(model.instance_features(tokens), model.query(tokens))
    with pytest.raises(ValueError, match="plan_text is empty"):
        model.instance_features(tokens, "  ")
    with pytest.raises(ValueError, match="visual tokens have width 7"):
        model.instance_features(torch.randn(1, 5, 7))


def test_instance_features_need_a_processor(make_model):
    bare = make_model()
    bare.processor = None
    with pytest.raises(ValueError, match="needs a processor"):
        bare.instance_features(torch.randn(1, 17, 32), "open the drawer")
