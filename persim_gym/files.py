"""Files written whole or not at all: a temporary name beside the target, then a rename."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` (parents created) so that no reader sees a partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_json_atomic(path: str | Path, obj: Any, indent: int = 1) -> Path:
    """:func:`write_text_atomic` of ``obj`` as JSON (non-JSON values via ``str``)."""
    return write_text_atomic(path, json.dumps(obj, indent=indent, default=str) + "\n")
