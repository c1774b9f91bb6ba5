"""Episode records for the tests.

`RECORDED` is a real record: `cybo up` (debug build) with an `episodes_dir`,
one task submitted over HTTP ("Grasp the bottle", robot `rr1`, scene
`grasp-bottle`, seed 1), which succeeded; the file is the agent's
`<episodes_dir>/<task_id>.jsonl`, unchanged.

`line_of` writes one event line the way `services/agent/src/record.rs`
(`line_of`) does, from a `cybo.v1.TaskEvent`, for records that exercise
what the recorded one lacks (a recovery, a replan, retries, a failure)."""

from __future__ import annotations

import json
import pathlib
from typing import Any, Dict, List

from cybo_client.grpc_client import pb
from cybo_client._gen.cybo.v1 import observation_pb2, plan_pb2, verdict_pb2

RECORDED = pathlib.Path(__file__).resolve().parent / "data" / "grasp-bottle-seed1.jsonl"


def _name(enum: Any, value: int, prefix: str) -> str:
    return enum.Name(value)[len(prefix) :]


def header(task_id: str = "t-synthetic") -> Dict[str, Any]:
    return {
        "type": "task",
        "task_id": task_id,
        "instruction": "Put the bottle in the basket",
        "robot": "g1",
        "options": {"no_supervisor": False, "no_replan": False, "scene": "place-basket", "seed": 3},
        "created_unix_ms": 1797700000000,
    }


def line_of(e: "pb.TaskEvent") -> Dict[str, Any]:
    """record.rs `line_of`: the record line of an event."""
    subtask_id = status = retries = None
    if e.HasField("subtask"):
        subtask_id, retries = e.subtask.subtask_id, e.subtask.retries
        status = _name(verdict_pb2.SubtaskStatus, e.subtask.status, "SUBTASK_STATUS_")
    elif e.HasField("verdict"):
        subtask_id = e.verdict.subtask_id
        status = _name(verdict_pb2.SubtaskStatus, e.verdict.status, "SUBTASK_STATUS_")
    failing: List[Dict[str, Any]] = []
    if e.HasField("verdict"):
        for p in e.verdict.predicates:
            if not p.satisfied:
                failing.append(
                    {
                        "path": p.path,
                        "key": p.predicate.key,
                        "measure": p.measure if p.HasField("measure") else None,
                        "margin": p.margin if p.HasField("margin") else None,
                    }
                )
    return {
        "type": "event",
        "seq": e.seq,
        "stamp_sec": e.stamp.nanos * 1e-9 if e.HasField("stamp") else None,
        "kind": _name(pb.TaskEventKind, e.kind, "TASK_EVENT_KIND_"),
        "state": _name(pb.TaskState, e.state, "TASK_STATE_") if e.state else None,
        "message": e.message,
        "subtask_id": subtask_id,
        "status": status,
        "retries": retries,
        "uncertain": e.verdict.uncertain if e.HasField("verdict") else None,
        "failing": failing,
        "command_digest": e.command_digest or None,
        "raw": e.SerializeToString().hex(),
    }


def _stamp(sec: float) -> "observation_pb2.Stamp":
    return observation_pb2.Stamp(nanos=int(round(sec * 1e9)))


def _plan(revision: int, reason: str, subtasks: List[tuple]) -> "pb.PlanRevision":
    plan = plan_pb2.Plan(task_id="t-synthetic", command="Put the bottle in the basket")
    for sid, name in subtasks:
        s = plan.subtasks.add(subtask_id=sid, name=name, type=plan_pb2.SUBTASK_TYPE_MANIPULATION, max_retry=2)
        s.target.phrase = "bottle"
        s.target.ref = "bottle_1"
        s.success_conditions.add(key="INSIDE", stable_frames=5)
    return pb.PlanRevision(revision=revision, plan=plan, reason=reason)


def synthetic_events() -> List["pb.TaskEvent"]:
    """A short episode with what the recorded one lacks: subtask 3 fails a
    verdict (a predicate with a detail), a recovery retries it, a replan
    makes revision 2, and the task ends FAILED."""
    S = verdict_pb2
    evs = [
        pb.TaskEvent(task_id="t-synthetic", seq=1, kind=pb.TASK_EVENT_KIND_STATE, state=pb.TASK_STATE_QUEUED, message="queued"),
        pb.TaskEvent(
            seq=2, stamp=_stamp(1.0), kind=pb.TASK_EVENT_KIND_PLAN, message="initial plan",
            plan=_plan(1, "initial", [(3, "place_bottle")]),
        ),
        pb.TaskEvent(
            seq=3, stamp=_stamp(1.0), kind=pb.TASK_EVENT_KIND_SUBTASK, message="subtask 3 (place_bottle): SUBTASK_STATUS_IN_PROGRESS",
            subtask=pb.SubtaskProgress(subtask_id=3, name="place_bottle", status=S.SUBTASK_STATUS_IN_PROGRESS, retries=0, revision=1),
        ),
    ]
    verdict = S.Verdict(subtask_id=3, status=S.SUBTASK_STATUS_FAILED, uncertain=True, elapsed_sec=4.5, stamp=_stamp(5.5))
    p = verdict.predicates.add(path="success_conditions[0]", unit="m", holds=False, satisfied=False, stable_count=0)
    p.predicate.key = "INSIDE"
    p.predicate.stable_frames = 5
    p.measure = 0.42
    p.margin = -0.3
    p.uncertain = True
    p.detail = "bottle_1 stale for 12 frames"
    verdict.diagnostics.add(name="bottle_1.position_sigma", value=0.08, unit="m")
    verdict.diagnostics.add(name="tracking_error", value=0.031, unit="m")
    evs += [
        pb.TaskEvent(
            seq=4, stamp=_stamp(5.5), kind=pb.TASK_EVENT_KIND_VERDICT, message="subtask 3 place_bottle: FAILED",
            verdict=verdict, command_digest="00000000000000aa",
        ),
        pb.TaskEvent(
            seq=5, stamp=_stamp(5.5), kind=pb.TASK_EVENT_KIND_RECOVERY, message="recovery: retry subtask 3 (1/2)",
            command_digest="00000000000000aa",
        ),
        pb.TaskEvent(
            seq=6, stamp=_stamp(5.6), kind=pb.TASK_EVENT_KIND_SUBTASK, message="subtask 3 (place_bottle): SUBTASK_STATUS_IN_PROGRESS",
            subtask=pb.SubtaskProgress(subtask_id=3, name="place_bottle", status=S.SUBTASK_STATUS_IN_PROGRESS, retries=1, revision=1),
            command_digest="00000000000000bb",
        ),
        pb.TaskEvent(
            seq=7, stamp=_stamp(9.0), kind=pb.TASK_EVENT_KIND_PLAN, message="replan: bottle_1 not in basket_1",
            plan=_plan(2, "replan: bottle_1 not in basket_1", [(4, "search_bottle"), (5, "place_bottle")]),
            command_digest="00000000000000bb",
        ),
        pb.TaskEvent(
            seq=8, stamp=_stamp(20.0), kind=pb.TASK_EVENT_KIND_STATE, state=pb.TASK_STATE_FAILED, message="subtask 5 failed",
            command_digest="00000000000000cc",
        ),
    ]
    return evs


def write(path: pathlib.Path, lines: List[Dict[str, Any]]) -> pathlib.Path:
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return path


def write_synthetic(path: pathlib.Path) -> pathlib.Path:
    return write(path, [header()] + [line_of(e) for e in synthetic_events()])
