"""Read a run directory written by :class:`app.flightlog.writer.FlightLogWriter`.

:func:`read_run` returns a :class:`FlightLog`: the header and the records grouped
by type, with the sampled streams (telemetry, setpoints) as numpy arrays. Any
malformed line raises :class:`app.errors.FlightLogError` naming the file and line,
except a truncated last line (a run killed mid-write), which is skipped and counted.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.errors import FlightLogError
from app.flightlog.writer import FORMAT, HEADER_NAME, LOG_NAME

__all__ = ["Stream", "FlightLog", "read_run"]


@dataclass(frozen=True, eq=False)
class Stream:
    """A sampled stream.

    Attributes
    ----------
    t_s : (N,) ndarray
        Times, seconds.
    p_W : (N, 3) ndarray
        Positions, metres, F_W.
    v_W : (N, 3) ndarray
        Velocities, m/s, F_W (zeros where the record has none).
    """

    t_s: NDArray[np.float64]
    p_W: NDArray[np.float64]
    v_W: NDArray[np.float64]

    @classmethod
    def from_records(cls, recs: list[dict[str, Any]]) -> "Stream":
        n = len(recs)
        t = np.array([r["t_s"] for r in recs], dtype=float) if n else np.zeros(0)
        p = np.array([_vec(r, "p_W") for r in recs], dtype=float).reshape(n, 3)
        v = np.array([_vec(r, "v_W") for r in recs], dtype=float).reshape(n, 3)
        return cls(t, p, v)

    def __len__(self) -> int:
        return len(self.t_s)


def _vec(rec: dict[str, Any], key: str) -> list[float]:
    v = rec.get(key)
    if v is None:
        return [np.nan, np.nan, np.nan]
    return [np.nan if x is None else float(x) for x in v]


@dataclass(frozen=True, eq=False)
class FlightLog:
    """One run: header and records.

    Attributes
    ----------
    run_dir : Path
    header : dict
        ``run.json`` (``format``, ``mission``, ``world``, ...).
    records : dict of str to list of dict
        Every record, grouped by ``type``, in file order.
    telemetry, setpoints : Stream
    truncated_lines : int
        Unparseable final lines skipped (0 for a cleanly closed log).
    """

    run_dir: Path
    header: dict[str, Any]
    records: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    telemetry: Stream = field(default_factory=lambda: Stream(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))))
    setpoints: Stream = field(default_factory=lambda: Stream(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))))
    truncated_lines: int = 0

    def of(self, type_: str) -> list[dict[str, Any]]:
        """The records of one type (empty list if none)."""
        return self.records.get(type_, [])

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        """``event`` records, optionally only those of one ``kind``."""
        return [r for r in self.of("event") if kind is None or r.get("kind") == kind]


def _is_vec3(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 3 and all(x is None or (isinstance(x, (int, float)) and not isinstance(x, bool)) for x in v)


def _malformed(rec: dict[str, Any]) -> str | None:
    """What is wrong with a record's fields that the reader and the plots use, or None."""
    kind = rec["type"]
    a = "an" if kind[:1] in ("a", "e", "i", "o", "u") else "a"
    if "data" in rec and not isinstance(rec["data"], dict):
        return f"{a} '{kind}' record's 'data' must be an object"
    if kind in ("telemetry", "setpoint"):
        for key in ("p_W", "v_W"):
            if rec.get(key) is not None and not _is_vec3(rec[key]):
                return f"{a} '{kind}' record's '{key}' must be 3 numbers"
    if kind == "trajectory" and rec.get("p_W") is not None:
        p = rec["p_W"]
        if not (isinstance(p, list) and all(_is_vec3(q) for q in p)):
            return "a 'trajectory' record's 'p_W' must be a list of 3-number points"
    if kind == "event" and isinstance(rec.get("data"), dict) and rec["data"].get("p_W") is not None:
        if not _is_vec3(rec["data"]["p_W"]):
            return "an 'event' record's 'data.p_W' must be 3 numbers"
    return None


def read_run(run_dir: str | Path) -> FlightLog:
    """Read ``run_dir/run.json`` and ``run_dir/log.jsonl``.

    Raises
    ------
    FlightLogError
        Missing directory or files, wrong format, or a malformed record.
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise FlightLogError(f"{run_dir}: is a file, not a run directory")
    if not run_dir.is_dir():
        raise FlightLogError(f"{run_dir}: no such run directory")
    head_path = run_dir / HEADER_NAME
    log_path = run_dir / LOG_NAME
    for p in (head_path, log_path):
        if not p.is_file():
            raise FlightLogError(f"{run_dir}: not a run directory (no {p.name})")
    try:
        header = json.loads(head_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise FlightLogError(f"{head_path}: not valid JSON ({err})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise FlightLogError(f"{head_path}: not a {FORMAT} header")
    for key in ("mission", "world"):
        if header.get(key) is not None and not isinstance(header[key], dict):
            raise FlightLogError(f"{head_path}: '{key}' must be an object, not {type(header[key]).__name__}")
    records: dict[str, list[dict[str, Any]]] = {}
    truncated = 0
    lines: list[str] = []
    for i, raw in enumerate(log_path.read_bytes().splitlines(keepends=True), start=1):
        try:
            lines.append(raw.decode("utf-8"))
        except UnicodeDecodeError:
            raise FlightLogError(f"{log_path}:{i}: not UTF-8 text") from None
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) and not line.endswith("\n"):
                truncated += 1
                continue
            raise FlightLogError(f"{log_path}:{i}: not a JSON record") from None
        if not isinstance(rec, dict) or not isinstance(rec.get("type"), str) or not isinstance(rec.get("t_s"), (int, float)):
            raise FlightLogError(f"{log_path}:{i}: a record needs a numeric 't_s' and a string 'type'")
        problem = _malformed(rec)
        if problem is not None:
            raise FlightLogError(f"{log_path}:{i}: {problem}")
        records.setdefault(rec["type"], []).append(rec)
    return FlightLog(
        run_dir=run_dir,
        header=header,
        records=records,
        telemetry=Stream.from_records(records.get("telemetry", [])),
        setpoints=Stream.from_records(records.get("setpoint", [])),
        truncated_lines=truncated,
    )
