"""The trainers' shared options (perfception/learn/config.py): one SGD
config and one run config nested in both, their flat names, and old files."""

from __future__ import annotations

import argparse

import pytest

from perfception.cli import ConfigOptions
from perfception.learn.classification.train import ClassifyConfig
from perfception.learn.config import SHORT_FLAGS, SgdConfig, TrainRunConfig
from perfception.learn.segmentation.train import SegmentConfig
from perfception.options import ConfigError
from perfception.radiance.config import FitRunConfig
from perfception.run.config import RunConfig


@pytest.mark.parametrize("cls", [SegmentConfig, ClassifyConfig])
def test_both_trainers_nest_the_same_sgd_and_run_options(cls):
    cfg = cls()
    assert type(cfg.optim) is SgdConfig and type(cfg.run) is TrainRunConfig
    assert isinstance(FitRunConfig(), RunConfig) and isinstance(cfg.run, RunConfig)  # the fit's run options too
    moved = cfg.with_options(steps=7, lr=0.02, seed=3, checkpoint_every=5, keep_freed_memory=False)
    assert (moved.optim.steps, moved.optim.lr, moved.run.seed, moved.run.checkpoint_every) == (7, 0.02, 3, 5)
    assert moved.optim.momentum == cfg.optim.momentum and not moved.run.keep_freed_memory
    with pytest.raises(ConfigError, match=r"optim\.lr = 0"):
        cfg.with_options(lr=0.0)


def test_a_config_file_written_flat_with_iterations_reads_into_the_nested_options():
    old = {"model": "Res16UNet18A", "iterations": 60000, "batch_size": 8, "lr": 0.1, "seed": 4, "checkpoint_every": 9}
    cfg = SegmentConfig.from_json(old)
    assert cfg.model == "Res16UNet18A" and (cfg.optim.steps, cfg.optim.batch_size) == (60000, 8)
    assert (cfg.run.seed, cfg.run.checkpoint_every) == (4, 9)
    assert SegmentConfig.from_json(cfg.to_json()) == cfg
    old2d = {"task": "2d", "iterations": 30, "warmup": 0.1}
    assert ClassifyConfig.from_json(old2d).optim == SgdConfig(steps=30, batch_size=8, warmup=0.1)


def test_the_command_line_takes_flat_and_dotted_flags_for_one_option():
    opts = ConfigOptions(SegmentConfig, exclude=("class_names", "augment.elastic"), short=SHORT_FLAGS)
    parser = argparse.ArgumentParser()
    opts.add_to(parser, SegmentConfig())
    cfg = opts.build(parser.parse_args(["--steps", "12", "--optim.lr", "0.05", "--seed", "2"]), SegmentConfig())
    assert (cfg.optim.steps, cfg.optim.lr, cfg.run.seed) == (12, 0.05, 2)
    assert "--optim.steps" in parser.format_help() and "--steps" in parser.format_help()
