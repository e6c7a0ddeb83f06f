"""EmbodiedGPT composed: vision encoder -> Embodied-former -> language projection -> LLaMA with prefix adapter.

    pixels (B, 3, H, W) | (B, T, 3, H, W) ─► encode_visual ─► (B, L, Dv)
        ─► former(queries, text) ─► z (B, N, D) ─► projection ─► z' (B, N, D')
        ─► scattered into the <image>/<video> placeholder positions of the prompt ─► LLaMA ─► text

For control, `instance_features` queries the former with the generated plan: z_instance = E(x_vis, x_plan, y_query).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file, save_model
from torch import nn
from transformers import LogitsProcessor, LogitsProcessorList
from transformers.modeling_outputs import CausalLMOutputWithPast

from embodiedgpt.configs import HUB_OPTIONS, EmbodiedGPTConfig
from embodiedgpt.models.bf16_products import bf16_products_in_fp32
from embodiedgpt.models.cls_prompts import LevelTokens
from embodiedgpt.models.decoding_loop import decode, plain_generation_config, sampling_warpers
from embodiedgpt.models.embodied_former import EmbodiedFormer
from embodiedgpt.models.fp32_products import route_linear_layers
from embodiedgpt.models.language import PrefixAdapter, build_language_model
from embodiedgpt.models.lean_llama import lean_inference
from embodiedgpt.models.lean_training import summed_answer_loss, supports_lean_training
from embodiedgpt.models.meta_init import meta_parameters, parameters_on_meta, resolve_dtype
from embodiedgpt.models.vision import VisionEncoder

if TYPE_CHECKING:
    from embodiedgpt.processing.processor import EmbodiedGPTProcessor

CONFIG_NAME = "config.json"
SHARED_PREFIX_MIN = 8  # tokens: a shorter prefix common to a batch's rows is not worth a pass of its own


class FiniteLogits(LogitsProcessor):
    """Refuses NaN or +inf logits: broken weights give an error, not fluent garbage with exit status 0 (-inf is
    what top-k / top-p filtering and masks write, and stays allowed)."""

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        if torch.isnan(scores).any() or torch.isposinf(scores).any():
            raise ValueError("the model's logits are NaN or infinite: its weights (or inputs) are broken")
        return scores


WEIGHTS_NAME = "model.safetensors"
# generate()'s arguments that models/decoding_loop.decode takes as they are
_DECODE_ARGUMENTS = (
    "max_new_tokens", "do_sample", "eos_token_id", "pad_token_id", "stop_strings", "tokenizer", "streamer"
)  # fmt: skip


def _dtype(name: str) -> torch.dtype:
    dtype = getattr(torch, name)
    assert isinstance(dtype, torch.dtype)
    return dtype


@dataclass
class VisualGroup:
    """The images (or clips) of some rows of a batch, so that one forward can mix images, clips and text."""

    rows: torch.Tensor  # (G,) indices into the batch
    pixel_values: torch.Tensor  # (G, 3, H, W) or (G, T, 3, H, W)
    former_input_ids: torch.Tensor | None = None
    former_attention_mask: torch.Tensor | None = None

    def to(self, device: torch.device) -> VisualGroup:
        move = [None if t is None else t.to(device) for t in (self.former_input_ids, self.former_attention_mask)]
        return VisualGroup(self.rows.to(device), self.pixel_values.to(device), *move)


class EmbodiedGPTForConditionalGeneration(nn.Module):
    def __init__(self, config: EmbodiedGPTConfig, *, load_pretrained_llm: bool = True) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.vision = VisionEncoder(config.vision)
        self.former = EmbodiedFormer(config.former, config.vision.hidden_size)
        self.level_tokens = LevelTokens(config.vision, config.former.hidden_size) if config.vision.cls_layers else None
        self.language_projection = nn.Linear(config.former.hidden_size, config.language.hidden_size)
        self.language_model = build_language_model(config.language, load_pretrained=load_pretrained_llm)
        self.adapter = PrefixAdapter(config.adapter, config.language) if config.adapter.enabled else None
        if self.adapter is not None:
            self.adapter.attach(self.language_model)
        self.lean_inference = True  # no-grad LLaMA passes through models/lean_llama.py (False: transformers')
        self.compiled_decoding = False  # True: single-row decoding steps compiled (models/static_decoding.py)
        self.fp32_products = True  # bf16 visual prompts' products through fp32 on CPUs without bf16 units
        # the answer loss through models/lean_training.py (False: transformers' full logits, the path before issue 21)
        self.lean_training = True
        self.vision.to(dtype=_dtype(config.vision.dtype))
        nn.Module.to(self.language_model, dtype=_dtype(config.language.dtype))  # PreTrainedModel.to is typed oddly
        self.vision.requires_grad_(not config.vision.frozen)
        self.language_model.requires_grad_(not config.language.frozen)
        self.processor: EmbodiedGPTProcessor | None = None
        self.conversion_report: Any = None  # a convert.ConversionReport, set by convert.from_instructblip / ...
        route_linear_layers(self)  # fp32 products through oneDNN where MKL is the slow path (fp32_products.py)

    # --- the visual path -----------------------------------------------------------------------------------------
    def encode_visual(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) image or (B, T, 3, H, W) video -> visual tokens (B, L, Dv)."""
        return self.vision(pixels)

    def _visual_tokens(self, visual: torch.Tensor) -> torch.Tensor:
        """Pixels (4-D / 5-D) are encoded; 3-D input is taken as precomputed visual tokens."""
        if visual.dim() == 3:
            if visual.shape[-1] != self.config.vision.hidden_size:
                raise ValueError(
                    f"visual tokens have width {visual.shape[-1]}; expected {self.config.vision.hidden_size}"
                )
            return visual
        return self.encode_visual(visual)

    def _visual_features(self, visual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Visual tokens and, where the model has multi-level CLS prompts, those CLS tokens."""
        if self.level_tokens is None:
            return self._visual_tokens(visual), None
        if visual.dim() == 3:
            raise ValueError("precomputed visual tokens carry no per-layer CLS tokens; vision.cls_layers needs pixels")
        return self.vision.encode(visual)

    def query(
        self, visual: torch.Tensor, text_ids: torch.Tensor | None = None, text_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """z (B, N, D): the former's queries after reading `visual` (pixels or tokens) and sharing attention with
        the text."""
        return self.former(self._visual_tokens(visual), text_ids, text_mask)

    def visual_prompts(
        self, visual: torch.Tensor, text_ids: torch.Tensor | None = None, text_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """z' (B, K + N, D'): the soft visual prompts for the LLM (K multi-level CLS prompts, then the queries)."""
        tokens, levels = self._visual_features(visual)
        z = self.former(tokens, text_ids, text_mask)
        if self.level_tokens is not None:
            assert levels is not None
            z = torch.cat([self.level_tokens(levels).to(z.dtype), z], dim=1)
        return self.language_projection(z.to(self.language_projection.weight.dtype))

    def instance_features(self, visual: torch.Tensor, plan_text: str | Sequence[str] | None = None) -> torch.Tensor:
        """z_instance (B, N, D) = E(x_vis, x_plan, y_query) for the policy. One plan string serves the whole batch;
        `plan_text` None queries the former without text (the "- closed loop" ablation)."""
        tokens = self._visual_tokens(visual)
        if plan_text is None:
            return self.former(tokens)
        if not self.config.former.text_input:
            raise ValueError("this model's former reads no text (former.text_input=false): it cannot take a plan")
        texts = [plan_text] * tokens.shape[0] if isinstance(plan_text, str) else list(plan_text)
        if any(not t.strip() for t in texts):
            raise ValueError("plan_text is empty; pass None to query the former without text")
        encoded = self._require_processor("instance_features").encode_former_text(texts)
        device = self.former.query_tokens.device
        return self.former(tokens, encoded["former_input_ids"].to(device), encoded["former_attention_mask"].to(device))

    # --- the language path ---------------------------------------------------------------------------------------
    def _placeholder_mask(self, input_ids: torch.Tensor) -> torch.Tensor:
        return (input_ids == self.config.image_token_id) | (input_ids == self.config.video_token_id)

    def embed_inputs(
        self, input_ids: torch.Tensor, visual_prompts: torch.Tensor | None, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Token embeddings with z' scattered into the placeholder positions: (B, S, D'). With `rows`, the prompts
        belong to those rows only and every other row must be text alone."""
        vocab = self.config.language.vocab_size
        if int(input_ids.max()) >= vocab or int(input_ids.min()) < 0:
            raise ValueError(f"input_ids must lie in [0, {vocab}); the tokenizer does not fit this model")
        embeds = self.language_model.get_input_embeddings()(input_ids)
        mask = self._placeholder_mask(input_ids)
        counts = mask.sum(dim=1)
        width = 0 if visual_prompts is None else visual_prompts.shape[1]
        visual_rows = set(range(len(counts))) if rows is None else set(rows.tolist())
        for row, count in enumerate(counts.tolist()):
            expected = width if row in visual_rows else 0
            if count != expected:
                raise ValueError(
                    f"sample {row} has {count} visual placeholder tokens but {expected} were expected "
                    f"({'no pixel_values given' if visual_prompts is None else 'num_visual_prompts'}); "
                    "build input_ids with EmbodiedGPTProcessor so that <image>/<video> is expanded"
                )
        if visual_prompts is None:
            return embeds
        # by index, row by row in order: masked_scatter did the same, but its backward (masked_select over the
        # mask broadcast to every channel) was 2 % of a demo training step
        owners = torch.arange(len(counts), device=input_ids.device) if rows is None else rows
        prompt_row, column = mask[owners].nonzero(as_tuple=True)
        return embeds.index_put((owners[prompt_row], column), visual_prompts.to(embeds.dtype).flatten(0, 1))

    def embed_groups(self, input_ids: torch.Tensor, groups: Sequence[VisualGroup]) -> torch.Tensor:
        """Embeddings of a batch whose rows carry images, clips or nothing: each group has its own visual pass,
        then one scatter (every group yields num_visual_prompts prompts per row)."""
        if not groups:
            return self.embed_inputs(input_ids, None)
        prompts = [self.visual_prompts(g.pixel_values, g.former_input_ids, g.former_attention_mask) for g in groups]
        rows = torch.cat([g.rows for g in groups])
        return self.embed_inputs(input_ids, torch.cat([p.to(prompts[0].dtype) for p in prompts]), rows)

    def _prepare(
        self,
        input_ids: torch.Tensor,
        pixel_values: torch.Tensor | None,
        former_input_ids: torch.Tensor | None,
        former_attention_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        prompts = None
        if pixel_values is not None:
            if pixel_values.shape[0] != input_ids.shape[0]:
                raise ValueError(f"{pixel_values.shape[0]} visual inputs for a batch of {input_ids.shape[0]} prompts")
            with bf16_products_in_fp32(self.fp32_products and self._bf16_on_cpu()):
                prompts = self.visual_prompts(pixel_values, former_input_ids, former_attention_mask)
        return self.embed_inputs(input_ids, prompts)

    def _bf16_on_cpu(self) -> bool:
        """Whether the visual path holds bf16 weights on the CPU (where bf16_products_in_fp32 may act)."""
        query = self.former.query_tokens
        return query.device.type == "cpu" and torch.bfloat16 in (self.vision.dtype, query.dtype)

    def forward(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        labels: torch.Tensor | None = None,
        former_input_ids: torch.Tensor | None = None,
        former_attention_mask: torch.Tensor | None = None,
        visual_groups: Sequence[VisualGroup] | None = None,
        answer_loss_only: bool = False,
    ) -> CausalLMOutputWithPast:
        """Logits, and the next-token loss on `labels` (placeholder positions are always masked out). A batch that
        mixes modalities gives its visual inputs as `visual_groups` instead of `pixel_values`. With
        `answer_loss_only` (training), only the loss: summed over the labelled tokens, with the LM head run only
        where a label follows (answers are a small part of a prompt, and the head's logits and their softmax were
        a tenth of a training step at the demo's sizes); no logits are returned."""
        if visual_groups is not None:
            if pixel_values is not None:
                raise ValueError("give pixel_values or visual_groups, not both")
            embeds = self.embed_groups(input_ids, visual_groups)
        else:
            embeds = self._prepare(input_ids, pixel_values, former_input_ids, former_attention_mask)
        if labels is not None:
            labels = labels.masked_fill(self._placeholder_mask(input_ids), -100)
        if answer_loss_only:
            if labels is None:
                raise ValueError("answer_loss_only needs labels")
            return CausalLMOutputWithPast(loss=self._summed_answer_loss(input_ids, embeds, attention_mask, labels))
        with lean_inference(self.language_model, self.adapter, self.lean_inference):  # without gradients only
            return self.language_model(inputs_embeds=embeds, attention_mask=attention_mask, labels=labels)

    def _summed_answer_loss(
        self, input_ids: torch.Tensor, embeds: torch.Tensor, attention_mask: torch.Tensor | None, labels: torch.Tensor
    ) -> torch.Tensor:
        """The summed next-token cross-entropy over the tokens with a label, in fp32: through the lean training
        pass where it applies (the system prompt once, the adapter's work only where it adds any, the last layer
        and the LM head only where a label follows), else transformers' pass with the head at those positions
        alone; with `lean_training` off, transformers' full logits (the old path, for benchmarks)."""
        llm = self.language_model
        if self.lean_training and supports_lean_training(llm):
            shared = self._shared_prefix(input_ids, attention_mask, labels)
            return summed_answer_loss(llm, self.adapter, embeds, attention_mask, labels, shared)
        targets = labels[:, 1:]
        if not self.lean_training:
            logits = llm(inputs_embeds=embeds, attention_mask=attention_mask).logits[:, :-1]
            return nn.functional.cross_entropy(logits.flatten(0, 1).float(), targets.flatten(), reduction="sum")
        hidden = llm.model(inputs_embeds=embeds, attention_mask=attention_mask).last_hidden_state
        predicting = targets != -100
        logits = llm.lm_head(hidden[:, :-1][predicting])
        return nn.functional.cross_entropy(logits.float(), targets[predicting], reduction="sum")

    def _shared_prefix(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None, labels: torch.Tensor | None = None
    ) -> int:
        """How many leading tokens a pass may run once for the whole batch: the same text in every row, before any
        visual prompt, padding or labelled token, and before the last position (whose logits are each row's own)
        (0 when that is under SHARED_PREFIX_MIN tokens or for one row)."""
        if input_ids.shape[0] < 2:
            return 0
        plain = (input_ids == input_ids[:1]).all(0) & ~self._placeholder_mask(input_ids).any(0)
        if attention_mask is not None:
            plain &= attention_mask.bool().all(0)
        limit = input_ids.shape[1] - 1
        if labels is not None and bool((labels != -100).any()):
            limit = int((labels != -100).any(0).nonzero()[0]) - 1  # the prediction of the first
        # labelled token (or of the first new one) comes from the position before it, which must be the rows' own
        breaks = (~plain).nonzero()
        shared = min(int(breaks[0]) if len(breaks) else input_ids.shape[1], limit)
        return shared if shared >= SHARED_PREFIX_MIN else 0

    @torch.no_grad()
    def generate(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        former_input_ids: torch.Tensor | None = None,
        former_attention_mask: torch.Tensor | None = None,
        *,
        max_new_tokens: int = 64,
        do_sample: bool = False,
        temperature: float = 1.0,
        top_p: float = 1.0,
        top_k: int = 0,
        stop_strings: Sequence[str] | None = None,
        use_cache: bool = True,
        seed: int | None = None,
        streamer: Any = None,
    ) -> torch.Tensor:
        """New token ids (B, <= max_new_tokens). Greedy by default; sampling with temperature / top-p / top-k.
        `stop_strings` needs an attached processor (for its tokenizer); `seed` makes sampling reproducible;
        `streamer` (a transformers streamer) receives the new tokens as they come."""
        if max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be >= 1, got {max_new_tokens}")
        if do_sample and temperature <= 0:
            raise ValueError(f"temperature must be > 0 when sampling, got {temperature}")
        embeds = self._prepare(input_ids, pixel_values, former_input_ids, former_attention_mask)
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        kwargs: dict[str, Any] = {
            "max_new_tokens": max_new_tokens,
            "do_sample": do_sample,
            "use_cache": use_cache,
            "pad_token_id": 0,
            "eos_token_id": self.language_model.generation_config.eos_token_id,
            "logits_processor": LogitsProcessorList([FiniteLogits()]),
        }
        if do_sample:
            kwargs.update(temperature=temperature, top_p=top_p, top_k=top_k)
        if self.processor is not None:
            tokenizer = self.processor.tokenizer
            kwargs.update(eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id)
        if stop_strings:
            kwargs.update(stop_strings=list(stop_strings), tokenizer=self._require_processor("stop_strings").tokenizer)
        if streamer is not None:
            kwargs["streamer"] = streamer
        lean = lean_inference(self.language_model, self.adapter, self.lean_inference, self.compiled_decoding)
        with torch.random.fork_rng(devices=[]), lean:
            if seed is not None:
                torch.manual_seed(seed)
            if self._own_decoding_loop(kwargs):
                warpers = sampling_warpers(temperature, top_p, top_k) if do_sample else []
                processors = LogitsProcessorList([*kwargs["logits_processor"], *warpers])
                same = {name: kwargs[name] for name in _DECODE_ARGUMENTS if name in kwargs}
                shared = self._shared_prefix(input_ids, attention_mask)
                return decode(self.language_model, embeds, attention_mask, processors=processors, shared=shared, **same)
            return self.language_model.generate(inputs_embeds=embeds, attention_mask=attention_mask, **kwargs)

    def _own_decoding_loop(self, kwargs: dict[str, Any]) -> bool:
        """Whether `generate` runs models/decoding_loop.py (tokens equal to transformers' generate, less time a
        step): with the lean passes (`lean_inference = False` restores transformers' generate too), a KV cache, a
        pad token, and a LLaMA whose generation config asks for nothing beyond what the loop does."""
        config = self.language_model.generation_config
        plain = plain_generation_config(config)
        return self.lean_inference and kwargs["use_cache"] and kwargs["pad_token_id"] is not None and plain

    # --- adapters and parameters ---------------------------------------------------------------------------------
    @contextmanager
    def adapter_disabled(self) -> Iterator[None]:
        """Run the frozen LLM alone, exactly as without the adapter."""
        if self.adapter is None:
            yield
            return
        with self.adapter.disabled():
            yield

    def parameter_counts(self) -> dict[str, dict[str, int]]:
        """Total and trainable parameter counts per module."""
        modules = {
            "vision": self.vision.vit,
            "video_patch_embedding": self.vision.video_patch_embedding,
            "former": self.former,
            **({"level_tokens": self.level_tokens} if self.level_tokens is not None else {}),
            "language_projection": self.language_projection,
            "language_model": self.language_model,
        }
        if self.adapter is not None:
            modules["adapter"] = self.adapter
        return {
            name: {
                "total": sum(p.numel() for p in m.parameters()),
                "trainable": sum(p.numel() for p in m.parameters() if p.requires_grad),
            }
            for name, m in modules.items()
        }

    def _require_processor(self, what: str) -> EmbodiedGPTProcessor:
        if self.processor is None:
            raise ValueError(
                f"{what} needs a processor: set model.processor = EmbodiedGPTProcessor(...) or load a saved folder"
            )
        return self.processor

    # --- persistence ---------------------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path, state: dict[str, torch.Tensor] | None = None) -> None:
        """config.json + model.safetensors (+ the processor's files when one is attached). `state` gives the
        tensors when the module's own are not whole (a sharded model gathers them first)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.config.save(directory / CONFIG_NAME)
        if state is None:
            save_model(self, str(directory / WEIGHTS_NAME), metadata={"format": "pt"})
        else:
            tensors = {k: v.contiguous() for k, v in state.items() if not self._is_tied(k)}
            save_file(tensors, str(directory / WEIGHTS_NAME), metadata={"format": "pt"})
        if self.processor is not None:
            self.processor.save_pretrained(directory)

    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        *,
        config: Any = None,
        dtype: torch.dtype | str | None = None,
        torch_dtype: torch.dtype | str | None = None,
        device_map: str | torch.device | None = None,
        **hub_options: Any,
    ) -> EmbodiedGPTForConditionalGeneration:
        """A saved folder. The model is built on the meta device and takes the stored tensors as its own, so no
        weight is randomly initialised first and the peak memory is about the weights' size. `dtype` (or
        transformers' older `torch_dtype`; "auto" or None: as stored) casts the floating weights as they are read;
        `device_map` is one device. transformers' `AutoModel.from_pretrained` calls this with `config` (its
        `AutoConfig`) and hub options, which are accepted and unused: nothing is fetched."""
        from embodiedgpt.processing.processor import PROCESSOR_CONFIG, EmbodiedGPTProcessor

        unknown = sorted(set(hub_options) - HUB_OPTIONS)
        if unknown:
            raise TypeError(f"from_pretrained got unexpected options {unknown}")
        directory = Path(directory)
        for name in (CONFIG_NAME, WEIGHTS_NAME):
            if not (directory / name).is_file():
                raise FileNotFoundError(f"{directory} is not a saved EmbodiedGPT model: {name} is missing")
        if config is None:
            config = EmbodiedGPTConfig.load(directory / CONFIG_NAME)
        elif not isinstance(config, EmbodiedGPTConfig):
            config = config.to_embodiedgpt()  # transformers' AutoConfig of this folder
        cast = resolve_dtype(dtype if dtype is not None else torch_dtype)
        with parameters_on_meta():
            model = cls(config, load_pretrained_llm=False)
        source = directory / WEIGHTS_NAME
        try:
            with safe_open(str(source), framework="pt") as weights:
                state = {key: _cast(weights.get_tensor(key), cast) for key in weights.keys()}  # noqa: SIM118
        except Exception as error:
            raise ValueError(f"cannot read {source}: {error}") from error
        model.load_state(state, source=str(source), assign=True)
        if (directory / PROCESSOR_CONFIG).is_file():
            model.processor = EmbodiedGPTProcessor.from_pretrained(directory)
            model.processor.check_compatible(config)
        if device_map is not None:
            model.to(torch.device(device_map))
        model.eval()
        return model

    def load_state(self, state: dict[str, torch.Tensor], *, source: str, assign: bool = False) -> None:
        """Strict load with a readable report; tied weights may be stored once (safetensors de-duplicates). With
        `assign`, the state's tensors become the parameters (for a model built on the meta device)."""
        own = self.state_dict()
        tied = {k for k in own if k not in state and self._is_tied(k)}
        missing = sorted(set(own) - set(state) - tied)
        unexpected = sorted(set(state) - set(own))
        wrong = [
            f"{k}: {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
            for k in own
            if k in state and state[k].shape != own[k].shape
        ]
        if missing or unexpected or wrong:
            report = {"missing": missing[:20], "unexpected": unexpected[:20], "shape mismatch": wrong[:20]}
            raise ValueError(f"weights in {source} do not fit the model: {json.dumps(report)}")
        self.load_state_dict(state, strict=False, assign=assign)
        if tied:  # the head shares the input embedding again (assign replaced the embedding's tensor)
            self.language_model.lm_head.weight = self.language_model.get_input_embeddings().weight
        empty = meta_parameters(self)
        if empty:
            raise ValueError(f"weights in {source} leave {len(empty)} parameters without data, e.g. {empty[:5]}")

    def _is_tied(self, key: str) -> bool:
        return self.config.language.tie_word_embeddings and key == "language_model.lm_head.weight"


def _cast(tensor: torch.Tensor, dtype: torch.dtype | None) -> torch.Tensor:
    return tensor.to(dtype) if dtype is not None and tensor.is_floating_point() else tensor
