"""The object recipe end to end as a user runs it: a CO3D sequence (with
masks) of an object inside an environment, fitted with the background
model, rendered from random poses and an orbit into separable layers."""

import json

import cv2
import numpy as np
import pytest
import torch

from perfception.geometry.readers import open_scene
from perfception.geometry.readers.nerf import read_cameras
from perfception.geometry.synthetic import ObjectConfig, make_object_world, sphere_cameras
from perfception.geometry.synthetic.export import render_views, write_co3d_sequence
from perfception.radiance.formats.scene_file import load_scene
from tests.conftest import fit_app, run_app

#: held-out views of the 36 (every 6th), and what the fit must beat a fit that learned nothing by
#: (measured: 16.0 dB against 15.2 dB, IoU 0.33 against 0.13; with the optimiser's update
#: switched off, both fail)
TEST_VIEWS, PSNR_OVER_FLAT, IOU_OVER_ALL = 6, 0.4, 0.15
# A cube tighter than object-quick's (margin 0.6 of the narrowest view) and 50 steps of the
# background alone: the grid then holds the object, not the environment (bench/classify_synthetic.py)
OBJECT_ARGS = [
    *(
        "--preset object-quick --steps 200 --resolution 16 --upsample-steps 100 "
        "--background.resolution 16 --object-margin 0.6 --foreground-delay-steps 50 --batch-size 1024 "
        "--holdout every:6 --max-image-side 64 --checkpoint-every 50 --quiet"
    ).split(),
]


@pytest.fixture(scope="module")
def co3d_object(tmp_path_factory):
    world = make_object_world(ObjectConfig(seed=2, ground=True, environment=True))
    cams = sphere_cameras(36, 64, 48, upper_only=True, seed=2)
    not_object = tuple(i for i, o in enumerate(world.objects) if o.name != "object")
    views = render_views(world, cams, supersample=1, exclude_from_coverage=not_object)
    return write_co3d_sequence(tmp_path_factory.mktemp("co3d"), "toy", "seq1", cams, views)


@pytest.fixture(scope="module")
def object_fit(co3d_object, tmp_path_factory):
    return fit_app(co3d_object, tmp_path_factory.mktemp("object_fit") / "fit", *OBJECT_ARGS)


def _baselines(capture, scene, names) -> tuple[float, float]:
    """What a fit that learned nothing scores on the held-out views: the PSNR
    of a flat image of the training views' mean colour, and the mask IoU of
    calling every pixel foreground (the mask's share of the image)."""
    from perfception.radiance.evaluate.metrics import psnr

    index = {r.name: i for i, r in enumerate(capture.records)}
    cam = scene.test_cameras[0]
    held = [capture[index[n]].resized(cam.width, cam.height) for n in names]
    train = [capture[i].resized(cam.width, cam.height) for n, i in index.items() if n not in names]
    mean = np.mean([f.color.reshape(-1, 3).mean(0) for f in train], 0) / 255.0
    flat = np.broadcast_to(mean, held[0].color.shape)
    return (
        float(np.mean([psnr(flat, f.color / 255.0) for f in held])),
        float(np.mean([f.mask.mean() for f in held])),
    )


