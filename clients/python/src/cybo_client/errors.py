"""Errors of the Agent API as exceptions carrying its problem details."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Optional


@dataclass(frozen=True)
class Problem:
    """An RFC 9457 problem-details document, as the API sends it."""

    type: str
    title: str
    status: int
    detail: str
    code: str = ""
    instance: Optional[str] = None
    active_task_id: Optional[str] = None
    extra: Dict[str, Any] = field(default_factory=dict)

    @property
    def slug(self) -> str:
        """`robot-busy` for `urn:cybo:problem:robot-busy`."""
        return self.type.rsplit(":", 1)[-1]

    @classmethod
    def from_json(cls, data: Dict[str, Any], status: int) -> "Problem":
        known = {"type", "title", "status", "detail", "code", "instance", "active_task_id"}
        return cls(
            type=str(data.get("type", "about:blank")),
            title=str(data.get("title", "")),
            status=int(data.get("status", status)),
            detail=str(data.get("detail", "")),
            code=str(data.get("code", "")),
            instance=data.get("instance"),
            active_task_id=data.get("active_task_id"),
            extra={k: v for k, v in data.items() if k not in known},
        )


class CyboError(Exception):
    """An Agent API error; `problem` holds the problem details."""

    def __init__(self, problem: Problem):
        super().__init__(f"{problem.status} {problem.title}: {problem.detail}")
        self.problem = problem

    @property
    def status(self) -> int:
        return self.problem.status


class InvalidRequest(CyboError):
    """400: malformed JSON, an unknown field, a bad instruction or option."""


class Unauthenticated(CyboError):
    """401: no or an unknown bearer token."""


class Forbidden(CyboError):
    """403: the token lacks the scope."""


class NotFound(CyboError):
    """404: no such task (or route)."""


class Conflict(CyboError):
    """409: the robot is busy (`active_task_id`), or the task has ended."""

    @property
    def active_task_id(self) -> Optional[str]:
        return self.problem.active_task_id


class PayloadTooLarge(CyboError):
    """413: the request body exceeds the agent's limit."""


class Unavailable(CyboError):
    """503: the agent is shutting down or not ready."""


class ServerError(CyboError):
    """5xx: the agent failed; details are in its log."""


_BY_STATUS = {400: InvalidRequest, 401: Unauthenticated, 403: Forbidden, 404: NotFound, 409: Conflict, 413: PayloadTooLarge, 503: Unavailable}


def error_for(problem: Problem) -> CyboError:
    """The exception class of a problem's status."""
    cls = _BY_STATUS.get(problem.status)
    if cls is None:
        cls = ServerError if problem.status >= 500 else CyboError
    return cls(problem)


# gRPC status code name -> HTTP status, as the agent maps them.
GRPC_TO_HTTP = {
    "INVALID_ARGUMENT": 400,
    "UNAUTHENTICATED": 401,
    "PERMISSION_DENIED": 403,
    "NOT_FOUND": 404,
    "FAILED_PRECONDITION": 409,
    "RESOURCE_EXHAUSTED": 413,
    "UNAVAILABLE": 503,
    "UNIMPLEMENTED": 501,
    "DEADLINE_EXCEEDED": 504,
}
