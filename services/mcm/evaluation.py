"""`phoenix eval mcm`: the MCM on held-out correction records (episodes it never saw).

Failure detection precision, recall and F1 against the corrector's verdicts; failure-type
accuracy on the true failures it caught (the type its reflection reads back to); the corrected
instruction's top-1 against the corrector on true failures, overall and per failure type; how
often a correction repeats the MPM's own (wrong) proposal; how the corrections that miss differ
from the corrector's (`correction_misses`: the `phoenix.failures.disagreement` kind of the MCM's
instruction against the corrector's, so a miss in the fine direction reads apart from a wrong
gripper state, which is what Stack_D0's frozen rule calls a failure); the top-1 of a model-free
reference, the proposal with only its gripper state set to the corrector's (`gripper_only_top1`);
detection per source (`per_source`: an export's held-out side mixes online, expert and phoenix
episodes, and expert ticks can only be false alarms, so runs with other mixes compare by source);
and a failure-type confusion PNG.

Two figures take detection and correction apart. With scored decoding every record's P(Yes) is
kept, so precision, recall and F1 are given at every threshold from the same pass
(`detection_curve`, drawn as a PNG with the threshold used marked): reading a better threshold
off the held-out side is choosing on the test set, so it is shown, not applied. And the second
turn is also run on the true failures the first turn missed, from the goal of its most probable
"Yes." answer (`corrected_top1_forced`): the corrected top-1 a perfect detector would give this MCM.
"""

from __future__ import annotations

import json
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from phoenix.failures import DISAGREEMENTS, FAILURE_TYPES, disagreement, read_failure_type
from phoenix.timing import elapsed_ms
from phoenix.vocabulary import decompose, instruction_index
from services.mcm.data import load_items

NONE = "no failure"


@dataclass
class MCMEvalResult:
    split: str
    decoding: str
    records: int
    failures: int
    precision: float | None
    recall: float | None
    f1: float | None
    type_accuracy: float | None  # on true failures it flagged
    corrected_top1: float | None  # on true failures: its instruction == the corrector's
    corrected_top1_flagged: float | None  # on true failures it flagged
    repeats_proposal: float | None  # on true failures it flagged: its "correction" is the MPM's proposal
    per_type_top1: dict[str, float] = field(default_factory=dict)
    # on true failures: how the MCM's instruction differs from the corrector's ("exact": it does not)
    correction_misses: dict[str, float] = field(default_factory=dict)
    # on true failures: the proposal's directions with the corrector's gripper state, no model
    gripper_only_top1: float | None = None
    ms_p50: float = 0.0
    confusion_png: str | None = None
    threshold: float = 0.5  # scored decoding's failure threshold on P(Yes), the one applied
    per_source: dict[str, dict] = field(default_factory=dict)  # source -> records, failures, false_alarms, precision, recall, f1
    # scored: [{threshold, precision, recall, f1}] on the same records, thresholds 0.05 ... 0.95
    detection_curve: list[dict] = field(default_factory=list)
    detection_curve_png: str | None = None
    # on true failures, the unflagged ones given the second turn anyway (scored decoding only)
    corrected_top1_forced: float | None = None

    def to_json(self) -> dict:
        return asdict(self)


def _ratio(num: int, den: int) -> float | None:
    return num / den if den else None


