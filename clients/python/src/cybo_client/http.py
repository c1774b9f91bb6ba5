"""The Agent API over HTTP/JSON (standard library only), with SSE for events."""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, Dict, Iterator, Optional, Tuple

from .errors import CyboError, Problem, error_for
from .models import Task, TaskEvent, TaskOptions, TaskPage


class AgentClient:
    """A client of one agent's HTTP API, e.g. `AgentClient("http://127.0.0.1:8051", token=...)`."""

    def __init__(self, base_url: str, token: Optional[str] = None, timeout: float = 30.0):
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.timeout = timeout

    # -- plumbing ---------------------------------------------------------

    def _request(self, method: str, path: str, body: Optional[Dict[str, Any]] = None, headers: Optional[Dict[str, str]] = None, timeout: Optional[float] = None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base_url + path, data=data, method=method)
        if data is not None:
            req.add_header("Content-Type", "application/json")
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        for k, v in (headers or {}).items():
            req.add_header(k, v)
        try:
            return urllib.request.urlopen(req, timeout=timeout or self.timeout)
        except urllib.error.HTTPError as e:
            raise _problem_error(e) from None

    def _json(self, method: str, path: str, body: Optional[Dict[str, Any]] = None) -> Tuple[int, Dict[str, Any]]:
        with self._request(method, path, body) as r:
            return r.status, json.loads(r.read() or b"null")

    def raw(self, method: str, path: str, data: bytes, content_type: str = "application/json") -> Dict[str, Any]:
        """Sends raw bytes (for tests of the API's error handling)."""
        req = urllib.request.Request(self.base_url + path, data=data, method=method)
        req.add_header("Content-Type", content_type)
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                return json.loads(r.read() or b"null")
        except urllib.error.HTTPError as e:
            raise _problem_error(e) from None

    # -- the API ----------------------------------------------------------

    def submit(self, instruction: str, robot: Optional[str] = None, options: Optional[TaskOptions] = None) -> str:
        """Submits a task; returns its id (the task is stored before this returns)."""
        body: Dict[str, Any] = {"instruction": instruction}
        if robot is not None:
            body["robot"] = robot
        if options is not None:
            body["options"] = options.to_json()
        _, data = self._json("POST", "/v1/tasks", body)
        return str(data["task_id"])

    def get(self, task_id: str) -> Task:
        _, data = self._json("GET", f"/v1/tasks/{urllib.parse.quote(task_id, safe='')}")
        return Task.from_json(data)

    def list(self, page_size: Optional[int] = None, page_token: str = "") -> TaskPage:
        q: Dict[str, Any] = {}
        if page_size is not None:
            q["page_size"] = page_size
        if page_token:
            q["page_token"] = page_token
        path = "/v1/tasks" + (("?" + urllib.parse.urlencode(q)) if q else "")
        _, data = self._json("GET", path)
        return TaskPage([Task.from_json(t) for t in data.get("tasks", [])], str(data.get("next_page_token", "")))

    def cancel(self, task_id: str) -> Task:
        _, data = self._json("POST", f"/v1/tasks/{urllib.parse.quote(task_id, safe='')}/cancel")
        return Task.from_json(data)

    def resume(self, task_id: str) -> Task:
        _, data = self._json("POST", f"/v1/tasks/{urllib.parse.quote(task_id, safe='')}/resume")
        return Task.from_json(data["task"])

    def events(self, task_id: str, after_seq: int = 0, timeout: Optional[float] = None) -> Iterator[TaskEvent]:
        """The task's events (SSE): the stored ones after `after_seq`, then
        live ones; ends after the task's final state event."""
        path = f"/v1/tasks/{urllib.parse.quote(task_id, safe='')}/events?after_seq={int(after_seq)}"
        with self._request("GET", path, headers={"Accept": "text/event-stream"}, timeout=timeout) as r:
            data_lines = []
            for raw in r:
                line = raw.decode("utf-8").rstrip("\r\n")
                if line == "":
                    if data_lines:
                        yield TaskEvent.from_json(json.loads("\n".join(data_lines)))
                        data_lines = []
                    continue
                if line.startswith(":"):
                    continue  # keep-alive comment
                name, _, value = line.partition(":")
                if name == "data":
                    data_lines.append(value[1:] if value.startswith(" ") else value)

    def wait(self, task_id: str, timeout: float = 300.0) -> Task:
        """Follows the event stream until the task ends; returns the task."""
        deadline = time.monotonic() + timeout
        last = 0
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"task {task_id} did not end within {timeout} s")
            try:
                for ev in self.events(task_id, after_seq=last, timeout=left):
                    last = ev.seq
                    if ev.ends_task:
                        return self.get(task_id)
            except (TimeoutError, OSError) as e:
                if isinstance(e, CyboError):
                    raise
                if time.monotonic() >= deadline:
                    raise TimeoutError(f"task {task_id} did not end within {timeout} s") from e
            task = self.get(task_id)
            if task.done or task.state == "INTERRUPTED":
                return task

    def healthy(self) -> bool:
        try:
            status, _ = self._json("GET", "/healthz")
            return status == 200
        except (CyboError, OSError):
            return False

    def openapi(self) -> Dict[str, Any]:
        return self._json("GET", "/v1/openapi.json")[1]


def _problem_error(e: urllib.error.HTTPError) -> CyboError:
    body = e.read()
    try:
        data = json.loads(body)
        if not isinstance(data, dict):
            raise ValueError
    except ValueError:
        data = {"title": e.reason or "error", "detail": body.decode("utf-8", "replace")}
    return error_for(Problem.from_json(data, e.code))
