import json

import pytest
import torch

from embodiedgpt import EmbodiedGPTConfig, EmbodiedGPTForConditionalGeneration
from embodiedgpt.models.summary import parameter_table


def test_presets_build_and_round_trip_through_json(tmp_path):
    for name in ("tiny", "demo", "paper"):
        config = EmbodiedGPTConfig.from_preset(name)
        config.save(tmp_path / f"{name}.json")
        assert EmbodiedGPTConfig.load(tmp_path / f"{name}.json") == config


def test_paper_preset_has_the_papers_sizes():
    c = EmbodiedGPTConfig.from_preset("paper")
    assert (c.vision.hidden_size, c.vision.num_hidden_layers, c.vision.num_attention_heads) == (1408, 39, 16)
    assert (c.vision.intermediate_size, c.vision.image_size, c.vision.patch_size) == (6144, 224, 14)
    assert (c.former.hidden_size, c.former.num_hidden_layers, c.former.num_query_tokens) == (768, 12, 32)
    assert c.former.cross_attention_frequency == 2
    assert (c.language.hidden_size, c.language.num_hidden_layers) == (4096, 32)
    assert c.adapter.enabled and c.max_length == 256


def test_paper_preset_builds_on_meta_device_with_expected_counts():
    config = EmbodiedGPTConfig.from_preset("paper")
    with torch.device("meta"):
        model = EmbodiedGPTForConditionalGeneration(config, load_pretrained_llm=False)
    counts = model.parameter_counts()
    # LLaMA-7B with two added rows in the embeddings and the head: 6 738 415 616 + 2 * 2 * 4096.
    assert counts["language_model"]["total"] == 6_738_415_616 + 4 * 4096
    # Adapter: 30 layers x 10 prompts x 4096 + 30 x 32 gates.
    assert counts["adapter"]["total"] == 30 * 10 * 4096 + 30 * 32
    # ViT-g/14 in the BLIP-2 layout: about 0.99 B parameters.
    assert 0.98e9 < counts["vision"]["total"] < 0.99e9
    assert counts["vision"]["trainable"] == 0 and counts["language_model"]["trainable"] == 0
    assert "| **total** |" in parameter_table(config)


def test_overrides_nested_and_dotted():
    c = EmbodiedGPTConfig.from_preset("tiny", vision={"hidden_size": 64}, max_length=128)
    assert c.vision.hidden_size == 64 and c.max_length == 128
    d = c.with_overrides({"former.num_query_tokens": 8})
    assert d.former.num_query_tokens == 8 and c.former.num_query_tokens == 4


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: EmbodiedGPTConfig.from_preset("huge"), "unknown preset"),
        (lambda: EmbodiedGPTConfig.from_preset("tiny", vision={"hiden_size": 3}), "hiden_size"),
        (lambda: EmbodiedGPTConfig.from_preset("tiny", colour="red"), "colour"),
        (lambda: EmbodiedGPTConfig.from_preset("tiny").with_overrides({"vision.nope": 1}), "vision.nope"),
        (lambda: EmbodiedGPTConfig.from_preset("tiny", vision={"num_frames": 7}), "num_frames"),
        (lambda: EmbodiedGPTConfig.from_preset("tiny", vision={"dtype": "float8"}), "vision.dtype"),
        (lambda: EmbodiedGPTConfig.from_preset("tiny", adapter={"num_layers": 9}), "adapter.num_layers"),
        (lambda: EmbodiedGPTConfig.from_preset("tiny", image_token_id=9999), "image_token_id"),
    ],
)
def test_bad_config_values_name_the_field(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_load_rejects_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="config file not found"):
        EmbodiedGPTConfig.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        EmbodiedGPTConfig.load(tmp_path / "bad.json")
    (tmp_path / "extra.json").write_text(json.dumps({"vision": {}, "wings": 2}))
    with pytest.raises(ValueError, match="wings"):
        EmbodiedGPTConfig.load(tmp_path / "extra.json")
