"""What LeRobot's own loader expects of a v3.0 dataset beyond a consistent layout (part of
``flyinghand dataset check``); each a line naming the file and the point. Checked against the
loader itself in ``tests/test_lerobot_load.py``.

- ``meta/tasks.parquet``: pandas reads it with the task strings as the index (LeRobot looks a
  task up in the index and returns the index entry as ``item["task"]``).
- Data files: a feature of shape [1] is a plain scalar column (LeRobot's features map shape
  (1,) to a plain value, not a one-element list).
- ``meta/stats.json``: an entry for every feature, images and index columns included, with
  min, max, mean, std, count and the quantiles (a missing entry silently turns that feature's
  normalisation off there).
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from flyinghand.groundstation.dataset.layout import STATS_PATH, TASKS_PATH
from flyinghand.groundstation.dataset.stats import STAT_NAMES


def tasks_problems(root: Path) -> list[str]:
    path = root / TASKS_PATH
    if not path.exists():
        return [f"{TASKS_PATH}: missing"]
    try:
        schema = pq.read_schema(path)
    except Exception as exc:
        return [f"{TASKS_PATH}: unreadable parquet ({exc})"]
    meta = (schema.metadata or {}).get(b"pandas")
    index = json.loads(meta).get("index_columns", []) if meta else []
    if index != ["task"] or "task" not in schema.names:
        return [
            f"{TASKS_PATH}: the task strings are not the table's index (index {index or 'a range'}"
            "): LeRobot looks tasks up in the index, and item['task'] would be a row number"
        ]
    return []


def column_problems(name: Path, table: pa.Table, features: dict) -> list[str]:
    out = []
    for key, f in features.items():
        if f["dtype"] in ("video", "image") or key not in table.column_names:
            continue
        kind = table.schema.field(key).type
        if list(f["shape"]) == [1] and (
            pa.types.is_list(kind) or pa.types.is_fixed_size_list(kind)
        ):
            out.append(
                f"{name}: {key} is stored as {kind} for shape [1]; LeRobot's features give a "
                "plain scalar"
            )
    return out


def stats_problems(root: Path, features: dict) -> list[str]:
    path = root / STATS_PATH
    try:
        stats = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        return [f"{STATS_PATH}: unreadable ({exc})"]
    out = []
    missing = [k for k, f in features.items() if f["dtype"] != "string" and k not in stats]
    if missing:
        out.append(f"{STATS_PATH}: no entry for {', '.join(missing)}")
    for key, entry in stats.items():
        lacking = [s for s in STAT_NAMES if s not in entry]
        if lacking:
            out.append(f"{STATS_PATH}: {key} lacks {', '.join(lacking)}")
    return out
