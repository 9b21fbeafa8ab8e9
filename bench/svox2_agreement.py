#!/usr/bin/env python3
"""How closely our renderers and svox2's agree on converted scenes, both
ways, as PSNR (dB) of one against the other at the same cameras.

    python bench/svox2_agreement.py [--json]

svox2 (``../shared/reference/svox2-ee80e2c``, its pure-PyTorch CPU renderer)
renders a grid it made and saved, and ours render that grid converted by
``radiance/formats/svox2.py`` (the torch path and the fused kernel); then
ours render a scene of ours and svox2 renders it written with ``--to
svox2``, cubes and boxes (svox2's per-axis radius). Foreground-only grids
convert exactly (the samplers are the same);
the background (MSI) figures measure where the two background samplers
differ (``radiance/DESIGN.md``). The scenes are the tests' (testkit/
svox2_oracle.py). The release rows put folders written by PeRFception's own
checkpoint hooks (testkit/perfception_oracle.py) through the converter, at the
capture's held-out cameras (worst of those, not of the 3 views).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from _common import REPO, emit

sys.path.insert(0, str(REPO))

from perfception.radiance.evaluate.metrics import psnr, render_camera  # noqa: E402
from perfception.radiance.formats.svox2 import read_svox2, write_svox2  # noqa: E402
from testkit import svox2_oracle as t  # noqa: E402
from testkit.svox2_oracle import import_svox2, svox2_render  # noqa: E402

EYES = ([0.3, -3.5, 1.0], [2.8, 1.5, -1.2], [-2.0, 2.0, 2.0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    svox2 = import_svox2()
    tmp = Path(tempfile.mkdtemp())
    rows = {}
    # cubes of SH degree 2, 1 and 0, and a box (a per-axis radius) of degree 2
    for basis, radius in ((9, 1.3), (4, 1.3), (1, 1.3), (9, t.BOX_RADIUS)):
        g = t.svox2_grid(svox2, basis, radius=radius)
        g.save(str(tmp / "g.npz"))
        scene = read_svox2(tmp / "g.npz")
        for backend in ("torch", "kernel"):
            vals = []
            for eye in EYES:
                cam, c2w = t.camera(np.asarray(eye) + [0.2, -0.1, 0.05], [0.2, -0.1, 0.05])
                ref = svox2_render(g, c2w, t.FOCAL, t.VIEW, t.VIEW, 1.0)
                vals.append(psnr(render_camera(scene.grid, cam, "white", backend).rgb, ref))
            what = f"SH basis {basis}" if np.ndim(radius) == 0 else f"per-axis radius {radius}"
            rows[f"svox2 -> ours, {what}, {backend}"] = min(vals)
    for density in (0.3, 1.0, 3.0):
        g = t.svox2_background_grid(svox2, density)
        g.save(str(tmp / "g.npz"))
        scene = read_svox2(tmp / "g.npz")
        vals = []
        for eye in EYES:
            cam, c2w = t.camera(eye, [0.0, 0.0, 0.0])
            vals.append(
                psnr(
                    render_camera(scene.grid, cam, scene.background_model, "kernel").rgb,
                    svox2_render(g, c2w, t.FOCAL, t.VIEW, t.VIEW, 0.5),
                )
            )
        rows[f"svox2 -> ours, with MSI background (layer density {density})"] = min(vals)
    for with_bg, box in ((False, False), (True, False), (False, True)):
        scene = t.our_scene(with_bg, box)
        a = write_svox2(scene, tmp / "o.npz")
        g = svox2.SparseGrid.load(str(tmp / "o.npz"))
        vals = []
        for eye in EYES:
            cam, c2w = t.camera(eye, scene.grid.normalization.center)
            ours = render_camera(scene.grid, cam, scene.background_model or "white", "kernel").rgb
            vals.append(psnr(ours, svox2_render(g, a @ c2w, t.FOCAL, t.VIEW, t.VIEW, 0.5 if with_bg else 1.0)))
        what = ", with MSI background" if with_bg else ", a box (per-axis radius)" if box else ""
        rows[f"ours -> svox2{what}"] = min(vals)
    rows.update(release_rows(svox2, tmp))
    table = {k: round(v, 1) for k, v in rows.items()}
    lines = ["PSNR (dB) of one renderer against the other, worst of 3 views:"] + [
        f"  {k:<58} {v:6.1f}" for k, v in table.items()
    ]
    emit({"psnr_db_worst_of_3_views": table}, args.json, lines)


def release_rows(svox2, tmp: Path) -> dict:
    """Release folders as PeRFception's own hooks write them (no config file,
    storages tagged cuda:0, a sparsified 16-layer background, the capture's
    cameras in label_info.npz) against svox2's render of the grid the
    authors' on_load_checkpoint restores, at the capture's held-out cameras
    (white background); and our checkpoint read back by on_load_checkpoint."""
    from perfception.radiance.formats.perfception_release import (
        read_perfception_checkpoint,
        write_perfception_checkpoint,
    )
    from testkit import perfception_oracle as ro

    rows = {}
    for r, idx in ((128, 0), (256, 1)):
        folder, ckpt, _, extr = ro.release_folder(tmp / f"release{r}", svox2, r, idx)
        scene = read_perfception_checkpoint(folder)
        restored = ro.restored_grid(svox2, ckpt, r)
        pairs = list(zip(scene.test_cameras, extr[::10]))
        for backend in ("torch", "kernel"):
            vals = [
                psnr(
                    render_camera(scene.grid, cam, "white", backend).rgb,
                    svox2_render(restored, c2w, ro.RELEASE_FOCAL, ro.RELEASE_VIEW, ro.RELEASE_VIEW, 1.0),
                )
                for cam, c2w in pairs
            ]
            rows[f"release {r}^3 (PeRFception's hooks, no config) -> ours, {backend}"] = min(vals)
        if r == 128:
            (tmp / "ours").mkdir(exist_ok=True)
            back = ro.restored_grid(svox2, write_perfception_checkpoint(scene, tmp / "ours", "co3d"), r)
            vals = [
                psnr(
                    render_camera(scene.grid, cam, "white", "kernel").rgb,
                    svox2_render(back, c2w, ro.RELEASE_FOCAL, ro.RELEASE_VIEW, ro.RELEASE_VIEW, 1.0),
                )
                for cam, c2w in pairs
            ]
            rows["ours -> release checkpoint -> PeRFception's on_load_checkpoint"] = min(vals)
    return rows


if __name__ == "__main__":
    main()
