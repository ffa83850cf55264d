"""`python -m phoenix.mllm.export_stock CHECKPOINT_DIR...`: add what stock Hugging Face tooling
needs (processor, chat template and, for the conv-stem tower, the model code: see
phoenix.mllm.hf_export) to checkpoints saved before Phoenix wrote those files. A training run
directory names its `model/`. The weights are not rewritten."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    from phoenix.mllm.checkpoint import CheckpointError, export_stock_files

    args = sys.argv[1:] if argv is None else argv
    if not args or any(a in ("-h", "--help") for a in args):
        print(__doc__)
        return 0 if args else 2
    status = 0
    for arg in args:
        try:
            print(f"{arg}: wrote {', '.join(export_stock_files(arg))}")
        except CheckpointError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = 1
    return status


if __name__ == "__main__":
    raise SystemExit(main())
