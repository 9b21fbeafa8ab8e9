"""Tiny captures and a build config that converts each in seconds."""

from pathlib import Path

import pytest

from perfception.dataset import BuildConfig
from perfception.geometry.depth_init import InitConfig
from perfception.geometry.poses import RandomPoseConfig

#: every preset cut to 60 steps on a 24^3 grid at the images' own size
FIT = {
    "steps": 60,
    "resolution": 24,
    "upsample_steps": (),
    "image_size": None,
    "max_image_side": None,
    "holdout": "every:4",
    "checkpoint_every": 20,
    "background": {"layers": 0, "color": "white", "eval_color": "white"},
}


def tiny_config(**kw) -> BuildConfig:
    base = dict(
        min_psnr=10.0,
        min_frames=5,
        init=InitConfig(image_size=None, grid_resolution=32, min_frames=5),
        random_poses=3,
        poses=RandomPoseConfig(longest_side=32, max_translation=1.0),
        fit_overrides=dict(FIT),
    )
    base.update(kw)
    return BuildConfig(**base)


@pytest.fixture(scope="session")
def small_object(tmp_path_factory) -> Path:
    """An object seen by 40 cameras at 48x48 (close enough for random poses)."""
    from perfception.geometry.synthetic import ObjectConfig, generate_object

    return generate_object(tmp_path_factory.mktemp("obj") / "toy", ObjectConfig(seed=4), views=40, width=48, height=48)


def tiny_flags() -> list:
    """:data:`FIT` and :func:`tiny_config` as ``apps/build_dataset.py`` options."""
    return [
        *(
            "--quiet --min-psnr 10 --min-frames 5 --init.image-size native "
            "--init.grid-resolution 32 --init.min-frames 5 --random-poses 3 "
            "--poses.longest-side 32 --poses.max-translation 1 --fit.steps 60 "
            "--fit.resolution 24 --fit.upsample-steps"
        ).split(),
        "",
        *(
            "--fit.image-size native --fit.max-image-side none --fit.holdout every:4 "
            "--fit.checkpoint-every 20 --fit.background.layers 0 --fit.background.color white "
            "--fit.background.eval-color white"
        ).split(),
    ]
