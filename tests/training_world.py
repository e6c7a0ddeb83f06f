"""A synthetic world for the training tests: four scenes as images and 8-frame clips, with the files of every stage.

A frozen random LLM outputs a near-uniform distribution that no visual prompt can steer, so the stages are tested
as the paper chains them: stage 0 teaches the LLM the answers, keyed by a tag word where the visual placeholder
will stand (under every prompt paraphrase, so that the prompt tells nothing); stage 1 teaches the former to put
the right "tag" there from the image; stage 2 answers a new question in a multi-turn chat, stage 3 plans from clips.
One query token and single-character tags keep the tag and the placeholder at the same token position.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from embodiedgpt.processing.prompts import CAPTION_PROMPTS, COT_PROMPTS

TAGS = ("Q", "Z", "X", "J")
CAPTIONS = ("a red cup on the table", "the robot opens the drawer", "a green apple in a bowl", "a sponge by the sink")
PLANS = (
    "Task: pick up the cup\nPlan: grasp the cup and lift it. Actions: 1. grasp(cup) 2. lift(cup)",
    "Task: open the drawer\nPlan: grasp the handle and pull it. Actions: 1. grasp(handle) 2. pull(handle)",
)
QUESTION = "What is in the scene?"


COLOURS = ((220, 40, 40), (40, 200, 40), (40, 40, 220), (200, 200, 200))


def scene(index: int, size: int = 40, shift: int = 0) -> np.ndarray:
    """(size, size, 3) uint8: a colour of its own and a dark band at its own height (moved down by `shift`)."""
    image = np.empty((size, size, 3), np.uint8)
    image[:] = COLOURS[index % len(COLOURS)]
    row = (index * size // 4 + shift) % size
    image[row : row + size // 4] = 10
    return image


def write_world(root: Path) -> dict[str, str]:
    """Writes every file; returns the --data spec of each stage."""
    images = root / "images"
    images.mkdir(parents=True, exist_ok=True)
    for i in range(len(TAGS)):
        Image.fromarray(scene(i)).save(images / f"{i}.png")
    pairs = [{"image": f"{i}.png", "caption": c} for i, c in enumerate(CAPTIONS)]
    (root / "pairs.jsonl").write_text("".join(json.dumps(p) + "\n" for p in pairs))

    text = [
        {"instruction": f"{TAGS[i]}\n{prompt}", "input": "", "output": CAPTIONS[i]}
        for i in range(len(TAGS))
        for prompt in CAPTION_PROMPTS
    ]
    text += [
        {"instruction": f"{TAGS[i]}\n{prompt}", "input": "", "output": PLANS[i]}
        for i in range(len(PLANS))
        for prompt in COT_PROMPTS
    ]
    (root / "alpaca.json").write_text(json.dumps(text))

    llava = [
        {
            "id": str(i),
            "image": f"{i}.png",
            "conversations": [
                {"from": "human", "value": f"<image>\n{QUESTION}"},
                {"from": "gpt", "value": caption},
                {"from": "human", "value": "Say it again."},
                {"from": "gpt", "value": caption},
            ],
        }
        for i, caption in enumerate(CAPTIONS)
    ]
    (root / "llava.json").write_text(json.dumps(llava))

    shards = root / "egocot"
    (shards / "clips").mkdir(parents=True, exist_ok=True)
    rows = []
    for i, plan in enumerate(PLANS):
        clip = np.stack([scene(i, shift=t) for t in range(8)]).transpose(0, 3, 1, 2)  # (8, 3, H, W)
        np.save(shards / "clips" / f"clip{i}.npy", clip)
        rows.append({"key": f"clip{i}", "image": f"clip{i}.npy", "plan_text": plan})
    (shards / "records-00000.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return {
        "0": "alpaca:" + str(root / "alpaca.json"),
        "1": f"image-text:{root / 'pairs.jsonl'},root={images}",
        "2": f"llava:{root / 'llava.json'},root={images}",
        "3": f"egocot-shards:{shards}",
    }