@dataclass
class _Detection:
    """Counts of flagged and missed failures, for precision, recall and F1."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    records: int = 0

    @property
    def failures(self) -> int:
        return self.tp + self.fn

    def add(self, truth: bool, flagged: bool) -> None:
        self.records += 1
        self.tp += truth and flagged
        self.fp += flagged and not truth
        self.fn += truth and not flagged

    def scores(self) -> tuple[float | None, float | None, float | None]:
        precision, recall = _ratio(self.tp, self.tp + self.fp), _ratio(self.tp, self.tp + self.fn)
        if precision and recall:
            return precision, recall, f_beta(precision, recall, 1.0)
        return precision, recall, (0.0 if self.tp + self.fp + self.fn else None)

    def to_json(self) -> dict:
        precision, recall, f1 = self.scores()
        return {"records": self.records, "failures": self.failures, "false_alarms": self.fp,
                "precision": precision, "recall": recall, "f1": f1}


CURVE_THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(1, 20))


def detection_curve(truths: list[bool], probabilities: list[float],
                    thresholds: tuple[float, ...] = CURVE_THRESHOLDS) -> list[dict]:
    """Precision, recall and F1 when a failure is flagged at P(Yes) >= each threshold."""
    points = []
    for threshold in thresholds:
        counts = _Detection()
        for truth, p in zip(truths, probabilities):
            counts.add(truth, p >= threshold)
        precision, recall, f1 = counts.scores()
        points.append({"threshold": threshold, "precision": precision, "recall": recall, "f1": f1})
    return points


def with_gripper_of(proposal: int, other: int) -> int:
    """`proposal`'s directions with `other`'s gripper state (the slight adjustment has none: kept)."""
    directions, _ = decompose(proposal)
    _, gripper = decompose(other)
    if gripper is None or not directions:
        return proposal
    return instruction_index(directions, gripper)


def evaluate_mcm(checkpoint: Path, data: Path, split: str = "heldout", decoding: str = "scored",
                 out: Path | None = None, limit: int | None = None, progress: bool = True,
                 threshold: float | None = None) -> MCMEvalResult:
    """`threshold` None: the checkpoint's (`failure_threshold`: calibrated, else 0.5)."""
    from phoenix.mllm.checkpoint import load_mllm
    from phoenix.mllm.correction import correct, failure_threshold
    from phoenix.plots import plot_confusion, plot_threshold_curve
    from phoenix.vocabulary import vocabulary_hash

    mllm = load_mllm(checkpoint, expected_vocabulary_hash=vocabulary_hash())
    mllm.model.eval()
    threshold = failure_threshold(mllm) if threshold is None else threshold
    items = load_items(data, split)[:limit] if limit else load_items(data, split)
    overall, by_source = _Detection(), defaultdict(_Detection)
    typed_right = 0
    fixed = fixed_flagged = repeats = 0  # the flagged true failures are overall.tp
    per_type: dict[str, list[bool]] = defaultdict(list)
    misses: Counter = Counter()
    gripper_only = 0
    labels = [NONE, *FAILURE_TYPES, "unreadable"]
    confusion = np.zeros((len(labels), len(labels)), dtype=np.int64)
    times = []
    truths, probabilities = [], []
    forced = 0  # true failures whose second turn is right, flagged or not
    for item in tqdm(items, desc=f"eval mcm {split}", unit="record", disable=not progress):
        start = time.perf_counter()
        result = correct(mllm, item.image, item.task_text, item.proposal, decoding, threshold=threshold,
                         previous=item.previous, exact=True)  # the curves and the calibration need P(Yes) itself
        times.append(elapsed_ms(start))
        predicted_type = (read_failure_type(result.reflection or "") or "unreadable") if result.failure else NONE
        truth_type = item.failure_type if item.failure and item.failure_type in FAILURE_TYPES else (NONE if not item.failure else "unreadable")
        confusion[labels.index(truth_type), labels.index(predicted_type)] += 1
        overall.add(item.failure, result.failure)
        if result.failure_probability is not None:
            truths.append(item.failure)
            probabilities.append(result.failure_probability)
        by_source[item.source or "unknown"].add(item.failure, result.failure)
        if item.failure:
            right = result.instruction == item.corrected
            misses[disagreement(result.instruction, item.corrected) or "exact"] += 1
            gripper_only += with_gripper_of(item.proposal, item.corrected) == item.corrected
            fixed += right
            per_type[item.failure_type or "unknown"].append(right)
            if result.failure:
                fixed_flagged += right
                repeats += result.instruction == item.proposal
                typed_right += predicted_type == item.failure_type
            second = result
            if not result.failure and decoding == "scored":  # threshold 0: from its most probable "Yes." answer
                second = correct(mllm, item.image, item.task_text, item.proposal, decoding, threshold=0.0,
                                 previous=item.previous)
            forced += second.instruction == item.corrected
    precision, recall, f1 = overall.scores()
    failures, flagged_true = overall.failures, overall.tp
    curve = detection_curve(truths, probabilities) if len(truths) == len(items) and items else []
    png = curve_png = None
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        png = str(plot_confusion(confusion, labels, out / f"mcm_confusion_{split}_{decoding}.png",
                                 f"MCM failure types, {split} ({decoding})", ylabel="corrector's type (count)"))
        if curve:
            curve_png = str(plot_threshold_curve(curve, threshold, out / f"mcm_detection_{split}.png",
                                                 f"MCM failure detection against P(Yes) threshold, {split}"))
    result = MCMEvalResult(
        split=split, decoding=decoding, records=len(items), failures=failures, precision=precision, recall=recall, f1=f1,
        type_accuracy=_ratio(typed_right, flagged_true), corrected_top1=_ratio(fixed, failures),
        corrected_top1_flagged=_ratio(fixed_flagged, flagged_true), repeats_proposal=_ratio(repeats, flagged_true),
        per_type_top1={k: float(np.mean(v)) for k, v in sorted(per_type.items())},
        correction_misses={k: misses[k] / failures for k in ("exact", *DISAGREEMENTS) if misses[k]},
        gripper_only_top1=_ratio(gripper_only, failures),
        ms_p50=float(np.median(times)) if times else 0.0, confusion_png=png, threshold=threshold,
        per_source={k: v.to_json() for k, v in sorted(by_source.items())},
        detection_curve=curve, detection_curve_png=curve_png,
        corrected_top1_forced=_ratio(forced, failures) if decoding == "scored" else None,
    )
    if out is not None:
        (Path(out) / f"mcm_eval_{split}_{decoding}.json").write_text(json.dumps(result.to_json(), indent=1))
    return result


