#!/usr/bin/env python3
"""A fake Unitree G1 on Unitree's own Python SDK (PyPI `unitree-sdk2py-dimos`
on `cyclonedds`), the real peer of the bridge's `g1` contract tests.

It speaks DDS on the loopback interface only (the reference's loopback-only
CycloneDDS config; it refuses any other interface) and:

- publishes `rt/lowstate` (hg `LowState_`) at 500 Hz with a fixed
  `mode_machine`, a counting `tick`, joint `i` at `q = 0.01 * i` rad (so the
  joint order can be checked on the other side), and the crc computed by the
  SDK's `utils.crc.CRC`;
- publishes `rt/dex3/{left,right}/state` (`HandState_`) at 50 Hz;
- subscribes `rt/lowcmd` and `rt/arm_sdk` (hg `LowCmd_`) and checks the crc
  of every command with the SDK's `CRC` (failures are counted), and records
  each command (arrival time `t`, the writer's DDS source timestamp `sent`,
  mode_machine, per-joint mode/q/dq/tau/kp/kd), all checked after the run
  so the listener keeps up with 500 Hz;
- subscribes `rt/dex3/{left,right}/cmd` (`HandCmd_`);
- serves `sport` (the G1 walking client's service) and `motion_switcher`
  with the SDK's own RPC server and records every request.

Protocol: prints `{"ready": true, ...}` on one stdout line when its entities
exist; then runs until a line `stop` arrives on stdin, stdin closes, or
`--max-seconds` pass; then prints one JSON line with the report and exits 0.
A line `lowstate-off` on stdin stops publishing `rt/lowstate` (the time is
reported as `lowstate_off_at`), to test the bridge's lost-state behaviour.
`--light` records only each command's times and crc verdict (for the
jitter benchmark). Times are wall-clock seconds (`time.time()`), so a
process on the same machine can compare them with its own clock.

Usage: python3 tests/peers/fake_g1.py --domain 37 [--mode-machine 5]
"""

import argparse
import json
import sys
import threading
import time

LOOPBACK_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<CycloneDDS><Domain Id="any">
  <General><Interfaces><NetworkInterface name="$__IF_NAME__$"/></Interfaces></General>
  <Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>20</MaxAutoParticipantIndex>
    <Peers><Peer Address="127.0.0.1"/></Peers></Discovery>
