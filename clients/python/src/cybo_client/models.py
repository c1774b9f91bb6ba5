"""Typed results of the Agent API (the JSON shapes of docs/api.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

TERMINAL_STATES = frozenset({"SUCCEEDED", "FAILED", "CANCELLED"})


@dataclass(frozen=True)
class TaskOptions:
    no_supervisor: bool = False
    stable_frames: Optional[int] = None
    no_replan: bool = False
    scene: Optional[str] = None
    seed: Optional[int] = None
    # Simulation: pick no scene, reset nothing; the bridge's current scene runs
    # as the previous task left it. Not together with `scene` or `seed` (the
    # agent answers 400 naming `options.keep_scene`).
    keep_scene: bool = False

    def to_json(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"no_supervisor": self.no_supervisor, "no_replan": self.no_replan}
        for k in ("stable_frames", "scene", "seed"):
            v = getattr(self, k)
            if v is not None:
                out[k] = v
        # Sent only when asked for: an agent without the option rejects unknown fields.
        if self.keep_scene:
            out["keep_scene"] = True
        return out

    @classmethod
    def from_json(cls, d: Optional[Dict[str, Any]]) -> "TaskOptions":
        d = d or {}
        return cls(
            no_supervisor=bool(d.get("no_supervisor", False)),
            stable_frames=d.get("stable_frames"),
            no_replan=bool(d.get("no_replan", False)),
            scene=d.get("scene"),
            seed=d.get("seed"),
            keep_scene=bool(d.get("keep_scene", False)),
        )


@dataclass(frozen=True)
class SubtaskProgress:
    subtask_id: int
    name: str
    status: str
    retries: int
    revision: int

    @classmethod
    def from_json(cls, d: Dict[str, Any]) -> "SubtaskProgress":
        return cls(int(d["subtask_id"]), str(d.get("name", "")), str(d["status"]), int(d.get("retries", 0)), int(d.get("revision", 0)))


@dataclass(frozen=True)
class PredicateResult:
    path: str
    key: str
    satisfied: bool
    holds: bool
    measure: Optional[float]
    unit: str
    margin: Optional[float]
    stable_count: int
    stable_frames: int
    uncertain: bool
    detail: str

    @classmethod
    def from_json(cls, d: Dict[str, Any]) -> "PredicateResult":
        return cls(
            path=str(d.get("path", "")),
            key=str(d.get("key", "")),
            satisfied=bool(d.get("satisfied", False)),
            holds=bool(d.get("holds", False)),
            measure=d.get("measure"),
            unit=str(d.get("unit", "")),
            margin=d.get("margin"),
            stable_count=int(d.get("stable_count", 0)),
            stable_frames=int(d.get("stable_frames", 0)),
            uncertain=bool(d.get("uncertain", False)),
            detail=str(d.get("detail", "")),
        )


@dataclass(frozen=True)
class Verdict:
    subtask_id: int
    status: str
    uncertain: bool
    reason: str
    predicates: List[PredicateResult]
    diagnostics: Dict[str, float]

    @property
    def failing(self) -> List[PredicateResult]:
        return [p for p in self.predicates if not p.satisfied]

    @classmethod
    def from_json(cls, d: Optional[Dict[str, Any]]) -> Optional["Verdict"]:
        if not d:
            return None
        return cls(
            subtask_id=int(d.get("subtask_id", 0)),
            status=str(d.get("status", "")),
            uncertain=bool(d.get("uncertain", False)),
            reason=str(d.get("reason", "")),
            predicates=[PredicateResult.from_json(p) for p in d.get("predicates", [])],
            diagnostics={str(x["name"]): float(x["value"]) for x in d.get("diagnostics", [])},
        )


@dataclass(frozen=True)
class PlanRevision:
    revision: int
    reason: str
    plan: Optional[Dict[str, Any]]

    @classmethod
    def from_json(cls, d: Dict[str, Any]) -> "PlanRevision":
        return cls(int(d["revision"]), str(d.get("reason", "")), d.get("plan"))


@dataclass(frozen=True)
class Task:
    task_id: str
    instruction: str
    robot: str
    state: str
    outcome: str
    created_unix_ms: int
    updated_unix_ms: int
    options: TaskOptions
    plans: List[PlanRevision] = field(default_factory=list)
    subtasks: List[SubtaskProgress] = field(default_factory=list)
    last_verdict: Optional[Verdict] = None

    @property
    def done(self) -> bool:
        return self.state in TERMINAL_STATES

    @classmethod
    def from_json(cls, d: Dict[str, Any]) -> "Task":
        return cls(
            task_id=str(d["task_id"]),
            instruction=str(d.get("instruction", "")),
            robot=str(d.get("robot", "")),
            state=str(d["state"]),
            outcome=str(d.get("outcome", "")),
            created_unix_ms=int(d.get("created_unix_ms", 0)),
            updated_unix_ms=int(d.get("updated_unix_ms", 0)),
            options=TaskOptions.from_json(d.get("options")),
            plans=[PlanRevision.from_json(p) for p in d.get("plans", [])],
            subtasks=[SubtaskProgress.from_json(s) for s in d.get("subtasks", [])],
            last_verdict=Verdict.from_json(d.get("last_verdict")),
        )


@dataclass(frozen=True)
class TaskEvent:
    task_id: str
    seq: int
    kind: str
    message: str
    stamp_sec: Optional[float] = None
    state: Optional[str] = None
    subtask: Optional[SubtaskProgress] = None
    verdict: Optional[Verdict] = None
    plan: Optional[PlanRevision] = None

    @property
    def ends_task(self) -> bool:
        return self.kind == "STATE" and self.state in TERMINAL_STATES

    @classmethod
    def from_json(cls, d: Dict[str, Any]) -> "TaskEvent":
        return cls(
            task_id=str(d.get("task_id", "")),
            seq=int(d["seq"]),
            kind=str(d["kind"]),
            message=str(d.get("message", "")),
            stamp_sec=d.get("stamp_sec"),
            state=d.get("state"),
            subtask=SubtaskProgress.from_json(d["subtask"]) if d.get("subtask") else None,
            verdict=Verdict.from_json(d.get("verdict")),
            plan=PlanRevision.from_json(d["plan"]) if d.get("plan") else None,
        )


@dataclass(frozen=True)
class TaskPage:
    tasks: List[Task]
    next_page_token: str
