"""Reads an episode record: the agent's JSONL file `<episodes_dir>/<task_id>.jsonl`.

The format is the one `services/agent/src/record.rs` writes:

- line 1, the header: `{"type": "task", task_id, instruction, robot,
  options, created_unix_ms}`;
- every further line, one event: `{"type": "event", seq, stamp_sec, kind,
  state, message, subtask_id, status, retries, uncertain, failing: [{path,
  key, measure, margin}], command_digest, raw}`, where `raw` is the whole
  `cybo.v1.TaskEvent`, protobuf-encoded, as base-16.

Blank lines are skipped, as the agent's own replay does. `raw` is decoded
with the stubs generated into this package (they give the plan revision of a
PLAN event, every predicate of a verdict with its unit, stable count and
detail, and the verdict's diagnostics). A line that is not what the format
says raises `EpisodeFormatError`, which names the file, the line number
(1-based) and the field.

Nothing here needs rerun-sdk; `cybo_client.rerun_export` builds on it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Union

# The kinds `task::kind_name` writes (UNSPECIFIED for a kind it does not know).
KINDS = ("STATE", "PLAN", "SUBTASK", "VERDICT", "RECOVERY", "LOG", "UNSPECIFIED")


class EpisodeFormatError(ValueError):
    """A line of an episode record is not what the format says.

    `path`, `line` (1-based) and `field` (e.g. `failing[0].measure`, or
    `None` when the line as a whole is wrong) say where."""

    def __init__(self, path: str, line: int, field: Optional[str], reason: str):
        self.path = path
        self.line = line
        self.field = field
        self.reason = reason
        where = f"{path}:{line}"
        super().__init__(f"{where}: field `{field}`: {reason}" if field else f"{where}: {reason}")


@dataclass(frozen=True)
class Header:
    task_id: str
    instruction: str
    robot: str
    options: Dict[str, Any]
    created_unix_ms: int


@dataclass(frozen=True)
class Failing:
    """A failing predicate of a VERDICT line (`failing[i]`)."""

    path: str
    key: str
    measure: Optional[float]
    margin: Optional[float]


@dataclass
class Event:
    """One event line. `pb` is the decoded `raw` (a `cybo.v1.TaskEvent`)."""

    line: int
    seq: int
    stamp_sec: Optional[float]
    kind: str
    state: Optional[str]
    message: str
    subtask_id: Optional[int]
    status: Optional[str]
    retries: Optional[int]
    uncertain: Optional[bool]
    failing: List[Failing]
    command_digest: Optional[str]
    pb: Any = field(repr=False, default=None)


@dataclass
class Episode:
    path: str
    header: Header
    events: List[Event]


class _Line:
    """Typed field access on one parsed line, raising EpisodeFormatError."""

    def __init__(self, path: str, number: int, obj: Dict[str, Any]):
        self.path = path
        self.lineno = number
        self.obj = obj

    def fail(self, name: Optional[str], reason: str) -> EpisodeFormatError:
        return EpisodeFormatError(self.path, self.lineno, name, reason)

    def _get(self, obj: Dict[str, Any], name: str, label: str, required: bool) -> Any:
        if name not in obj:
            if required:
                raise self.fail(label, "missing")
            return None
        return obj[name]

    def string(self, name: str, obj: Optional[Dict[str, Any]] = None, label: Optional[str] = None, optional: bool = False) -> Optional[str]:
        v = self._get(self.obj if obj is None else obj, name, label or name, not optional)
        if v is None and optional:
            return None
        if not isinstance(v, str):
            raise self.fail(label or name, f"expected a string{' or null' if optional else ''}, got {_show(v)}")
        return v

    def integer(self, name: str, optional: bool = False, minimum: int = 0) -> Optional[int]:
        v = self._get(self.obj, name, name, not optional)
        if v is None and optional:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise self.fail(name, f"expected an integer >= {minimum}{' or null' if optional else ''}, got {_show(v)}")
        return v

    def number(self, name: str, obj: Optional[Dict[str, Any]] = None, label: Optional[str] = None) -> Optional[float]:
        v = self._get(self.obj if obj is None else obj, name, label or name, False)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(label or name, f"expected a finite number or null, got {_show(v)}")
        return float(v)

    def boolean(self, name: str) -> Optional[bool]:
        v = self._get(self.obj, name, name, False)
        if v is None:
            return None
        if not isinstance(v, bool):
            raise self.fail(name, f"expected true, false or null, got {_show(v)}")
        return v


def _show(v: Any) -> str:
    text = json.dumps(v) if not isinstance(v, float) or math.isfinite(v) else str(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _header(ln: _Line) -> Header:
    if ln.obj.get("type") != "task":
        raise ln.fail("type", f'the first line must be the header, `"type": "task"`, got {_show(ln.obj.get("type"))}')
    options = ln.obj.get("options")
    if not isinstance(options, dict):
        raise ln.fail("options", f"expected an object, got {_show(options)}")
    created = ln.obj.get("created_unix_ms")
    if isinstance(created, bool) or not isinstance(created, int):
        raise ln.fail("created_unix_ms", f"expected an integer, got {_show(created)}")
    return Header(
        task_id=ln.string("task_id") or "",
        instruction=ln.string("instruction") or "",
        robot=ln.string("robot") or "",
        options=options,
        created_unix_ms=created,
    )


def _decode_raw(ln: _Line, raw: str, seq: int) -> Any:
    from ._gen.cybo.v1 import agent_pb2
    from google.protobuf.message import DecodeError

    try:
        data = bytes.fromhex(raw)
    except ValueError:
        raise ln.fail("raw", "not base-16") from None
    try:
        ev = agent_pb2.TaskEvent.FromString(data)
    except DecodeError as e:
        raise ln.fail("raw", f"not a protobuf-encoded cybo.v1.TaskEvent ({e})") from None
    if ev.seq != seq:
        raise ln.fail("raw", f"encodes the event seq {ev.seq}, the line's `seq` is {seq}")
    return ev


def _event(ln: _Line) -> Event:
    if ln.obj.get("type") != "event":
        raise ln.fail("type", f'expected "event", got {_show(ln.obj.get("type"))}')
    seq = ln.integer("seq", minimum=1)
    assert seq is not None
    kind = ln.string("kind")
    if kind not in KINDS:
        raise ln.fail("kind", f"expected one of {', '.join(KINDS)}, got {_show(kind)}")
    stamp = ln.number("stamp_sec")
    if stamp is not None and stamp < 0:
        raise ln.fail("stamp_sec", f"expected a number >= 0 or null, got {_show(stamp)}")
    failing_raw = ln.obj.get("failing", [])
    if not isinstance(failing_raw, list):
        raise ln.fail("failing", f"expected a list, got {_show(failing_raw)}")
    failing = []
    for i, f in enumerate(failing_raw):
        label = f"failing[{i}]"
        if not isinstance(f, dict):
            raise ln.fail(label, f"expected an object, got {_show(f)}")
        failing.append(
            Failing(
                path=ln.string("path", f, f"{label}.path") or "",
                key=ln.string("key", f, f"{label}.key") or "",
                measure=ln.number("measure", f, f"{label}.measure"),
                margin=ln.number("margin", f, f"{label}.margin"),
            )
        )
    raw = ln.string("raw")
    assert raw is not None
    return Event(
        line=ln.lineno,
        seq=seq,
        stamp_sec=stamp,
        kind=kind,
        state=ln.string("state", optional=True),
        message=ln.string("message") or "",
        subtask_id=ln.integer("subtask_id", optional=True),
        status=ln.string("status", optional=True),
        retries=ln.integer("retries", optional=True),
        uncertain=ln.boolean("uncertain"),
        failing=failing,
        command_digest=ln.string("command_digest", optional=True),
        pb=_decode_raw(ln, raw, seq),
    )


def read_episode(path: Union[str, "os.PathLike[str]"]) -> Episode:
    """Reads and checks an episode record. Raises `EpisodeFormatError` for
    a line that is not what the format says, `OSError` for an unreadable file."""
    name = os.fspath(path)
    header: Optional[Header] = None
    events: List[Event] = []
    with open(name, "rb") as fh:
        for number, data in enumerate(fh, start=1):
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError as e:
                raise EpisodeFormatError(name, number, None, f"not UTF-8 ({e.reason} at byte {e.start})") from None
            if not text.strip():
                continue
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as e:
                raise EpisodeFormatError(name, number, None, f"not JSON: {e.msg} (column {e.colno})") from None
            if not isinstance(obj, dict):
                raise EpisodeFormatError(name, number, None, f"expected a JSON object, got {_show(obj)}")
            ln = _Line(name, number, obj)
            if header is None:
                header = _header(ln)
            else:
                events.append(_event(ln))
    if header is None:
        raise EpisodeFormatError(name, 1, None, "empty record (no header line)")
    return Episode(path=name, header=header, events=events)
