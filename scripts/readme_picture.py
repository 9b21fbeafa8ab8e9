#!/usr/bin/env python3
"""Make docs/report.png, the README's picture of an export report: a
generated room (ScanNet layout), depth init, a quick fit, voxel labels,
apps/export.py, then a screenshot of its index.html in headless Chromium.

    .venv/bin/python scripts/readme_picture.py [--work DIR]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]


def app(*args) -> None:
    subprocess.run([sys.executable, *map(str, args)], check=True, cwd=REPO, stdout=subprocess.DEVNULL)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default=None, help="keep the intermediate files here")
    args = ap.parse_args()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="perfception_picture_"))
    apps = REPO / "apps"
    app(apps / "make_synthetic.py", "room", "--out", work / "room", "--seed", "1", "--frames", "40")
    app(
        apps / "init_from_depth.py",
        work / "room",
        "--out",
        work / "init",
        "--image-size",
        "native",
        "--grid-resolution",
        "96",
        "--quiet",
    )
    app(
        apps / "fit.py",
        work / "room",
        "--out",
        work / "fit",
        "--init",
        work / "init" / "grid.npz",
        "--resolution",
        "96",
        "--steps",
        "1000",
        "--quiet",
    )
    app(apps / "segment.py", "label", work / "fit" / "scene.npz", work / "room" / "scene0001_00_vh_clean_2.labels.ply")
    app(apps / "export.py", work / "fit" / "scene.npz", "--out", work / "report", "--what", "views,report", "--quiet")
    chromium = shutil.which("chromium-headless-shell") or shutil.which("chromium")
    if chromium is None:
        sys.exit("error: no headless Chromium (scripts/setup.sh installs chromium-headless-shell)")
    shot = work / "shot.png"
    subprocess.run(
        [
            chromium,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--virtual-time-budget=8000",
            "--window-size=1100,1900",
            f"--screenshot={shot}",
            (work / "report" / "index.html").as_uri(),
        ],
        check=True,
        capture_output=True,
    )
    img = cv2.imread(str(shot))
    out = REPO / "docs" / "report.png"
    out.parent.mkdir(exist_ok=True)
    cv2.imwrite(
        str(out), cv2.resize(img, None, fx=0.6, fy=0.6, interpolation=cv2.INTER_AREA), [cv2.IMWRITE_PNG_COMPRESSION, 9]
    )
    print(f"wrote {out}")
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
