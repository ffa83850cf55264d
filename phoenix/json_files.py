"""Reading the JSON files runs and datasets keep (records, metas, conversations), with one error
for a missing file and one for a file that is not JSON, each in the caller's error type."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_json(path: Path, error: type[Exception], missing: str) -> Any:
    """The JSON in `path`; `error(missing)` when it is not a file, and `error("PATH: not JSON
    (...)")` when it does not parse (a binary file included), never a bare decoder error."""
    path = Path(path)
    if not path.is_file():
        raise error(missing)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not JSON ({exc})") from None
