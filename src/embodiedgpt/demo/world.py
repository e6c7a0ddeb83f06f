"""The demo's small world: robot demonstrations turned into the inputs of the EgoCOT / EgoVQA builders, so that the
demo's training data comes out of the same builder code path as the real datasets.

    videos/<task>-<episode>[-<view>].mp4   one camera of one demonstration (the view named unless it is the
                                  control view), written at len(frames) fps: the episode lasts one second
    narrations_<split>.json        Ego4D layout: one narration "#C C <task>" per video at 0.5 s, whose clip spans
                                  the whole episode; or, grounded, k narrations at (j + 0.5) / k s, each saying
                                  what the simulator's state says at that moment ("#C C open the drawer; the drawer
                                  handle is near the gripper: to the left; the drawer is closed"), whose clips
                                  (the builder's pairing, b = 1 / k) are the k consecutive parts of the episode
    ExpertPlanBackend              the "LLM" of the build: it answers Listing 2 with the expert's own plan of that
                                  task (a different recorded paraphrase per sample; for a grounded narration its
                                  reach step says where the object is then) and Listing 3 with questions
                                  about the task and its object, and for a grounded narration the scene's own
                                  questions (where, how far, what state), so every answer says what was so
    grounded/                      frames from every few steps of each episode, captioned and questioned from the
                                  simulator's state (envs/grounding.py): where the object is relative to the
                                  gripper, how far, and its state; the image-text and LLaVA formats of stage 1;
                                  and plan queries: the episode's expert plan (grounded on its first frame, or
                                  as recorded), answered with the frame's scene
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from embodiedgpt.data.lerobot import EpisodeDataset
from embodiedgpt.envs.expert_plans import grounded_on, with_direction
from embodiedgpt.envs.grounding import Scene, describe
from embodiedgpt.fileio import write_text_atomic
from embodiedgpt.llm_client import Messages, Sampling
from embodiedgpt.processing.plan_format import Plan, format_plan
from embodiedgpt.processing.prompts import EGOCOT_PROMPT
from embodiedgpt.processing.video import VideoWriter

ACTOR = "C"


def video_uid(task: str, episode: int, view: str | None = None) -> str:
    """The video's name; `view`: the camera when it is not the control view."""
    return f"{task}-{episode:03d}" + (f"-{view}" if view else "")


def caption_of(task_text: str) -> str:
    """The narration's caption for a task (after the builder's normalisation: "#C C open the drawer" -> this)."""
    return f"{ACTOR} {task_text}"


def write_episode_videos(
    dataset: EpisodeDataset, task: str, episodes: Sequence[int], camera: str, out: Path, named: str | None = None
) -> None:
    """The `camera` videos of `episodes`; `named`: the view in their names (None for the control view)."""
    out.mkdir(parents=True, exist_ok=True)
    for index in episodes:
        path = out / f"{video_uid(task, index, named)}.mp4"
        if path.is_file():
            continue
        frames = dataset.episode(index, [camera]).images[camera]
        with VideoWriter(path, float(len(frames)), frames.shape[1:3]) as writer:
            for frame in frames:
                writer.write(np.ascontiguousarray(frame))


Narrations = list[tuple[float, str]]  # (timestamp in seconds, caption) of one video


def task_narrations(text: str) -> Narrations:
    """The video's one narration: the task, at 0.5 s (its clip spans the whole one-second episode)."""
    return [(0.5, caption_of(text))]


def grounded_narrations(
    dataset: EpisodeDataset, task: str, index: int, moments: int
) -> tuple[Narrations, dict[str, Scene]]:
    """`moments` narrations of one episode at (j + 0.5) / moments s, each the task and the scene at that frame, and
    each caption's scene (for the backend's grounded plans and EgoVQA answers)."""
    episode = dataset.episode(index, [])
    states = episode.environment_state
    narrations: Narrations = []
    scenes: dict[str, Scene] = {}
    for j in range(moments):
        when = (j + 0.5) / moments
        scene = describe(task, states[min(len(states) - 1, int(when * len(states)))], states[0])
        caption = caption_of(f"{episode.task}; {scene.caption()}")
        narrations.append((when, caption))
        scenes[caption] = scene
    return narrations, scenes


def write_narrations(entries: Sequence[tuple[str, Narrations]], path: Path) -> None:
    """(video uid, its narrations) pairs -> an Ego4D narration.json."""
    data = {
        uid: {
            "narration_pass_1": {
                "narrations": [{"timestamp_sec": when, "narration_text": f"#C {caption}"} for when, caption in timed]
            }
        }
        for uid, timed in entries
    }
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


def recorded_plans(dataset: EpisodeDataset) -> list[Plan]:
    """The expert plan of every episode, as the recorder stored it."""
    return [dataset.recorded_plan(i) for i in range(len(dataset))]


