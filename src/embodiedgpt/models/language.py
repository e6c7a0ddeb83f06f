"""The frozen LLaMA and its prefix adapter (LLaMA-Adapter v1 style).

The adapter is our own small module rather than peft's `AdaptionPrompt`: it must switch off exactly (peft's
disable path did not restore the base logits when we measured it; tests/test_adapter.py checks ours) and it must
leave the LLaMA's state-dict keys untouched so any local Hugging Face LLaMA folder loads as it is. It attaches through
forward hooks on the attention modules of the top `num_layers` layers and adds, per layer,

    tanh(gate) * softmax(Q K_p^T / sqrt(d)) V_p        (K_p, V_p: the layer's frozen k/v projections of the prompts)

to the attention output before `o_proj`, the two softmaxes taken separately and no rotary embedding on the
prompts. The gates start at zero, so the adapted model's logits equal the frozen model's exactly at initialisation.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM
from transformers.models.llama.modeling_llama import rotate_half

from embodiedgpt.configs import AdapterConfig, LanguageConfig
from embodiedgpt.models import fp32_products, row_kernels


def hf_language_config(config: LanguageConfig) -> LlamaConfig:
    return LlamaConfig(
        vocab_size=config.vocab_size,
        hidden_size=config.hidden_size,
        intermediate_size=config.intermediate_size,
        num_hidden_layers=config.num_hidden_layers,
        num_attention_heads=config.num_attention_heads,
        num_key_value_heads=config.num_key_value_heads,
        max_position_embeddings=config.max_position_embeddings,
        rms_norm_eps=config.rms_norm_eps,
        rope_parameters={"rope_type": "default", "rope_theta": config.rope_theta},
        tie_word_embeddings=config.tie_word_embeddings,
        bos_token_id=1,
        eos_token_id=2,
        pad_token_id=0,
    )


_CHECKED_FIELDS = ("hidden_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads")


def build_language_model(config: LanguageConfig, *, load_pretrained: bool = True) -> LlamaForCausalLM:
    """A LlamaForCausalLM: from `config.pretrained_path` (a local HF folder) when set and asked for, else fresh,
    built directly in `config.dtype` (a 7B model in half precision never holds a float32 copy)."""
    if not (config.pretrained_path and load_pretrained):
        return LlamaForCausalLM._from_config(hf_language_config(config), dtype=getattr(torch, config.dtype))
    path = Path(config.pretrained_path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"language.pretrained_path {path} is not a Hugging Face model folder (no config.json)")
    model = LlamaForCausalLM.from_pretrained(path, local_files_only=True, dtype=torch.float32)
    mismatched = [
        f"{name}: config {getattr(config, name)} vs folder {getattr(model.config, name)}"
        for name in _CHECKED_FIELDS
        if getattr(config, name) != getattr(model.config, name)
    ]
    if mismatched:
        raise ValueError(f"language config does not match the LLaMA in {path}: " + "; ".join(mismatched))
    if model.config.vocab_size > config.vocab_size:
        raise ValueError(
            f"language.vocab_size={config.vocab_size} is smaller than the LLaMA's vocabulary "
            f"({model.config.vocab_size}) in {path}"
        )
    if model.config.vocab_size < config.vocab_size:  # room for <image> / <video>; existing rows are kept as they are
        model.resize_token_embeddings(config.vocab_size)
    return model


def _rotate(q: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotary embedding on the queries alone (B, H, S, d); the prompts' keys get none."""
    return q * cos.unsqueeze(1) + rotate_half(q) * sin.unsqueeze(1)


