"""Converters: tiny public-layout checkpoints convert, and our modules then compute what transformers' modules
(or an independent re-computation of the release's forward) compute on the same inputs."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F

from checkpoint_sources import RELEASE_TOKENS, blip2, instructblip, llama, release
from embodiedgpt.convert import ConversionError, convert, from_instructblip, write
from embodiedgpt.convert.blip2 import release_cls_layers
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.training.stages import apply_stage

ATOL = 1e-5


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("sources")
    return {
        "instructblip": (root / "instructblip", instructblip(root / "instructblip")),
        "blip2": (root / "blip2", blip2(root / "blip2")),
        "llama": (root / "llama", llama(root / "llama")),
        "release": (root / "release", release(root / "release")),
    }


def image_batch():
    return torch.randn(2, 3, 28, 28, generator=torch.Generator().manual_seed(3))


def test_instructblip_vision_former_and_projection_match_transformers(sources):
    directory, reference = sources["instructblip"]
    converted = convert("instructblip", directory)
    assert converted.report.complete and not converted.report.ignored
    model = converted.model
    pixels = image_batch()
    with torch.no_grad():
        image_embeds = reference.vision_model(pixel_values=pixels).last_hidden_state
        torch.testing.assert_close(model.encode_visual(pixels), image_embeds, atol=ATOL, rtol=ATOL)

        text = model.processor.encode_former_text(["pick up the red cup", "open the drawer"])
        ids, mask = text["former_input_ids"], text["former_attention_mask"]
        queries = reference.query_tokens.expand(2, -1, -1)
        expected = reference.qformer(
            input_ids=ids,
            attention_mask=torch.cat([torch.ones(2, 4, dtype=mask.dtype), mask], dim=1),
            query_embeds=queries,
            encoder_hidden_states=image_embeds,
        ).last_hidden_state[:, :4]
        torch.testing.assert_close(model.query(pixels, ids, mask), expected, atol=ATOL, rtol=ATOL)
        torch.testing.assert_close(
            model.visual_prompts(pixels, ids, mask), reference.language_projection(expected), atol=ATOL, rtol=ATOL
        )


def test_instructblip_language_model_keeps_its_logits_and_rows(sources):
    directory, reference = sources["instructblip"]
    model = convert("instructblip", directory).model
    old_vocab = reference.config.text_config.vocab_size
    assert model.config.language.vocab_size == old_vocab + 2  # <image>, <video> appended
    assert (model.config.image_token_id, model.config.video_token_id) == (old_vocab, old_vocab + 1)
    ours = model.language_model.get_input_embeddings().weight
    theirs = reference.language_model.get_input_embeddings().weight
    torch.testing.assert_close(ours[:old_vocab], theirs)  # existing rows undisturbed
    torch.testing.assert_close(ours[old_vocab:], theirs.mean(0, keepdim=True).expand(2, -1))
    ids = torch.randint(0, old_vocab, (2, 9), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = reference.language_model(input_ids=ids).logits
        got = model.language_model(input_ids=ids).logits  # the adapter is attached, at zero gates
    torch.testing.assert_close(got[..., :old_vocab], expected, atol=ATOL, rtol=ATOL)


def test_blip2_former_reads_pixels_alone_like_transformers(sources):
    directory, reference = sources["blip2"]
    converted = convert("blip2", directory)
    model = converted.model
    assert not model.config.former.text_input
    assert converted.report.complete
    pixels = image_batch()
    with torch.no_grad():
        image_embeds = reference.vision_model(pixel_values=pixels).last_hidden_state
        expected = reference.qformer(
            query_embeds=reference.query_tokens.expand(2, -1, -1), encoder_hidden_states=image_embeds
        ).last_hidden_state
        text = model.processor.encode_former_text(["open the drawer", "a robot"])
        torch.testing.assert_close(model.query(pixels), expected, atol=ATOL, rtol=ATOL)
        with_text = model.query(pixels, text["former_input_ids"], text["former_attention_mask"])
        torch.testing.assert_close(with_text, expected, atol=ATOL, rtol=ATOL)  # text is not read
    with pytest.raises(ValueError, match="reads no text"):
        model.instance_features(pixels, "open the drawer")
    layer = model.former.qformer.encoder.layer[0]
    torch.testing.assert_close(layer.intermediate.dense.weight, layer.intermediate_query.dense.weight)


def test_llm_from_another_folder_replaces_the_source_llm(sources, tmp_path):
    directory, _ = sources["instructblip"]
    llm_dir, reference_llm = sources["llama"]
    converted = convert("instructblip", directory, llm=llm_dir)
    ignored = converted.report.ignored
    assert ignored and all(k.startswith("language_model.") for k in ignored)
    ids = torch.randint(0, reference_llm.config.vocab_size, (1, 7), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        expected = reference_llm(input_ids=ids).logits
        got = converted.model.language_model(input_ids=ids).logits[..., : reference_llm.config.vocab_size]
    torch.testing.assert_close(got, expected, atol=ATOL, rtol=ATOL)

    wide = tmp_path / "wide-llama"
    llama(wide, hidden_size=48)
    other = convert("instructblip", directory, llm=wide)
    assert "language_projection.weight" in other.report.ignored
    assert "language_projection.weight" in other.report.initialised
    assert other.model.language_projection.weight.shape == (48, 24)


def release_forward(state, pixels):
    """The release's visual path recomputed from its tensors (BLIP-2 modules for the ViT and Q-Former)."""
    from transformers import Blip2Config, Blip2ForConditionalGeneration

    from checkpoint_sources import QFORMER, VISION, text_config

    reference = (
        Blip2ForConditionalGeneration(
            Blip2Config(
                vision_config={**VISION, "layer_norm_eps": 1e-5},
                qformer_config=QFORMER,
                text_config=text_config(state["language_model.model.embed_tokens.weight"].shape[0]),
                num_query_tokens=4,
            )
        )
        .float()
        .eval()
    )
    reference.load_state_dict({k: v.float() for k, v in state.items() if k in reference.state_dict()})
    s = {k: v.float() for k, v in state.items()}
    vision = reference.vision_model
    if pixels.dim() == 5:  # joint video embedding: one CLS, time-major patches, 1 + T'P positions
        patches = (
            F.conv3d(
                pixels.transpose(1, 2),
                s["vision_model.video_embeddings.patch_embedding.weight"],
                s["vision_model.video_embeddings.patch_embedding.bias"],
                stride=(2, 14, 14),
            )
            .flatten(2)
            .transpose(1, 2)
        )
        cls = s["vision_model.video_embeddings.class_embedding"].expand(pixels.shape[0], 1, -1)
        hidden = torch.cat([cls, patches], dim=1) + s["vision_model.video_embeddings.position_embedding"]
    else:
        hidden = vision.embeddings(pixels)
    states = [hidden]
    for layer in vision.encoder.layers:
        hidden = layer(hidden)
        states.append(hidden)
    image_embeds = vision.post_layernorm(hidden)
    cls_tokens = []
    for n, index in enumerate(release_cls_layers(len(vision.encoder.layers))):
        cls_tokens.append(
            F.layer_norm(states[index][:, 0], (32,), s[f"layer_norms.{n}.weight"], s[f"layer_norms.{n}.bias"], eps=1e-5)
        )
    levels = torch.stack(cls_tokens, dim=1)
    levels = F.silu(F.linear(levels, s["vision_adapter.fc1.weight"], s["vision_adapter.fc1.bias"]))
    levels = F.linear(levels, s["vision_adapter.fc2.weight"], s["vision_adapter.fc2.bias"])
    levels = F.layer_norm(
        levels, (24,), s["vision_adapter.layernorm.weight"], s["vision_adapter.layernorm.bias"], eps=1e-5
    )
    queries = reference.qformer(
        query_embeds=reference.query_tokens.expand(pixels.shape[0], -1, -1), encoder_hidden_states=image_embeds
    ).last_hidden_state
    return reference.language_projection(torch.cat([levels, queries], dim=1))


