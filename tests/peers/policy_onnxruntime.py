#!/usr/bin/env python3
"""Peer for the execution service's walking-policy runtime.

Two jobs:

* ``--write-fixture``: an independent reference of unitree_rl_gym's G1 policy.
  It reads the raw little-endian f32 tensors straight out of ``motion.pt``
  (a zip; entries ``<module>/data/N``), runs LSTM(47->64) -> Linear(64->32)
  -> ELU -> Linear(32->12) in float64 numpy on a deterministic sequence of
  observations, and writes inputs and outputs to
  ``services/execution/tests/fixtures/policy_reference.json``. The Rust tests
  check both the native and the tract-onnx paths against it.
* default: runs the committed ONNX file
  (``services/execution/data/g1_motion_policy.onnx``) in onnxruntime on the
  same inputs, checks it against the fixture, times one step (median, p99),
  and prints the ratio to tract-onnx's timing from
  ``target/cybo-bench/policy.json`` (written by
  ``cargo bench -p cybo-execution --bench policy``, run it first, or pass
  ``--run-bench`` to have this script run it in the same run).

Needs ``numpy`` and ``onnxruntime`` (PyPI).
"""
import argparse
import json
import pathlib
import subprocess
import sys
import time
import zipfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
MOTION_PT = ROOT / "crates/cybo-g1/third_party/unitree/unitree_rl_gym/deploy/pre_train/g1/motion.pt"
ONNX = ROOT / "services/execution/data/g1_motion_policy.onnx"
FIXTURE = ROOT / "services/execution/tests/fixtures/policy_reference.json"
BENCH = ROOT / "target/cybo-bench/policy.json"

SHAPES = {  # entry index -> (name, shape)
    0: ("h0", (64,)),
    1: ("c0", (64,)),
    2: ("w1", (32, 64)),
    3: ("b1", (32,)),
    4: ("w2", (12, 32)),
    5: ("b2", (12,)),
    6: ("w_ih", (256, 47)),
    7: ("w_hh", (256, 64)),
    8: ("b_ih", (256,)),
    9: ("b_hh", (256,)),
}


def load_weights(path=MOTION_PT):
    with zipfile.ZipFile(path) as z:
        prefix = next(n[: -len("data.pkl")] for n in z.namelist() if n.endswith("data.pkl"))
        out = {}
        for idx, (name, shape) in SHAPES.items():
            raw = z.read(f"{prefix}data/{idx}")
            out[name] = np.frombuffer(raw, dtype="<f4").astype(np.float64).reshape(shape)
    return out


def reference_step(w, obs, h, c):
    gates = w["w_ih"] @ obs + w["b_ih"] + w["w_hh"] @ h + w["b_hh"]
    i, f, g, o = np.split(gates, 4)  # PyTorch gate order i, f, g, o
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))
    c = sig(f) * c + sig(i) * np.tanh(g)
    h = sig(o) * np.tanh(c)
    z = w["w1"] @ h + w["b1"]
    z = np.where(z > 0, z, np.expm1(z))
    return w["w2"] @ z + w["b2"], h, c


def recorded_inputs(steps=60):
    """A deterministic walking-like observation sequence (50 Hz)."""
    rng = np.random.default_rng(7)
    default = np.array([-0.1, 0, 0, 0.3, -0.2, 0] * 2)
    obs = []
    action = np.zeros(12)
    for k in range(steps):
        t = k * 0.02
        phase = (t % 0.8) / 0.8
        q = default + 0.2 * np.sin(2 * np.pi * phase + np.arange(12) * 0.5) + 0.01 * rng.standard_normal(12)
        dq = 2.0 * np.cos(2 * np.pi * phase + np.arange(12) * 0.5)
        gyro = 0.1 * rng.standard_normal(3)
        grav = np.array([0.02 * np.sin(t), -0.03 * np.cos(t), -1.0])
        grav /= np.linalg.norm(grav)
        cmd = np.array([0.5, 0.0, 0.1])
        o = np.concatenate([
            gyro * 0.25, grav, cmd * np.array([2.0, 2.0, 0.25]), q - default, dq * 0.05, action,
            [np.sin(2 * np.pi * phase), np.cos(2 * np.pi * phase)],
        ])
        o = o.astype(np.float32).astype(np.float64)  # inputs are what an f32 runtime sees
        obs.append(o)
        action = 0.3 * np.sin(np.arange(12) + k * 0.1)  # stand-in for feedback, any value works
    return np.array(obs)


