"""The EgoCOT / EgoVQA build: ingest -> first cleaning -> clips -> keyframes -> LLM samples -> parse -> CLIP.

Work is done in shards of `shard_size` narrations. A shard's outputs (released-schema records, rich records,
rejects) are written together, atomically, when the whole shard is done; a finished shard is never redone. Inside
an unfinished shard, keyframes already on disk and LLM samples already in the cache are reused, so killing the run
at any point and running the same command again ends with every record exactly once and no repeated LLM request.
"""

from __future__ import annotations

import json
import logging
import re
from collections import Counter
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from embodiedgpt.configuration import Config, at_least, greater_than
from embodiedgpt.egocot.cleaning import NO_INTERACTION_PHRASES, clean
from embodiedgpt.egocot.clip_filter import ClipScorer
from embodiedgpt.egocot.clips import Clip, pair_clips
from embodiedgpt.egocot.generation import PROMPT_VERSION, egocot_request, egovqa_request, parse_cot, parse_qa
from embodiedgpt.egocot.keyframes import extract_keyframes, find_video
from embodiedgpt.egocot.narrations import load_narrations
from embodiedgpt.fileio import atomic_write, write_text_atomic
from embodiedgpt.llm_client import LLMError, LLMUnavailable, Sampler
from embodiedgpt.processing.plan_format import PlanParseError, format_plan
from embodiedgpt.processing.video import VIDEO_SUFFIXES, VideoWriter, decode_video

log = logging.getLogger(__name__)
Kind = Literal["egocot", "egovqa"]
KEYFRAME_VIDEO_FPS = 4


@dataclass(frozen=True)
class BuildConfig(Config):
    section = "EgoCOT build"
    narrations: str
    videos: str
    out: str
    kind: Kind = "egocot"
    alpha: float | None = None  # None: computed from the narrations (the paper's value is 4.9 s)
    limit: int | None = None  # first N narrations that survive the first cleaning
    size: int = 224
    clip_format: Literal["npy", "mp4"] = "npy"  # (8, 3, H, W) uint8 like the release, or an 8-frame mp4
    shard_size: int = 256
    caption_threshold: float = 0.2
    plan_threshold: float = 0.2
    no_interaction_phrases: tuple[str, ...] = NO_INTERACTION_PHRASES

    def problems(self) -> list[str]:
        problems = at_least(self, 8, "size") + at_least(self, 1, "shard_size")
        if self.alpha is not None:
            problems += greater_than(self, 0, "alpha")
        if self.limit is not None:
            problems += at_least(self, 1, "limit")
        return problems


class PendingClips(RuntimeError):
    """Clips the LLM could not answer yet: their shards stay unfinished, and a rerun retries exactly their requests
    (every reply that came is cached)."""

    def __init__(self, count: int, example: str) -> None:
        self.count = count
        super().__init__(f"{count} clips are waiting for the LLM ({example}); run the same command again to retry them")


@dataclass
class Manifest:
    config: dict[str, Any]
    alpha: float = 0.0
    model: str = ""
    clip_model: str | None = None
    prompt_version: str = PROMPT_VERSION
    counts: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    first_cleaning_percent: dict[str, float] = field(default_factory=dict)
    shards: list[str] = field(default_factory=list)
    pending: int = 0  # clips waiting for the LLM (their shards are not finished)


def _write_lines(path: Path, rows: list[dict[str, Any]]) -> None:
    write_text_atomic(path, "".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows))


def safe_name(key: str) -> str:
    """A file name for a narration key: only letters, digits, '.', '-' and '_' survive (no '/', no '..'), and a
    short hash of the key keeps two keys that differ only in the dropped characters apart."""
    import hashlib

    readable = re.sub(r"[^A-Za-z0-9._-]+", "_", key).strip("._") or "clip"
    return f"{readable[:80]}_{hashlib.sha256(key.encode()).hexdigest()[:8]}"