@pytest.mark.parametrize("modality", ["image", "video"])
def test_release_layout_converts_and_matches_its_own_forward(sources, modality):
    directory, state = sources["release"]
    converted = convert("release", directory)
    model = converted.model
    report = converted.report
    assert report.complete and len(report.mapped) > 100
    assert model.config.vision.video_embedding == "joint"
    assert model.config.vision.cls_layers == [0, 1, 2, 3]  # range((L+1)//4 - 1, L+1, (L+1)//4) for L = 3
    assert model.config.num_visual_prompts == 8 and model.processor.num_query_tokens == 8
    assert model.config.vision.dtype == "float16" and model.config.language.dtype == "float16"
    for token in RELEASE_TOKENS:  # the release's added tokens keep their ids
        assert token in model.processor.tokenizer.get_vocab()
    pixels = image_batch() if modality == "image" else torch.randn(2, 8, 3, 28, 28)
    model.vision.float()
    with torch.no_grad():
        got = model.visual_prompts(pixels).float()
        expected = release_forward(state, pixels)
    torch.testing.assert_close(got, expected, atol=1e-3, rtol=1e-3)


def test_release_model_generates_and_trains_its_cls_prompts_in_stage_1(sources):
    directory, _ = sources["release"]
    model = convert("release", directory).model.float()
    from embodiedgpt.inference import GenerationOptions, Visual, respond

    reply = respond(
        model,
        [{"role": "human", "content": "What is on the table?"}],
        Visual(torch.randn(1, 3, 28, 28), "image"),
        GenerationOptions(max_new_tokens=4),
    )
    assert isinstance(reply, str)
    trained = apply_stage(model, 1)
    assert any(n.startswith("level_tokens.") for n in trained)


