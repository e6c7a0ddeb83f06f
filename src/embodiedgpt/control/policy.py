"""`EmbodiedGPTPolicy`: the one owner of the low-level policy (LeRobot's `PreTrainedPolicy` interface).

It holds the feature extractor of its variant (the Embodied-former read with the plan, the global ResNet), the
optional fine-tuned copy of the instance encoder, the head, and the per-episode plan cache. Behaviour cloning,
evaluation, the benchmark, the demo and the server's `/v1/act` all go through it:

    reset()                        forget the episode's plans
    select_action(batch) -> (B, A) or (A,)   a batch in the shared keys: observation.images.<camera>,
                                   observation.state, task (plans on the first step, again every `replan_every`)
    forward(batch) -> (loss, info) behaviour-cloning loss; the batch carries raw observations, or the cached
                                   parts of them (observation.features, or visual tokens and z_global)
    save_pretrained(dir) / from_pretrained(dir)   config.json + model.safetensors: the head, the tuned tensors
                                   of the instance encoder and a randomly initialised global encoder (a pretrained
                                   one is rebuilt from its folder); the EmbodiedGPT model is named by its folder
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from embodiedgpt.configuration import Config, a_device, at_least, build, one_of, override
from embodiedgpt.control.features import FINETUNE, VARIANTS, FeatureExtractor, Observation, Pooling, variant
from embodiedgpt.fileio import read_json, write_text_atomic
from embodiedgpt.keys import (
    ACTION,
    ACTIVE,
    FORMER_ATTENTION_MASK,
    FORMER_INPUT_IDS,
    OBS_FEATURES,
    OBS_GLOBAL_FEATURES,
    OBS_STATE,
    OBS_VISUAL_TOKENS,
    TASK,
    image_key,
)
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.models.policy_networks import GlobalEncoder, NetworkConfig, PolicyHead

CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}


@dataclass
class EmbodiedGPTPolicyConfig(Config):
    section = "policy"
    variant: str = "embodiedgpt"
    camera: str = "left"
    state_dim: int = 0  # proprioception values per step (0: none)
    action_dim: int = 4
    networks: NetworkConfig = field(default_factory=NetworkConfig)
    pooling: str = "flatten"  # z_instance: the queries flattened, or their mean
    projected: bool = False  # z_instance after the language mapping layer (z') instead of the former's z
    finetune: str = "none"  # "queries" / "queries+projection": a copy of those trains with the head
    precision: str = "fp32"  # of the frozen encoders: fp32 or bf16
    plan_tokens: int = 96
    replan_every: int | None = None  # None: one plan per episode, at its first step
    task: str | None = None  # the task to plan for; default: the batch's `task` (not every vector env carries it)
    model: str | None = None  # the EmbodiedGPT folder the features come from (variants with a former)
    device: str = "cpu"  # where the encoders and the head run: "cpu", "cuda" or "cuda:N" (observations and
    # actions stay numpy on the CPU); from_pretrained(..., device=) overrides the saved one

    def problems(self) -> list[str]:
        problems = one_of(self, "variant", list(VARIANTS)) + one_of(self, "finetune", FINETUNE)
        problems += one_of(self, "pooling", ("flatten", "mean")) + one_of(self, "precision", sorted(PRECISIONS))
        problems += at_least(self, 0, "state_dim") + at_least(self, 1, "action_dim", "plan_tokens") + a_device(self)
        if self.replan_every is not None:
            problems += at_least(self, 1, "replan_every")
        return problems

    @property
    def dtype(self) -> torch.dtype:
        return PRECISIONS[self.precision]


def build_extractor(
    config: EmbodiedGPTPolicyConfig, model: EmbodiedGPTForConditionalGeneration | None = None
) -> FeatureExtractor:
    """The variant's feature extractor; a variant with a former loads `config.model` unless `model` is given."""
    spec = variant(config.variant)
    if spec.uses_former and model is None:
        if config.model is None:
            raise ValueError(f"variant {config.variant} needs an EmbodiedGPT model folder (policy config 'model')")
        model = EmbodiedGPTForConditionalGeneration.from_pretrained(config.model)
    pooling: Pooling = "mean" if config.pooling == "mean" else "flatten"
    return FeatureExtractor(
        config.variant,
        GlobalEncoder(config.networks),
        model if spec.uses_former else None,
        pooling=pooling,
        dtype=config.dtype,
        plan_tokens=config.plan_tokens,
        projected=config.projected,
        device=config.device,
    )


