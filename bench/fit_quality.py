#!/usr/bin/env python3
"""Fit quality on the real samples: the 7-Scenes kitchen and the lego.

    python bench/fit_quality.py [--json] [--only kitchen|lego|object|lego_env|fox] [--full [--select-align]]

Kitchen: 100 frames at 320x240, every 10th held out, initialised from depth
(apps/init_from_depth.py's stage at a 128^3 grid), 128^3 Plenoxel, 6,000
steps. 7-Scenes ships only its depth camera's intrinsics (585 px); the Kinect
v1 colour camera is ~525 px, so colour is resampled onto the depth camera
with fx = fy = 525 (--color-intrinsics); with 585 for both the held-out PSNR
is ~2 dB lower (blur from a 10 % scale mismatch).

Lego: the 100 training renders at 200x200 on white, every 10th held out,
dense 64^3 start upsampled to 128^3 at step 800, 2,000 steps.

Object (no constant background can fit it): a generated object on a ground
plane inside a textured dome with pillars (``make_synthetic.py object
--ground --environment``), 60 opaque views at 160x120, every 6th held out;
lego_env: the lego's 100 views at 200x200 composited over the same kind of
environment rendered from the lego's cameras. Each is fitted twice in the
same run with the object-quick recipe at 1,500 steps (64^3 -> 128^3): with
the background model (``psnr_background``) and with a constant random
background instead (``psnr_constant``).

Each is timed end to end (reading, init, fit, evaluation); goals: kitchen
>= 20 dB and lego >= 27 dB mean held-out PSNR, each within 10 minutes on 2
CPU cores.

``--full`` fits the images at the sizes users fit them (JSON keys
``kitchen_full`` and ``lego_full``), each end to end in at most 10 minutes
on 2 cores:

* kitchen at 640x480, all 100 frames, every 10th held out, depth init at
  128^3, 128^3 Plenoxel upsampled to 256^3 at 40 % of 9,000 steps, the
  training cameras aligned to the grid at 2.5, 5, 10, 20, 40 and 60 % of
  the steps (``--align.steps``, the schedule ``--select-align`` chose on
  validation); goal >= 23.4 dB (the paper's PeRFception-ScanNet
  mean). 7-Scenes' poses are depth-tracked and the colour camera is not
  registered to the depth camera, so the recorded test poses are off by
  centimetres, which no fit can undo. Reported three ways: at the recorded
  poses (``psnr_mean``); at the recorded poses moved by the training
  cameras' corrections interpolated in capture order
  (``interpolated_psnr_mean``, no held-out photograph used); and with each
  held-out camera aligned to the fitted scene (``aligned_psnr_mean``, BARF's
  protocol). ``--full --select-align`` chooses the schedule on a
  validation split that is never a test frame (``kitchen_select_align``:
  five candidates, then the chosen one scored on the test views once);
  plain ``--full`` fits the schedule it chose (see ``kitchen_full``);
* lego at 400x400, every 10th held out, dense 128^3 start upsampled to
  256^3 at 30 % of 5,000 steps; goal >= 31 dB. The score is on held-out
  *training* views at 400x400 (only the train split is in ``../shared``);
  Plenoxels' own lego figure is 34.1 dB at 800x800 on the official test
  split (its 31.7 dB is the mean over the eight scenes): a reference, not
  the same measurement.

``fox`` (in the default run): the shared instant-ngp fox capture (50
photos at 1080x1920 with lens distortion, every 10th held out) with the
``object-quick`` preset as ``apps/fit.py CAPTURE --preset object-quick``
runs it, end to end, with its peak memory.

Every case reports LPIPS-VGG (``lpips_mean``, the paper's) and LPIPS-Alex
(``lpips_alex_mean``) beside PSNR and SSIM.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _common import FOX, KITCHEN, KITCHEN_COLOR_K, LEGO, emit, require

from perfception.geometry.depth_init import InitConfig, run_init
from perfception.geometry.readers import open_scene
from perfception.geometry.readers.nerf import write_transforms
from perfception.geometry.synthetic import ObjectConfig, Raycaster, generate_object
from perfception.geometry.synthetic.objects import make_object_world
from perfception.radiance.presets import preset
from perfception.radiance.train.fit_job import run_fit

#: where the fits run: ``--device`` sets it (each preset() call takes it)
DEVICE = {"device": "cpu", "backend": "auto"}
KITCHEN_FULL_STEPS = 9000
LEGO_FULL_STEPS = 5000


def fit_kitchen(
    work: Path, name: str, size: tuple, steps: int, holdout: str = "every:10", drop_test: bool = False, **fit
) -> dict:
    """The kitchen, every 10th frame held out (``holdout``), initialised from
    its depth at 128^3 and fitted at ``size`` from 128^3 (``fit`` adds preset
    options). ``drop_test``: first remove the test frames (every 10th) from
    the capture altogether, init included (the validation fits)."""
    t = time.perf_counter()
    scene = open_scene(require(KITCHEN, "the 7-Scenes kitchen sample"), color_intrinsics=KITCHEN_COLOR_K)
    if drop_test:
        scene = scene.select([i for i in range(len(scene)) if i % 10 != 0])
    init = run_init(scene, InitConfig(image_size=size, grid_resolution=128), show_progress=False)
    init.grid.save(work / f"{name}_grid.npz")
    cfg = preset(
        "quick",
        resolution=128,
        steps=steps,
        image_size=size,
        holdout=holdout,
        background={"color": "black", "eval_color": "black"},
        **fit,
        **DEVICE,
    )
    res = run_fit(scene, work / name, cfg, init_grid=work / f"{name}_grid.npz", show_progress=False)
    return summary(res.metrics, time.perf_counter() - t)


def fit_lego(work: Path, name: str, size: tuple, resolution: int, steps: int, upsample_at: int) -> dict:
    """Lego on white, every 10th view held out, a dense ``resolution``^3
    start upsampled (threshold 5) at step ``upsample_at``."""
    t = time.perf_counter()
    scene = open_scene(require(LEGO, "the NeRF-synthetic lego sample"))
    cfg = preset(
        "quick",
        resolution=resolution,
        steps=steps,
        image_size=size,
        holdout="every:10",
        background={"color": "white", "eval_color": "white"},
        init="dense",
        upsample_steps=(upsample_at,),
        upsample_threshold=5.0,
        **DEVICE,
    )
    res = run_fit(scene, work / name, cfg, show_progress=False)
    return summary(res.metrics, time.perf_counter() - t)


def kitchen(work: Path) -> dict:
    return fit_kitchen(work, "kitchen", (320, 240), 6000)


def lego(work: Path) -> dict:
    return fit_lego(work, "lego", (200, 200), 64, 2000, 800)


def kitchen_full_recipe(steps: int, align_at: tuple) -> dict:
    """The preset options of ``kitchen_full`` with the training cameras aligned
    at the shares ``align_at`` of the steps."""
    return dict(
        upsample_steps=(int(steps * 0.4),),
        upsample_threshold=5.0,
        align={"steps": tuple(int(steps * f) for f in align_at), "max_side": 240, "eval": True, "interpolate": True},
    )


#: The alignment schedules ``--select-align`` chooses among (shares of the steps).
ALIGN_CANDIDATES = (
    (0.4, 0.6, 0.8),
    (0.2, 0.4, 0.6, 0.8),
    (0.1, 0.2, 0.4, 0.6),
    (0.05, 0.1, 0.2, 0.4, 0.6),
    (0.025, 0.05, 0.1, 0.2, 0.4, 0.6),
)


def kitchen_select_align(work: Path, steps: int = KITCHEN_FULL_STEPS) -> dict:
    """``kitchen_full`` with its alignment schedule chosen on a validation
    split, never on the test views: the test frames (every 10th) are removed,
    every 9th of the other 90 (the capture's frames 1, 11, 21, ...) is held
    out as validation, each of ALIGN_CANDIDATES is fitted on the remaining 80
    and scored on validation (at the poses interpolated from the training
    corrections: no validation photograph is used to place its camera); the
    best is then fitted once on the standard split (90 training frames) and
    its test views reported."""
    validation = {}
    for i, align_at in enumerate(ALIGN_CANDIDATES):
        r = fit_kitchen(
            work,
            f"kitchen_val{i}",
            (640, 480),
            steps,
            holdout="every:9",
            drop_test=True,
            **kitchen_full_recipe(steps, align_at),
        )
        validation["/".join(f"{100 * f:g}" for f in align_at)] = {
            "interpolated_psnr_mean": r.get("interpolated_psnr_mean"),
            "psnr_mean": r["psnr_mean"],
            "seconds": r["seconds"],
        }
    best = max(range(len(ALIGN_CANDIDATES)), key=lambda i: list(validation.values())[i]["interpolated_psnr_mean"] or -1)
    out = fit_kitchen(work, "kitchen_selected", (640, 480), steps, **kitchen_full_recipe(steps, ALIGN_CANDIDATES[best]))
    out["validation"] = validation
    out["chosen_align_percent"] = list(validation)[best]
    return out


def kitchen_full(work: Path, steps: int = KITCHEN_FULL_STEPS) -> dict:
    # Coarse to fine: 128^3 from the depth init, 256^3 from 40 % of the steps
    # (0.8 dB above 256^3 from the start at 6,000 steps, in 20 % more time).
    # The training cameras are aligned to the grid at 2.5, 5, 10, 20, 40 and
    # 60 % (renders of at most 240 px): the schedule --select-align chose on
    # validation frames (docs/results/fit_quality_full.json at 3e81840:
    # interpolated validation PSNR 22.35 dB aligning at 40/60/80 %, 22.40 at
    # 20/40/60/80, 22.41 at 10/20/40/60, 22.50 at 5/10/20/40/60, 22.65 at
    # 2.5/5/10/20/40/60): aligning early, before the grid has absorbed each
    # view's pose error, is what counts (the earliest candidate won: a
    # schedule earlier still is untried). The held-out views are scored at
    # their recorded poses, aligned, and at the interpolated training
    # corrections.
    return fit_kitchen(work, "kitchen_full", (640, 480), steps, **kitchen_full_recipe(steps, ALIGN_CANDIDATES[-1]))


def lego_full(work: Path, steps: int = LEGO_FULL_STEPS) -> dict:
    return fit_lego(work, "lego_full", (400, 400), 128, steps, int(steps * 0.3))


def fox(work: Path) -> dict:
    """The fox photos with the object-quick preset (lens distortion, background model)."""
    import resource

    t = time.perf_counter()
    scene = open_scene(require(FOX, "the instant-ngp fox sample"))
    res = run_fit(scene, work / "fox", preset("object-quick", **DEVICE), show_progress=False)
    out = summary(res.metrics, time.perf_counter() - t)
    out["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # this process so far
    return out


OBJECT_STEPS = 1500


def fit_with_and_without_background(work: Path, name: str, scene_dir: Path, holdout: str) -> dict:
    """The object-quick recipe at OBJECT_STEPS, with the background model and
    with a constant (random) background instead, on the same views."""
    out = {}
    for kind, layers in (("background", 16), ("constant", 0)):
        t = time.perf_counter()
        cfg = preset("object-quick", steps=OBJECT_STEPS, holdout=holdout, background={"layers": layers}, **DEVICE)
        res = run_fit(open_scene(scene_dir), work / f"{name}_{kind}", cfg, show_progress=False)
        out[f"psnr_{kind}"] = res.metrics["psnr_mean"]
        out["seconds" if kind == "background" else "seconds_constant"] = time.perf_counter() - t
        out[f"num_voxels_{kind}"] = res.metrics["num_voxels"]
    return out


def object_env(work: Path) -> dict:
    scene = generate_object(
        work / "object_env", ObjectConfig(seed=3, ground=True, environment=True), views=60, width=160, height=120
    )
    return fit_with_and_without_background(work, "object", scene, "every:6")


def lego_env(work: Path, size: int = 200) -> dict:
    """The lego's views composited over an environment (a dome and pillars,
    ray cast from the lego's cameras, so it is one consistent 3D world)."""
    import cv2
    import numpy as np

    lego = open_scene(require(LEGO, "the NeRF-synthetic lego sample"))
    world = make_object_world(ObjectConfig(seed=5, environment=True))
    env_only = type(world)(
        [o for o in world.objects if o.name == "dome" or o.name.startswith("pillar")], world.light, 0.8
    )
    caster = Raycaster(env_only)
    out = work / "lego_env"
    (out / "images").mkdir(parents=True)
    cams, paths = [], []
    for i, frame in enumerate(lego):
        f = frame.resized(size, size)
        env = caster.render(f.camera, 1).color.astype(np.float32) / 255
        a = (f.alpha if f.alpha is not None else np.ones(f.color.shape[:2], np.float32))[..., None]
        rgb = np.clip(np.round((f.color / 255 * a + env * (1 - a)) * 255), 0, 255).astype(np.uint8)
        cv2.imwrite(str(out / "images" / f"{i:03d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cams.append(f.camera)
        paths.append(f"images/{i:03d}.png")
    write_transforms(out / "transforms.json", cams, paths)
    return fit_with_and_without_background(work, "lego_env", out, "every:10")


#: metrics.json keys of the pose-refined fits carried into the summary
POSE_FIGURES = (
    "aligned_psnr_mean",
    "aligned_ssim_mean",
    "test_alignment",
    "interpolated_psnr_mean",
    "interpolated_ssim_mean",
    "test_interpolation",
    "camera_alignment",
    "align_seconds",
    "correction_drift",
)


def summary(m: dict, seconds: float) -> dict:
    return {
        "psnr_mean": m["psnr_mean"],
        "ssim_mean": m["ssim_mean"],
        "lpips_mean": m.get("lpips_mean"),
        "lpips_alex_mean": m.get("lpips_alex_mean"),
        "seconds": seconds,
        "train_seconds": m["train_seconds"],
        "num_voxels": m["num_voxels"],
        "file_bytes": m["file_bytes"],
        "test_views": m["test_views"],
        "steps": m["steps"],
        "quantization_loss_db": m["quantization_loss_db"],
        "share_above_20_db": m["share_above_20_db"],
        "step_phase_ms": {k: 1e3 * v / max(1, m["steps"]) for k, v in m.get("phase_seconds", {}).items()},
        **{k: m[k] for k in POSE_FIGURES if k in m},
    }


def _f(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", choices=["kitchen", "lego", "object", "lego_env", "fox"])
    ap.add_argument("--full", action="store_true", help="640x480 kitchen and 400x400 lego instead of the quick sizes")
    ap.add_argument("--device", default="cpu", help="cpu (the fused kernel) or cuda (the PyTorch path)")
    ap.add_argument(
        "--select-align",
        action="store_true",
        help="with --full: choose the kitchen's alignment schedule on a validation split "
        "(6 full fits, hours on 2 cores)",
    )
    args = ap.parse_args()
    DEVICE.update(device=args.device, backend="auto")
    cases = (
        (("kitchen_full", kitchen_select_align if args.select_align else kitchen_full), ("lego_full", lego_full))
        if args.full
        else (("kitchen", kitchen), ("lego", lego), ("object", object_env), ("lego_env", lego_env), ("fox", fox))
    )
    result = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, fn in cases:
            if args.only in (None, name, name.split("_")[0]) and not (args.only == "lego" and name == "lego_env"):
                result[name] = fn(Path(tmp))
    lines = []
    for name, r in result.items():
        if "psnr_background" in r:
            lines.append(
                f"{name:8} held-out PSNR with the background model {r['psnr_background']:.2f} dB ({r['seconds']:.0f} "
                "s), "
                f"with a constant background {r['psnr_constant']:.2f} dB ({r['seconds_constant']:.0f} s)"
            )
            continue
        lines.append(
            f"{name:8} PSNR {r['psnr_mean']:.2f} dB  SSIM {r['ssim_mean']:.3f}  LPIPS-VGG {_f(r['lpips_mean'])} (Alex "
            f"{_f(r['lpips_alex_mean'])})  {r['seconds']:.0f} s total ({r['train_seconds']:.0f} s training, "
            f"{r['steps']} steps)  "
            f"{r['num_voxels']} voxels  {r['file_bytes'] / 1e6:.2f} MB  quantisation {r['quantization_loss_db']:+.3f} "
            "dB"
        )
        if "aligned_psnr_mean" in r:
            a = r["test_alignment"]
            lines.append(
                f"         held-out cameras aligned: PSNR {r['aligned_psnr_mean']:.2f} dB  SSIM "
                f"{r['aligned_ssim_mean']:.3f}  "
                f"(moved {a['translation_rms']:.3f} world units, {a['rotation_rms_deg']:.2f} deg RMS)"
            )
        if "interpolated_psnr_mean" in r:
            a = r["test_interpolation"]
            lines.append(
                "         held-out cameras moved by the interpolated training corrections: PSNR "
                f"{r['interpolated_psnr_mean']:.2f} dB  "
                f"SSIM {r['interpolated_ssim_mean']:.3f}  (moved {a['translation_rms']:.3f} world units, "
                f"{a['rotation_rms_deg']:.2f} deg RMS)"
            )
        for a in r.get("camera_alignment", []):
            lines.append(
                f"         step {a['step']}: {a['moved']}/{a['cameras']} training cameras aligned, "
                f"{a['translation_rms']:.3f} world units, {a['rotation_rms_deg']:.2f} deg RMS"
            )
        if (d := r.get("correction_drift")) and d["translation_lag1"] is not None:
            lines.append(
                f"         training corrections drift: lag-one correlation {d['translation_lag1']:.2f} (translation), "
                f"{d['rotation_lag1']:.2f} (rotation)"
            )
        lines.append("         per step: " + ", ".join(f"{k} {v:.1f} ms" for k, v in r["step_phase_ms"].items()))
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