def _keyframes(clip: Clip, config: BuildConfig, clips_dir: Path) -> tuple[str, np.ndarray]:
    """The clip's keyframes (8, 3, H, W), from disk when a previous run saved them."""
    name = f"{safe_name(clip.narration.key)}.{config.clip_format}"
    path = clips_dir / name
    if path.is_file():
        return name, np.load(path) if config.clip_format == "npy" else decode_video(path).transpose(0, 3, 1, 2)
    frames = extract_keyframes(find_video(config.videos, clip.narration.video_uid), clip.start, clip.end, config.size)
    with atomic_write(path) as tmp:
        if config.clip_format == "npy":
            with tmp.open("wb") as handle:  # a file object: np.save would add ".npy" to a path
                np.save(handle, frames)
        else:
            with VideoWriter(tmp, KEYFRAME_VIDEO_FPS, (config.size, config.size)) as writer:
                for frame in frames.transpose(0, 2, 3, 1):
                    writer.write(np.ascontiguousarray(frame))
    return name, frames


@dataclass(frozen=True)
class Services:
    """A picklable recipe for the LLM sampler and the CLIP scorer, so that every Ray worker builds its own."""

    llm_base_url: str | None = None
    llm_model: str | None = None
    llm_local: str | None = None
    clip: str | None = None
    concurrency: int = 4
    budget: int | None = None  # per process (each Ray worker has its own)
    clip_bf16: bool = False

    def sampler(self, out: str | Path) -> Sampler:
        from embodiedgpt.llm_client import LocalChatBackend, OpenAIChatBackend, SampleCache, Sampling

        if bool(self.llm_local) == bool(self.llm_base_url):
            raise ValueError("give either --llm-base-url URL --llm-model NAME, or --llm-local DIR")
        if self.llm_base_url and not self.llm_model:
            raise ValueError("--llm-base-url needs --llm-model")
        backend: Any = (
            LocalChatBackend(self.llm_local) if self.llm_local else OpenAIChatBackend(self.llm_base_url, self.llm_model)  # type: ignore[arg-type]
        )
        return Sampler(backend, SampleCache(Path(out) / "cache"), Sampling(), self.concurrency, self.budget)

    def scorer(self) -> ClipScorer | None:
        return ClipScorer(self.clip, bf16=self.clip_bf16) if self.clip else None


def _ray_shard(row: dict[str, Any], config: BuildConfig, services: Services) -> dict[str, Any]:
    builder = Builder(config, services.sampler(config.out), services.scorer())
    builder._shard(row["clips"], row["name"])
    return {"name": row["name"]}


def run_shards_on_ray(config: BuildConfig, services: Services, shards: list[tuple[str, list[Clip]]]) -> None:
    """Unfinished shards as a Ray Dataset, one shard per task; outputs land in the same files as in-process."""
    try:
        import ray
        import ray.data
    except ImportError as error:
        raise ImportError("--runner ray needs Ray Data: pip install 'ray[data]'") from error
    if not ray.is_initialized():
        ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    items = [{"name": name, "clips": clips} for name, clips in shards]
    ray.data.from_items(items).map(partial(_ray_shard, config=config, services=services)).materialize()


