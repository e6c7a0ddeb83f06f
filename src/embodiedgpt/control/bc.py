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

from embodiedgpt.control.features import FeatureExtractor, InstanceEncoder
from embodiedgpt.data.lerobot import EpisodeDataset
from embodiedgpt.fileio import atomic_write, write_text_atomic
from embodiedgpt.keys import OBS_STATE, image_key
from embodiedgpt.models.policy import GlobalEncoder, PolicyConfig, PolicyHead
from embodiedgpt.processing.video import keyframe_indices

POLICY_FILE, HEAD_FILE, INSTANCE_FILE = "policy.json", "head.safetensors", "instance.safetensors"
GLOBAL_FILE = "global_encoder.safetensors"  # only for a randomly initialised ResNet, which no folder can rebuild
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
    """Every frame of the chosen episodes: the policy's inputs, or with `tokens` the parts of them (to fine-tune
    the instance encoder, which then makes z_instance at every step)."""

    features: torch.Tensor  # (N, F) frozen features, or (N, G) z_global alone when `tokens` is set
    state: torch.Tensor  # (N, P)
    action: torch.Tensor  # (N, A)
    texts: list[str | None]  # per episode
    episode: torch.Tensor  # (N,) the position of each frame's episode in `texts`
    tokens: torch.Tensor | None = None  # (N, L, Dv) visual tokens, half precision

    @property
    def inputs(self) -> torch.Tensor:
        return torch.cat([self.features, self.state], dim=1)


def fingerprint(extractor: FeatureExtractor, camera: str, extra: dict[str, Any]) -> str:
    """Names the cache of one feature set: the variant, the encoders' identities, camera, pooling, precision."""
    key = {"variant": extractor.variant.name, "camera": camera, "pooling": extractor.pooling, **extra}
    key |= {"dtype": str(extractor.dtype), "projected": extractor.projected}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _episode_tensors(extractor: FeatureExtractor, frames: np.ndarray, text: str | None, parts: bool) -> dict:
    """Features (or, with `parts`, visual tokens and z_global) of every frame, 32 at a time."""
    chunks = [
        extractor.observe(frames[i : i + 32], [text] * len(frames[i : i + 32])) for i in range(0, len(frames), 32)
    ]
    if not parts:
        return {"features": torch.cat([extractor.features(o) for o in chunks])}
    tokens = torch.cat([o.tokens for o in chunks]).half()  # type: ignore[misc]
    return {"features": torch.cat([o.global_features for o in chunks]), "tokens": tokens}


def demonstration_features(
    dataset: EpisodeDataset,
    episodes: list[int],
    camera: str,
    extractor: FeatureExtractor,
    cache: Path,
    *,
    parts: bool = False,
    progress: bool = True,
) -> Demonstrations:
    """The features of `episodes` (with `parts`: visual tokens and z_global, to fine-tune the instance encoder),
    from the cache where present; an episode is written whole or not at all."""
    if parts and extractor.instance is None:
        raise ValueError(f"variant {extractor.variant.name} has no Embodied-former to fine-tune")
    cache.mkdir(parents=True, exist_ok=True)
    loaded: list[dict[str, torch.Tensor]] = []
    texts: list[str | None] = []
    for index in tqdm(episodes, desc=f"features ({camera})", disable=not progress):
        path = cache / f"episode_{index:06d}{'_parts' if parts else ''}.safetensors"
        if not path.is_file():
            episode = dataset.episode(index, [camera])
            frames = episode.images[camera]
            text = extractor.text_for(frames[keyframe_indices(len(frames))], episode.task)
            tensors = _episode_tensors(extractor, frames, text, parts)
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
    instance: InstanceEncoder | None = None,
    extractor: FeatureExtractor | None = None,
    progress: bool = True,
) -> tuple[PolicyHead, BCResult]:
    """Train the head (and, given a trainable `instance` copy with its `extractor`, its trainable parameters on
    `demos.tokens`); `evaluate(head)` (a success rate) runs every `eval_every` steps and at the end, and the state
    of the best evaluation is restored (the final one when there is no evaluation)."""
    torch.manual_seed(config.seed)
    if (instance is None) != (demos.tokens is None) or (instance is not None and extractor is None):
        raise ValueError("fine-tuning needs the demonstrations' visual tokens, a trainable instance and its extractor")
    texts = extractor.encode_texts(demos.texts) if extractor is not None else (None, None)

    def inputs_of(rows: torch.Tensor) -> torch.Tensor:
        if instance is None:
            return torch.cat([demos.features[rows], demos.state[rows]], dim=1)
        assert demos.tokens is not None
        ids, mask = (None if t is None else t[demos.episode[rows]] for t in texts)
        z = instance(demos.tokens[rows].to(extractor.dtype), ids, mask)  # type: ignore[union-attr]
        return torch.cat([z, demos.features[rows], demos.state[rows]], dim=1)

    width = inputs_of(torch.zeros(1, dtype=torch.long)).shape[1]
    head = PolicyHead(width, demos.action.shape[1], policy_config)
    trained = list(head.parameters()) + ([p for p in instance.parameters() if p.requires_grad] if instance else [])
    optimizer = torch.optim.Adam(trained, lr=config.lr)
    modules: list[torch.nn.Module] = [head] + ([instance] if instance is not None else [])
    rng = np.random.default_rng(config.seed)
    result, best_state = BCResult(), None
    bar = tqdm(range(1, config.steps + 1), desc="behaviour cloning", disable=not progress)
    recent: list[float] = []
    for step in bar:
        rows = torch.from_numpy(rng.integers(0, len(demos.action), size=config.batch_size))
        loss = head.loss(inputs_of(rows), demos.action[rows])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        recent.append(loss.item())
        if step % LOG_EVERY == 0 or step == config.steps:  # the mean since the last entry: batches are noisy
            result.history.append({"step": step, "loss": float(np.mean(recent))})
            bar.set_postfix(loss=f"{np.mean(recent):.4f}")
            recent.clear()
        if evaluate is not None and (step % config.eval_every == 0 or step == config.steps):
            for module in modules:
                module.eval()
            success = evaluate(head)
            for module in modules:
                module.train()
            result.history.append({"step": step, "success_rate": success})
            result.final_success = success
            if best_state is None or success > result.best_success:
                result.best_success, result.best_step = success, step
                best_state = [{k: v.clone() for k, v in m.state_dict().items()} for m in modules]
    if best_state is not None:
        for module, state in zip(modules, best_state, strict=True):
            module.load_state_dict(state)
    for module in modules:
        module.eval()
    return head, result


