#!/usr/bin/env python3
"""Submits an instruction to a running agent and prints its progress.

    cybo up                                   # in another terminal
    python examples/submit_and_watch.py "Help me tidy up the desk." --url http://127.0.0.1:8051
"""

import argparse
import sys

from cybo_client import AgentClient, CyboError, TaskOptions


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("instruction")
    ap.add_argument("--url", default="http://127.0.0.1:8051")
    ap.add_argument("--token")
    ap.add_argument("--robot")
    ap.add_argument("--scene")
    ap.add_argument("--seed", type=int)
    args = ap.parse_args()
    client = AgentClient(args.url, token=args.token)
    try:
        task_id = client.submit(args.instruction, robot=args.robot, options=TaskOptions(scene=args.scene, seed=args.seed))
        print(f"task {task_id}")
        for ev in client.events(task_id):
            stamp = f"{ev.stamp_sec:7.1f}s" if ev.stamp_sec is not None else "       -"
            print(f"[{stamp}] {ev.kind:<8} {ev.message}")
            if ev.verdict:
                for p in ev.verdict.failing:
                    print(f"           failing {p.path} {p.key} phi={p.measure}")
        task = client.get(task_id)
    except CyboError as e:
        print(f"error: {e.problem.title}: {e.problem.detail}", file=sys.stderr)
        return 1
    print(f"{task.state}: {task.outcome}")
    return 0 if task.state == "SUCCEEDED" else 2


if __name__ == "__main__":
    sys.exit(main())
