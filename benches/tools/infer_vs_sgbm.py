#!/usr/bin/env python3
"""`gousm infer` against OpenCV's SGBM on one stereo pair, side by side, alternated rounds.

Each round runs `gousm infer` once (a fresh process, one cold forward pass, the way a user runs
it; its own printed forward time is taken), then OpenCV's SGBM 3-way (block 5, 2 threads) on
the same pair at 64, 128 and 192 disparities (the network's range is 192 px) in this process
(warm: its buffers and threads exist after the first round), and SGBM at 64 disparities cold:
the first call of a fresh process, as `gousm infer` is timed. Prints medians and ranges. Needs
opencv-contrib-python-headless (or opencv-python-headless) from PyPI.

    target/release/gousm synth --out runs/p450 --count 1 --width 450 --height 375 --seed 424242
    python3 benches/tools/infer_vs_sgbm.py runs/p450/left/000000.png runs/p450/right/000000.png \
        [--gousm target/release/gousm] [--rounds 10] [-- extra gousm infer flags]
"""
import argparse
import re
import statistics as st
import subprocess
import sys
import tempfile
import time

import cv2


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("left")
    ap.add_argument("right")
    ap.add_argument("--gousm", default="target/release/gousm")
    ap.add_argument("--rounds", type=int, default=10)
    # Everything after `--` goes to `gousm infer` (a `nargs="*"` positional would reject it).
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    a = ap.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    a.extra = extra
    cv2.setNumThreads(2)
    left, right = cv2.imread(a.left), cv2.imread(a.right)
    if left is None or right is None:
        sys.exit(f"cannot read {a.left} or {a.right}")

    # OpenCV's suggested penalties for 3 channels and block 5; both timings use the same matcher.
    p1, p2 = 8 * 3 * 25, 32 * 3 * 25

    def sgbm(n):
        m = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=n, blockSize=5, P1=p1, P2=p2,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        t = time.perf_counter()
        m.compute(left, right)
        return (time.perf_counter() - t) * 1e3

    def sgbm_cold(n):
        code = (
            "import cv2,time,sys;cv2.setNumThreads(2);l=cv2.imread(sys.argv[1]);r=cv2.imread(sys.argv[2]);"
            f"m=cv2.StereoSGBM_create(minDisparity=0,numDisparities={n},blockSize=5,P1={p1},P2={p2},"
            "mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY);t=time.perf_counter();m.compute(l,r);"
            "print((time.perf_counter()-t)*1e3)")
        p = subprocess.run([sys.executable, "-c", code, a.left, a.right], capture_output=True,
                           text=True, check=True)
        return float(p.stdout.strip())

    times = {"gousm infer": [], "SGBM 64": [], "SGBM 128": [], "SGBM 192": [],
             "SGBM 64 cold": []}
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [a.gousm, "infer", "--left", a.left, "--right", a.right, "--out", f"{tmp}/d.png"]
        for _ in range(a.rounds):
            # OpenCV's worker threads spin for a while after a parallel call; let them settle so
            # that neither tool is timed while the other's threads still hold the cores.
            time.sleep(0.3)
            p = subprocess.run(cmd + a.extra, capture_output=True, text=True)
            found = re.search(r"forward ([\d.]+) ms", p.stdout + p.stderr)
            if p.returncode != 0 or not found:
                sys.exit(f"gousm infer failed: {p.stderr.strip()}")
            times["gousm infer"].append(float(found.group(1)))
            for n in (64, 128, 192):
                time.sleep(0.3)
                times[f"SGBM {n}"].append(sgbm(n))
            time.sleep(0.3)
            times["SGBM 64 cold"].append(sgbm_cold(64))
    base = st.median(times["gousm infer"])
    for k, v in times.items():
        m = st.median(v)
        print(f"{k:12s} median {m:6.1f} ms  range {min(v):.1f}-{max(v):.1f}  gousm/this {base / m:.2f}")


if __name__ == "__main__":
    main()