class PrefixAdapter(nn.Module):
    def __init__(self, config: AdapterConfig, language: LanguageConfig) -> None:
        super().__init__()
        self.num_layers = config.num_layers
        self.first_layer = language.num_hidden_layers - config.num_layers
        self.prompts = nn.Parameter(torch.randn(config.num_layers, config.num_prompt_tokens, language.hidden_size))
        self.gates = nn.Parameter(torch.zeros(config.num_layers, language.num_attention_heads))
        self.enabled = True
        self.cache_prompts = True  # False: recompute the prompts' keys and values at every call (the old path)
        self._handles: list[Any] = []
        self._prompt_cache: dict[int, tuple[tuple, tuple[torch.Tensor, torch.Tensor]]] = {}  # layer -> (key, k/v)

    def attach(self, model: LlamaForCausalLM) -> None:
        """Hook the adapter into the top layers of `model` (idempotent)."""
        self.detach()
        layers = model.model.layers
        for index in range(self.num_layers):
            attention = layers[self.first_layer + index].self_attn
            self._handles.append(attention.register_forward_hook(self._hook(index), with_kwargs=True))

    def detach(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles.clear()

    @contextmanager
    def disabled(self) -> Iterator[None]:
        previous, self.enabled = self.enabled, False
        try:
            yield
        finally:
            self.enabled = previous

    def adds_nothing(self) -> bool:
        """Whether the prompt attention adds exactly nothing: disabled, or gates at zero (tanh(0) = 0) whose
        gradients nothing takes (autograd off, or neither the gates nor the prompts train: their gradients would
        need it)."""
        if not self.enabled:
            return True
        trains = torch.is_grad_enabled() and (self.gates.requires_grad or self.prompts.requires_grad)
        return not (trains or bool(self.gates.any()))

    def _hook(self, index: int) -> Callable[[nn.Module, tuple, dict, tuple], tuple]:
        def hook(module: nn.Module, args: tuple, kwargs: dict, output: tuple) -> tuple:
            if not self.enabled:
                return output
            hidden = kwargs["hidden_states"] if "hidden_states" in kwargs else args[0]
            attn_output, weights = output
            extra = self.prefix_attention(module, index, hidden, kwargs["position_embeddings"])
            return attn_output + extra, weights

        return hook

    def prompt_keys_values(
        self, attention: Any, index: int, dtype: torch.dtype, heads: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values (H, n, d) of this layer's prompts. They do not depend on the input, so without autograd
        they are computed once per set of weights: the cache key holds each weight's identity and in-place version
        counter, which every optimiser step and load_state_dict bumps. Weights made under inference_mode keep no
        version counter, so theirs are computed at every call."""
        weights = (self.prompts, attention.k_proj.weight, attention.v_proj.weight)
        training = torch.is_grad_enabled() and any(w.requires_grad for w in weights)
        use_cache = self.cache_prompts and not training and not any(w.is_inference() for w in weights)
        key = (dtype, heads, *((id(w), w.data_ptr(), w._version) for w in weights)) if use_cache else ()
        if use_cache and self._prompt_cache.get(index, (None,))[0] == key:
            return self._prompt_cache[index][1]
        head_dim: int = attention.head_dim
        prompt = self.prompts[index].to(dtype)  # (n, D)
        k = attention.k_proj(prompt).view(prompt.shape[0], -1, head_dim).transpose(0, 1)  # (Hkv, n, d)
        v = attention.v_proj(prompt).view(prompt.shape[0], -1, head_dim).transpose(0, 1)
        groups = heads // k.shape[0]
        k, v = k.repeat_interleave(groups, dim=0), v.repeat_interleave(groups, dim=0)  # (H, n, d)
        if use_cache:
            self._prompt_cache[index] = (key, (k.detach(), v.detach()))
        else:
            self._prompt_cache.pop(index, None)
        return k, v

    def prefix_attention(
        self, attention: Any, index: int, hidden: torch.Tensor, position_embeddings: tuple
    ) -> torch.Tensor:
        """The gated attention of the sequence (B, S, D) over this layer's prompts -> (B, S, D)."""
        batch, length, _ = hidden.shape
        head_dim: int = attention.head_dim  # a LlamaAttention
        q = attention.q_proj(hidden).view(batch, length, -1, head_dim).transpose(1, 2)  # (B, H, S, d)
        cos, sin = position_embeddings
        out = self.prompt_attention(attention, index, _rotate(q, cos, sin)).transpose(1, 2).reshape(batch, length, -1)
        return fp32_products.linear(out, attention.o_proj.weight)  # o_proj's bias, if any, is in the base output

    def prompt_attention(
        self,
        attention: Any,
        index: int,
        q: torch.Tensor,
        keys_values: tuple[torch.Tensor, torch.Tensor] | None = None,
        few_rows: bool = False,
    ) -> torch.Tensor:
        """tanh(gate) * softmax(Q K_p^T / sqrt(d)) V_p for the rotated queries (B, H, S, d) -> (B, H, S, d), before
        `o_proj` (models/lean_llama.py adds it to the attention's output there); `keys_values`: the layer's
        `prompt_keys_values`, when the caller has them. A few query rows without autograd (`few_rows`: a decoding
        step, a short prompt) go through one kernel call where the row kernels build (models/row_kernels.py)."""
        k, v = keys_values or self.prompt_keys_values(attention, index, q.dtype, q.shape[1])  # (H, n, d) each
        if few_rows and row_kernels.available() and not torch.compiler.is_compiling():
            batch, heads, length, head_dim = q.shape
            rows = q.transpose(1, 2).reshape(batch * length, heads, head_dim)
            gates = self.gates[index].float()  # tanh'd in fp32 and rounded to q's dtype, as below
            out = row_kernels.prompt_attention_rows(rows, k, v, gates, attention.scaling)
            return out.view(batch, length, heads, head_dim).transpose(1, 2)
        scores = torch.matmul(q, k.transpose(-1, -2)) * attention.scaling  # (B, H, S, n)
        probs = torch.softmax(scores.float(), dim=-1).to(q.dtype)
        gate = torch.tanh(self.gates[index]).to(q.dtype).view(1, -1, 1, 1)
        return gate * torch.matmul(probs, v)
