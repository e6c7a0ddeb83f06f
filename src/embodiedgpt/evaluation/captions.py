"""Caption metrics as the COCO caption toolkit defines them: PTB tokenisation (lower case, punctuation dropped),
corpus BLEU-1..4 with the closest reference length, METEOR 1.5, ROUGE-L (beta 1.2) and CIDEr-D (document
frequencies from the references, sigma 6, clipping, x10), computed by `pycocoevalcap` itself. The Java scorers
(the PTB tokenizer, METEOR) run where Java is on PATH; without it METEOR is skipped and a Python PTB-style
tokenizer stands in (said in the results). SPICE needs Stanford CoreNLP models that are a download: it runs only
where they are present, and is otherwise skipped with that message.
"""

from __future__ import annotations

import contextlib
import io
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from embodiedgpt.fileio import read_json

BLEU = ("BLEU-1", "BLEU-2", "BLEU-3", "BLEU-4")
METRICS = (*BLEU, "METEOR", "ROUGE-L", "CIDEr", "SPICE")
# The tokens the toolkit's PTBTokenizer drops after tokenising.
PUNCTUATION = {"''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-", ".", "?", "!", ",", ":", "-", "--", "...", ";"}
_BRACKETS = {"(": "-lrb-", ")": "-rrb-", "{": "-lcb-", "}": "-rcb-"}  # kept by the toolkit (lower-cased names)
_CLITICS = re.compile(r"(?i)(\w)(n't|'s|'re|'ve|'ll|'d|'m)\b")
_PTB_SPLIT = re.compile(r"(?i)n't|'(?:s|re|ve|ll|d|m)\b|\.\.\.|--|\w+(?:[.-]\w+)*\.?|[^\s\w]")


def _require_toolkit() -> None:
    try:
        import pycocoevalcap  # noqa: F401
    except ImportError as error:
        raise ImportError("caption metrics need pycocoevalcap: pip install 'embodiedgpt[eval]'") from error


def java_available() -> bool:
    return shutil.which("java") is not None


def python_ptb_tokenize(text: str) -> str:
    """A PTB-style tokenisation for machines without Java: contractions split, punctuation dropped, lower case."""
    tokens = _PTB_SPLIT.findall(_CLITICS.sub(r"\1 \2", text.replace("\n", " ")))
    words = [_BRACKETS.get(t, t.removesuffix(".") if t.count(".") == 1 else t) for t in tokens]
    return " ".join(t.lower() for t in words if t and t not in PUNCTUATION and not re.fullmatch(r"[^\w\s-]", t))


def tokenize(captions: dict[Any, list[str]], use_java: bool) -> dict[Any, list[str]]:
    if not use_java:
        return {key: [python_ptb_tokenize(c) for c in texts] for key, texts in captions.items()}
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    with contextlib.redirect_stdout(io.StringIO()):  # it prints a rate line per call
        return PTBTokenizer().tokenize({k: [{"caption": c} for c in texts] for k, texts in captions.items()})


def spice_available() -> bool:
    try:
        import pycocoevalcap
    except ImportError:
        return False
    lib = Path(pycocoevalcap.__file__).parent / "spice" / "lib"
    return java_available() and any(lib.glob("stanford-corenlp-3.6.0*.jar"))


@dataclass
class CaptionScores:
    corpus: dict[str, float]  # metric -> score over all items (the toolkit's numbers)
    per_item: dict[Any, dict[str, float]]  # item -> metric -> its own score
    skipped: dict[str, str] = field(default_factory=dict)  # metric -> why it did not run
    tokenizer: str = "ptb-java"
    notes: list[str] = field(default_factory=list)


