"""The Rerun export: episode records to .rrd, read back with rerun-sdk's own
reader (`rerun.chunk.RrdReader`) and checked entity by entity.

Skipped when rerun-sdk is not installed, unless CYBO_REQUIRE_RERUN=1 (as
ci.sh sets it), where its absence fails."""

from __future__ import annotations

import datetime
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from typing import Any, Dict, List

import pytest

from records import RECORDED, write_synthetic

if os.environ.get("CYBO_REQUIRE_RERUN") == "1":  # CI installs the extra: its absence is a failure
    try:
        import rerun  # noqa: F401
    except ImportError:
        pytest.fail("CYBO_REQUIRE_RERUN=1 but rerun-sdk is not installed: pip install 'cybo-client[rerun]'", pytrace=False)
else:
    pytest.importorskip("rerun", reason="rerun-sdk is not installed: pip install 'cybo-client[rerun]' to run the Rerun export tests")

from rerun.chunk import RrdReader  # noqa: E402

from cybo_client import rerun_export  # noqa: E402


def read_rrd(path) -> Dict[str, Dict[str, List[Any]]]:
    """Entity path -> column -> values, over the temporal rows of every chunk
    of the file's one recording, in (seq) order; static rows under `static:`."""
    out: Dict[str, Dict[str, List[Any]]] = defaultdict(lambda: defaultdict(list))
    rows: Dict[str, List[Dict[str, Any]]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch().to_pydict()
        n = chunk.num_rows
        for i in range(n):
            row = {k: v[i] for k, v in batch.items() if k != "rerun.controls.RowId"}
            key = ("static:" if chunk.is_static else "") + chunk.entity_path
            rows[key].append(row)
    for key, rs in rows.items():
        rs.sort(key=lambda r: r.get("seq") or 0)
        cols = sorted({c for r in rs for c in r})
        for r in rs:
            for col in cols:  # a row of a chunk without this column (e.g. no stamp) gets None
                v = r.get(col)
                out[key][col].append(v[0] if isinstance(v, list) and len(v) == 1 else v)
    return out


def sec(v):
    return v.total_seconds() if isinstance(v, datetime.timedelta) else v


def test_recorded_episode_to_rrd(tmp_path):
    out = tmp_path / "episode.rrd"
    ep, entities = rerun_export.export(RECORDED, out)
    assert out.stat().st_size > 0
    reader = RrdReader(out)
    [store] = reader.recordings()
    assert (store.application_id, store.recording_id) == ("cybo-waiter", ep.header.task_id)
    data = read_rrd(out)
    temporal = {k for k in data if not k.startswith("static:")} - {"/__properties"}
    expected = {
        "/events",
        "/state",
        "/log",
        "/plan",
        "/plan/revision",
        "/plan/revisions",
        "/commands/digest",
        "/subtasks/1/status",
        "/subtasks/1/retries",
        "/subtasks/1/verdict",
        "/subtasks/1/failing",
        "/subtasks/1/elapsed_sec",
        "/subtasks/1/predicates/success_conditions_0/measure",
        "/subtasks/1/predicates/success_conditions_0/margin",
        "/subtasks/1/diagnostics/success_conditions_0/reach_distance",
        "/subtasks/2/status",
        "/subtasks/2/retries",
        "/subtasks/2/verdict",
        "/subtasks/2/failing",
        "/subtasks/2/predicates/preconditions_2/measure",
        "/subtasks/2/diagnostics/bottle_1/confidence",
    }
    assert expected <= temporal, expected - temporal
    assert set(entities) - {"/task"} == temporal - {"/__properties"}
    assert "static:/task" in data and "/recovery" not in data  # the record has no RECOVERY event
    # No 3D data in the record, so none in the recording.
    assert not [c for cols in data.values() for c in cols if c.startswith(("Boxes3D", "Transform3D"))]

    task_doc = data["static:/task"]["TextDocument:text"][0]
    assert "Grasp the bottle" in task_doc and "scene=grasp-bottle" in task_doc

    events = data["/events"]
    assert events["seq"] == list(range(1, 29))
    assert len(events["TextLog:text"]) == 28 and events["TextLog:text"][0] == "STATE: queued"
    # QUEUED has no stamp: on the seq timeline only.
    assert events["stamp"][0] is None and sec(events["stamp"][-1]) == pytest.approx(12.6)

    state = data["/state"]
    assert state["TextLog:text"] == ["QUEUED: queued", "PLANNING: planning", "RUNNING: running", "SUCCEEDED: every subtask done"]
    assert [sec(s) for s in state["stamp"][1:]] == pytest.approx([0.0, 8.2, 12.6])

    status = data["/subtasks/2/status"]
    assert status["TextLog:text"] == ["subtask 2 (grasp_bottle): IN_PROGRESS, retries 0", "subtask 2 (grasp_bottle): DONE, retries 0"]
    assert [sec(s) for s in status["stamp"]] == pytest.approx([8.6, 12.5])
    assert data["/subtasks/2/retries"]["Scalars:scalars"] == [0.0, 0.0]

    failing = data["/subtasks/1/failing"]["TextLog:text"]
    assert failing == ["success_conditions[0] REACHABLE: measure 0.3683 (m), margin 0.1817, holds, stable 1/5"]
    measure = data["/subtasks/1/predicates/success_conditions_0/measure"]
    assert measure["Scalars:scalars"][0] == pytest.approx(0.36825, abs=1e-4)
    assert "REACHABLE measure [m]" in data["static:/subtasks/1/predicates/success_conditions_0/measure"]["SeriesLines:names"][0]

    plan = data["/plan"]["TextDocument:text"]
    assert len(plan) == 1 and "Plan revision 1" in plan[0] and "grasp_bottle" in plan[0]
    assert data["/plan/revision"]["Scalars:scalars"] == [1.0]
    # The digest is logged when it changes: the first one comes with the survey's LOG event.
    digests = data["/commands/digest"]["TextLog:text"]
    assert digests[0] == "603d5ba6759c6fa1" and len(digests) == len(set(digests))


def test_recovery_replan_and_failure_to_rrd(tmp_path):
    out = tmp_path / "synthetic.rrd"
    rerun_export.export(write_synthetic(tmp_path / "s.jsonl"), out)
    data = read_rrd(out)
    assert data["/recovery"]["TextLog:text"] == ["recovery: retry subtask 3 (1/2)"]
    assert data["/recovery"]["TextLog:level"] == ["WARN"]
    assert data["/plan/revision"]["Scalars:scalars"] == [1.0, 2.0]
    assert [sec(s) for s in data["/plan/revision"]["stamp"]] == pytest.approx([1.0, 9.0])
    assert "replan: bottle_1 not in basket_1" in data["/plan"]["TextDocument:text"][1]
    assert data["/plan/revisions"]["TextLog:text"][1] == "revision 2: replan: bottle_1 not in basket_1 (2 subtasks)"
    assert data["/subtasks/3/retries"]["Scalars:scalars"] == [0.0, 1.0]
    assert data["/subtasks/3/verdict"]["TextLog:level"] == ["ERROR"]
    [failing] = data["/subtasks/3/failing"]["TextLog:text"]
    assert failing == "success_conditions[0] INSIDE: measure 0.42 (m), margin -0.3, does not hold, stable 0/5, uncertain - bottle_1 stale for 12 frames"
    assert data["/subtasks/3/diagnostics/tracking_error"]["Scalars:scalars"] == [pytest.approx(0.031)]
    assert data["/subtasks/3/diagnostics/bottle_1/position_sigma"]["Scalars:scalars"] == [pytest.approx(0.08)]
    assert data["/subtasks/3/elapsed_sec"]["Scalars:scalars"] == [4.5]
    assert data["/state"]["TextLog:text"][-1] == "FAILED: subtask 5 failed"
    assert data["/state"]["TextLog:level"][-1] == "ERROR"
    assert data["/commands/digest"]["TextLog:text"] == ["00000000000000aa", "00000000000000bb", "00000000000000cc"]


def test_cli_writes_an_rrd(tmp_path):
    episode = tmp_path / "ep.jsonl"
    shutil.copy(RECORDED, episode)
    r = subprocess.run([sys.executable, "-m", "cybo_client.rerun_cli", str(episode)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "ep.rrd").stat().st_size > 0 and "wrote" in r.stdout
    out = tmp_path / "named.rrd"
    r = subprocess.run([sys.executable, "-m", "cybo_client.rerun_cli", str(episode), "-o", str(out), "-q"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout == "" and "/subtasks/2/status" in read_rrd(out)
    script = shutil.which("cybo-rerun", path=os.path.dirname(sys.executable))
    if script:  # the console script of an installed package
        r = subprocess.run([script, "--help"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and "EPISODE" in r.stdout