def test_the_fit_keeps_its_background_model_and_scores_the_masks(object_fit, co3d_object):
    m = json.loads((object_fit / "metrics.json").read_text())
    assert m["test_views"] == TEST_VIEWS
    assert all("psnr_fg" in v and "mask_iou" in v for v in m["per_view"])
    scene = load_scene(object_fit / "scene.npz")
    flat_psnr, all_fg_iou = _baselines(open_scene(co3d_object), scene, [v["name"] for v in m["per_view"]])
    # the fit learned the held-out views and the object's extent, not the mean colour or the whole image
    assert m["psnr_mean"] > flat_psnr + PSNR_OVER_FLAT, (m["psnr_mean"], flat_psnr)
    assert m["mask_iou_mean"] > all_fg_iou + IOU_OVER_ALL, (m["mask_iou_mean"], all_fg_iou)
    assert m["mask_iou_mean"] == pytest.approx(np.mean([v["mask_iou"] for v in m["per_view"]]))
    # each view's mask IoU again, from the scene file and the capture's own masks
    from perfception.radiance.evaluate.metrics import render_camera

    capture = open_scene(co3d_object)
    index = {r.name: i for i, r in enumerate(capture.records)}
    for view, cam in zip(m["per_view"], scene.test_cameras, strict=True):
        frame = capture[index[view["name"]]]
        size = (cam.width, cam.height)
        mask = cv2.resize(frame.mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
        alpha = render_camera(scene.grid, cam, scene.background_model).alpha > 0.1
        iou = np.logical_and(alpha, mask).sum() / np.logical_or(alpha, mask).sum()
        assert view["mask_iou"] == pytest.approx(iou, abs=0.02), view["name"]
    bg = scene.background_model
    assert bg is not None and (bg.nlayers, bg.height, bg.width) == (16, 16, 32)
    assert scene.background["type"] == "msi" and float(bg.density.abs().max()) > 0
    assert scene.grid.normalization.rotation is not None  # turned so the cameras' up is +z
    cfg = json.loads((object_fit / "config.json").read_text())
    assert cfg["background"]["layers"] == 16 and cfg["views"]["object_frames"] is True


def test_random_poses_and_orbits_render_separable_layers(object_fit, tmp_path):
    out = tmp_path / "poses"
    run_app(
        "render.py",
        object_fit / "scene.npz",
        "--out",
        out,
        *(
            "--random-poses 5 --layers rgb,fg,bg,mask --max-rotation-deg 90 --max-translation "
            "3 --pose-longest-side 40 --quiet"
        ).split(),
        check=True,
    )
    cams = read_cameras(out / "transforms.json")
    assert len(cams) == 5 and all(max(c.width, c.height) == 40 for _, c in cams)
    for fp, _ in cams:
        stem = fp[: -len(".png")]
        assert cv2.imread(str(out / fp)) is not None
        fg = cv2.imread(str(out / f"{stem}_fg.png"), cv2.IMREAD_UNCHANGED)
        assert fg.shape[2] == 4
        assert (
            cv2.imread(str(out / f"{stem}_bg.png")) is not None
            and cv2.imread(str(out / f"{stem}_mask.png")) is not None
        )
    again = open_scene(out)  # a render set is a capture: it can be fitted or rendered again
    assert len(again) == 5
    orbit = tmp_path / "orbit"
    run_app(
        "render.py", object_fit / "scene.npz", "--out", orbit, "--orbit", "4", "--scale", "0.5", "--quiet", check=True
    )
    assert len(read_cameras(orbit / "transforms.json")) == 4


@pytest.mark.slow  # two fits
def test_a_background_fit_resumes_exactly(co3d_object, tmp_path):
    from perfception.radiance.presets import preset
    from perfception.radiance.train.fit_job import run_fit

    cfg = preset(
        "object-quick",
        steps=40,
        resolution=16,
        upsample_steps=(20,),
        background={"resolution": 8},
        batch_size=512,
        holdout="every:6",
        max_image_side=48,
        checkpoint_every=10,
        foreground_delay_steps=5,
    )
    scene = open_scene(co3d_object)
    full = run_fit(scene, tmp_path / "full", cfg, show_progress=False)
    assert run_fit(scene, tmp_path / "split", cfg, show_progress=False, stop_after=15) is None  # past the delay
    resumed = run_fit(scene, tmp_path / "split", cfg, resume=True, show_progress=False)
    a, b = full.fitter, resumed.fitter
    torch.testing.assert_close(a.grid.density, b.grid.density, rtol=0, atol=0)
    torch.testing.assert_close(a.background.color, b.background.color, rtol=0, atol=0)
    torch.testing.assert_close(a.background.density, b.background.density, rtol=0, atol=0)
    assert torch.equal(a.background.active, b.background.active) and not bool(a.background.active.all())
    assert resumed.metrics["psnr_mean"] == pytest.approx(full.metrics["psnr_mean"])
    assert np.isfinite(full.metrics["psnr_mean"])
