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
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from embodiedgpt.control.features import FeatureExtractor
from embodiedgpt.data.lerobot import EpisodeDataset
from embodiedgpt.fileio import atomic_write, write_text_atomic
from embodiedgpt.keys import OBS_STATE, image_key
from embodiedgpt.models.policy import PolicyConfig, PolicyHead
from embodiedgpt.processing.video import keyframe_indices

POLICY_FILE, HEAD_FILE = "policy.json", "head.safetensors"
LOG_EVERY = 100


@dataclass(frozen=True)
class BCConfig:
    steps: int = 20_000
    batch_size: int = 32
    lr: float = 1e-3
    eval_every: int = 1_000
    seed: int = 0

    def __post_init__(self) -> None:
        if min(self.steps, self.batch_size, self.eval_every) < 1 or self.lr <= 0:
            raise ValueError(f"behaviour cloning config {self}: steps, batch_size, eval_every >= 1 and lr > 0")


@dataclass
class Demonstrations:
    features: torch.Tensor  # (N, F)
    state: torch.Tensor  # (N, P)
    action: torch.Tensor  # (N, A)
    texts: list[str | None]  # per episode

    @property
    def inputs(self) -> torch.Tensor:
        return torch.cat([self.features, self.state], dim=1)


def fingerprint(extractor: FeatureExtractor, camera: str, extra: dict[str, Any]) -> str:
    """Names the cache of one feature set: the variant, the encoders' identities, camera, pooling, precision."""
    key = {"variant": extractor.variant.name, "camera": camera, "pooling": extractor.pooling, **extra}
    key["dtype"] = str(extractor.dtype)
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def demonstration_features(
    dataset: EpisodeDataset,
    episodes: list[int],
    camera: str,
    extractor: FeatureExtractor,
    cache: Path,
    *,
    progress: bool = True,
) -> Demonstrations:
    """The features of `episodes`, from the cache where present (an episode is written whole or not at all)."""
    cache.mkdir(parents=True, exist_ok=True)
    parts: list[dict[str, torch.Tensor]] = []
    texts: list[str | None] = []
    for index in tqdm(episodes, desc=f"features ({camera})", disable=not progress):
        path = cache / f"episode_{index:06d}.safetensors"
        if not path.is_file():
            episode = dataset.episode(index, [camera])
            frames = episode.images[camera]
            text = extractor.text_for(frames[keyframe_indices(len(frames))], episode.task)
            features = torch.cat(
                [extractor(frames[i : i + 32], [text] * len(frames[i : i + 32])) for i in range(0, len(frames), 32)]
            )
            tensors = {
                "features": features,
                "state": torch.from_numpy(episode.state),
                "action": torch.from_numpy(episode.action),
            }
            with atomic_write(path) as tmp:
                save_file(tensors, str(tmp), metadata={"text": json.dumps(text)})
        parts.append(load_file(str(path)))
        with safe_open(str(path), "pt") as handle:
            texts.append(json.loads(handle.metadata()["text"]))
    features, state, action = (torch.cat([p[key] for p in parts]) for key in ("features", "state", "action"))
    return Demonstrations(features, state, action, texts)


@dataclass
class BCResult:
    history: list[dict[str, float]] = field(default_factory=list)  # {"step", "loss"} and {"step", "success_rate"}
    best_success: float = 0.0
    best_step: int = 0
    final_success: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def train_policy(
    demos: Demonstrations,
    config: BCConfig,
    policy_config: PolicyConfig,
    evaluate: Callable[[PolicyHead], float] | None,
    *,
    progress: bool = True,
) -> tuple[PolicyHead, BCResult]:
    """Train the head; `evaluate(head)` (a success rate) runs every `eval_every` steps and at the end, and the head
    of the best evaluation is returned (the final one when there is no evaluation)."""
    torch.manual_seed(config.seed)
    inputs, actions = demos.inputs, demos.action
    head = PolicyHead(inputs.shape[1], actions.shape[1], policy_config)
    optimizer = torch.optim.Adam(head.parameters(), lr=config.lr)
    rng = np.random.default_rng(config.seed)
    result, best_state = BCResult(), None
    bar = tqdm(range(1, config.steps + 1), desc="behaviour cloning", disable=not progress)
    recent: list[float] = []
    for step in bar:
        rows = torch.from_numpy(rng.integers(0, len(inputs), size=config.batch_size))
        loss = head.loss(inputs[rows], actions[rows])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        recent.append(loss.item())
        if step % LOG_EVERY == 0 or step == config.steps:  # the mean since the last entry: batches are noisy
            result.history.append({"step": step, "loss": float(np.mean(recent))})
            bar.set_postfix(loss=f"{np.mean(recent):.4f}")
            recent.clear()
        if evaluate is not None and (step % config.eval_every == 0 or step == config.steps):
            head.eval()
            success = evaluate(head)
            head.train()
            result.history.append({"step": step, "success_rate": success})
            result.final_success = success
            if best_state is None or success > result.best_success:
                result.best_success, result.best_step = success, step
                best_state = {k: v.clone() for k, v in head.state_dict().items()}
    if best_state is not None:
        head.load_state_dict(best_state)
    return head.eval(), result


def save_policy(directory: Path, head: PolicyHead, info: dict[str, Any]) -> None:
    """head.safetensors + policy.json (dimensions, policy config, and where the features came from)."""
    directory.mkdir(parents=True, exist_ok=True)
    save_file(head.state_dict(), str(directory / HEAD_FILE))
    payload = {"input_dim": head.input_dim, "action_dim": head.action_dim, "policy": asdict(head.config), **info}
    write_text_atomic(directory / POLICY_FILE, json.dumps(payload, indent=2) + "\n")


def load_policy_head(directory: Path) -> tuple[PolicyHead, dict[str, Any]]:
    for name in (POLICY_FILE, HEAD_FILE):
        if not (directory / name).is_file():
            raise FileNotFoundError(f"{directory} is not a saved policy: {name} is missing")
    info = json.loads((directory / POLICY_FILE).read_text())
    head = PolicyHead(info["input_dim"], info["action_dim"], PolicyConfig(**info["policy"]))
    head.load_state_dict(load_file(str(directory / HEAD_FILE)))
    return head.eval(), info


class ClosedLoopPolicy:
    """Observation in, action out: the plan at the episode's first step (again every `replan_every` steps when
    set), the features, the head. Batched over the envs of an evaluation round."""

    batched = True

    def __init__(
        self, extractor: FeatureExtractor, head: PolicyHead, camera: str, replan_every: int | None = None
    ) -> None:
        self.extractor, self.head, self.camera, self.replan_every = extractor, head.eval(), camera, replan_every
        self.reset()

    def reset(self) -> None:
        self.texts: list[str | None] | None = None
        self.steps = 0

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        images = np.asarray(obs[image_key(self.camera)])
        state = torch.as_tensor(np.asarray(obs[OBS_STATE]), dtype=torch.float32)
        if images.ndim == 3:  # a single observation
            return self.select_action({k: np.asarray(v)[None] for k, v in obs.items()})[0]
        replan = self.replan_every is not None and self.steps % self.replan_every == 0
        if self.texts is None or replan or len(self.texts) != len(images):
            tasks = np.asarray(obs["task"]).reshape(-1)
            self.texts = [self.extractor.text_for(images[i], str(tasks[i])) for i in range(len(images))]
        self.steps += 1
        features = self.extractor(images, self.texts)
        return self.head.act(torch.cat([features, state], dim=1)).numpy()
