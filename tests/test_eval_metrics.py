"""Evaluation metrics against hand-computed values and an independent CIDEr-D."""

from __future__ import annotations

import math
from collections import Counter

import pytest

from embodiedgpt.evaluation import captions
from embodiedgpt.evaluation.captions import python_ptb_tokenize, score_captions, tokenize
from embodiedgpt.evaluation.plan_metrics import score_plan, summarise_plans
from embodiedgpt.evaluation.vqa import exact_match, normalize_answer, vqa_accuracy

REFERENCES = {
    1: ["A man is riding a horse.", "A person rides a horse on the beach!"],
    2: ["Two dogs play in the snow."],
    3: ["A red cup on a wooden table.", "A cup sits on the table.", "The table holds a red mug."],
}
PREDICTIONS = {1: "A man riding a horse.", 2: "A dog playing in snow.", 3: "A red cup on the table."}
BP = math.exp(1 - 6 / 5)  # item 1: hypothesis of 5 words, closest reference 6 words


def test_bleu_of_one_pair_by_hand():
    scores = score_captions(REFERENCES, {1: PREDICTIONS[1]}, meteor=False)
    # unigrams 5/5; bigrams a-man, riding-a, a-horse of 4; trigrams riding-a-horse of 3; no 4-gram
    assert scores.corpus["BLEU-1"] == pytest.approx(BP, abs=1e-6)
    assert scores.corpus["BLEU-2"] == pytest.approx(BP * math.sqrt(3 / 4), abs=1e-6)
    assert scores.corpus["BLEU-3"] == pytest.approx(BP * (1 * 3 / 4 * 1 / 3) ** (1 / 3), abs=1e-6)
    assert scores.corpus["BLEU-4"] < 1e-3
    # ROUGE-L: LCS 5 with reference 1, P = 1, R = 5/6, beta = 1.2
    p, r, b2 = 1.0, 5 / 6, 1.2**2
    assert scores.corpus["ROUGE-L"] == pytest.approx((1 + b2) * p * r / (r + b2 * p), abs=1e-6)


def test_corpus_bleu_pools_counts_over_items():
    scores = score_captions(REFERENCES, {1: PREDICTIONS[1], 2: PREDICTIONS[2]}, meteor=False)
    # 10 hypothesis words against 12 closest-reference words; 5 + 2 clipped unigram matches
    assert scores.corpus["BLEU-1"] == pytest.approx(math.exp(1 - 12 / 10) * 7 / 10, abs=1e-6)
    assert scores.per_item[2]["BLEU-1"] == pytest.approx(math.exp(1 - 6 / 5) * 2 / 5, abs=1e-6)


def cider_d(references: dict[int, list[str]], predictions: dict[int, str], sigma: float = 6.0) -> float:
    """CIDEr-D from its definition (Vedantam et al.; the COCO toolkit's variant): tf-idf n-gram vectors with
    document frequencies over the references, clipped products, a Gaussian length penalty, mean over n = 1..4 and
    over references, x 10."""
    tokens = {k: [s.split() for s in v] for k, v in references.items()}
    hyps = {k: v.split() for k, v in predictions.items()}

    def grams(words: list[str], n: int) -> Counter:
        return Counter(tuple(words[i : i + n]) for i in range(len(words) - n + 1))

    df: Counter = Counter()
    for refs in tokens.values():
        for n in range(1, 5):
            df.update({g for ref in refs for g in grams(ref, n)})
    log_images = math.log(len(references))

    def vector(words: list[str], n: int) -> dict:
        return {g: c * (log_images - math.log(max(1.0, df[g]))) for g, c in grams(words, n).items()}

    total = 0.0
    for key, hyp in hyps.items():
        per_ref = []
        for ref in tokens[key]:
            penalty = math.exp(-((len(hyp) - len(ref)) ** 2) / (2 * sigma**2))
            score = 0.0
            for n in range(1, 5):
                vh, vr = vector(hyp, n), vector(ref, n)
                nh, nr = math.sqrt(sum(v * v for v in vh.values())), math.sqrt(sum(v * v for v in vr.values()))
                if nh and nr:
                    score += penalty * sum(min(v, vr.get(g, 0.0)) * vr.get(g, 0.0) for g, v in vh.items()) / (nh * nr)
            per_ref.append(score / 4)
        total += 10 * sum(per_ref) / len(per_ref)
    return total / len(hyps)


