#!/usr/bin/env python3
"""Side by side: our grounding lift vs Open3D on the same synthetic frames.

Open3D does depth -> cloud (`PointCloud.create_from_depth_image` with the
intrinsics, the camera extrinsic and depth_scale 1000), statistical outlier
removal (nb_neighbors=20, std_ratio=2.0) and the oriented bounding box, on the
same segmentation mask eroded by the same `erode_px` (the erosion is done in
numpy, outside Open3D's timing). Both run on one core (OMP_NUM_THREADS=1).

    pip install open3d-cpu numpy
    python3 tests/peers/open3d_lift.py            # builds and runs the Rust side
    python3 tests/peers/open3d_lift.py --frames DIR   # frames already written

Prints per case our median time, Open3D's, the ratio, and each side's
centroid and extent errors against the ray caster's ground truth (centroid:
AABB centre; extents: AABB size, m).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

try:
    import open3d as o3d  # noqa: E402
except ImportError as e:  # pragma: no cover
    sys.exit(f"open3d is not installed (pip install open3d-cpu): {e}")

ROOT = Path(__file__).resolve().parents[2]


def erode(mask: np.ndarray, r: int) -> np.ndarray:
    """Square (2r+1) erosion; outside the image counts as outside the mask."""
    m = mask.astype(bool)
    for _ in range(r):
        p = np.pad(m, 1, constant_values=False)
        out = np.ones_like(m)
        for dv in range(3):
            for du in range(3):
                out &= p[dv : dv + m.shape[0], du : du + m.shape[1]]
        m = out
    return m


def open3d_lift(depth_mm: np.ndarray, meta: dict) -> tuple[float, np.ndarray, np.ndarray]:
    intr = o3d.camera.PinholeCameraIntrinsic(meta["width"], meta["height"], meta["fx"], meta["fy"], meta["cx"], meta["cy"])
    extrinsic = np.linalg.inv(np.array(meta["camera_to_world"]))
    img = o3d.geometry.Image(depth_mm)
    t = time.perf_counter()
    pcd = o3d.geometry.PointCloud.create_from_depth_image(img, intr, extrinsic, depth_scale=1000.0, depth_trunc=4.0)
    pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    obb = pcd.get_oriented_bounding_box()
    aabb = pcd.get_axis_aligned_bounding_box()
    elapsed = time.perf_counter() - t
    _ = obb.extent
    return elapsed, np.asarray(aabb.get_center()), np.asarray(aabb.get_extent())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=Path, help="directory written by the lift_peer example")
    ap.add_argument("--iterations", type=int, default=50)
    args = ap.parse_args()
    frames = args.frames
    if frames is None:
        frames = Path(tempfile.mkdtemp(prefix="cybo-lift-peer-"))
        cmd = ["cargo", "run", "--release", "-q", "-p", "cybo-grounding", "--example", "lift_peer", "--", str(frames), "200"]
        subprocess.run(cmd, cwd=ROOT, check=True)
    print(f"open3d {o3d.__version__}, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}")
    header = f"{'case':<20} {'px':>6} {'ours us':>9} {'o3d us':>9} {'ratio':>6}  {'c err ours/o3d mm':>18}  {'ext err ours/o3d mm':>19}  {'ours-o3d c mm':>13}"
    print(header)
    for meta_path in sorted(frames.glob("*.json")):
        meta = json.loads(meta_path.read_text())
        name = meta["name"]
        w, h = meta["width"], meta["height"]
        depth = np.fromfile(frames / f"{name}.depth", dtype="<u2").reshape(h, w)
        mask = np.fromfile(frames / f"{name}.mask", dtype=np.uint8).reshape(h, w)
        masked = np.where(erode(mask, meta["erode_px"]), depth, 0).astype(np.uint16)
        times = []
        for _ in range(args.iterations):
            dt, c_o3d, d_o3d = open3d_lift(masked, meta)
            times.append(dt)
        o3d_us = float(np.median(times)) * 1e6
        truth_c, truth_d = np.array(meta["truth_center"]), np.array(meta["truth_dims"])
        ours_c, ours_d = np.array(meta["ours_center"]), np.array(meta["ours_dims"])
        ours_us = meta["ours_median_us"]
        ce = (np.linalg.norm(ours_c - truth_c) * 1e3, np.linalg.norm(c_o3d - truth_c) * 1e3)
        ee = (np.abs(ours_d - truth_d).max() * 1e3, np.abs(d_o3d - truth_d).max() * 1e3)
        agree = np.linalg.norm(ours_c - c_o3d) * 1e3
        print(
            f"{name:<20} {meta['mask_pixels']:>6} {ours_us:>9.1f} {o3d_us:>9.1f} {o3d_us / ours_us:>5.1f}x"
            f"  {ce[0]:>8.1f} / {ce[1]:>7.1f}  {ee[0]:>9.1f} / {ee[1]:>7.1f}  {agree:>13.1f}"
        )


if __name__ == "__main__":
    main()
