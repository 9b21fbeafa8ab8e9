#!/usr/bin/env python3
"""Generate a deterministic synthetic scene.

    python apps/make_synthetic.py room OUT [--seed N] [--frames N] [--size WxH]
    python apps/make_synthetic.py object OUT [--seed N] [--views N] [--size WxH] [--ground]

Rooms are written in the ScanNet export layout (with a labelled
``*_vh_clean_2.labels.ply``); objects in the NeRF ``transforms.json`` layout.
"""

from __future__ import annotations

import argparse

from perfception.cli import parse_size, run_app
from perfception.geometry.synthetic import ObjectConfig, RoomConfig, generate_object, generate_room


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="kind", required=True)
    room = sub.add_parser("room", help="an indoor room, ScanNet export layout")
    room.add_argument("out")
    room.add_argument("--seed", type=int, default=0)
    room.add_argument("--frames", type=int, default=40)
    room.add_argument("--size", default="160x120", help="image WIDTHxHEIGHT")
    room.add_argument("--furniture", type=int, default=6)
    room.add_argument("--no-ceiling", action="store_true")
    room.add_argument("--spacing", type=float, default=0.04, help="mesh vertex spacing (m)")
    obj = sub.add_parser("object", help="one object seen from a sphere of cameras, NeRF layout")
    obj.add_argument("out")
    obj.add_argument("--seed", type=int, default=0)
    obj.add_argument("--views", type=int, default=40)
    obj.add_argument("--size", default="100x100")
    obj.add_argument("--ground", action="store_true", help="add a ground plane")
    args = ap.parse_args(argv)
    w, h = parse_size(args.size, "--size", allow_native=False)
    if args.kind == "room":
        cfg = RoomConfig(seed=args.seed, furniture=args.furniture, ceiling=not args.no_ceiling, spacing=args.spacing)
        path = generate_room(args.out, cfg, frames=args.frames, width=w, height=h)
    else:
        path = generate_object(
            args.out, ObjectConfig(seed=args.seed, ground=args.ground), views=args.views, width=w, height=h
        )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    run_app(main)