def test_cider_d_matches_an_independent_computation():
    scores = score_captions(REFERENCES, PREDICTIONS, meteor=False)
    tokenised_refs = tokenize(REFERENCES, captions.java_available())
    tokenised = {
        k: v[0] for k, v in tokenize({k: [p] for k, p in PREDICTIONS.items()}, captions.java_available()).items()
    }
    assert scores.corpus["CIDEr"] == pytest.approx(cider_d(tokenised_refs, tokenised), rel=1e-6)
    assert scores.corpus["CIDEr"] > 0


@pytest.mark.skipif(not captions.java_available(), reason="METEOR and the PTB tokenizer need Java")
def test_meteor_runs_and_the_python_tokenizer_agrees_with_the_toolkit():
    scores = score_captions(REFERENCES, PREDICTIONS)
    assert 0 < scores.corpus["METEOR"] < 1 and scores.tokenizer == "ptb-java"
    texts = ["A man's riding a horse, isn't he? (Yes!)", "Two dogs -- play in the snow...", "A 3.5 m well-known pole."]
    assert [python_ptb_tokenize(t) for t in texts] == tokenize({0: texts}, True)[0]


def test_without_java_meteor_is_skipped_with_a_message(monkeypatch):
    monkeypatch.setattr(captions, "java_available", lambda: False)
    scores = score_captions(REFERENCES, PREDICTIONS)
    assert "METEOR" not in scores.corpus and "Java" in scores.skipped["METEOR"]
    assert "SPICE" in scores.skipped and scores.tokenizer.startswith("python")


def test_caption_inputs_are_checked():
    with pytest.raises(ValueError, match="no references"):
        score_captions(REFERENCES, {9: "a cat"})
    with pytest.raises(ValueError, match="no predictions"):
        score_captions(REFERENCES, {})


def test_vqa_normalisation_and_leave_one_out_accuracy():
    assert normalize_answer("Two dogs.") == "2 dogs"
    assert normalize_answer("the red one!") == "red 1"
    assert normalize_answer("dont") == "don't"
    assert normalize_answer("3,000") == "3000"
    humans = ["yes"] * 4 + ["no"] * 6
    # n matching humans among 10: mean over leave-one-out subsets of min(matches / 3, 1)
    for n, expected in [(0, 0.0), (1, 0.3), (2, 0.6), (3, 0.9), (4, 1.0)]:
        assert vqa_accuracy("Yes", humans[4 - n : 4] + ["no"] * (10 - n)) == pytest.approx(expected)
    assert vqa_accuracy("no", humans) == 1.0
    assert exact_match("The drawer.", "drawer") == 1.0 and exact_match("cup", "mug") == 0.0
    with pytest.raises(ValueError, match="at least one"):
        vqa_accuracy("yes", [])


def test_plan_pairs_precision_recall_and_exact_match():
    reference = "Task: open the drawer Plan: pull it Actions: 1. grasp(handle, gripper) 2. pull(handle)"
    same = score_plan("Plan: pull Actions: 1. Grasp(the handle, gripper) 2. pull(handle)", reference)
    assert same.exact and same.precision == same.recall == 1.0
    partial = score_plan("Actions: 1. grasp(handle) 2. push(handle) 3. pull(handle)", reference)
    # predicted pairs: (grasp, handle) (push, handle) (pull, handle); expected: (grasp, handle) (grasp, gripper)
    # (pull, handle) -> 2 matched of 3 and 3
    assert (partial.matched, partial.predicted, partial.expected) == (2, 3, 3) and not partial.exact
    assert partial.f1 == pytest.approx(2 / 3)
    broken = score_plan("I would rather not.", reference)
    assert not broken.parsed and broken.error and broken.f1 == 0.0
    summary = summarise_plans([same, partial, broken])
    assert summary["parse_rate"] == pytest.approx(2 / 3)
    assert summary["precision"] == pytest.approx(5 / 6) and summary["recall"] == pytest.approx(5 / 9)
    assert summary["exact_match"] == pytest.approx(1 / 3)


def test_cider_on_one_image_says_why_it_is_zero():
    scores = score_captions(REFERENCES, {1: PREDICTIONS[1]}, meteor=False)
    assert scores.corpus["CIDEr"] == 0.0 and "single image" in scores.notes[0]
    assert not score_captions(REFERENCES, PREDICTIONS, meteor=False).notes
