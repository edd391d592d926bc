"""The JSONL / CSV training log."""

from __future__ import annotations

import json
from pathlib import Path

from stlsynth.outputs import check_output_path, write_error


class TrainLog:
    """JSONL training log (``.jsonl``) or CSV (``.csv``), one row per logged iteration."""

    def __init__(self, path: Path | None, header: dict, append: bool):
        """Checks ``path`` now but opens it only at the first record, so a run that fails
        before its first logged iteration leaves an existing log as it was."""
        self.path, self.fh, self.csv_cols = path, None, None
        self.header, self.append = header, append
        if path is None:
            return
        check_output_path(path, (".jsonl", ".csv"), "a training log")
        self.csv = path.suffix.lower() == ".csv"

    def _open(self) -> None:
        path = self.path
        exists = self.append and path.exists()
        try:
            self.fh = path.open("a" if exists else "w", encoding="utf-8")
        except OSError as exc:
            raise write_error(path, "a training log", exc) from None
        if not exists and not self.csv:
            self.write_raw({"type": "header", **self.header})

    def write_raw(self, rec: dict) -> None:
        self.fh.write(json.dumps(rec) + "\n")
        self.fh.flush()

    def write(self, rec: dict) -> None:
        if self.path is None:
            return
        if self.fh is None:
            self._open()
        if not self.csv:
            self.write_raw({"type": "iter", **rec})
            return
        flat = {k: v for k, v in rec.items() if not isinstance(v, dict | list)}
        for k, v in rec.get("params", {}).items():
            vals = v if isinstance(v, list) else [v]
            for i, x in enumerate(vals):
                flat[f"{k}[{i}]" if isinstance(v, list) else k] = x
        for k, v in rec.get("branches", {}).items():
            flat[f"branch_{k}"] = v
        if self.csv_cols is None:
            self.csv_cols = list(flat)
            if self.fh.tell() == 0:
                self.fh.write(",".join(self.csv_cols) + "\n")
        self.fh.write(",".join("" if flat.get(c) is None else str(flat.get(c))
                               for c in self.csv_cols) + "\n")
        self.fh.flush()

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()


