"""The learning-curve file of a training run, `curve.jsonl`: its name and its reader.

`training.run.learning_curve` appends one record per evaluated point (the greedy SR, SPL and NE of
each seed at a training step); `evaluation.sample_efficiency` and the reproduce suite read it back.
"""

from __future__ import annotations

import json
from pathlib import Path

CURVE_FILE = "curve.jsonl"


def read_curve(workdir: str | Path) -> list[dict]:
    """curve.jsonl's points in step order, the last record of a repeated step kept (a resumed
    run may evaluate a point twice)."""
    path = Path(workdir) / CURVE_FILE
    if not path.exists():
        return []
    points = {}
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            points[rec["step"]] = rec
    return [points[k] for k in sorted(points)]