class Builder:
    def __init__(self, config: BuildConfig, sampler: Sampler, scorer: ClipScorer | None = None) -> None:
        self.config, self.sampler, self.scorer = config, sampler, scorer
        self.out = Path(config.out)
        self.clips_dir = self.out / "clips"
        self.clips_dir.mkdir(parents=True, exist_ok=True)
        self.progress = False
        if scorer is None:
            log.warning("no CLIP model given: the CLIP filter is skipped and scores are null")

    def run(self, progress: bool = True, ray_services: Services | None = None) -> Manifest:
        """Build every shard not built yet; with `ray_services`, the unfinished shards run on Ray first."""
        self.progress = self.sampler.progress = progress
        config = self.config
        videos = Path(config.videos)
        if not videos.is_dir():
            raise FileNotFoundError(f"videos folder not found: {videos}")
        if not any(p.suffix.lower() in VIDEO_SUFFIXES for p in videos.iterdir()):
            raise FileNotFoundError(f"{videos} holds no videos ({', '.join(VIDEO_SUFFIXES)}): every clip would fail")
        narrations = load_narrations(config.narrations)
        kept, dropped, report = clean(narrations, config.no_interaction_phrases)
        if config.limit is not None:
            kept = kept[: config.limit]
        clips, alpha = pair_clips(kept, alpha=config.alpha, gaps_from=narrations)
        manifest = Manifest(asdict(config), alpha=alpha, model=self.sampler.backend.model)
        manifest.clip_model = self.scorer.name if self.scorer else None
        manifest.first_cleaning_percent = report.percentages()
        rejected: Counter[str] = Counter(dict(report.dropped))
        counts: Counter[str] = Counter(narrations=report.total, after_first_cleaning=report.kept, clips=len(clips))
        _write_lines(self.out / "rejects-cleaning.jsonl", [{"key": n.key, "reason": r} for n, r in dropped])
        shards = range(0, len(clips), config.shard_size)
        if ray_services is not None:
            pending = [
                (f"{n:05d}", clips[start : start + config.shard_size])
                for n, start in enumerate(shards)
                if not (self.out / f"records-{n:05d}.jsonl").is_file()
            ]
            if pending:
                run_shards_on_ray(config, ray_services, pending)
        waiting: list[str] = []
        for number, start in enumerate(tqdm(shards, desc=f"{config.kind} shards", disable=not progress)):
            name = f"{number:05d}"
            done = self.out / f"records-{name}.jsonl"
            if not done.is_file():
                waiting += self._shard(clips[start : start + config.shard_size], name)
                if waiting and not done.is_file():
                    continue
            rows = [json.loads(line) for line in done.read_text().splitlines()]
            rejects = [json.loads(line) for line in (self.out / f"rejects-{name}.jsonl").read_text().splitlines()]
            counts["records"] += len(rows)
            rejected.update(r["reason"] for r in rejects)
            manifest.shards.append(name)
        manifest.counts, manifest.rejected, manifest.pending = dict(counts), dict(rejected), len(waiting)
        self._write_rejects(manifest)
        (self.out / "manifest.json").write_text(json.dumps(asdict(manifest), indent=2) + "\n")
        if waiting:
            raise PendingClips(len(waiting), waiting[0])
        return manifest

    def _write_rejects(self, manifest: Manifest) -> None:
        """rejects.jsonl: every rejected narration, from the cleaning file and every shard (rebuilt each run)."""
        parts = [self.out / "rejects-cleaning.jsonl", *(self.out / f"rejects-{s}.jsonl" for s in manifest.shards)]
        with (self.out / "rejects.jsonl").open("w") as handle:
            for part in parts:
                handle.write(part.read_text())

    def _shard(self, clips: list[Clip], name: str) -> list[str]:
        """Builds the shard, or leaves it unfinished when the LLM could not answer some clips yet: returns those
        clips ("key: why")."""
        kind = self.config.kind
        rejects: list[dict[str, Any]] = []
        usable: list[tuple[Clip, str, np.ndarray]] = []
        for clip in tqdm(clips, desc=f"shard {name}: keyframes", leave=False, disable=not self.progress):
            try:
                image, frames = _keyframes(clip, self.config, self.clips_dir)
                usable.append((clip, image, frames))
            except (FileNotFoundError, ValueError) as error:
                rejects.append({"key": clip.narration.key, "reason": "video", "detail": str(error)})
        request = egocot_request if kind == "egocot" else egovqa_request
        samples = self.sampler.samples([request(clip.narration.caption) for clip, _, _ in usable])
        waiting = [
            f"{clip.narration.key}: {next(r for r in replies if isinstance(r, LLMUnavailable))}"
            for (clip, _, _), replies in zip(usable, samples, strict=True)
            if any(isinstance(r, LLMUnavailable) for r in replies)
        ]
        if waiting:  # nothing of the shard is final yet; its answered requests are cached for the rerun
            return waiting
        records, released = [], []
        for (clip, image, frames), replies in zip(usable, samples, strict=True):
            record, reason, sample_rejects = self._record(clip, image, frames, replies)
            rejects += sample_rejects
            if record is None:
                rejects.append({"key": clip.narration.key, "reason": reason})
                continue
            records.append(record)
            if kind == "egocot":
                released.append(
                    {
                        "image": image,
                        "caption": record["caption"],
                        "planing": record["plan_text"],
                        "score": record["score"],
                    }
                )
        if kind == "egocot":
            _write_lines(self.out / f"egocot-{name}.jsonl", released)
        _write_lines(self.out / f"rejects-{name}.jsonl", rejects)
        _write_lines(self.out / f"records-{name}.jsonl", records)  # last: its presence marks the shard done
        return []

    def _record(
        self, clip: Clip, image: str, frames: np.ndarray, replies: list[str | LLMError]
    ) -> tuple[dict[str, Any] | None, str, list[dict[str, Any]]]:
        """(record or None, why not, one reject row per failed sample: nothing is dropped silently)."""
        narration, kind = clip.narration, self.config.kind
        parsed: list[Any] = []
        failed: list[dict[str, Any]] = []
        for index, reply in enumerate(replies):
            row = {"key": narration.key, "sample": index}
            if isinstance(reply, LLMError):
                failed.append(row | {"reason": "sample_llm_error", "detail": str(reply)[:300]})
                continue
            try:
                parsed.append(parse_cot(reply, narration.caption) if kind == "egocot" else parse_qa(reply))
            except (PlanParseError, ValueError) as error:
                failed.append(row | {"reason": "sample_unparsable", "detail": str(error)[:300], "text": reply[:1000]})
        if not parsed:
            llm_failed = all(isinstance(r, LLMError) for r in replies)
            return None, "llm_error" if llm_failed else "unparsable", failed
        if kind == "egocot":
            candidates = [format_plan(p) for p in parsed]
        else:
            pairs = list(dict.fromkeys(pair for sample in parsed for pair in sample))
            candidates = [f"{q} {a}" for q, a in pairs]
        caption_score: float | None = None
        scores: list[float | None] = [None] * len(candidates)
        if self.scorer is not None:
            caption_score, *measured = self.scorer.scores(frames, [narration.caption, *candidates])
            scores = list(measured)
            if caption_score < self.config.caption_threshold:
                return None, "clip_caption", failed
        best = int(np.argmax([s if s is not None else 0.0 for s in scores])) if kind == "egocot" else 0
        best_score = scores[best] if scores else None
        if kind == "egocot" and best_score is not None and best_score < self.config.plan_threshold:
            return None, "clip_plan", failed
        record: dict[str, Any] = {
            "key": narration.key,
            "video_uid": narration.video_uid,
            "narration_source": narration.source,
            "timestamp": narration.timestamp,
            "clip_start": clip.start,
            "clip_end": clip.end,
            "image": image,
            "caption": narration.caption,
            "caption_score": caption_score,
            "model": self.sampler.backend.model,
            "prompt_version": PROMPT_VERSION,
            "failed_samples": [f["sample"] for f in failed],
        }
        if kind == "egocot":
            plan = parsed[best]
            record |= {
                "plan_text": candidates[best],
                "plan": plan.plan,
                "actions": [{"verb": a.verb, "args": a.args} for a in plan.actions],
                "score": scores[best],
                "plan_scores": scores,
            }
        else:
            kept = [
                {"question": q, "answer": a, "score": s}
                for (q, a), s in zip(pairs, scores, strict=True)
                if s is None or s >= self.config.plan_threshold
            ]
            if not kept:
                return None, "clip_qa", failed
            record["qa"] = kept
        return record, "", failed