class ExpertPlanBackend:
    """A chat backend for the builders that knows the expert plans of each task instead of asking a model, and the
    scene of each grounded caption: its plan's reach step says where the object is (`with_direction`), and its
    questions ask where, how far and in what state."""

    model = "expert-plans-grounded"  # a cache of the plans before they were grounded is not read again

    def __init__(self, plans: dict[str, list[Plan]], scenes: dict[str, Scene] | None = None) -> None:
        if not plans or not all(plans.values()):
            raise ValueError("the expert-plan backend needs at least one plan per task")
        self.plans = {caption_of(task): variants for task, variants in plans.items()}
        self.scenes = scenes or {}

    def complete(self, messages: Messages, sampling: Sampling, sample_index: int) -> str:
        prompt = messages[-1]["content"]
        is_plan = prompt.startswith(EGOCOT_PROMPT)
        match = re.search(r"(?:Task|input): (?P<caption>.+?)\s*$", prompt)
        caption = match.group("caption") if match else ""
        task = caption.split("; ", 1)[0]  # a grounded caption: the task, then the scene
        if task not in self.plans or (task != caption and caption not in self.scenes):
            raise KeyError(f"no expert plan for the caption {caption!r}")
        variants = self.plans[task]
        plan = variants[sample_index % len(variants)]
        scene = self.scenes.get(caption)
        if is_plan:
            if scene is not None:
                plan = with_direction(plan, scene.direction)
            steps = "\n".join(f"{i}. {action}" for i, action in enumerate(plan.actions, start=1))
            return f"Task: {plan.task}\nplans: {plan.plan}\nActions:\n{steps}"
        thing = plan.actions[0].args[0] if plan.actions and plan.actions[0].args else "object"
        pairs = [
            ("What is the robot doing?", f"It is going to {plan.task}."),
            ("Which object does the robot handle first?", f"The {thing}."),
            *(scene.questions() if scene is not None else []),
        ]
        return "\n".join(f"question: {q}\nanswer: {a}" for q, a in pairs)


# the plan queries' plans: the episode's plan with its reach step grounded on the first frame ("(to the left)"),
# or as recorded (no direction: the former cannot copy the answer from the words)
PLAN_QUERIES = ("grounded", "plain")


@dataclass
class GroundedRows:
    """The grounded frames of some episodes, in stage 1's formats."""

    captions: list[dict[str, str]] = field(default_factory=list)  # image-text rows
    questions: list[dict[str, object]] = field(default_factory=list)  # LLaVA rows: one question each
    # LLaVA rows: the episode's plan, answered with the frame's scene; per PLAN_QUERIES kind asked for
    plan_queries: dict[str, list[dict[str, object]]] = field(default_factory=dict)

    def extend(self, other: GroundedRows) -> None:
        self.captions += other.captions
        self.questions += other.questions
        for kind, rows in other.plan_queries.items():
            self.plan_queries.setdefault(kind, []).extend(rows)


def grounded_frames(
    dataset: EpisodeDataset,
    task: str,
    episodes: Sequence[int],
    camera: str,
    stride: int,
    out: Path,
    plan_queries: Sequence[str] = (),
) -> GroundedRows:
    """Every `stride`-th frame of `episodes` as a PNG in `out`, with a caption that says where the object is and
    in what state, one question-answer turn per question of its scene, and the `plan_queries` kinds asked for
    (PLAN_QUERIES): the episode's expert plan (the text the former reads in the control loop), grounded on its
    first frame or as recorded, answered with the frame's scene, so that the former learns to read a plan as a
    question about the scene."""
    unknown = sorted(set(plan_queries) - set(PLAN_QUERIES))
    if unknown:
        raise ValueError(f"plan queries {unknown}: expected some of {PLAN_QUERIES}")
    out.mkdir(parents=True, exist_ok=True)
    rows = GroundedRows(plan_queries={kind: [] for kind in plan_queries})
    for index in episodes:
        episode = dataset.episode(index, [camera])
        frames, states = episode.images[camera], episode.environment_state
        plans: dict[str, str] = {}
        if plan_queries:  # only plan queries need the episode's recorded plan
            recorded = dataset.recorded_plan(index)
            grounded = grounded_on(recorded, task, states[0])
            plans = {kind: format_plan(grounded if kind == "grounded" else recorded) for kind in plan_queries}
        for t in range(0, len(frames), stride):
            name = f"{video_uid(task, index)}_{camera}_{t:04d}.png"
            if not (out / name).is_file():
                Image.fromarray(frames[t]).save(out / name)
            scene = describe(task, states[t], states[0])
            caption = scene.caption()
            rows.captions.append({"image": name, "caption": f"a robot arm about to {episode.task}; {caption}"})
            for k, (question, answer) in enumerate(scene.questions()):
                rows.questions.append({"id": f"{name}#{k}", "image": name, "conversations": _turn(question, answer)})
            for kind, plan in plans.items():
                turns = _turn(plan, caption)
                rows.plan_queries[kind].append({"id": f"{name}#plan-{kind}", "image": name, "conversations": turns})
    return rows


def _turn(question: str, answer: str) -> list[dict[str, str]]:
    return [{"from": "human", "value": f"<image>\n{question}"}, {"from": "gpt", "value": answer}]
