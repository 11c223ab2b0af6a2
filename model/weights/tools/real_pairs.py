#!/usr/bin/env python3
"""Unpacks the real unlabelled stereo pairs of the training recipe into left/ + right/ folders.

Every pair was recorded by the authors of the package it ships in; none comes from a stereo
benchmark. Sources (see model/weights/README.md, "Real unlabelled pairs"):

- oakd:   the 12 OAK-D indoor pairs of the `stereodemo` 0.7 wheel (PyPI, MIT), rectified.
- opencv: the 13 chessboard calibration pairs of OpenCV's samples (Debian `opencv-doc`
          4.6.0+dfsg-12, samples/data/left01..14.jpg, right01..14.jpg; Apache-2.0 AND
          BSD-3-Clause), an office with a person holding a 9x6 board. Not rectified: calibrated
          here from their own chessboard (25 mm squares) and rectified with OpenCV.
- mrpt:   MRPT's rectified office pair (Debian `mrpt-doc` 1:2.5.8+ds-2,
          samples/vision_feature_extraction/imgs/imL_p01.jpg, imR_p01.jpg; BSD-3-Clause).

Usage (needs pip's opencv-python-headless and numpy for the opencv set, apt-get for the
Debian packages):
    python3 model/weights/tools/real_pairs.py runs/data
writes runs/data/{oakd-train,oakd-val,opencv-train,mrpt-train}/{left,right}/NAME.png and prints
the vertical misalignment left after rectification (the median |dy| of matched features); also
runs/data/oakd-val-x1.5, the held-out pairs resized by 1.5 (bilinear): a check of the weights at
larger disparities than the OAK-D camera gives (never trained on).
"""
import glob
import os
import subprocess
import sys
import tempfile
import zipfile

HELD_OUT = {"corridor", "desk", "toy"}  # OAK-D pairs never trained on since 2026-12-21
OPENCV_IDS = ["01", "02", "03", "04", "05", "06", "07", "08", "09", "11", "12", "13", "14"]


def save(root, split, name, left, right):
    import cv2

    for side, img in (("left", left), ("right", right)):
        os.makedirs(f"{root}/{split}/{side}", exist_ok=True)
        if not cv2.imwrite(f"{root}/{split}/{side}/{name}.png", img):
            sys.exit(f"{root}/{split}/{side}/{name}.png: cannot write")


def oakd(root, work):
    subprocess.run(["pip", "download", "stereodemo==0.7", "--no-deps", "-d", work], check=True)
    z = zipfile.ZipFile(f"{work}/stereodemo-0.7-py3-none-any.whl")
    for f in z.namelist():
        if f.startswith("stereodemo/datasets/oak-d/") and f.endswith(".png"):
            b = os.path.basename(f)
            side = "left" if b.endswith("_left.png") else "right"
            name = b.rsplit("_", 1)[0]
            split = "oakd-val" if name in HELD_OUT else "oakd-train"
            os.makedirs(f"{root}/{split}/{side}", exist_ok=True)
            open(f"{root}/{split}/{side}/{name}.png", "wb").write(z.read(f))


def debian(work, pkg):
    subprocess.run(["apt-get", "download", pkg], cwd=work, check=True)
    deb = glob.glob(f"{work}/{pkg}_*.deb")[0]
    subprocess.run(["dpkg-deb", "-x", deb, f"{work}/x"], check=True)
    return f"{work}/x"


def vertical_misalignment(left, right):
    """Median |dy| of ORB matches that pass the ratio test: about 0 for a rectified pair."""
    import cv2
    import numpy as np

    orb = cv2.ORB_create(4000)
    ka, da = orb.detectAndCompute(left, None)
    kb, db = orb.detectAndCompute(right, None)
    m = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
    good = [a for a, b in (p for p in m if len(p) == 2) if a.distance < 0.75 * b.distance]
    dy = [abs(ka[g.queryIdx].pt[1] - kb[g.trainIdx].pt[1]) for g in good]
    dx = [ka[g.queryIdx].pt[0] - kb[g.trainIdx].pt[0] for g in good]
    return float(np.median(dy)), float(np.median(dx)), len(good)


