"""The sweep's results on disk: one JSON record per finished run, appended as each run ends.

An append-only JSON-lines file survives a kill at any moment: every finished run is one line written and synced
before the next starts, and a line cut short by the kill is ignored on reading. A re-run takes what is there
and flies only the runs without a record whose fingerprint matches (a changed mission or grid value flies again).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpcflight.sweep.spec import RunSpec

__all__ = ["RESULTS_FILE", "ResultStore", "Resume"]

RESULTS_FILE = "runs.jsonl"


@dataclass
class Resume:
    """What a (re-)started sweep has to do."""

    done: list[dict[str, Any]] = field(default_factory=list)  # records that still count
    pending: list[RunSpec] = field(default_factory=list)
    stale: int = 0  # records of runs whose mission has changed since (flown again)
    retried: int = 0  # failed runs flown again (--retry-failed)


class ResultStore:
    def __init__(self, out_dir: Path) -> None:
        self.path = Path(out_dir) / RESULTS_FILE
        self.skipped_lines = 0

    def records(self) -> dict[str, dict[str, Any]]:
        """run_id -> its latest record (a later line for the same run replaces an earlier one)."""
        out: dict[str, dict[str, Any]] = {}
        self.skipped_lines = 0
        if not self.path.exists():
            return out
        with open(self.path, encoding="utf-8") as fh:
            for line in fh:
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    self.skipped_lines += 1  # the line a kill cut short
                    continue
                if isinstance(rec, dict) and isinstance(rec.get("run_id"), str):
                    out[rec["run_id"]] = rec
                else:
                    self.skipped_lines += 1
        return out

    def append(self, record: dict[str, Any]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        line = json.dumps(record, sort_keys=True, default=str) + "\n"
        if self.path.exists() and self.path.stat().st_size > 0:
            with open(self.path, "rb") as fh:
                fh.seek(-1, os.SEEK_END)
                if fh.read(1) != b"\n":  # a line cut short by a kill: do not glue this record onto it
                    line = "\n" + line
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())

    def resume(self, runs: list[RunSpec], retry_failed: bool = False) -> Resume:
        recs = self.records()
        plan = Resume()
        for run in runs:
            rec = recs.get(run.run_id)
            if rec is None:
                plan.pending.append(run)
            elif rec.get("fingerprint") != run.fingerprint:
                plan.stale += 1
                plan.pending.append(run)
            elif rec.get("status") != "ok" and retry_failed:
                plan.retried += 1
                plan.pending.append(run)
            else:
                plan.done.append(rec)
        return plan