def save_policy(
    directory: Path,
    head: PolicyHead,
    info: dict[str, Any],
    instance: InstanceEncoder | None = None,
    global_encoder: GlobalEncoder | None = None,
) -> None:
    """head.safetensors + policy.json (dimensions, policy config, and where the features came from), the
    fine-tuned tensors of the instance encoder in instance.safetensors when there are any, and the global encoder's
    weights when they are random (a pretrained one is rebuilt from its folder)."""
    directory.mkdir(parents=True, exist_ok=True)
    save_file(head.state_dict(), str(directory / HEAD_FILE))
    if global_encoder is not None and not global_encoder.pretrained:
        save_file({k: v.contiguous() for k, v in global_encoder.state_dict().items()}, str(directory / GLOBAL_FILE))
    if instance is not None:
        tuned = {n: p.detach().contiguous() for n, p in instance.named_parameters() if p.requires_grad}
        save_file(tuned, str(directory / INSTANCE_FILE))
    payload = {"input_dim": head.input_dim, "action_dim": head.action_dim, "policy": asdict(head.config), **info}
    write_text_atomic(directory / POLICY_FILE, json.dumps(payload, indent=2) + "\n")


def read_policy_info(directory: Path) -> dict[str, Any]:
    """policy.json of a saved policy: its dimensions, policy config and where its features came from."""
    for name in (POLICY_FILE, HEAD_FILE):
        if not (directory / name).is_file():
            raise FileNotFoundError(f"{directory} is not a saved policy: {name} is missing")
    info: dict[str, Any] = json.loads((directory / POLICY_FILE).read_text())
    return info


def load_policy_head(directory: Path) -> tuple[PolicyHead, dict[str, Any]]:
    info = read_policy_info(directory)
    head = PolicyHead(info["input_dim"], info["action_dim"], PolicyConfig(**info["policy"]))
    head.load_state_dict(load_file(str(directory / HEAD_FILE)))
    return head.eval(), info


def load_policy(directory: Path, extractor: FeatureExtractor) -> ClosedLoopPolicy:
    """A saved policy driven by `extractor` (which must be the variant's, as policy.json records)."""
    head, info = load_policy_head(directory)
    if info.get("variant") not in (None, extractor.variant.name):
        raise ValueError(f"{directory} was trained on {info['variant']} features, not {extractor.variant.name}")
    if (directory / GLOBAL_FILE).is_file():
        extractor.global_encoder.load_state_dict(load_file(str(directory / GLOBAL_FILE)))
    elif not extractor.global_encoder.pretrained:  # another random ResNet would give other features
        raise ValueError(f"{directory}: the policy's random global encoder was not saved with it ({GLOBAL_FILE})")
    instance = None
    if info.get("finetune", "none") != "none":
        if extractor.instance is None or not (directory / INSTANCE_FILE).is_file():
            raise ValueError(f"{directory}: a fine-tuned policy needs {INSTANCE_FILE} and an Embodied-former")
        instance = extractor.instance.trainable_copy(info["finetune"])
        instance.load_state_dict(load_file(str(directory / INSTANCE_FILE)), strict=False)
        instance.eval()
    return ClosedLoopPolicy(extractor, head, info.get("camera", "left"), instance=instance)


class ClosedLoopPolicy:
    """Observation in, action out: the plan at the episode's first step (again every `replan_every` steps when
    set), the features, the head. Batched over the envs of an evaluation round."""

    batched = True

    def __init__(
        self,
        extractor: FeatureExtractor,
        head: PolicyHead,
        camera: str,
        replan_every: int | None = None,
        instance: InstanceEncoder | None = None,
        task_text: str | None = None,
    ) -> None:
        self.extractor, self.head, self.camera, self.replan_every = extractor, head.eval(), camera, replan_every
        self.instance = instance  # a fine-tuned copy of the extractor's instance encoder, if any
        self.task_text = task_text  # the task to plan for; default: the observation's `task` (not every vector
        # env carries text through its shared memory)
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
            tasks = (
                [self.task_text] * len(images)
                if self.task_text
                else [str(t) for t in np.asarray(obs["task"]).reshape(-1)]
            )
            if not all(t.strip() for t in tasks):
                raise ValueError("the observation carries no task text: give ClosedLoopPolicy(task_text=...)")
            self.texts = [self.extractor.text_for(images[i], tasks[i]) for i in range(len(images))]
        self.steps += 1
        with torch.no_grad():
            features = self.extractor.features(self.extractor.observe(images, self.texts), self.instance)
        return self.head.act(torch.cat([features, state], dim=1)).numpy()
