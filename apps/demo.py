#!/usr/bin/env python3
"""The README's first command: the main pipeline on the embedded samples.

    python apps/demo.py --out outputs/demo

It generates a small synthetic room (ScanNet layout) and describes it and
the bundled label-fusion RGB-D frames (samples/labelfusion).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from perfception.cli import run_app
from perfception.geometry.readers import open_scene
from perfception.geometry.summary import format_summary, summarize
from perfception.geometry.synthetic import RoomConfig, generate_room

REPO = Path(__file__).resolve().parents[1]
LABELFUSION = REPO / "samples" / "labelfusion"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="outputs/demo", help="output folder")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    room = generate_room(out / "room", RoomConfig(seed=0), frames=40, width=160, height=120)
    report = {}
    for name, scene in (("room", open_scene(room)), ("labelfusion", open_scene(LABELFUSION, depth_encoding="sun3d"))):
        s = summarize(scene)
        print(f"== {name}\n{format_summary(s)}\n")
        report[name] = s.to_json()
    (out / "scene_info.json").write_text(json.dumps(report, indent=1))
    print(f"outputs in {out.resolve()}: room/ (generated ScanNet-layout scene), scene_info.json")
    return 0


if __name__ == "__main__":
    run_app(main)
