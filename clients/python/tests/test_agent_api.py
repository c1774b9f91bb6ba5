"""The client against a real `cybo up`. The loop's outcome is not what is
tested here (the other services' logic is still landing): tasks are made to
fail fast with an unknown scene, or are cancelled."""

from __future__ import annotations

import pytest

from cybo_client import AgentClient, Conflict, InvalidRequest, NotFound, PayloadTooLarge, TaskOptions
from cybo_client.grpc_client import AgentGrpcClient, pb

BAD_SCENE = TaskOptions(scene="no-such-scene-for-tests", seed=1)


def test_submit_wait_get_list_over_http(up):
    c = AgentClient(up.http)
    assert c.healthy()
    task_id = c.submit("Help me tidy up the desk.", robot="py-http", options=BAD_SCENE)
    task = c.wait(task_id, timeout=60)
    assert task.state == "FAILED", task
    assert task.outcome
    assert task.robot == "py-http"
    assert task.options.scene == "no-such-scene-for-tests"
    events = list(c.events(task_id))
    assert [e.seq for e in events] == list(range(1, len(events) + 1))
    assert events[0].state == "QUEUED"
    assert events[-1].ends_task and events[-1].state == "FAILED"
    assert [e.seq for e in c.events(task_id, after_seq=1)][0] == 2
    page = c.list(page_size=10)
    assert task_id in [t.task_id for t in page.tasks]
    assert "/v1/tasks" in c.openapi()["paths"]


def test_errors_carry_problem_details(up):
    c = AgentClient(up.http)
    with pytest.raises(NotFound) as e:
        c.get("no-such-task")
    assert e.value.problem.status == 404
    assert e.value.problem.slug == "task-not-found"
    assert "no-such-task" in e.value.problem.detail
    with pytest.raises(InvalidRequest) as e:
        c.submit("   ")
    assert "instruction" in e.value.problem.detail
    with pytest.raises(InvalidRequest) as e:
        c.raw("POST", "/v1/tasks", b'{"instruction": ')
    assert e.value.problem.type == "urn:cybo:problem:invalid-argument"
    with pytest.raises(PayloadTooLarge):
        c.raw("POST", "/v1/tasks", b'{"instruction": "' + b"x" * 70000 + b'"}')


def test_busy_robot_and_cancel(up):
    c = AgentClient(up.http)
    first = c.submit("Help me tidy up the desk.", robot="py-busy")
    try:
        c.submit("Bring me a cup.", robot="py-busy")
        # The first task ended before the second arrived (a fast failure).
        assert c.get(first).done
    except Conflict as e:
        assert e.active_task_id == first
        assert e.problem.status == 409
    try:
        task = c.cancel(first)
        assert task.state in {"CANCELLED", "FAILED", "SUCCEEDED"}
    except Conflict as e:
        assert e.problem.slug == "task-ended"
    assert c.wait(first, timeout=60).done


def test_keep_scene_options_json():
    assert "keep_scene" not in TaskOptions(scene="tidy-desk").to_json()
    assert TaskOptions(keep_scene=True).to_json()["keep_scene"] is True
    assert TaskOptions.from_json({"keep_scene": True}).keep_scene
    assert not TaskOptions.from_json({}).keep_scene


def test_keep_scene_over_http_and_grpc(up):
    c = AgentClient(up.http)
    for bad in (TaskOptions(keep_scene=True, scene="tidy-desk"), TaskOptions(keep_scene=True, seed=1)):
        with pytest.raises(InvalidRequest) as e:
            c.submit("Help me tidy up the desk.", robot="py-keep", options=bad)
        assert e.value.problem.status == 400
        assert "options.keep_scene" in e.value.problem.detail
        with AgentGrpcClient(up.grpc) as g, pytest.raises(InvalidRequest) as e:
            g.submit("Help me tidy up the desk.", robot="py-keep", options=bad)
        assert e.value.problem.code == "INVALID_ARGUMENT"
        assert "options.keep_scene" in e.value.problem.detail
    # Alone it is accepted and stored; no scene is picked for an instruction that fits one.
    task_id = c.submit("Help me tidy up the desk.", robot="py-keep", options=TaskOptions(keep_scene=True))
    try:
        task = c.get(task_id)
        assert task.options.keep_scene
        assert task.options.scene is None
    finally:
        try:
            c.cancel(task_id)
        except Conflict:
            pass
    assert c.wait(task_id, timeout=60).done


def test_grpc_client(up):
    with AgentGrpcClient(up.grpc) as g:
        task_id = g.submit("Help me tidy up the desk.", robot="py-grpc", options=BAD_SCENE)
        task = g.wait(task_id, timeout=60)
        assert task.state == pb.TASK_STATE_FAILED
        assert task.task_id == task_id
        assert task_id in [t.task_id for t in g.list(page_size=50).tasks]
        with pytest.raises(NotFound) as e:
            g.get("no-such-task")
        assert e.value.problem.code == "NOT_FOUND"
        with pytest.raises(InvalidRequest):
            g.submit("")


def test_kill_9_loses_nothing_acknowledged(up):
    c = AgentClient(up.http)
    ended = c.submit("tidy", robot="py-k1", options=BAD_SCENE)
    c.wait(ended, timeout=60)
    before = list(c.events(ended))
    running = c.submit("Help me tidy up the desk.", robot="py-k2")
    up.kill()  # SIGKILL: no shutdown, no drain
    up.start()
    c = AgentClient(up.http)
    assert [(e.seq, e.kind, e.state, e.message) for e in c.events(ended)] == [(e.seq, e.kind, e.state, e.message) for e in before]
    assert c.get(ended).state == "FAILED"
    # Acknowledged: the task is there; if it was still running it is now INTERRUPTED.
    t = c.get(running)
    assert t.state in {"INTERRUPTED", "SUCCEEDED", "FAILED", "CANCELLED"}, t.state