def source_counts(data: Path, split: str = "heldout") -> Counter:
    return Counter(it.source for it in load_items(data, split))


def f_beta(precision: float | None, recall: float | None, beta: float) -> float | None:
    """F-beta of one curve point (beta < 1 weighs precision more); 0 where nothing is flagged."""
    if recall is None:
        return None
    if precision is None or precision + recall == 0:
        return 0.0
    b2 = beta * beta
    return (1 + b2) * precision * recall / (b2 * precision + recall)


def best_threshold(curve: list[dict], beta: float = 1.0) -> dict | None:
    """The detection curve's point of best F-beta (the lowest threshold on a tie), with its
    `fbeta` and `beta` added; None without one. beta 1 is F1."""
    points = [{**p, "beta": beta, "fbeta": f_beta(p["precision"], p["recall"], beta)} for p in curve]
    points = [p for p in points if p["fbeta"] is not None]
    return max(points, key=lambda p: (p["fbeta"], -p["threshold"])) if points else None


def calibrate(checkpoint: Path, point: dict, data: Path, split: str) -> Path:
    """Record `point`'s threshold in the checkpoint (`extra["failure_threshold"]`, with where it was
    chosen), so in-process correctors and the server flag failures there unless told otherwise."""
    from phoenix.mllm.checkpoint import CheckpointError, MLLMMeta, resolve_model_dir

    model_dir = resolve_model_dir(checkpoint)
    meta = MLLMMeta.load(model_dir)
    if meta is None or meta.purpose != "mcm":
        raise CheckpointError(f"{checkpoint}: not an MCM checkpoint, nothing to calibrate")
    meta.extra["failure_threshold"] = float(point["threshold"])
    meta.extra["failure_threshold_chosen_on"] = {
        "data": str(data), "split": split, "f1": point["f1"], "precision": point["precision"], "recall": point["recall"],
        **({"beta": point["beta"], "fbeta": point["fbeta"]} if "beta" in point else {})}
    meta.save(model_dir)
    return model_dir
