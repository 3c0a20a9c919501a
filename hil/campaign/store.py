"""The results folder of a campaign: one file per finished case, the table, the spec and provenance.

Layout (docs/campaigns.md)::

    OUT/spec.toml            the spec as given (copied)
    OUT/provenance.json      beamctl version, artifact sha256s, plant file, versions, host, scheduler, times
    OUT/cases/<id>.json      one row per finished case, written atomically when the case ends
    OUT/table.csv            every case of the spec that has finished: one row each (pandas.read_csv)
    OUT/summary.json         the printed summary (and the JSON of --json), figures' paths
    OUT/figures/*.png
    OUT/recordings/<id>/     HDF5 per case, only with campaign.record = true

A case is finished when its file exists; rerunning into the same folder skips every case whose file
says ``status = "done"`` (failed cases run again). Case ids carry a hash of the case's inputs, so a
changed spec does not take an old result for a new case.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any

__all__ = ["CampaignStore", "flatten_row", "TABLE2_COLUMNS"]

TABLE2_COLUMNS = ("table2_before_mm", "table2_peak_mm", "table2_after_mm")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _clean(v: Any) -> Any:
    """JSON-safe: NaN/inf as None."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def flatten_row(row: dict[str, Any]) -> dict[str, Any]:
    """A row for the CSV table: ``table2`` split into three columns, no traceback."""
    out = {k: v for k, v in row.items() if k not in ("table2", "traceback")}
    t2 = row.get("table2")
    if "table2" in row:
        for i, c in enumerate(TABLE2_COLUMNS):
            out[c] = t2[i] if t2 else None
    return out


class CampaignStore:
    """The folder ``out`` of one campaign (created)."""

    def __init__(self, out: str | Path) -> None:
        self.out = Path(out)
        self.cases_dir = self.out / "cases"
        self.cases_dir.mkdir(parents=True, exist_ok=True)

    @property
    def table_path(self) -> Path:
        return self.out / "table.csv"

    def finished(self) -> dict[str, dict[str, Any]]:
        """Rows already stored, by case id (unreadable files are ignored: the case runs again)."""
        rows = {}
        for p in sorted(self.cases_dir.glob("*.json")):
            try:
                row = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            if isinstance(row, dict) and "id" in row:
                rows[row["id"]] = row
        return rows

    def write_case(self, row: dict[str, Any]) -> None:
        """Store one finished case (atomically: a kill leaves the old file or the new one)."""
        _atomic_write(self.cases_dir / f"{row['id']}.json", json.dumps(_clean(row), indent=1, sort_keys=True))

    def write_text(self, name: str, text: str) -> Path:
        p = self.out / name
        _atomic_write(p, text)
        return p

    def write_table(self, rows: list[dict[str, Any]], columns_first: list[str]) -> Path:
        """The CSV table of ``rows`` (sorted by index): ``columns_first`` first, then every other key."""
        flat = [flatten_row(r) for r in sorted(rows, key=lambda r: r["index"])]
        cols = list(dict.fromkeys(["id", "index"] + columns_first + ["seed", "status"]))
        for r in flat:
            for k in r:
                if k not in cols:
                    cols.append(k)
        tmp = self.table_path.with_name(f".table.csv.{os.getpid()}.tmp")
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            for r in flat:
                w.writerow({k: ("" if v is None else v) for k, v in _clean(r).items()})
        os.replace(tmp, self.table_path)
        return self.table_path