class EmbodiedGPTPolicy(nn.Module):
    """Observations in, actions out; see the module docstring. Batched over the envs of an evaluation round."""

    batched = True
    name = "embodiedgpt"

    def __init__(
        self,
        config: EmbodiedGPTPolicyConfig,
        model: EmbodiedGPTForConditionalGeneration | None = None,
        *,
        extractor: FeatureExtractor | None = None,
    ) -> None:
        """`extractor` shares an already built (frozen) extractor of the same variant between policies."""
        super().__init__()
        self.config = config
        self.extractor = extractor if extractor is not None else build_extractor(config, model)
        if self.extractor.variant.name != config.variant:
            raise ValueError(f"the extractor reads {self.extractor.variant.name} features, not {config.variant}")
        if self.extractor.device != torch.device(config.device):  # the extractor checked that its device exists
            where = f"the extractor runs on {self.extractor.device}, the policy on {config.device}"
            raise ValueError(f"{where}: one device")
        self.device = self.extractor.device
        self.global_encoder = self.extractor.global_encoder
        self.instance = None
        if config.finetune != "none":
            if self.extractor.instance is None:
                raise ValueError(f"variant {config.variant} has no Embodied-former to fine-tune")
            self.instance = self.extractor.instance.trainable_copy(config.finetune)
        blocks = (*self.extractor.blocks, config.state_dim)
        self.head = PolicyHead(self.extractor.dim + config.state_dim, config.action_dim, config.networks, blocks)
        self.head.to(self.device)
        self.reset()
        self.eval()  # a policy acts unless it is being trained (train_policy switches the head to train mode)

    # --- the encoders are frozen: only the head follows train / eval ---------------------------------------------
    def train(self, mode: bool = True) -> EmbodiedGPTPolicy:
        """The head's mode only: the frozen encoders (and a fine-tuned instance copy, whose former is frozen) stay
        in eval mode, so their dropout and BatchNorm statistics never change."""
        self.training = mode
        self.head.train(mode)
        return self

    def trained_modules(self) -> list[nn.Module]:
        return [self.head] + ([self.instance] if self.instance is not None else [])

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        for module in self.trained_modules():
            yield from (p for p in module.parameters() if p.requires_grad)

    # --- acting ------------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        self.texts: list[str | None] | None = None
        self.steps = 0

    def text_for(self, frames: np.ndarray, task: str) -> str | None:
        """What the former reads for an episode of `task` (the plan, the task or nothing, by variant)."""
        return self.extractor.text_for(frames, task)

    def _tasks(self, batch: dict[str, Any], count: int) -> list[str]:
        if self.config.task:
            return [self.config.task] * count
        tasks = [str(t) for t in np.asarray(batch.get(TASK, [""] * count)).reshape(-1)]
        if len(tasks) != count or not all(t.strip() for t in tasks):
            raise ValueError("the observation carries no task text: set the policy config's 'task'")
        return tasks

    def _state(self, batch: dict[str, Any], count: int) -> torch.Tensor:
        if self.config.state_dim == 0:
            return torch.zeros(count, 0)
        state = torch.as_tensor(np.asarray(batch[OBS_STATE]), dtype=torch.float32)
        if state.shape != (count, self.config.state_dim):
            raise ValueError(f"{OBS_STATE} has shape {tuple(state.shape)}; expected ({count}, {self.config.state_dim})")
        return state  # on the CPU: `act` moves the rows it acts on

    def select_action(self, batch: dict[str, Any]) -> np.ndarray:
        images = np.asarray(batch[image_key(self.config.camera)])
        if images.ndim == 3:  # a single observation
            return self.select_action({k: np.asarray(v)[None] for k, v in batch.items()})[0]
        active = np.asarray(batch.get(ACTIVE, np.ones(len(images), bool)), dtype=bool)
        if active.shape != (len(images),):
            raise ValueError(f"{ACTIVE} has shape {active.shape}; expected ({len(images)},), one flag per row")
        rows = np.flatnonzero(active)
        replan = self.config.replan_every is not None and self.steps % self.config.replan_every == 0
        if self.texts is None or replan or len(self.texts) != len(images):
            tasks = self._tasks(batch, len(images))
            texts = self.extractor.texts_for([images[i] for i in rows], [tasks[i] for i in rows])
            self.texts = [None] * len(images)
            for i, text in zip(rows, texts, strict=True):
                self.texts[i] = text
        self.steps += 1
        state = self._state(batch, len(images))
        actions = np.zeros((len(images), self.config.action_dim), np.float32)  # rows out of their episode: unused
        if len(rows):
            actions[rows] = self.act(images[rows], [self.texts[i] for i in rows], state[torch.from_numpy(rows)])
        return actions

    @torch.no_grad()
    def act(self, images: np.ndarray, texts: Sequence[str | None], state: torch.Tensor) -> np.ndarray:
        """Actions (B, A) for images (B, H, W, 3) uint8, the former's text per row and the state (B, P)."""
        features = self.extractor.features(self.extractor.observe(images, texts), self.instance)
        return self.head.act(torch.cat([features, state.to(self.device)], dim=1)).cpu().numpy()

    # --- training ----------------------------------------------------------------------------------------------------
    def inputs(self, batch: dict[str, Any]) -> torch.Tensor:
        """The head's inputs [z_instance, z_global, state] from a batch of raw observations (images and the
        former's `text` per row), or of cached parts: `observation.features` (frozen [z_instance, z_global]), or
        `observation.visual_tokens` with `observation.global_features` and the former's text ids (to train the
        instance copy). Tensors are moved to the policy's device."""
        batch = {k: v.to(self.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        state = batch[OBS_STATE] if self.config.state_dim else None
        if OBS_FEATURES in batch:
            features = batch[OBS_FEATURES]
        else:
            if OBS_VISUAL_TOKENS in batch:
                tokens = batch[OBS_VISUAL_TOKENS].to(self.extractor.dtype)
                ids, mask = batch.get(FORMER_INPUT_IDS), batch.get(FORMER_ATTENTION_MASK)
                observation = Observation(tokens, ids, mask, batch[OBS_GLOBAL_FEATURES])
            else:
                observation = self.extractor.observe(batch[image_key(self.config.camera)], batch["text"])
            features = self.extractor.features(observation, self.instance)
        return features if state is None else torch.cat([features, state], dim=1)

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        loss = self.head.loss(self.inputs(batch), batch[ACTION].to(self.device))
        return loss, {"loss": float(loss.detach())}

    # --- files -------------------------------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {f"head.{k}": v for k, v in self.head.state_dict().items()}
        if not self.global_encoder.pretrained:  # no folder can rebuild a random ResNet
            tensors |= {f"global_encoder.{k}": v for k, v in self.global_encoder.state_dict().items()}
        if self.instance is not None:
            tensors |= {f"instance.{n}": p.detach() for n, p in self.instance.named_parameters() if p.requires_grad}
        save_file({k: v.cpu().contiguous() for k, v in tensors.items()}, str(directory / WEIGHTS_FILE))
        payload = asdict(self.config) | {"type": self.name, "input_dim": self.head.input_dim}
        write_text_atomic(directory / CONFIG_FILE, json.dumps(payload, indent=2) + "\n")

    @classmethod
    def read_config(cls, directory: str | Path) -> EmbodiedGPTPolicyConfig:
        directory = Path(directory)
        for name in (CONFIG_FILE, WEIGHTS_FILE):
            if not (directory / name).is_file():
                raise FileNotFoundError(f"{directory} is not a saved policy: {name} is missing")
        data = dict(read_json(directory / CONFIG_FILE, "policy config"))
        if data.pop("type", None) != cls.name:
            raise ValueError(f"{directory / CONFIG_FILE} is not an {cls.name} policy config")
        data.pop("input_dim", None)
        networks = data.get("networks")
        if isinstance(networks, dict) and "input_norm" not in networks:  # saved before the setting: R3M's BatchNorm
            data["networks"] = networks | {"input_norm": "batchnorm"}
        return build(EmbodiedGPTPolicyConfig, data)

    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        model: EmbodiedGPTForConditionalGeneration | None = None,
        *,
        extractor: FeatureExtractor | None = None,
        device: str | None = None,
    ) -> EmbodiedGPTPolicy:
        """The saved policy, in eval mode; `model` (or `extractor`) replaces loading the EmbodiedGPT folder;
        `device` replaces the saved config's (a policy trained on a GPU machine, run on a CPU one)."""
        directory = Path(directory)
        config = cls.read_config(directory)
        if device is not None:
            config = override(config, {"device": device})
        policy = cls(config, model, extractor=extractor)
        saved_width = read_json(directory / CONFIG_FILE, "policy config").get("input_dim")
        if saved_width is not None and saved_width != policy.head.input_dim:
            raise ValueError(
                f"{directory} was trained on {saved_width} inputs per step; with this model its inputs are "
                f"{policy.head.input_dim} wide: load it with the EmbodiedGPT model it was trained on"
            )
        tensors = load_file(str(directory / WEIGHTS_FILE))
        parts: dict[str, dict[str, torch.Tensor]] = {"head": {}, "global_encoder": {}, "instance": {}}
        for key, value in tensors.items():
            part, _, name = key.partition(".")
            if part not in parts:
                raise ValueError(f"{directory / WEIGHTS_FILE}: unexpected tensor {key!r}")
            parts[part][name] = value
        policy.head.load_state_dict(parts["head"])
        if parts["global_encoder"]:
            policy.global_encoder.load_state_dict(parts["global_encoder"])
        elif not policy.global_encoder.pretrained:  # another random ResNet would give other features
            raise ValueError(f"{directory}: the policy's random global encoder was not saved with it")
        if policy.instance is not None:
            if not parts["instance"]:
                raise ValueError(f"{directory}: a fine-tuned policy needs its instance tensors")
            policy.instance.load_state_dict(parts["instance"], strict=False)
        return policy.eval()
