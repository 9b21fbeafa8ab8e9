"""Convert scenes between perfception and svox2 / PeRFception's releases (both ways).

    python apps/convert.py SRC --out DIR
    python apps/convert.py scene.npz --to svox2 --out grid.npz
    python apps/convert.py scene.npz --to perfception-ckpt --out DIR [--layout co3d|scannet] [--no-quantize]

Read: SRC is a svox2 grid (SparseGrid.save's .npz), a PeRFception release
scene folder (last.ckpt or data.ckpt with config.gin / args.txt, ScanNet's
trans_info.npz) or its checkpoint, or a NeRF-Downstream data.npz; the kind
is detected. DIR becomes one scene folder of ours (scene.npz, and labels.npz
/ init_grid.npz where the source has them) that render.py, export.py,
segment.py and classify.py take as they take a fitted scene. The scene keeps
the source's world frame (svox2's world; a ScanNet scan's own frame through
trans_info.npz; the releases' normalised cube otherwise).

Write: --to svox2 writes a grid that svox2.SparseGrid.load reads and renders
like ours (its key perfception_world_to_svox2, a 4x4 rigid map, carries our
cameras into its frame); --to perfception-ckpt writes the releases'
checkpoint layout (Lightning checkpoint, config.gin or args.txt, and for
--layout scannet trans_info.npz), SH quantised to 8 bits unless
--no-quantize.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from perfception.errors import InputError
from perfception.radiance.formats.foreign import read_foreign, scene_tensor_summary, write_scene_folder
from perfception.radiance.formats.perfception_release import write_perfception_checkpoint
from perfception.radiance.formats.scene_file import load_scene
from perfception.radiance.formats.svox2 import write_svox2
from perfception.run.folder import atomic_folder, claim_file

PROGRAM = "convert"
TARGETS = ("scene", "svox2", "perfception-ckpt")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "src",
        help="a svox2 grid, a PeRFception release scene folder / checkpoint, a data.npz, or (with --to) our scene.npz",
    )
    ap.add_argument(
        "--out", required=True, help="output: a scene folder (--to scene, perfception-ckpt) or a .npz (--to svox2)"
    )
    ap.add_argument(
        "--to", choices=TARGETS, default="scene", help="what to write (default: scene, one of our scene folders)"
    )
    ap.add_argument(
        "--layout",
        choices=("co3d", "scannet"),
        default="co3d",
        help="--to perfception-ckpt: CO3D's last.ckpt + config.gin, or ScanNet's data.ckpt + args.txt + trans_info.npz",
    )
    ap.add_argument(
        "--no-quantize", action="store_true", help="--to perfception-ckpt: keep the SH (and background) in float32"
    )
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    src = Path(args.src)
    if args.to == "scene":
        foreign = read_foreign(src)
        path = write_scene_folder(foreign, Path(args.out), PROGRAM)
        extra = [k for k, v in (("labels", foreign.labels), ("init grid", foreign.init_grid)) if v is not None]
        print(
            f"{foreign.kind} -> {path}: {scene_tensor_summary(foreign.scene)}"
            + (f"; with {', '.join(extra)}" if extra else "")
        )
        return 0
    scene = load_scene(src)
    if args.to == "svox2":
        out = Path(args.out)
        if out.suffix != ".npz":
            raise InputError(out, "is not an .npz file name", "give --out NAME.npz for --to svox2")
        write_svox2(scene, claim_file(out, (src,)))
        print(f"{src} -> {out} (svox2 grid): {scene_tensor_summary(scene)}")
        return 0
    with atomic_folder(Path(args.out), PROGRAM, (src,)) as tmp:
        ckpt = write_perfception_checkpoint(scene, tmp, args.layout, quantize=not args.no_quantize)
    print(f"{src} -> {Path(args.out) / ckpt.name} ({args.layout} layout): {scene_tensor_summary(scene)}")
    return 0
