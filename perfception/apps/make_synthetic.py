"""Generate a deterministic synthetic scene.

    python apps/make_synthetic.py room --out DIR [--seed N] [--frames N] [--size WxH] [--furniture N] [--no-ceiling]
    python apps/make_synthetic.py object --out DIR [--seed N] [--views N] [--size WxH] [--ground]

Rooms are written in the ScanNet export layout (with a labelled
``*_vh_clean_2.labels.ply``); objects in the NeRF ``transforms.json`` layout.
"""

from __future__ import annotations

import argparse

from perfception.cli import ConfigOptions, count_type, parse_size, run_app
from perfception.geometry.synthetic import ObjectConfig, RoomConfig, generate_object, generate_room
from perfception.run.folder import check_replaceable

ROOM = ConfigOptions(RoomConfig, flags={"size": "--room-size"}, title="room")
OBJECT = ConfigOptions(ObjectConfig, title="object")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="kind", required=True)
    room = sub.add_parser("room", help="an indoor room, ScanNet export layout")
    room.add_argument("--out", required=True, help="output folder")
    room.add_argument(
        "--frames", type=count_type("--frames"), default=40, help="camera frames along the walk (default: 40)"
    )
    room.add_argument("--size", default="160x120", help="image WIDTHxHEIGHT (default: 160x120)")
    ROOM.add_to(room, RoomConfig())
    obj = sub.add_parser("object", help="one object seen from a sphere of cameras, NeRF layout")
    obj.add_argument("--out", required=True, help="output folder")
    obj.add_argument("--views", type=count_type("--views"), default=40, help="cameras on the sphere (default: 40)")
    obj.add_argument("--size", default="100x100", help="image WIDTHxHEIGHT (default: 100x100)")
    OBJECT.add_to(obj, ObjectConfig())
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    w, h = parse_size(args.size, "--size", allow_native=False)
    check_replaceable(args.out, "make-synthetic")  # said before the rendering, not after
    if args.kind == "room":
        path = generate_room(args.out, ROOM.build(args, RoomConfig()), frames=args.frames, width=w, height=h)
    else:
        path = generate_object(args.out, OBJECT.build(args, ObjectConfig()), views=args.views, width=w, height=h)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    run_app(main)
