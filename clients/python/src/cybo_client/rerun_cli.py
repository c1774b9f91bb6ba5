"""`cybo-rerun EPISODE.jsonl [-o OUT.rrd]`: an episode record to a Rerun recording.

Exit codes: 0 written, 2 bad input (a malformed record: the message names the
line and the field), an unreadable file, or rerun-sdk not installed."""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import List, Optional

from .episode import EpisodeFormatError, read_episode


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(
        prog="cybo-rerun",
        description="Export a Cybo-Waiter episode record (<episodes_dir>/<task_id>.jsonl) to a Rerun .rrd file.",
    )
    ap.add_argument("episode", type=pathlib.Path, help="the episode record (JSONL)")
    ap.add_argument("-o", "--out", type=pathlib.Path, help="the .rrd file to write (default: EPISODE with the suffix .rrd)")
    ap.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    args = ap.parse_args(argv)
    out = args.out or args.episode.with_suffix(".rrd")

    def fail(msg: str) -> int:
        print(f"cybo-rerun: error: {msg}", file=sys.stderr)
        return 2

    try:
        episode = read_episode(args.episode)
    except EpisodeFormatError as e:
        return fail(str(e))
    except OSError as e:
        return fail(f"cannot read {args.episode}: {e.strerror or e}")
    try:
        from . import rerun_export
    except ImportError as e:
        return fail(str(e))
    try:
        _, entities = rerun_export.export(episode, out)
    except OSError as e:
        return fail(f"cannot write {out}: {e.strerror or e}")
    if not args.quiet:
        print(f"wrote {out}: {len(episode.events)} events of task {episode.header.task_id}, {len(entities)} entities")
        print(f"open it with: rerun {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