</Domain></CycloneDDS>"""

NUM_JOINTS = 29


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--domain", type=int, default=1)
    ap.add_argument("--interface", default="lo")
    ap.add_argument("--mode-machine", type=int, default=5)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--max-seconds", type=float, default=120.0)
    ap.add_argument("--light", action="store_true")
    ap.add_argument("--release-steps", type=int, default=1,
                    help="ReleaseMode calls needed before CheckMode reports an empty mode name")
    args = ap.parse_args()
    if args.interface != "lo":
        print(json.dumps({"error": "the fake G1 runs on the loopback interface `lo` only"}), flush=True)
        return 2

    # The SDK builds its CycloneDDS config from a template naming the
    # interface; give it the loopback-only template (unicast peer 127.0.0.1,
    # so discovery does not depend on multicast, which `lo` lacks).
    import unitree_sdk2py.core.channel as channel_mod
    channel_mod.ChannelConfigHasInterface = LOOPBACK_XML
    from unitree_sdk2py.core.channel import ChannelFactoryInitialize, ChannelPublisher, ChannelSubscriber
    from unitree_sdk2py.idl.default import (
        unitree_hg_msg_dds__HandState_,
        unitree_hg_msg_dds__LowState_,
        unitree_hg_msg_dds__MotorState_,
    )
    from unitree_sdk2py.idl.unitree_hg.msg.dds_ import HandCmd_, HandState_, LowCmd_, LowState_
    from unitree_sdk2py.rpc.server import Server
    from unitree_sdk2py.utils.crc import CRC

    ChannelFactoryInitialize(args.domain, args.interface)
    crc = CRC()
    lock = threading.Lock()
    t0 = time.time()
    report = {
        "lowcmd": {"received": 0, "crc_failures": 0, "mode_machine_mismatches": 0, "records": []},
        "arm_sdk": {"received": 0, "crc_failures": 0, "records": []},
        "hand_cmd": {"left": 0, "right": 0, "last": {}},
        "rpc": [],
        "lowstate_published": 0,
        "mode_machine": args.mode_machine,
        "t0": t0,
        "lowstate_off_at": None,
    }
    lowstate_off = threading.Event()

    # The listener runs on CycloneDDS's receive thread: while it works, the
    # next samples wait in the socket buffer. Checking the crc and copying
    # 35 motors in Python for each of 500 samples a second, next to the 500
    # Hz state publisher, took more than the 2 ms between samples on a busy
    # 2-core machine, and arrivals lagged the bridge by 300 ms and more.
    # So the listener only keeps the sample with its two times (arrival, and
    # the writer's DDS source timestamp: when the bridge wrote it), and all
    # checks run in `summarize` after the run.
    pending = {"lowcmd": [], "arm_sdk": []}

    def keep_lowcmd(section: str, msg) -> None:
        now = time.time()
        info = getattr(msg, "sample_info", None)
        src_ns = getattr(info, "source_timestamp", 0) if info is not None else 0
        sent = src_ns / 1e9 if src_ns and src_ns > 0 else None
        with lock:
            pending[section].append((now, sent, msg))

    def summarize(section: str) -> None:
        s = report[section]
        for now, sent, msg in pending[section]:
            ok = crc.Crc(msg) == msg.crc
            m = msg.motor_cmd
            rec = {"t": now, "sent": sent, "crc_ok": ok}
            if not args.light:
                rec.update({
                    "mode_machine": msg.mode_machine,
                    "mode_pr": msg.mode_pr,
                    "mode": [m[i].mode for i in range(35)],
                    "q": [round(m[i].q, 6) for i in range(35)],
                    "dq": [round(m[i].dq, 6) for i in range(NUM_JOINTS)],
                    "tau": [round(m[i].tau, 6) for i in range(NUM_JOINTS)],
                    "kp": [round(m[i].kp, 6) for i in range(NUM_JOINTS)],
                    "kd": [round(m[i].kd, 6) for i in range(NUM_JOINTS)],
                })
            s["received"] += 1
            if not ok:
                s["crc_failures"] += 1
            if section == "lowcmd" and msg.mode_machine != args.mode_machine:
                s["mode_machine_mismatches"] += 1
            s["records"].append(rec)
        pending[section].clear()

    lowcmd_sub = ChannelSubscriber("rt/lowcmd", LowCmd_)
    lowcmd_sub.Init(lambda msg: keep_lowcmd("lowcmd", msg), 0)
    arm_sub = ChannelSubscriber("rt/arm_sdk", LowCmd_)
    arm_sub.Init(lambda msg: keep_lowcmd("arm_sdk", msg), 0)

    def hand_handler(side):
        def handle(msg):
            with lock:
                report["hand_cmd"][side] += 1
                report["hand_cmd"]["last"][side] = {
                    "mode": [c.mode for c in msg.motor_cmd],
                    "q": [round(c.q, 6) for c in msg.motor_cmd],
                    "kp": [round(c.kp, 6) for c in msg.motor_cmd],
                }
        return handle

    hand_subs = []
    for side in ("left", "right"):
        sub = ChannelSubscriber(f"rt/dex3/{side}/cmd", HandCmd_)
        sub.Init(hand_handler(side), 0)
        hand_subs.append(sub)

    # The walking service and the motion switcher, on the SDK's RPC server.
    fsm = {"id": 500}
    switcher = {"name": "ai", "releases": 0}

    def rpc_record(service, api_id, parameter):
        with lock:
            report["rpc"].append({"t": time.time(), "service": service, "api_id": api_id, "parameter": parameter})

    class SportServer(Server):
        def __init__(self):
            super().__init__("sport")

        def Init(self):
            self._SetApiVersion("1.0.0.0")
            for api_id in (7101, 7102, 7103, 7104, 7105, 7106, 7107):
                self._RegistHandler(api_id, self._setter(api_id), False)
            self._RegistHandler(7001, self._get_fsm, False)

        def _setter(self, api_id):
            def handle(parameter):
                rpc_record("sport", api_id, parameter)
                if api_id == 7101:
                    try:
                        fsm["id"] = int(json.loads(parameter)["data"])
                    except (ValueError, KeyError, TypeError):
                        return 4, ""
                return 0, ""
            return handle

        def _get_fsm(self, parameter):
            rpc_record("sport", 7001, parameter)
            return 0, json.dumps({"data": fsm["id"]})

    class SwitcherServer(Server):
        def __init__(self):
            super().__init__("motion_switcher")

        def Init(self):
            self._SetApiVersion("1.0.0.1")
            self._RegistHandler(1001, self._check, False)
            self._RegistHandler(1003, self._release, False)

        def _check(self, parameter):
            rpc_record("motion_switcher", 1001, parameter)
            return 0, json.dumps({"form": "0", "name": switcher["name"]})

        def _release(self, parameter):
            rpc_record("motion_switcher", 1003, parameter)
            switcher["releases"] += 1
            if switcher["releases"] >= args.release_steps:
                switcher["name"] = ""
            return 0, ""

    servers = [SportServer(), SwitcherServer()]
    for s in servers:
        s.Init()
        s.Start(False)

    lowstate_pub = ChannelPublisher("rt/lowstate", LowState_)
    lowstate_pub.Init()
    hand_pubs = {}
    for side in ("left", "right"):
        p = ChannelPublisher(f"rt/dex3/{side}/state", HandState_)
        p.Init()
        hand_pubs[side] = p

    stop = threading.Event()

    def publish_lowstate():
        state = unitree_hg_msg_dds__LowState_()
        state.mode_machine = args.mode_machine
        state.imu_state.quaternion = [1.0, 0.0, 0.0, 0.0]
        state.imu_state.accelerometer = [0.0, 0.0, 9.81]
        for i in range(NUM_JOINTS):
            state.motor_state[i].q = 0.01 * i
            state.motor_state[i].dq = 0.0
        period = 1.0 / args.rate
        start = time.monotonic()
        n = 0
        while not stop.is_set():
            if lowstate_off.is_set():
                time.sleep(0.01)
                continue
            state.tick = n
            state.crc = crc.Crc(state)
            lowstate_pub.Write(state)
            n += 1
            with lock:
                report["lowstate_published"] = n
            delay = start + n * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def publish_hands():
        while not stop.is_set():
            for side, pub in hand_pubs.items():
                hs = unitree_hg_msg_dds__HandState_()
                hs.motor_state = [unitree_hg_msg_dds__MotorState_() for _ in range(7)]
                for k in range(7):
                    hs.motor_state[k].q = 0.1 * k
                pub.Write(hs)
            time.sleep(0.02)

    threads = [threading.Thread(target=publish_lowstate, daemon=True),
               threading.Thread(target=publish_hands, daemon=True)]
    for t in threads:
        t.start()

    print(json.dumps({"ready": True, "domain": args.domain, "mode_machine": args.mode_machine}), flush=True)

    def wait_stdin():
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == "stop":
                break
            if cmd == "lowstate-off":
                with lock:
                    report["lowstate_off_at"] = time.time()
                lowstate_off.set()
        stop.set()

    threading.Thread(target=wait_stdin, daemon=True).start()
    stop.wait(args.max_seconds)
    stop.set()
    for t in threads:
        t.join(timeout=1.0)
    with lock:
        summarize("lowcmd")
        summarize("arm_sdk")
        out = json.dumps(report)
    sys.stdout.write(out + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
