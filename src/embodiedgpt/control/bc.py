"""Behaviour cloning on recorded demonstrations (appendix A, after R3M): features of every demonstration frame
computed once and cached per episode on disk, then the policy head trained with Adam (lr 1e-3, batch 32, 20 000
steps), evaluated in simulation every 1 000 steps; the best and the final success rates are both reported.

    cache/<fingerprint>/episode_000007.safetensors     features (T, F), state (T, P), action (T, A); the text in
                                                       its metadata (the plan the former read)
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from embodiedgpt.configuration import Config, at_least, greater_than, seed_range
from embodiedgpt.control.features import FeatureExtractor, Observation
from embodiedgpt.control.policy import EmbodiedGPTPolicy
from embodiedgpt.data.lerobot import EpisodeDataset, first_frames
from embodiedgpt.fileio import atomic_write
from embodiedgpt.keys import (
    ACTION,
    FORMER_ATTENTION_MASK,
    FORMER_INPUT_IDS,
    OBS_FEATURES,
    OBS_GLOBAL_FEATURES,
    OBS_STATE,
    OBS_VISUAL_TOKENS,
)

LOG_EVERY = 100
CHUNK = 32  # frames through the encoders at once


@dataclass(frozen=True)
class BCConfig(Config):
    section = "behaviour cloning"
    steps: int = 20_000
    batch_size: int = 32
    lr: float = 1e-3
    eval_every: int = 1_000
    seed: int = 0

    def problems(self) -> list[str]:
        return at_least(self, 1, "steps", "batch_size", "eval_every") + greater_than(self, 0, "lr") + seed_range(self)


@dataclass
class Demonstrations:
    """Every frame of the chosen episodes: the policy's inputs, or with `tokens` the parts of them (to fine-tune
    the instance encoder, which then makes z_instance at every step)."""

    features: torch.Tensor  # (N, F) frozen features, or (N, G) z_global alone when `tokens` is set
    state: torch.Tensor  # (N, P)
    action: torch.Tensor  # (N, A)
    texts: list[str | None]  # per episode
    episode: torch.Tensor  # (N,) the position of each frame's episode in `texts`
    tokens: torch.Tensor | None = None  # (N, L, Dv) visual tokens, half precision

    @classmethod
    def concatenate(cls, parts: list[Demonstrations]) -> Demonstrations:
        """The frames of several sets (say, one per task) as one, each episode keeping its text."""
        if not parts:
            raise ValueError("concatenate needs at least one set of demonstrations")
        offsets = np.cumsum([0] + [len(p.texts) for p in parts[:-1]])
        tokens = [p.tokens for p in parts]
        return cls(
            torch.cat([p.features for p in parts]),
            torch.cat([p.state for p in parts]),
            torch.cat([p.action for p in parts]),
            [text for p in parts for text in p.texts],
            torch.cat([p.episode + int(offset) for p, offset in zip(parts, offsets, strict=True)]),
            None if any(t is None for t in tokens) else torch.cat(tokens),  # type: ignore[arg-type]
        )

    def batch(
        self, rows: torch.Tensor, text_ids: torch.Tensor | None = None, text_mask: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """The policy's training batch of frames `rows`; `text_ids` / `text_mask` are the former's text per episode."""
        batch = {OBS_STATE: self.state[rows], ACTION: self.action[rows]}
        if self.tokens is None:
            return batch | {OBS_FEATURES: self.features[rows]}
        batch |= {OBS_VISUAL_TOKENS: self.tokens[rows], OBS_GLOBAL_FEATURES: self.features[rows]}
        if text_ids is not None and text_mask is not None:
            batch |= {
                FORMER_INPUT_IDS: text_ids[self.episode[rows]],
                FORMER_ATTENTION_MASK: text_mask[self.episode[rows]],
            }
        return batch


def fingerprint(extractor: FeatureExtractor, camera: str, extra: dict[str, Any]) -> str:
    """Names the cache of one feature set: the variant, the encoders' identities, camera, pooling, precision."""
    key = {"variant": extractor.variant.name, "camera": camera, "pooling": extractor.pooling, **extra}
    key |= {"dtype": str(extractor.dtype), "projected": extractor.projected}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class SharedParts:
    """Where encoder outputs that several variants share are kept, per episode: the visual tokens of one model
    (embodiedgpt and no-closed-loop read the same ViT) and the z_global of one global encoder (every variant's),
    each in the extractor's precision, so a variant reading them computes exactly what it would compute itself."""

    tokens: Path | None  # None: not shared (the variant has no former, or no other variant reads its model)
    global_features: Path | None  # None: not shared

    def load(
        self, extractor: FeatureExtractor, index: int, frames: np.ndarray
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        """The episode's visual tokens (None without a former) and z_global, read where stored, else computed (and
        stored where a folder is set)."""
        name = f"episode_{index:06d}.safetensors"
        tokens = None
        if extractor.model is not None:
            tokens = _stored(self.tokens, name, partial(_chunked, extractor.visual_tokens, frames))
        return tokens, _stored(self.global_features, name, partial(_chunked, extractor.global_features, frames))


NOT_SHARED = SharedParts(None, None)


def _chunked(encode: Callable[[np.ndarray], torch.Tensor | None], frames: np.ndarray) -> torch.Tensor:
    """`encode` of `frames`, CHUNK at a time, on the CPU (where caches are written and demonstrations kept)."""
    return torch.cat([encode(frames[i : i + CHUNK]).cpu() for i in range(0, len(frames), CHUNK)])  # type: ignore[union-attr]


def _stored(folder: Path | None, name: str, compute: Callable[[], torch.Tensor]) -> torch.Tensor:
    if folder is None:
        return compute()
    path = folder / name
    if path.is_file():
        return load_file(str(path))["value"]
    value = compute()
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        save_file({"value": value.contiguous()}, str(tmp))
    return value


@torch.no_grad()
def _episode_tensors(
    extractor: FeatureExtractor, frames: np.ndarray, text: str | None, parts: bool, shared: SharedParts | None, i: int
) -> dict:
    """Features (or, with `parts`, visual tokens and z_global) of every frame, CHUNK at a time."""
    tokens, global_features = (shared or NOT_SHARED).load(extractor, i, frames)
    if parts:
        return {"features": global_features, "tokens": tokens.half()}  # type: ignore[union-attr]
    features = []
    for start in range(0, len(frames), CHUNK):
        rows = slice(start, start + CHUNK)
        ids, mask = extractor.encode_texts([text] * len(frames[rows]))
        chunk = tokens[rows] if tokens is not None else None
        features.append(extractor.features(Observation(chunk, ids, mask, global_features[rows])))
    return {"features": torch.cat(features).cpu()}


def demonstration_features(
    dataset: EpisodeDataset,
    episodes: list[int],
    camera: str,
    extractor: FeatureExtractor,
    cache: Path,
    *,
    parts: bool = False,
    shared: SharedParts | None = None,
    progress: bool = True,
) -> Demonstrations:
    """The features of `episodes` (with `parts`: visual tokens and z_global, to fine-tune the instance encoder),
    from the cache where present; an episode is written whole or not at all. With `shared`, the encoders' outputs
    are read from (or left in) the folders other variants share."""
    if parts and extractor.instance is None:
        raise ValueError(f"variant {extractor.variant.name} has no Embodied-former to fine-tune")
    cache.mkdir(parents=True, exist_ok=True)
    paths = {index: cache / f"episode_{index:06d}{'_parts' if parts else ''}.safetensors" for index in episodes}
    missing = [index for index in episodes if not paths[index].is_file()]
    if missing and extractor.variant.text == "plan":  # planned together (the loop below finds them remembered)
        extractor.plans(*first_frames(dataset, missing, camera))
    loaded: list[dict[str, torch.Tensor]] = []
    texts: list[str | None] = []
    for index in tqdm(episodes, desc=f"features ({camera})", disable=not progress):
        path = paths[index]
        if not path.is_file():
            episode = dataset.episode(index, [camera])
            frames = episode.images[camera]
            text = extractor.text_for(frames[0], episode.task)  # what a rollout of this reset plans from
            tensors = _episode_tensors(extractor, frames, text, parts, shared, index)
            tensors |= {"state": torch.from_numpy(episode.state), "action": torch.from_numpy(episode.action)}
            with atomic_write(path) as tmp:
                save_file(tensors, str(tmp), metadata={"text": json.dumps(text)})
        loaded.append(load_file(str(path)))
        with safe_open(str(path), "pt") as handle:
            texts.append(json.loads(handle.metadata()["text"]))
    features, state, action = (torch.cat([p[key] for p in loaded]) for key in ("features", "state", "action"))
    episode_of = torch.cat([torch.full((len(p["action"]),), i) for i, p in enumerate(loaded)])
    tokens = torch.cat([p["tokens"] for p in loaded]) if parts else None
    return Demonstrations(features, state, action, texts, episode_of, tokens)


def evaluation_steps(config: BCConfig) -> list[int]:
    """The steps after which `train_policy` evaluates: every `eval_every`, and the last."""
    return sorted({*range(config.eval_every, config.steps + 1, config.eval_every), config.steps})


@dataclass
class BCResult:
    history: list[dict[str, float]] = field(default_factory=list)  # {"step", "loss"} and {"step", "success_rate"}
    best_success: float = 0.0
    best_step: int = 0
    final_success: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def train_policy(
    policy: EmbodiedGPTPolicy,
    demos: Demonstrations,
    config: BCConfig,
    evaluate: Callable[[EmbodiedGPTPolicy], float] | None,
    *,
    progress: bool = True,
) -> BCResult:
    """Train the policy's head from the seed's initialisation (and a fine-tuned instance copy on `demos.tokens`);
    `evaluate(policy)` (a success rate) runs every `eval_every` steps and at the end, and the state of the best
    evaluation is restored (the final one when there is no evaluation)."""
    torch.manual_seed(config.seed)
    policy.head.initialise()
    if (policy.instance is None) != (demos.tokens is None):
        raise ValueError(
            "fine-tuning needs a policy with `finetune` set and the demonstrations' visual tokens (parts=True); "
            "a frozen policy needs neither"
        )
    ids, mask = policy.extractor.encode_texts(demos.texts) if demos.tokens is not None else (None, None)
    # fused: one kernel over every parameter; the per-tensor default made a step 1.7x as long (the head's first layer
    # is ~5000 x 256), 40 % of behaviour cloning's time
    optimizer = torch.optim.Adam(list(policy.trainable_parameters()), lr=config.lr, fused=True)
    modules = policy.trained_modules()
    rng = np.random.default_rng(config.seed)
    result, best_state = BCResult(), None
    evaluated_at = set(evaluation_steps(config))
    policy.train()
    bar = tqdm(range(1, config.steps + 1), desc="behaviour cloning", disable=not progress)
    recent: list[float] = []
    for step in bar:
        rows = torch.from_numpy(rng.integers(0, len(demos.action), size=config.batch_size))
        loss, _ = policy(demos.batch(rows, ids, mask))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        recent.append(loss.item())
        if step % LOG_EVERY == 0 or step == config.steps:  # the mean since the last entry: batches are noisy
            result.history.append({"step": step, "loss": float(np.mean(recent))})
            bar.set_postfix(loss=f"{np.mean(recent):.4f}")
            recent.clear()
        if evaluate is not None and step in evaluated_at:
            success = evaluate(policy.eval())
            policy.train()
            result.history.append({"step": step, "success_rate": success})
            result.final_success = success
            if best_state is None or success > result.best_success:
                result.best_success, result.best_step = success, step
                best_state = [{k: v.clone() for k, v in m.state_dict().items()} for m in modules]
    if best_state is not None:
        for module, state in zip(modules, best_state, strict=True):
            module.load_state_dict(state)
    policy.eval()
    return result