def write_fixture():
    w = load_weights()
    obs = recorded_inputs()
    h, c = w["h0"].copy(), w["c0"].copy()
    actions = []
    for o in obs:
        a, h, c = reference_step(w, o, h, c)
        actions.append(a)
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    data = {
        "about": "float64 numpy reference of unitree_rl_gym G1 motion.pt (tests/peers/policy_onnxruntime.py --write-fixture); starts from the file's stored h, c",
        "obs": [[float(v) for v in o] for o in obs],
        "actions": [[float(v) for v in a] for a in actions],
        "h_final": [float(v) for v in h],
        "c_final": [float(v) for v in c],
    }
    FIXTURE.write_text(json.dumps(data, indent=None) + "\n")
    print(f"wrote {FIXTURE.relative_to(ROOT)}: {len(obs)} steps")


def q(v, p):
    v = sorted(v)
    return v[round((len(v) - 1) * p)]


def run_peer(run_bench):
    import onnxruntime as ort

    if run_bench:
        subprocess.run(["cargo", "bench", "-p", "cybo-execution", "--bench", "policy"], cwd=ROOT, check=True)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(ONNX), opts, providers=["CPUExecutionProvider"])
    fx = json.loads(FIXTURE.read_text())
    w = load_weights()
    h = w["h0"].astype(np.float32)[None, :]
    c = w["c0"].astype(np.float32)[None, :]
    worst = 0.0
    for o, a_ref in zip(fx["obs"], fx["actions"]):
        a, h, c = sess.run(None, {"obs": np.array([o], dtype=np.float32), "h_in": h, "c_in": c})
        worst = max(worst, float(np.max(np.abs(a[0] - np.array(a_ref)))))
    print(f"onnxruntime vs numpy reference: max |action diff| = {worst:.2e} over {len(fx['obs'])} steps")
    n = 20000
    times = []
    hh, cc = np.zeros((1, 64), np.float32), np.zeros((1, 64), np.float32)
    for k in range(n):
        o = np.sin(0.37 * np.arange(47, dtype=np.float32) + 0.05 * k).astype(np.float32)[None, :] * 0.5
        t0 = time.perf_counter()
        a, hh, cc = sess.run(None, {"obs": o, "h_in": hh, "c_in": cc})
        times.append(time.perf_counter() - t0)
    med, p99 = q(times, 0.5), q(times, 0.99)
    print(f"onnxruntime {ort.__version__} (1 thread, python call included): median {med*1e6:.2f} µs, p99 {p99*1e6:.2f} µs")
    if BENCH.exists():
        b = json.loads(BENCH.read_text())
        print(f"tract-onnx: median {b['tract_median_s']*1e6:.2f} µs, p99 {b['tract_p99_s']*1e6:.2f} µs; "
              f"native: median {b['native_median_s']*1e6:.2f} µs, p99 {b['native_p99_s']*1e6:.2f} µs")
        print(f"ratio onnxruntime / tract: median {med / b['tract_median_s']:.2f}x, p99 {p99 / b['tract_p99_s']:.2f}x")
        print(f"ratio onnxruntime / native: median {med / b['native_median_s']:.2f}x, p99 {p99 / b['native_p99_s']:.2f}x")
    else:
        print(f"no {BENCH.relative_to(ROOT)}: run `cargo bench -p cybo-execution --bench policy` first for the ratios")
    return 0 if worst < 1e-5 else 1


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write-fixture", action="store_true")
    ap.add_argument("--run-bench", action="store_true", help="run the Rust policy bench first, in the same run")
    args = ap.parse_args()
    if args.write_fixture:
        write_fixture()
        return 0
    return run_peer(args.run_bench)


if __name__ == "__main__":
    sys.exit(main())
