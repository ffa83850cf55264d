"""Does the MPM's own distribution help the MCM's second turn pick the corrected instruction?

On the held-out true failures of an exported correction dataset (`phoenix corrections export`),
score the 37 instructions twice: the MCM's turn 2 (its own turn-1 goal, its camera) and the MPM
(the task question on the record's own frame, the MPM's camera). Then report corrected top-1
against the corrector for: the MCM alone (what the closed loop does today), the MPM alone, the
MPM restricted to the MCM's gripper state, and the sum of log-probabilities with the MPM
weighted by lambda (a product of experts). Also how often each repeats the proposal.

    .venv/bin/python benchmarks/correction_fusion.py --mcm MCM_DIR --mpm MPM_DIR --data EXPORT_DIR
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phoenix.mllm.checkpoint import load_mllm  # noqa: E402
from phoenix.mllm.correction import correct  # noqa: E402
from phoenix.mllm.decoding import score_candidates  # noqa: E402
from phoenix.mllm.motion import mpm_human_turn  # noqa: E402
from phoenix.vocabulary import VOCABULARY, decompose, vocabulary_hash  # noqa: E402


def _image(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _own_frame(view_path: str, camera: str | None) -> str:
    """The record's own frame (the MPM's camera) next to an exported extra view:
    frames/EP/CAMERA/00005.png -> frames/EP/00005.png."""
    path = Path(view_path)
    return str(path.parent.parent / path.name) if camera and path.parent.name == camera else view_path


def _normalised(logprobs: np.ndarray) -> np.ndarray:
    top = logprobs.max()
    return logprobs - (top + np.log(np.exp(logprobs - top).sum()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mcm", type=Path, required=True)
    parser.add_argument("--mpm", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="an export directory (heldout.json, meta.json)")
    parser.add_argument("--sources", default="online", help="comma-separated record sources to keep ('' for all)")
    parser.add_argument("--lambdas", default="0.25,0.5,1,2")
    parser.add_argument("--out", type=Path, default=None, help="write the per-record scores here as JSON")
    args = parser.parse_args()

    meta = json.loads((args.data / "meta.json").read_text())
    root = Path(meta["image_root"])
    keep = {s for s in args.sources.split(",") if s}
    entries = [e for e in json.loads((args.data / "heldout.json").read_text())
               if e["record"]["failure"] and (not keep or e.get("source") in keep)]
    mcm = load_mllm(args.mcm, expected_vocabulary_hash=vocabulary_hash())
    mpm = load_mllm(args.mpm, expected_vocabulary_hash=vocabulary_hash())
    mcm.model.eval(), mpm.model.eval()
    lambdas = [float(x) for x in args.lambdas.split(",")]

    rows = []
    for e in tqdm(entries, desc="held-out failures", unit="record"):
        r = e["record"]
        wrist, frame = _image(root / e["image"]), _image(root / _own_frame(e["image"], meta.get("camera")))
        verdict = correct(mcm, wrist, r["task_text"], int(r["proposal"]))
        goal = verdict.goal or r["task_text"]
        s_mcm = _normalised(score_candidates(mcm, wrist, mpm_human_turn(goal), VOCABULARY).logprobs.astype(np.float64))
        s_mpm = _normalised(score_candidates(mpm, frame, mpm_human_turn(r["task_text"]), VOCABULARY).logprobs.astype(np.float64))
        rows.append({"id": e["id"], "proposal": int(r["proposal"]), "corrected": int(r["corrected"]),
                     "flagged": verdict.failure, "mcm": s_mcm.tolist(), "mpm": s_mpm.tolist()})
    if args.out:
        args.out.write_text(json.dumps(rows))

    def report(name: str, pick) -> None:
        right = [pick(x) == x["corrected"] for x in rows]
        repeat = [pick(x) == x["proposal"] for x in rows]
        flagged = [ok for ok, x in zip(right, rows) if x["flagged"]]
        print(f"{name:44s} top-1 {np.mean(right):6.1%}  on flagged {np.mean(flagged) if flagged else float('nan'):6.1%}"
              f"  repeats proposal {np.mean(repeat):6.1%}")

    print(f"{len(rows)} held-out true failures ({args.sources or 'all sources'}), {sum(x['flagged'] for x in rows)} flagged by the MCM")
    gripper = np.array([decompose(i)[1] or "-" for i in range(len(VOCABULARY))])
    report("MCM turn 2 (today)", lambda x: int(np.argmax(x["mcm"])))
    report("MPM alone", lambda x: int(np.argmax(x["mpm"])))
    report("MPM, restricted to the MCM's gripper state",
           lambda x: int(np.argmax(np.where(gripper == gripper[int(np.argmax(x["mcm"]))], x["mpm"], -np.inf))))
    for lam in lambdas:
        report(f"MCM + {lam:g} x MPM (log-probabilities)", lambda x, lam=lam: int(np.argmax(np.array(x["mcm"]) + lam * np.array(x["mpm"]))))
        report(f"MCM + {lam:g} x MPM, proposal excluded",
               lambda x, lam=lam: int(np.argmax(np.where(np.arange(len(VOCABULARY)) == x["proposal"], -np.inf,
                                                         np.array(x["mcm"]) + lam * np.array(x["mpm"])))))


if __name__ == "__main__":
    main()