def opencv_chessboards(root, work):
    import cv2
    import numpy as np

    d = debian(work, "opencv-doc") + "/usr/share/doc/opencv-doc/examples/data"
    board, square = (9, 6), 0.025
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    obj, pl, pr, imgs = [], [], [], []
    for i in OPENCV_IDS:
        a = cv2.imread(f"{d}/left{i}.jpg", cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(f"{d}/right{i}.jpg", cv2.IMREAD_GRAYSCALE)
        if a is None or b is None:
            sys.exit(f"{d}/left{i}.jpg or right{i}.jpg: cannot read")
        fa, ca = cv2.findChessboardCorners(a, board)
        fb, cb = cv2.findChessboardCorners(b, board)
        if fa and fb:
            imgs.append((i, a, b))
            o = np.zeros((board[0] * board[1], 3), np.float32)
            o[:, :2] = np.mgrid[0 : board[0], 0 : board[1]].T.reshape(-1, 2) * square
            obj.append(o)
            pl.append(cv2.cornerSubPix(a, ca, (11, 11), (-1, -1), crit))
            pr.append(cv2.cornerSubPix(b, cb, (11, 11), (-1, -1), crit))
    size = imgs[0][1].shape[::-1]
    _, k1, d1, _, _ = cv2.calibrateCamera(obj, pl, size, None, None)
    _, k2, d2, _, _ = cv2.calibrateCamera(obj, pr, size, None, None)
    rms, k1, d1, k2, d2, r, t, _, _ = cv2.stereoCalibrate(
        obj, pl, pr, k1, d1, k2, d2, size, flags=cv2.CALIB_FIX_INTRINSIC
    )
    r1, r2, p1, p2, _, _, _ = cv2.stereoRectify(k1, d1, k2, d2, size, r, t, alpha=0)
    m1 = cv2.initUndistortRectifyMap(k1, d1, r1, p1, size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(k2, d2, r2, p2, size, cv2.CV_32FC1)
    print(f"opencv: {len(obj)} boards, stereo rms {rms:.3f} px, baseline {np.linalg.norm(t):.4f} m, "
          f"f {p1[0, 0]:.1f} px")
    # The board's corners after rectification: the same row in both views if the rectification
    # is right (feature matches would mislead here: a chessboard repeats itself).
    for (i, a, b), cl, cr in zip(imgs, pl, pr):
        ql = cv2.undistortPoints(cl, k1, d1, R=r1, P=p1).reshape(-1, 2)
        qr = cv2.undistortPoints(cr, k2, d2, R=r2, P=p2).reshape(-1, 2)
        dy = np.abs(ql[:, 1] - qr[:, 1])
        print(f"  chess{i}: board corners |dy| median {np.median(dy):.2f} max {dy.max():.2f} px, "
              f"disparity {np.median(ql[:, 0] - qr[:, 0]):.1f} px")
        la = cv2.remap(a, *m1, cv2.INTER_LINEAR)
        rb = cv2.remap(b, *m2, cv2.INTER_LINEAR)
        save(root, "opencv-train", f"opencv_chess{i}", la, rb)


def mrpt_office(root, work):
    import cv2

    d = debian(work, "mrpt-doc") + "/usr/share/doc/mrpt-doc/samples/vision_feature_extraction/imgs"
    a, b = cv2.imread(f"{d}/imL_p01.jpg"), cv2.imread(f"{d}/imR_p01.jpg")
    if a is None or b is None:
        sys.exit(f"{d}/imL_p01.jpg or imR_p01.jpg: cannot read")
    dy, dx, n = vertical_misalignment(cv2.cvtColor(a, cv2.COLOR_BGR2GRAY), cv2.cvtColor(b, cv2.COLOR_BGR2GRAY))
    print(f"mrpt office: median |dy| {dy:.2f} px, median dx {dx:.1f} px ({n} matches)")
    save(root, "mrpt-train", "mrpt_office_p01", a, b)


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: real_pairs.py OUT_DIR")
    root = sys.argv[1]
    with tempfile.TemporaryDirectory() as work:
        oakd(root, work)
        opencv_chessboards(root, work)
        mrpt_office(root, work)
    resized(root, "oakd-val", 1.5)


def resized(root, name, factor):
    """`root/name` resized by `factor` (OpenCV's bilinear filter) into `root/name-xFACTOR`."""
    import cv2
    out = os.path.join(root, f"{name}-x{factor}")
    for side in ("left", "right"):
        os.makedirs(os.path.join(out, side), exist_ok=True)
        for f in sorted(os.listdir(os.path.join(root, name, side))):
            img = cv2.imread(os.path.join(root, name, side, f))
            h, w = img.shape[:2]
            size = (int(round(w * factor)), int(round(h * factor)))
            cv2.imwrite(os.path.join(out, side, f),
                        cv2.resize(img, size, interpolation=cv2.INTER_LINEAR))
    print(f"{out}: {name} resized by {factor}")


if __name__ == "__main__":
    main()
