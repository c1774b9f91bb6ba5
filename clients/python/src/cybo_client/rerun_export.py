"""Exports an episode record (`<episodes_dir>/<task_id>.jsonl`) to a Rerun
recording (`.rrd`), to look at in the Rerun viewer (`rerun episode.rrd`).

Needs the `rerun` extra: `pip install 'cybo-client[rerun]'`. Command line:
`cybo-rerun EPISODE.jsonl -o episode.rrd` (see `cybo_client.rerun_cli`).

Every event is logged on two timelines: `stamp`, the record's observation
time (a duration, seconds), and `seq`, the event's sequence number. An event
without a stamp (the `QUEUED` state event, before any observation) is on
`seq` only. What the record holds, and so what is exported (entity paths):

- `task`: the header (instruction, robot, options, task id), static;
- `events`: every event's kind and message, as a text log;
- `state`: the task state changes (STATE events);
- `plan`: the current plan as a Markdown document, one per plan revision
  (PLAN events: revision, reason, subtasks), and `plan/revision` its number;
- `subtasks/<id>/status`: the subtask's status changes (SUBTASK events),
  `subtasks/<id>/retries` the retries used;
- `subtasks/<id>/verdict`: each verdict's status and message;
  `subtasks/<id>/failing`: one entry per failing predicate (path, key,
  measure and unit, margin, stable frames, detail);
- `subtasks/<id>/predicates/<path>/measure` and `.../margin`: each
  evaluated predicate's φ and signed margin (e.g. `success_conditions_0`);
- `subtasks/<id>/diagnostics/<name>`: the verdict's named continuous
  measures (reach distance, tilt, grounding confidence, position sigma, ...);
  `subtasks/<id>/elapsed_sec` the observation time spent on the subtask;
- `recovery`, `log`: RECOVERY and LOG events;
- `commands/digest`: the chained body-command digest, when it changes.

The record holds no 3D data (no grounded boxes, no robot pose: objects are
named by reference only), so no Boxes3D or Transform3D is logged.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from typing import Any, Dict, List, Optional, Set, Tuple, Union

from .episode import Episode, Event, read_episode

# The versions this module was tested with (keep in step with pyproject.toml's `rerun` extra).
RERUN_REQUIREMENT = "rerun-sdk>=0.47,<0.48"
INSTALL_HINT = f"pip install 'cybo-client[rerun]' (or pip install '{RERUN_REQUIREMENT}')"

try:
    import rerun as rr
except ImportError as _e:
    raise ImportError(
        f"cybo_client.rerun_export needs the rerun-sdk package, which is not installed: {INSTALL_HINT}"
    ) from _e


def _tested(version: str) -> bool:
    m = re.match(r"(\d+)\.(\d+)", version)
    return bool(m) and (int(m.group(1)), int(m.group(2))) == (0, 47)


if not _tested(getattr(rr, "__version__", "")):
    warnings.warn(
        f"cybo_client.rerun_export was tested with {RERUN_REQUIREMENT}; rerun-sdk {getattr(rr, '__version__', '?')} "
        f"is installed and its API may differ: {INSTALL_HINT}",
        RuntimeWarning,
        stacklevel=2,
    )

APPLICATION_ID = "cybo-waiter"
STAMP = "stamp"
SEQ = "seq"

_STATE_LEVEL = {"FAILED": "ERROR", "CANCELLED": "WARN", "INTERRUPTED": "WARN"}
_STATUS_LEVEL = {"FAILED": "ERROR", "BLOCKED": "WARN", "DONE": "INFO", "IN_PROGRESS": "INFO"}
_KIND_LEVEL = {"RECOVERY": "WARN", "LOG": "DEBUG"}


def entity_part(name: str) -> List[str]:
    """Entity path parts of a predicate path or diagnostic name:
    `preconditions[0].tilt` -> `["preconditions_0", "tilt"]`."""
    name = re.sub(r"\[(\d+)\]", r"_\1", name)
    parts = [re.sub(r"[^A-Za-z0-9_\-]", "_", p) for p in name.split(".") if p]
    return parts or ["_"]


def _path(*parts: Union[str, int]) -> str:
    return "/".join(str(p) for p in parts)


def _num(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.4g}"


def _enum_name(pb_enum: Any, value: int, prefix: str) -> str:
    try:
        name = pb_enum.Name(value)
    except ValueError:
        return str(value)
    return name[len(prefix) :] if name.startswith(prefix) else name


class _Exporter:
    def __init__(self, episode: Episode, rec: "rr.RecordingStream"):
        self.ep = episode
        self.rec = rec
        self.names: Dict[int, str] = {}
        self.series: Set[str] = set()
        self.last_digest: Optional[str] = None
        self.entities: Set[str] = set()

    # --- helpers ---------------------------------------------------------
    def log(self, path: str, archetype: Any, static: bool = False) -> None:
        self.entities.add("/" + path)
        self.rec.log(path, archetype, static=static)

    def text(self, path: str, text: str, level: str = "INFO") -> None:
        self.log(path, rr.TextLog(text, level=level))

    def scalar(self, path: str, value: Optional[float], label: str) -> None:
        if value is None or not math.isfinite(value):
            return
        if path not in self.series:
            self.series.add(path)
            self.log(path, rr.SeriesLines(names=label), static=True)
        self.log(path, rr.Scalars(float(value)))

    def subtask_label(self, sid: int) -> str:
        name = self.names.get(sid)
        return f"subtask {sid} ({name})" if name else f"subtask {sid}"

    # --- the episode -----------------------------------------------------
    def header(self) -> None:
        h = self.ep.header
        opts = ", ".join(f"{k}={v}" for k, v in sorted(h.options.items()) if v is not None)
        doc = (
            f"# {h.instruction}\n\n"
            f"- task: `{h.task_id}`\n- robot: `{h.robot}`\n- options: {opts or '-'}\n"
            f"- created (unix ms): {h.created_unix_ms}\n- events: {len(self.ep.events)}\n"
        )
        self.log("task", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN), static=True)

    def event(self, ev: Event) -> None:
        self.rec.reset_time()
        self.rec.set_time(SEQ, sequence=ev.seq)
        if ev.stamp_sec is not None:
            self.rec.set_time(STAMP, duration=ev.stamp_sec)
        self.text("events", f"{ev.kind}: {ev.message}", _KIND_LEVEL.get(ev.kind, "INFO"))
        if ev.command_digest is not None and ev.command_digest != self.last_digest:
            self.last_digest = ev.command_digest
            self.text("commands/digest", ev.command_digest, "DEBUG")
        handler = getattr(self, f"on_{ev.kind.lower()}", None)
        if handler is not None:
            handler(ev)

    def on_state(self, ev: Event) -> None:
        state = ev.state or "UNSPECIFIED"
        self.text("state", f"{state}: {ev.message}", _STATE_LEVEL.get(state, "INFO"))

    def on_plan(self, ev: Event) -> None:
        pb = ev.pb
        if pb is None or not pb.HasField("plan"):
            self.text("plan/log", ev.message)
            return
        rev = pb.plan
        from ._gen.cybo.v1 import plan_pb2

        rows = []
        for s in rev.plan.subtasks:
            self.names[s.subtask_id] = s.name
            target = s.target.ref or s.target.phrase
            dest = (s.destination.ref or s.destination.phrase) if s.HasField("destination") else ""
            kind = _enum_name(plan_pb2.SubtaskType, s.type, "SUBTASK_TYPE_").lower()
            succ = ", ".join(p.key for p in s.success_conditions)
            rows.append(f"| {s.subtask_id} | {s.name} | {kind} | {target} | {dest} | {succ} | {s.max_retry} |")
        doc = f"# Plan revision {rev.revision}\n\n{rev.reason or ev.message}\n\n"
        if rev.plan.command:
            doc += f"Command: {rev.plan.command}\n\n"
        doc += "| id | subtask | type | target | destination | success conditions | max retry |\n"
        doc += "|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
        self.log("plan", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN))
        self.text("plan/revisions", f"revision {rev.revision}: {rev.reason or ev.message} ({len(rows)} subtasks)")
        self.scalar("plan/revision", float(rev.revision), "plan revision")

    def on_subtask(self, ev: Event) -> None:
        sid = ev.subtask_id
        if sid is None:
            return
        if ev.pb is not None and ev.pb.HasField("subtask") and ev.pb.subtask.name:
            self.names[sid] = ev.pb.subtask.name
        status = ev.status or "UNSPECIFIED"
        retries = "" if ev.retries is None else f", retries {ev.retries}"
        self.text(_path("subtasks", sid, "status"), f"{self.subtask_label(sid)}: {status}{retries}", _STATUS_LEVEL.get(status, "INFO"))
        if ev.retries is not None:
            self.scalar(_path("subtasks", sid, "retries"), float(ev.retries), f"{self.subtask_label(sid)} retries")

    def on_verdict(self, ev: Event) -> None:
        sid = ev.subtask_id
        if sid is None:
            return
        status = ev.status or "UNSPECIFIED"
        level = _STATUS_LEVEL.get(status, "INFO")
        if ev.uncertain and level == "INFO":
            level = "WARN"
        self.text(_path("subtasks", sid, "verdict"), f"{status}{' (uncertain)' if ev.uncertain else ''}: {ev.message}", level)
        verdict = ev.pb.verdict if ev.pb is not None and ev.pb.HasField("verdict") else None
        by_path = {p.path: p for p in verdict.predicates} if verdict is not None else {}
        for f in ev.failing:
            p = by_path.get(f.path)
            unit = f" ({p.unit})" if p is not None and p.unit and f.measure is not None else ""
            text = f"{f.path} {f.key}: measure {_num(f.measure)}{unit}, margin {_num(f.margin)}"
            if p is not None:
                text += f", {'holds' if p.holds else 'does not hold'}, stable {p.stable_count}/{p.predicate.stable_frames}"
                if p.uncertain:
                    text += ", uncertain"
                if p.detail:
                    text += f" - {p.detail}"
            self.text(_path("subtasks", sid, "failing"), text, "WARN")
        if verdict is None:
            for f in ev.failing:
                base = _path("subtasks", sid, "predicates", *entity_part(f.path))
                self.scalar(base + "/measure", f.measure, f"{f.path} {f.key} measure")
                self.scalar(base + "/margin", f.margin, f"{f.path} {f.key} margin")
            return
        for p in verdict.predicates:
            base = _path("subtasks", sid, "predicates", *entity_part(p.path))
            unit = f" [{p.unit}]" if p.unit else ""
            key = p.predicate.key
            self.scalar(base + "/measure", p.measure if p.HasField("measure") else None, f"{p.path} {key} measure{unit}")
            self.scalar(base + "/margin", p.margin if p.HasField("margin") else None, f"{p.path} {key} margin{unit}")
        for d in verdict.diagnostics:
            if d.name == "elapsed_sec":
                continue  # the verdict's own field, below
            unit = f" [{d.unit}]" if d.unit else ""
            self.scalar(_path("subtasks", sid, "diagnostics", *entity_part(d.name)), d.value, f"{d.name}{unit}")
        self.scalar(_path("subtasks", sid, "elapsed_sec"), verdict.elapsed_sec, f"{self.subtask_label(sid)} elapsed [s]")

    def on_recovery(self, ev: Event) -> None:
        self.text("recovery", ev.message, "WARN")

    def on_log(self, ev: Event) -> None:
        self.text("log", ev.message, "INFO")


def log_episode(episode: Episode, rec: "rr.RecordingStream") -> List[str]:
    """Logs an episode into an open recording; returns the entity paths logged."""
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    ex = _Exporter(episode, rec)
    ex.header()
    for ev in episode.events:
        ex.event(ev)
    return sorted(ex.entities)


def export(episode: Union[Episode, str, "os.PathLike[str]"], out: Union[str, "os.PathLike[str]"]) -> Tuple[Episode, List[str]]:
    """Writes `episode` (an `Episode` or the path of its JSONL record) to the
    `.rrd` file `out`. Returns the episode and the entity paths written.
    Raises `cybo_client.episode.EpisodeFormatError` for a malformed record."""
    ep = episode if isinstance(episode, Episode) else read_episode(episode)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=ep.header.task_id or None)
    rec.save(os.fspath(out))
    try:
        rec.send_recording_name(f"{ep.header.task_id}: {ep.header.instruction}")
        if ep.header.created_unix_ms > 0:
            rec.send_recording_start_time_nanos(ep.header.created_unix_ms * 1_000_000)
        entities = log_episode(ep, rec)
        rec.flush()
    finally:
        rec.disconnect()
    return ep, entities
