#!/usr/bin/env python3
"""Agreement of weights with OpenCV's semi-global matcher on the held-out real pairs.

A second look at real images, never used to train or to choose weights: the project's own
proxy labels (`gousm-train validate --set data.proxy_labels=true`) keep only the classical
matcher's most certain pixels, and weights can fit those while failing elsewhere. This script
scores `gousm infer` against OpenCV's SGBM (3-way, 64 levels, block 5, left-right checked,
speckles removed), which labels 58-83 % of the pixels of the three held-out OAK-D pairs. SGBM
is a classical matcher, not ground truth: it is wrong on some of those pixels too, so the
figure is a disagreement, comparable between weights, not an error rate.

Usage (needs pip's opencv-python-headless and numpy, and `cargo build --release`):
    python3 model/weights/tools/sgbm_agreement.py WEIGHTS.safetensors [int8|f32] [DATA_DIR]
DATA_DIR defaults to runs/data/oakd-val (written by real_pairs.py). Prints, per pair and as a
mean, the share of SGBM's pixels where the network's disparity is off by more than 3 px and
5 % (D1), at the last anytime stage and at stage 0.
"""
import os
import subprocess
import sys
import tempfile

import cv2
import numpy as np


def sgbm(left, right):
    """OpenCV's checked SGBM disparity (px, 0 = no value)."""
    m = cv2.StereoSGBM_create(
        0, 64, 5, P1=8 * 3 * 25, P2=32 * 3 * 25, uniquenessRatio=10, disp12MaxDiff=1,
        speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    d = m.compute(left, right).astype(np.float32) / 16.0
    d[d < 0] = 0.0
    return d


def network(weights, precision, left, right, stage, out):
    """`gousm infer` at one anytime stage; the disparity PNG (px * 256)."""
    subprocess.run(
        ["target/release/gousm", "infer", "--left", left, "--right", right, "--out", out,
         "--weights", weights, "--stage", str(stage), "--precision", precision,
         "--neighbours", "0"],
        check=True, capture_output=True)
    return cv2.imread(out, cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0


def d1(pred, ref):
    """Share of the reference's labelled pixels off by > 3 px and > 5 %."""
    valid = ref > 0
    err = np.abs(pred - ref)
    return float(((err > 3.0) & (err > 0.05 * ref))[valid].mean())


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    weights = sys.argv[1]
    precision = sys.argv[2] if len(sys.argv) > 2 else "int8"
    data = sys.argv[3] if len(sys.argv) > 3 else "runs/data/oakd-val"
    names = sorted(os.path.splitext(n)[0] for n in os.listdir(os.path.join(data, "left")))
    scores = {3: [], 0: []}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            lp, rp = (os.path.join(data, side, name + ".png") for side in ("left", "right"))
            ref = sgbm(cv2.imread(lp), cv2.imread(rp))
            row = []
            for stage in (3, 0):
                pred = network(weights, precision, lp, rp, stage, os.path.join(tmp, "d.png"))
                scores[stage].append(d1(pred, ref))
                row.append(f"{100 * scores[stage][-1]:.1f}")
            print(f"{name}: labelled {100 * (ref > 0).mean():.0f} %, D1 stage 3 / 0: "
                  f"{row[0]} / {row[1]} %")
    print(f"mean D1 stage 3 / 0: {100 * np.mean(scores[3]):.2f} / {100 * np.mean(scores[0]):.2f} %")


if __name__ == "__main__":
    main()
