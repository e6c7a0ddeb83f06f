"""The demo's small world: robot demonstrations turned into the inputs of the EgoCOT / EgoVQA builders, so that the
demo's training data comes out of the same builder code path as the real datasets.

    videos/<task>-<episode>.mp4   one camera of one demonstration, written at len(frames) fps: the episode lasts
                                  one second, and its narration at 0.5 s gets a clip spanning all of it
    narrations_<split>.json        Ego4D layout, one narration "#C C <task>" per video
    ExpertPlanBackend              the "LLM" of the build: it answers Listing 2 with the expert's own plan of that
                                  task (a different recorded paraphrase per sample) and Listing 3 with questions
                                  about the task and its object, so every plan says what the robot really did
    grounded/                      frames from every few steps of each episode, captioned and questioned from the
                                  simulator's state (envs/grounding.py): where the object is relative to the
                                  gripper, how far, and its state; the image-text and LLaVA formats of stage 1
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from embodiedgpt.data.lerobot import EpisodeDataset
from embodiedgpt.envs.grounding import describe
from embodiedgpt.fileio import write_text_atomic
from embodiedgpt.llm_client import Messages, Sampling
from embodiedgpt.processing.plan_format import Plan
from embodiedgpt.processing.prompts import EGOCOT_PROMPT
from embodiedgpt.processing.video import VideoWriter

ACTOR = "C"


def video_uid(task: str, episode: int) -> str:
    return f"{task}-{episode:03d}"


def caption_of(task_text: str) -> str:
    """The narration's caption for a task (after the builder's normalisation: "#C C open the drawer" -> this)."""
    return f"{ACTOR} {task_text}"


def write_episode_videos(dataset: EpisodeDataset, task: str, episodes: Sequence[int], camera: str, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for index in episodes:
        path = out / f"{video_uid(task, index)}.mp4"
        if path.is_file():
            continue
        frames = dataset.episode(index, [camera]).images[camera]
        with VideoWriter(path, float(len(frames)), frames.shape[1:3]) as writer:
            for frame in frames:
                writer.write(np.ascontiguousarray(frame))


def write_narrations(entries: Sequence[tuple[str, str]], path: Path) -> None:
    """(video uid, task text) pairs -> an Ego4D narration.json with one narration per video."""
    data = {
        uid: {"narration_pass_1": {"narrations": [{"timestamp_sec": 0.5, "narration_text": f"#C {caption_of(text)}"}]}}
        for uid, text in entries
    }
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


def recorded_plans(dataset: EpisodeDataset) -> list[Plan]:
    """The expert plan of every episode, as the recorder stored it."""
    return [Plan.from_dict(json.loads(row["plan_json"])) for row in dataset.episodes]


class ExpertPlanBackend:
    """A chat backend for the builders that knows the expert plans of each task instead of asking a model."""

    model = "expert-plans"

    def __init__(self, plans: dict[str, list[Plan]]) -> None:
        if not plans or not all(plans.values()):
            raise ValueError("the expert-plan backend needs at least one plan per task")
        self.plans = {caption_of(task): variants for task, variants in plans.items()}

    def complete(self, messages: Messages, sampling: Sampling, sample_index: int) -> str:
        prompt = messages[-1]["content"]
        is_plan = prompt.startswith(EGOCOT_PROMPT)
        match = re.search(r"(?:Task|input): (?P<caption>.+?)\s*$", prompt)
        caption = match.group("caption") if match else ""
        if caption not in self.plans:
            raise KeyError(f"no expert plan for the caption {caption!r}")
        variants = self.plans[caption]
        plan = variants[sample_index % len(variants)]
        if is_plan:
            steps = "\n".join(f"{i}. {action}" for i, action in enumerate(plan.actions, start=1))
            return f"Task: {plan.task}\nplans: {plan.plan}\nActions:\n{steps}"
        thing = plan.actions[0].args[0] if plan.actions and plan.actions[0].args else "object"
        return (
            f"question: What is the robot doing?\nanswer: It is going to {plan.task}.\n"
            f"question: Which object does the robot handle first?\nanswer: The {thing}."
        )


def grounded_frames(
    dataset: EpisodeDataset, task: str, episodes: Sequence[int], camera: str, stride: int, out: Path
) -> tuple[list[dict[str, str]], list[dict[str, object]]]:
    """Every `stride`-th frame of `episodes` as a PNG in `out`, with (image-text rows: a caption that says where
    the object is and in what state) and (LLaVA rows: one question-answer turn about it)."""
    out.mkdir(parents=True, exist_ok=True)
    captions: list[dict[str, str]] = []
    questions: list[dict[str, object]] = []
    for index in episodes:
        episode = dataset.episode(index, [camera])
        frames, states = episode.images[camera], episode.environment_state
        for t in range(0, len(frames), stride):
            name = f"{video_uid(task, index)}_{camera}_{t:04d}.png"
            if not (out / name).is_file():
                Image.fromarray(frames[t]).save(out / name)
            scene = describe(task, states[t], states[0])
            captions.append({"image": name, "caption": f"a robot arm about to {episode.task}; {scene.caption()}"})
            for k, (question, answer) in enumerate(scene.questions()):
                turns = [{"from": "human", "value": f"<image>\n{question}"}, {"from": "gpt", "value": answer}]
                questions.append({"id": f"{name}#{k}", "image": name, "conversations": turns})
    return captions, questions
