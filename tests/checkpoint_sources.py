"""Tiny public-layout checkpoints for the converter tests: InstructBLIP and BLIP-2 built and saved with
transformers' own classes, a LLaMA folder, and the paper's release layout ("husky") written shard by shard."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    Blip2Config,
    Blip2ForConditionalGeneration,
    InstructBlipConfig,
    InstructBlipForConditionalGeneration,
    LlamaConfig,
    LlamaForCausalLM,
    PreTrainedTokenizerFast,
)

from embodiedgpt.processing.tokenizers import train_tokenizer

VISION = {
    "hidden_size": 32,
    "intermediate_size": 64,
    "num_hidden_layers": 3,
    "num_attention_heads": 4,
    "image_size": 28,
    "patch_size": 14,
}
QFORMER = {"hidden_size": 24, "num_hidden_layers": 2, "num_attention_heads": 4, "intermediate_size": 48}
CORPUS = ["pick up the red cup and put it in the sink", "open the drawer", "a robot arm above a table"] * 20
RELEASE_TOKENS = ["<human>", "<bot>", "<img>", "</img>", "<vid>", "</vid>"]


def llama_tokenizer(extra: list[str] = ()) -> PreTrainedTokenizerFast:
    """A LLaMA-like tokenizer: <unk> <s> </s>, no pad and no visual tokens (those the converter adds)."""
    tokenizer = Tokenizer(models.BPE(unk_token="<unk>"))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=300,
        special_tokens=["<unk>", "<s>", "</s>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tokenizer.train_from_iterator(CORPUS, trainer=trainer)
    wrapped = PreTrainedTokenizerFast(tokenizer_object=tokenizer, bos_token="<s>", eos_token="</s>", unk_token="<unk>")
    if extra:
        wrapped.add_tokens(list(extra), special_tokens=True)
    return wrapped


def text_config(vocab_size: int, hidden_size: int = 40) -> dict:
    return {
        "model_type": "llama",
        "hidden_size": hidden_size,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "vocab_size": vocab_size,
        "max_position_embeddings": 256,
    }


def _save_tokenizers(directory: Path, llm: PreTrainedTokenizerFast, qformer_vocab: int | None) -> None:
    llm.save_pretrained(directory)
    if qformer_vocab is not None:
        train_tokenizer(CORPUS, qformer_vocab).save_pretrained(directory / "qformer_tokenizer")


def instructblip(directory: Path, seed: int = 0) -> InstructBlipForConditionalGeneration:
    torch.manual_seed(seed)
    tokenizer = llama_tokenizer()
    config = InstructBlipConfig(
        vision_config=VISION,
        qformer_config={**QFORMER, "vocab_size": 300},
        text_config=text_config(len(tokenizer)),
        num_query_tokens=4,
    )
    model = InstructBlipForConditionalGeneration(config).eval()
    _randomise(model)
    model.save_pretrained(directory)
    _save_tokenizers(directory, tokenizer, qformer_vocab=300)
    return model


def blip2(directory: Path, seed: int = 0) -> Blip2ForConditionalGeneration:
    torch.manual_seed(seed)
    tokenizer = llama_tokenizer()
    config = Blip2Config(
        vision_config=VISION, qformer_config=QFORMER, text_config=text_config(len(tokenizer)), num_query_tokens=4
    )
    model = Blip2ForConditionalGeneration(config).eval()
    _randomise(model)
    model.save_pretrained(directory)
    _save_tokenizers(directory, tokenizer, qformer_vocab=None)
    return model


def llama(directory: Path, hidden_size: int = 40, seed: int = 1) -> LlamaForCausalLM:
    torch.manual_seed(seed)
    tokenizer = llama_tokenizer()
    model = LlamaForCausalLM(LlamaConfig(**text_config(len(tokenizer), hidden_size))).eval()
    _randomise(model)
    model.save_pretrained(directory, max_shard_size="50KB")
    tokenizer.save_pretrained(directory)
    return model


def _randomise(model: torch.nn.Module) -> None:
    """transformers initialises some tensors to constants (LayerNorms, 1e-10 ranges); random values everywhere
    make a wrong mapping show in the outputs."""
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.copy_(torch.randn_like(parameter) * 0.2 + (1.0 if parameter.dim() == 1 else 0.0) * 0.5)


def release(directory: Path, seed: int = 0) -> dict[str, torch.Tensor]:
    """The release's layout: BLIP-2 tensors plus video_embeddings, layer_norms.N and vision_adapter, a LLaMA with
    six added tokens, HF-Trainer style `.bin` shards and their index. Returns the tensors."""
    torch.manual_seed(seed)
    tokenizer = llama_tokenizer(RELEASE_TOKENS)
    config = Blip2Config(
        vision_config=VISION, qformer_config=QFORMER, text_config=text_config(len(tokenizer)), num_query_tokens=4
    )
    model = Blip2ForConditionalGeneration(config)
    _randomise(model)
    state = dict(model.state_dict())
    width, patches = VISION["hidden_size"], (VISION["image_size"] // VISION["patch_size"]) ** 2
    extra = {
        "vision_model.video_embeddings.class_embedding": torch.randn(1, 1, width),
        "vision_model.video_embeddings.patch_embedding.weight": torch.randn(width, 3, 2, 14, 14) * 0.05,
        "vision_model.video_embeddings.patch_embedding.bias": torch.randn(width),
        "vision_model.video_embeddings.position_embedding": torch.randn(1, 1 + 4 * patches, width),
        "vision_adapter.fc1.weight": torch.randn(width // 4, width) * 0.2,
        "vision_adapter.fc1.bias": torch.randn(width // 4),
        "vision_adapter.fc2.weight": torch.randn(QFORMER["hidden_size"], width // 4) * 0.2,
        "vision_adapter.fc2.bias": torch.randn(QFORMER["hidden_size"]),
        "vision_adapter.layernorm.weight": torch.randn(QFORMER["hidden_size"]),
        "vision_adapter.layernorm.bias": torch.randn(QFORMER["hidden_size"]),
    }
    for n in range(4):
        extra[f"layer_norms.{n}.weight"] = torch.randn(width)
        extra[f"layer_norms.{n}.bias"] = torch.randn(width)
    state.update(extra)
    state = {k: v.to(torch.float16) for k, v in state.items()}
    directory.mkdir(parents=True)
    raw = {
        "model_type": "husky",
        "architectures": ["HuskyForConditionalGeneration"],
        "vision_config": {**VISION, "model_type": "husky_vision_model"},
        "qformer_config": {**QFORMER, "model_type": "husky_qformer"},
        "text_config": text_config(len(tokenizer)),
        "num_query_tokens": 4,
    }
    (directory / "config.json").write_text(json.dumps(raw))
    names = sorted(state)
    shards = [names[i::3] for i in range(3)]
    weight_map = {}
    for i, shard in enumerate(shards, start=1):
        file = f"pytorch_model-{i:05d}-of-00003.bin"
        torch.save({k: state[k] for k in shard}, directory / file)
        weight_map.update(dict.fromkeys(shard, file))
    (directory / "pytorch_model.bin.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    tokenizer.save_pretrained(directory)
    return state