def test_written_folder_reloads_to_the_same_outputs(sources, tmp_path):
    directory, _ = sources["instructblip"]
    converted = convert("instructblip", directory)
    out = write(converted, tmp_path / "converted")
    report = json.loads((out / "conversion.json").read_text())
    assert report["source_type"] == "InstructBLIP" and not report["missing"]
    reloaded = EmbodiedGPTForConditionalGeneration.from_pretrained(out)
    pixels = image_batch()
    with torch.no_grad():
        torch.testing.assert_close(reloaded.visual_prompts(pixels), converted.model.visual_prompts(pixels))
    with pytest.raises(FileExistsError, match="exists"):
        write(converted, out)


def test_incomplete_sources_are_refused_with_the_tensor_names(sources, tmp_path):
    from safetensors.torch import load_file, save_file

    directory, _ = sources["instructblip"]
    broken = tmp_path / "broken"
    broken.mkdir()
    for file in directory.rglob("*"):
        if file.is_file() and file.suffix != ".safetensors":
            target = broken / file.relative_to(directory)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(file.read_bytes())
    state = load_file(str(directory / "model.safetensors"))
    del state["qformer.encoder.layer.0.attention.attention.query.weight"]
    state["qformer.encoder.layer.1.output.dense.bias"] = torch.zeros(5)
    state["extra.head.weight"] = torch.zeros(2)
    save_file(state, str(broken / "model.safetensors"))
    with pytest.raises(ConversionError) as error:
        convert("instructblip", broken)
    message = str(error.value)
    assert "former.qformer.encoder.layer.0.attention.attention.query.weight" in message
    assert "extra.head.weight" in message
    assert "qformer.encoder.layer.1.output.dense.bias: (5,) vs ours (24,)" in message
    partial = convert("instructblip", broken, allow_partial=True).report
    assert partial.missing == ["former.qformer.encoder.layer.0.attention.attention.query.weight"]
    assert len(partial.mismatched) == 1 and partial.unexpected == ["extra.head.weight"]


def test_bad_folders_get_a_clear_error_each(sources, tmp_path):
    directory, _ = sources["release"]
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.json").write_text(json.dumps({"model_type": "instructblip"}))
    with pytest.raises(FileNotFoundError, match="holds no weights"):
        convert("instructblip", empty)
    with pytest.raises(ValueError, match="type 'husky'; expected 'instructblip'"):
        convert("instructblip", directory)
    with pytest.raises(FileNotFoundError, match=r"no config\.json"):
        convert("release", tmp_path)

    truncated = tmp_path / "truncated"
    truncated.mkdir()
    for file in directory.iterdir():
        if file.is_file():
            (truncated / file.name).write_bytes(file.read_bytes())
    shard = truncated / "pytorch_model-00002-of-00003.bin"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"pytorch_model-00002-of-00003\.bin.*truncated or corrupt"):
        convert("release", truncated)
    shard.unlink()
    with pytest.raises(FileNotFoundError, match=r"shards that are missing.*00002"):
        convert("release", truncated)
    with pytest.raises(ValueError, match="unknown converter"):
        convert("minigpt4", directory)


def test_from_instructblip_and_the_convert_command(sources, tmp_path, capsys):
    from embodiedgpt.cli import main

    directory, _ = sources["instructblip"]
    llm_dir, _ = sources["llama"]
    model = from_instructblip(directory, llm=llm_dir)
    assert model.conversion_report is not None and model.conversion_report.complete
    out = tmp_path / "cli"
    assert main(["convert", "instructblip", str(directory), str(out), "--llm", str(llm_dir)]) == 0
    printed = capsys.readouterr().out
    assert "| mapped from InstructBLIP | 122 |" in printed and (out / "model.safetensors").is_file()
    assert main(["convert", "instructblip", str(directory), str(out)]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    release_dir, _ = sources["release"]
    assert main(["convert", "blip2", str(release_dir), str(tmp_path / "wrong")]) == 2
    assert "type 'husky'; expected 'blip-2'" in capsys.readouterr().err
    assert not (tmp_path / "wrong").exists()
