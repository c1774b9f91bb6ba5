"""The Agent API over gRPC (`cybo.v1.AgentService`), with stubs generated
from the repository's proto/ when this package was built."""

from __future__ import annotations

from typing import Iterator, Optional

import grpc

from ._gen.cybo.v1 import agent_pb2, agent_pb2_grpc
from .errors import GRPC_TO_HTTP, Problem, error_for
from .models import TaskOptions

pb = agent_pb2

TERMINAL = {pb.TASK_STATE_SUCCEEDED, pb.TASK_STATE_FAILED, pb.TASK_STATE_CANCELLED}


def _error(e: grpc.RpcError):
    code = e.code().name if hasattr(e, "code") and e.code() else "UNKNOWN"
    status = GRPC_TO_HTTP.get(code, 500)
    detail = e.details() if hasattr(e, "details") else str(e)
    return error_for(Problem(type=f"urn:cybo:grpc:{code.lower()}", title=code, status=status, detail=detail or "", code=code))


class AgentGrpcClient:
    """A client of one agent's gRPC API, e.g. `AgentGrpcClient("127.0.0.1:50051")`.

    Results are the generated protobuf messages (`cybo_client.grpc_client.pb`);
    errors raise the same exceptions as the HTTP client."""

    def __init__(self, target: str, token: Optional[str] = None, timeout: float = 30.0):
        self.channel = grpc.insecure_channel(target)
        self.stub = agent_pb2_grpc.AgentServiceStub(self.channel)
        self.metadata = [("authorization", f"Bearer {token}")] if token else []
        self.timeout = timeout

    def close(self) -> None:
        self.channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _call(self, method, request, **kw):
        try:
            return method(request, metadata=self.metadata, **kw)
        except grpc.RpcError as e:
            raise _error(e) from None

    def submit(self, instruction: str, robot: str = "", options: Optional[TaskOptions] = None) -> str:
        opts = pb.TaskOptions()
        if options is not None:
            opts.no_supervisor = options.no_supervisor
            opts.no_replan = options.no_replan
            if options.stable_frames is not None:
                opts.stable_frames = options.stable_frames
            if options.scene is not None:
                opts.scene = options.scene
            if options.seed is not None:
                opts.seed = options.seed
            opts.keep_scene = options.keep_scene
        req = pb.SubmitTaskRequest(instruction=instruction, robot=robot, options=opts)
        return self._call(self.stub.SubmitTask, req, timeout=self.timeout).task_id

    def get(self, task_id: str):
        return self._call(self.stub.GetTask, pb.GetTaskRequest(task_id=task_id), timeout=self.timeout)

    def list(self, page_size: int = 0, page_token: str = ""):
        return self._call(self.stub.ListTasks, pb.ListTasksRequest(page_size=page_size, page_token=page_token), timeout=self.timeout)

    def cancel(self, task_id: str):
        return self._call(self.stub.CancelTask, pb.CancelTaskRequest(task_id=task_id), timeout=self.timeout).task

    def watch(self, task_id: str, after_seq: int = 0, timeout: Optional[float] = None) -> Iterator:
        stream = self._call(self.stub.WatchTask, pb.WatchTaskRequest(task_id=task_id, after_seq=after_seq), timeout=timeout)
        try:
            yield from stream
        except grpc.RpcError as e:
            raise _error(e) from None

    def wait(self, task_id: str, timeout: float = 300.0):
        for ev in self.watch(task_id, timeout=timeout):
            if ev.kind == pb.TASK_EVENT_KIND_STATE and ev.state in TERMINAL:
                break
        return self.get(task_id)
