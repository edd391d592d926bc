"""The JSONL / CSV training log."""

from __future__ import annotations

import contextlib
import json
import shutil
from pathlib import Path

from stlsynth.outputs import atomic_write, check_output_path, write_error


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
        """Start the new log as a temporary file beside ``path`` (a copy of the old log when
        appending): ``path`` itself changes only at :meth:`close`, all at once
        (:func:`~stlsynth.outputs.atomic_write`), so a failed write or a killed run leaves
        the old log as it was."""
        path = self.path
        exists = self.append and path.exists()
        self._stack = contextlib.ExitStack()
        self.fh = self._stack.enter_context(atomic_write(path, "a training log"))
        if exists:
            try:
                with path.open("rb") as old:
                    shutil.copyfileobj(old, self.fh)
            except OSError as exc:
                self._fail(exc)
        if not exists and not self.csv:
            self.write_raw({"type": "header", **self.header})

    def _fail(self, exc: OSError) -> None:
        """Drop the temporary file (the old log stays) and raise the write error."""
        fh, self.fh = self.fh, None
        if fh is not None:
            self._stack.__exit__(type(exc), exc, exc.__traceback__)
        raise write_error(self.path, "a training log", exc) from None

    def _put(self, text: str) -> None:
        try:
            self.fh.write(text.encode("utf-8"))
            self.fh.flush()
        except OSError as exc:
            self._fail(exc)

    def write_raw(self, rec: dict) -> None:
        self._put(json.dumps(rec) + "\n")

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
                self._put(",".join(self.csv_cols) + "\n")
        self._put(",".join("" if flat.get(c) is None else str(flat.get(c))
                           for c in self.csv_cols) + "\n")

    def close(self) -> None:
        """Put the log in place (renamed over ``path``); a second call does nothing."""
        fh, self.fh = self.fh, None
        if fh is not None:
            self._stack.close()


