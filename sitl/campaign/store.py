"""The campaign directory: the fsync'ed resume log, envelopes, the tidy table (one runner at a time)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from sitl.campaign.spec import CampaignError, Status, format_value


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Store:
    """A campaign directory (layout in the module docstring); one runner at a time (flock)."""

    RESULTS = "results.jsonl"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._lock = None
        self.dropped_torn_line = False
        self.skipped_lines = 0

    def __enter__(self) -> Store:
        if self.root.exists() and not self.root.is_dir():
            raise CampaignError(f"campaign directory {self.root} exists and is not a directory")
        (self.root / "envelopes").mkdir(parents=True, exist_ok=True)
        self._lock = open(self.root / ".lock", "w")
        try:
            import fcntl

            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - no flock (Windows): one runner is on trust
            pass
        except OSError:
            self._lock.close()
            raise CampaignError(f"another campaign runner is using {self.root}") from None
        return self

    def __exit__(self, *exc) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def clear(self) -> None:
        for name in (self.RESULTS, "results.csv", "results.parquet", "campaign.json"):
            (self.root / name).unlink(missing_ok=True)
        for d in ("envelopes", "histories", "report"):
            shutil.rmtree(self.root / d, ignore_errors=True)
        (self.root / "envelopes").mkdir(parents=True, exist_ok=True)

    def rows(self) -> list[dict]:
        """Every row of the log in order; a torn last line (crash mid-write) is cut off."""
        path = self.root / self.RESULTS
        if not path.exists():
            return []
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with open(path, "r+b") as f:
                f.truncate(cut)
            data = data[:cut]
            self.dropped_torn_line = True
        rows = []
        for line in data.splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:
                self.skipped_lines += 1
        return rows

    def finished(self, ids: set[str]) -> dict[str, dict]:
        """case id -> its last row, for cases of this campaign that finished (ok or diverged)."""
        out: dict[str, dict] = {}
        for r in self.rows():
            cid = r.get("case_id")
            if cid in ids:
                if r.get("status") in (Status.OK.value, Status.DIVERGED.value):
                    out[cid] = r
                else:
                    out.pop(cid, None)
        return out

    def append(self, row: dict) -> None:
        line = (json.dumps(row, sort_keys=True) + "\n").encode()
        with open(self.root / self.RESULTS, "ab") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def envelope_path(self, cid: str) -> Path:
        return self.root / "envelopes" / f"{cid}.npz"

    def write_envelope(self, cid: str, env: dict) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, **env)
        _atomic_write(self.envelope_path(cid), buf.getvalue())

    def read_envelope(self, cid: str) -> dict | None:
        p = self.envelope_path(cid)
        if not p.exists():
            return None
        with np.load(p) as z:
            return {k: z[k] for k in z.files}

    def write_json(self, name: str, obj) -> Path:
        p = self.root / name
        _atomic_write(p, (json.dumps(obj, indent=1, sort_keys=False) + "\n").encode())
        return p

    def write_table(self, rows: list[dict]) -> dict[str, Path]:
        """results.csv (and results.parquet when pyarrow is importable): one row per case."""
        import csv
        import io

        flat = [table_row(r) for r in rows]
        cols: list[str] = []
        for r in flat:
            cols += [k for k in r if k not in cols]
        lead = ["index", "case_id", "status"]
        tail = ["wall_seconds", "code_digest", "error"]
        cols = lead + [c for c in cols if c not in lead + tail] + [c for c in tail if c in cols]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
        w.writeheader()
        for r in flat:
            w.writerow({k: ("" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k]))
                        for k in cols})
        out = {"csv": self.root / "results.csv"}
        _atomic_write(out["csv"], buf.getvalue().encode())
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:  # pragma: no cover - CSV is the table; Parquet is a convenience
            return out
        tmp = self.root / f".results.parquet.tmp-{os.getpid()}"
        pq.write_table(pa.Table.from_pylist([{k: r.get(k) for k in cols} for r in flat]), tmp)
        os.replace(tmp, self.root / "results.parquet")
        out["parquet"] = self.root / "results.parquet"
        return out


def table_row(row: dict) -> dict:
    """A log row flattened for the tidy table (signs as a +/-/0 string, metrics as columns)."""
    out = {"index": row["index"], "case_id": row["case_id"], "status": row["status"]}
    for k, v in row.get("factors", {}).items():
        out[k] = format_value(v) if isinstance(v, list) else v
    for k, v in row.get("metrics", {}).items():
        out[k] = v
    out["wall_seconds"] = row.get("wall_seconds")
    out["code_digest"] = row.get("code_digest")
    out["error"] = row.get("error")
    return out
