"""Reading whitespace- or comma-separated numeric text files with line-numbered errors.

Every dataset text file (trajectories, timestamps, calibration rows, image lists) goes through
`read_table`, so a malformed line is always reported as `file:line: what was expected`.
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np

from momentba_plugin.errors import DatasetError


def _split(line: str) -> List[str]:
    """Fields of a data line: comma-separated when it has a comma, else whitespace-separated."""
    return [f.strip() for f in line.split(",")] if "," in line else line.split()


def first_data_line(path, what: str = "file") -> Tuple[int, str]:
    """(line number, stripped text) of the first non-blank, non-comment line, or (0, '') if none."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{what} not found: {path}")
    with open(path, encoding="utf-8-sig") as f:
        for number, line in enumerate(f, start=1):
            line = line.strip()
            if line and not line.startswith("#"):
                return number, line
    return 0, ""


def read_lines(path, what: str = "file") -> List[Tuple[int, List[str]]]:
    """(line number, fields) for every non-blank line of `path` that does not start with '#'.

    Fields are split on commas when the line has one, else on whitespace. A UTF-8 byte-order
    mark is ignored. Raises DatasetError naming `what` and the path when the file is missing.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{what} not found: {path}")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read {what} {path}: {exc}") from exc
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        rows.append((number, _split(line)))
    return rows


def read_table(path, columns: Optional[int] = None, min_columns: int = 1, what: str = "file",
               layout: str = "") -> Tuple[np.ndarray, np.ndarray]:
    """Parse a numeric table: returns (values (N, C) float64, line numbers (N,) int).

    `columns` fixes the number of fields per row (else at least `min_columns`, and every row as
    many as the first). `layout` describes the expected row for error messages. An empty file,
    a row with the wrong number of fields or a field that is not a number raises DatasetError
    with the file and line number.
    """
    rows = read_lines(path, what)
    if not rows:
        raise DatasetError(f"{what} {path} has no data rows" + (f" (expected '{layout}')" if layout else ""))
    expected = columns if columns is not None else len(rows[0][1])
    if expected < min_columns:
        number, fields = rows[0]
        raise DatasetError(f"{path}:{number}: {what} row has {len(fields)} fields, expected at least "
                           f"{min_columns}" + (f" ('{layout}')" if layout else ""))
    values = np.empty((len(rows), expected))
    for k, (number, fields) in enumerate(rows):
        if len(fields) != expected:
            raise DatasetError(f"{path}:{number}: {what} row has {len(fields)} fields, expected {expected}"
                               + (f" ('{layout}')" if layout else ""))
        try:
            values[k] = [float(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not _is_number(f))
            shown = bad if len(bad) <= 40 else f"{bad[:40]}... ({len(bad)} characters)"
            raise DatasetError(f"{path}:{number}: {what} row has a field that is not a number: "
                               f"{shown!r}") from None
    return values, np.array([number for number, _ in rows], dtype=int)


def _is_number(field: str) -> bool:
    try:
        float(field)
    except ValueError:
        return False
    return True


def read_file_list(path, what: str, base_dir, stamp_divisor: float = 1.0, layout: str = "timestamp filename"):
    """(timestamps (N,) s, paths) from a list of `timestamp filename` rows (TUM rgb.txt, EuRoC data.csv).

    Timestamps are divided by `stamp_divisor` (1e9 for nanoseconds: float(ns) / 1e9, as evo
    converts); file names are relative to `base_dir`. Rows must have two fields and increasing timestamps, and every
    listed file must exist; otherwise DatasetError with the file (and line).
    """
    rows = read_lines(path, what)
    if not rows:
        raise DatasetError(f"{what} {path} has no rows (expected '{layout}')")
    stamps, files = np.empty(len(rows)), []
    for k, (number, fields) in enumerate(rows):
        try:
            if len(fields) != 2:
                raise ValueError
            stamps[k] = float(fields[0]) / stamp_divisor
        except ValueError:
            raise DatasetError(f"{path}:{number}: expected '{layout}', got {' '.join(fields)!r}") from None
        files.append(Path(base_dir) / fields[1])
    k = first_bad_row(np.diff(stamps) > 0)
    if k is not None:
        raise DatasetError(f"{path}:{rows[k + 1][0]}: timestamps must increase")
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise DatasetError(f"file listed in {path} not found: {missing[0]} ({len(missing)} missing in all)")
    return stamps, files


def first_bad_row(ok: np.ndarray) -> Optional[int]:
    """Index of the first False in a boolean row mask, or None when all rows are fine."""
    bad = np.flatnonzero(~np.asarray(ok, dtype=bool))
    return int(bad[0]) if bad.size else None


def timestamps_or_rate(times_path, n: int, rate_hz: float):
    """Frame timestamps (n,) s from `times_path` (one number per line) when it exists, else
    frame index / rate_hz. Returns (timestamps, where they came from). The file must hold n
    non-decreasing values."""
    times_path = Path(times_path)
    if not times_path.is_file():
        return np.arange(n) / rate_hz, f"frame index / {rate_hz:g} Hz (no {times_path.name})"
    values, lines = read_table(times_path, columns=1, what="timestamps file", layout="seconds")
    if len(values) != n:
        raise DatasetError(f"{times_path} has {len(values)} timestamps for {n} images")
    k = first_bad_row(np.isfinite(values[:, 0]))
    if k is None:
        k = first_bad_row(np.diff(values[:, 0]) >= 0)
        k = None if k is None else k + 1
    if k is not None:
        raise DatasetError(f"{times_path}:{lines[k]}: timestamps must be finite and not decrease")
    return values[:, 0], str(times_path)
