"""Python client of the Cybo-Waiter Agent API.

- `AgentClient`: HTTP/JSON (submit, get, list, events over SSE, wait, cancel, resume);
- `AgentGrpcClient` (in `cybo_client.grpc_client`): gRPC `cybo.v1.AgentService`,
  with stubs generated from proto/ at build time;
- typed results (`Task`, `TaskEvent`, ...) and exceptions carrying the API's
  problem details (`CyboError.problem`).
"""

from .errors import (
    Conflict,
    CyboError,
    Forbidden,
    InvalidRequest,
    NotFound,
    PayloadTooLarge,
    Problem,
    ServerError,
    Unauthenticated,
    Unavailable,
)
from .http import AgentClient
from .models import PlanRevision, PredicateResult, SubtaskProgress, Task, TaskEvent, TaskOptions, TaskPage, Verdict

__all__ = [
    "AgentClient",
    "Conflict",
    "CyboError",
    "Forbidden",
    "InvalidRequest",
    "NotFound",
    "PayloadTooLarge",
    "PlanRevision",
    "PredicateResult",
    "Problem",
    "ServerError",
    "SubtaskProgress",
    "Task",
    "TaskEvent",
    "TaskOptions",
    "TaskPage",
    "Unauthenticated",
    "Unavailable",
    "Verdict",
]
