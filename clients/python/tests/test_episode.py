"""The episode-record reader (no rerun-sdk needed): the recorded record, bad
input named by line and field, the CLI's errors, and a fresh record from a
real `cybo up` read back event for event (and exported, where rerun-sdk is)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from cybo_client import AgentClient, TaskOptions
from cybo_client.episode import EpisodeFormatError, read_episode
from conftest import Up
from records import RECORDED, write, write_synthetic

INSTALL = "pip install 'cybo-client[rerun]'"


def test_reads_the_recorded_episode():
    ep = read_episode(RECORDED)
    assert ep.header.instruction == "Grasp the bottle"
    assert ep.header.options["scene"] == "grasp-bottle"
    assert [e.seq for e in ep.events] == list(range(1, 29))
    assert ep.events[0].state == "QUEUED" and ep.events[0].stamp_sec is None
    assert ep.events[-1].state == "SUCCEEDED" and ep.events[-1].stamp_sec == pytest.approx(12.6)
    plan = [e for e in ep.events if e.kind == "PLAN"]
    assert len(plan) == 1 and plan[0].pb.plan.revision == 1
    assert [s.name for s in plan[0].pb.plan.plan.subtasks] == ["approach_bottle", "grasp_bottle"]
    verdict = next(e for e in ep.events if e.kind == "VERDICT")
    assert verdict.failing[0].key == "REACHABLE" and verdict.failing[0].measure == pytest.approx(0.368, abs=1e-3)
    assert verdict.pb.verdict.predicates[1].unit == "m"


def test_reads_a_synthetic_episode(tmp_path):
    ep = read_episode(write_synthetic(tmp_path / "s.jsonl"))
    assert [e.kind for e in ep.events] == ["STATE", "PLAN", "SUBTASK", "VERDICT", "RECOVERY", "SUBTASK", "PLAN", "STATE"]
    assert ep.events[3].failing[0].key == "INSIDE" and ep.events[3].uncertain is True


def _recorded_lines():
    return [json.loads(x) for x in RECORDED.read_text().splitlines()]


def _with(line_no: int, **fields):
    """The recorded record with fields of line `line_no` (1-based) replaced."""
    lines = _recorded_lines()
    lines[line_no - 1].update(fields)
    return lines


def _failing_measure_bad():
    lines = _recorded_lines()
    lines[7]["failing"][0]["measure"] = "0.37 m"
    return lines


def _without_message():
    lines = _recorded_lines()
    del lines[9]["message"]
    return lines


def _other_raw():
    lines = _recorded_lines()
    lines[7]["raw"] = lines[8]["raw"]
    return lines


BAD = [
    ("failing-measure", _failing_measure_bad, 8, "failing[0].measure", "expected a finite number or null"),
    ("seq-string", lambda: _with(5, seq="4"), 5, "seq", "expected an integer"),
    ("seq-zero", lambda: _with(5, seq=0), 5, "seq", "expected an integer >= 1"),
    ("kind", lambda: _with(3, kind="BOGUS"), 3, "kind", "expected one of"),
    ("stamp", lambda: _with(4, stamp_sec="8.2"), 4, "stamp_sec", "expected a finite number"),
    ("failing-list", lambda: _with(8, failing={"path": "x"}), 8, "failing", "expected a list"),
    ("message-missing", _without_message, 10, "message", "missing"),
    ("raw-not-hex", lambda: _with(6, raw="zz"), 6, "raw", "not base-16"),
    ("raw-not-proto", lambda: _with(6, raw="ff" * 8), 6, "raw", "not a protobuf-encoded cybo.v1.TaskEvent"),
    ("raw-other-event", _other_raw, 8, "raw", "encodes the event seq 8"),
    ("header-type", lambda: _with(1, type="event"), 1, "type", "must be the header"),
    ("header-options", lambda: _with(1, options=None), 1, "options", "expected an object"),
    ("event-type", lambda: _with(2, type="task"), 2, "type", 'expected "event"'),
]


@pytest.mark.parametrize("name,make,line,field,reason", BAD, ids=[b[0] for b in BAD])
def test_bad_field_names_line_and_field(tmp_path, name, make, line, field, reason):
    path = write(tmp_path / "bad.jsonl", make())
    with pytest.raises(EpisodeFormatError) as e:
        read_episode(path)
    assert (e.value.line, e.value.field) == (line, field)
    assert reason in e.value.reason
    assert f"bad.jsonl:{line}: field `{field}`" in str(e.value)


def test_bad_json_and_blank_lines(tmp_path):
    text = RECORDED.read_text().splitlines()
    # A blank line is skipped but counted: the broken line is line 6 of the file.
    broken = text[:3] + [""] + text[3:4] + ['{"type": "event", "seq": 4, '] + text[5:]
    path = tmp_path / "broken.jsonl"
    path.write_text("\n".join(broken) + "\n")
    with pytest.raises(EpisodeFormatError) as e:
        read_episode(path)
    assert e.value.line == 6 and e.value.field is None and "not JSON" in str(e.value)
    path.write_text("\n".join(text[:3] + [""] + text[3:]) + "\n")
    assert len(read_episode(path).events) == 28
    path.write_text("\n\n")
    with pytest.raises(EpisodeFormatError, match="empty record"):
        read_episode(path)
    path.write_text("[1, 2]\n")
    with pytest.raises(EpisodeFormatError, match=":1: expected a JSON object"):
        read_episode(path)


def _cli(*args, block_rerun=False):
    code = "import sys\n"
    if block_rerun:
        code += "sys.modules['rerun'] = None\n"
    code += "from cybo_client.rerun_cli import main\nsys.exit(main(sys.argv[1:]))\n"
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, timeout=120)


def test_cli_bad_input_is_an_error_not_a_traceback(tmp_path):
    path = write(tmp_path / "bad.jsonl", _failing_measure_bad())
    out = tmp_path / "bad.rrd"
    r = _cli(path, "-o", out)
    assert r.returncode == 2, r
    assert "Traceback" not in r.stderr
    assert r.stderr.startswith("cybo-rerun: error: ") and "bad.jsonl:8: field `failing[0].measure`" in r.stderr
    assert not out.exists()
    r = _cli(tmp_path / "missing.jsonl")
    assert r.returncode == 2 and "cannot read" in r.stderr and "Traceback" not in r.stderr


def test_without_rerun_the_error_says_what_to_install(tmp_path):
    r = subprocess.run(
        [sys.executable, "-c", "import sys; sys.modules['rerun'] = None; import cybo_client.rerun_export"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode != 0 and "ImportError" in r.stderr
    assert "needs the rerun-sdk package" in r.stderr and INSTALL in r.stderr
    r = _cli(RECORDED, "-o", tmp_path / "x.rrd", block_rerun=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and INSTALL in r.stderr
    assert not (tmp_path / "x.rrd").exists()


@pytest.fixture(scope="module")
def fresh_record(tmp_path_factory):
    """A task run now on a real `cybo up` (grasp-bottle, seed 1, a few
    seconds): its record's path and the events the API serves."""
    up = Up(tmp_path_factory.mktemp("fresh")).start()
    try:
        c = AgentClient(up.http)
        task_id = c.submit("Grasp the bottle", robot="py-rerun", options=TaskOptions(scene="grasp-bottle", seed=1))
        task = c.wait(task_id, timeout=240)
        assert task.done, task
        yield up.workdir / "episodes" / f"{task_id}.jsonl", task_id, list(c.events(task_id))
    finally:
        up.kill()


def test_a_fresh_record_reads_back_as_the_api_serves_it(fresh_record):
    path, task_id, api = fresh_record
    ep = read_episode(path)
    assert ep.header.task_id == task_id and ep.header.robot == "py-rerun"
    assert [(e.seq, e.kind, e.state, e.message) for e in ep.events] == [(e.seq, e.kind, e.state, e.message) for e in api]
    assert [e.stamp_sec for e in ep.events] == [pytest.approx(e.stamp_sec) if e.stamp_sec is not None else None for e in api]
    assert api[-1].ends_task


def test_a_fresh_record_exports(fresh_record, tmp_path):
    if os.environ.get("CYBO_REQUIRE_RERUN") != "1":
        pytest.importorskip("rerun", reason=f"rerun-sdk is not installed: {INSTALL} to run the Rerun export tests")
    from cybo_client import rerun_export

    out = tmp_path / "fresh.rrd"
    ep, entities = rerun_export.export(fresh_record[0], out)
    assert out.stat().st_size > 0
    assert {"/task", "/events", "/state", "/plan", "/subtasks/1/status"} <= set(entities)