def score_captions(
    references: dict[Any, list[str]], predictions: dict[Any, str], *, meteor: bool = True, spice: bool = False
) -> CaptionScores:
    """Scores of one caption per item against that item's references (only items with a prediction count)."""
    _require_toolkit()
    if not predictions:
        raise ValueError("no predictions to score")
    unknown = [k for k in predictions if k not in references]
    if unknown:
        raise ValueError(f"{len(unknown)} predictions have no references, e.g. {unknown[:3]}")
    empty = [k for k in predictions if not references[k]]
    if empty:
        raise ValueError(f"{len(empty)} items have an empty reference list, e.g. {empty[:3]}")
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge

    use_java = java_available()
    keys = list(predictions)
    gts = tokenize({k: references[k] for k in keys}, use_java)
    res = tokenize({k: [predictions[k]] for k in keys}, use_java)
    res = {k: [v[0] if v[0] else "<empty>"] for k, v in res.items()}  # the toolkit asserts non-empty hypotheses
    corpus: dict[str, float] = {}
    per_item: dict[Any, dict[str, float]] = {k: {} for k in keys}
    skipped: dict[str, str] = {}

    def record(name: str, total: float, items: Any) -> None:
        corpus[name] = float(total)
        for key, value in zip(keys, items, strict=True):
            per_item[key][name] = float(value)

    with contextlib.redirect_stdout(io.StringIO()):
        bleu, bleu_items = Bleu(4).compute_score(gts, res, verbose=0)
    for n, name in enumerate(BLEU):
        record(name, bleu[n], bleu_items[n])
    if not meteor:
        skipped["METEOR"] = "not asked for"
    elif not use_java:
        skipped["METEOR"] = "needs Java (not found on PATH)"
    else:
        from pycocoevalcap.meteor.meteor import Meteor

        scorer = Meteor()
        try:
            record("METEOR", *scorer.compute_score(gts, res))
        finally:  # its Java process would otherwise live until garbage collection
            scorer.meteor_p.kill()
            scorer.meteor_p.wait()
    record("ROUGE-L", *Rouge().compute_score(gts, res))
    record("CIDEr", *Cider().compute_score(gts, res))
    if not spice:
        skipped["SPICE"] = "not asked for (--spice)"
    elif not spice_available():
        skipped["SPICE"] = "needs Java and Stanford CoreNLP 3.6.0 models (a download; see pycocoevalcap's spice/)"
    else:
        from pycocoevalcap.spice.spice import Spice

        total, items = Spice().compute_score(gts, res)
        record("SPICE", total, [item["All"]["f"] for item in items])
    notes = []
    if len(keys) == 1:  # idf = log(#images) - log(df) is 0 for every n-gram of a one-image corpus
        notes.append("CIDEr-D is 0 on a single image: its document frequencies need a corpus of several")
    return CaptionScores(corpus, per_item, skipped, "ptb-java" if use_java else "python-ptb-style (no Java)", notes)


def load_coco_captions(path: str | Path) -> tuple[dict[int, str], dict[int, list[str]]]:
    """A COCO captions file (captions_val2014.json layout) -> (image id -> file name, image id -> captions)."""
    data = read_json(path, "COCO annotations file")
    if not isinstance(data, dict) or not isinstance(data.get("images"), list) or "annotations" not in data:
        raise ValueError(f"{path}: expected COCO captions with 'images' and 'annotations' lists")
    files = {int(image["id"]): str(image["file_name"]) for image in data["images"]}
    references: dict[int, list[str]] = {image_id: [] for image_id in files}
    for index, annotation in enumerate(data["annotations"]):
        image_id, caption = annotation.get("image_id"), annotation.get("caption")
        if image_id not in references or not isinstance(caption, str) or not caption.strip():
            raise ValueError(f"{path}: annotation {index} needs an 'image_id' among the images and a caption")
        references[image_id].append(caption)
    return files, {k: v for k, v in references.items() if v}


def load_coco_results(path: str | Path) -> dict[int, str]:
    """Predictions in the COCO results layout: [{"image_id": ..., "caption": ...}, ...]."""
    data = read_json(path, "predictions file")
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a JSON list of {{'image_id', 'caption'}}")
    predictions: dict[int, str] = {}
    for index, row in enumerate(data):
        if not isinstance(row, dict) or "image_id" not in row or not isinstance(row.get("caption"), str):
            raise ValueError(f"{path}: item {index} needs 'image_id' and a 'caption' string")
        if row["image_id"] in predictions:
            raise ValueError(f"{path}: image {row['image_id']} has two predictions")
        predictions[int(row["image_id"])] = row["caption"]
    return predictions
