"""Options generated from the config dataclasses (perfception/cli.py)."""

import argparse
import dataclasses
import typing
from pathlib import Path

import pytest

from perfception.cli import ConfigOptions
from perfception.errors import InputError
from perfception.geometry.depth_init import InitConfig
from perfception.geometry.readers import SourceConfig
from perfception.options import ConfigError, field_docs
from perfception.radiance.config import SHORT_FLAGS, FitConfig
from perfception.radiance.presets import PRESETS, preset, with_overrides
from tests.conftest import REPO


def parse(options: ConfigOptions, base, argv):
    ap = argparse.ArgumentParser(prog="t", exit_on_error=False)
    options.add_to(ap, base)
    return ap, ap.parse_args(argv)


def _leaves(cls, parent=""):
    """Every (dotted field, its config class) of ``cls``, nested configs walked."""
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(f.type) or (isinstance(f.type, type) and dataclasses.is_dataclass(f.type)):
            yield from _leaves(f.type, f"{parent}{f.name}.")
        else:
            yield f"{parent}{f.name}", cls


def test_every_field_becomes_an_option_with_its_docstring_as_help():
    opts = ConfigOptions(FitConfig, exclude=("preset",), short=SHORT_FLAGS)
    ap, _ = parse(opts, PRESETS["quick"], [])
    text = ap.format_help()
    hints = typing.get_type_hints(FitConfig)
    groups = [f.name for f in dataclasses.fields(FitConfig) if dataclasses.is_dataclass(hints[f.name])]
    assert set(groups) == {"grid", "optim", "loss", "background", "align", "views", "run"}
    assert len(dataclasses.fields(FitConfig)) <= 12
    for f in dataclasses.fields(FitConfig):
        assert field_docs(FitConfig)[f.name], f"FitConfig.{f.name} has no docstring entry"
    for group in groups:
        cls = hints[group]
        for f in dataclasses.fields(cls):
            assert field_docs(cls)[f.name], f"{cls.__name__}.{f.name} has no docstring entry"
            if dataclasses.is_dataclass(typing.get_type_hints(cls)[f.name]):
                continue
            dotted = f"{group}.{f.name}"
            assert "--" + dotted.replace("_", "-") in text, dotted  # every nested option by its dotted name
            if dotted in SHORT_FLAGS:  # and by its short one
                assert "--" + SHORT_FLAGS[dotted].replace("_", "-") in text, dotted
    assert "--lr-density.lr-init" in text and "--lr-sh.decay-steps" in text
    assert "--optim.lr-density.lr-init" in text
    assert "--background.layers" in text and "--background.lr-color.lr-init" in text
    assert "--align.steps" in text and "--align.max-side" in text and "--align.interpolate" in text
    assert "rays per step" in text and "(default: 4096; > 0)" in text


def test_short_and_dotted_flags_set_one_option_and_old_flat_files_read():
    opts = ConfigOptions(FitConfig, exclude=("preset",), short=SHORT_FLAGS)
    base = PRESETS["quick"]
    _, a = parse(opts, base, ["--resolution", "32", "--loss.lambda-beta", "0.5", "--foreground-delay-steps", "3"])
    _, b = parse(
        opts, base, ["--grid.resolution", "32", "--lambda-beta", "0.5", "--background.foreground-delay-steps", "3"]
    )
    assert (
        opts.build(a, base)
        == opts.build(b, base)
        == preset("quick", grid={"resolution": 32}, loss={"lambda_beta": 0.5}, background={"foreground_delay_steps": 3})
    )
    cfg = preset("co3d", resolution=64, eval_every=7, background={"layers": 4})
    flat = {k: v for k, v in cfg.to_json().items() if not isinstance(v, dict) or k in ("background", "align")}
    for group in ("grid", "optim", "loss", "views", "run"):
        flat.update(cfg.to_json()[group])  # as a config.json written before the options were nested
    flat["foreground_delay_steps"] = flat["background"].pop("foreground_delay_steps")
    assert FitConfig.from_json(flat) == cfg
    assert FitConfig.from_json(cfg.to_json()) == cfg


def test_only_given_options_override_the_preset_and_steps_rescale_it():
    opts = ConfigOptions(FitConfig, exclude=("preset",), short=SHORT_FLAGS)
    base = PRESETS["co3d"]
    _, args = parse(opts, base, ["--steps", "7680", "--batch-size", "100", "--lr-sh.lr-final", "1e-6"])
    cfg = opts.build(args, base, apply=with_overrides)
    assert cfg == preset("co3d", steps=7680, batch_size=100, lr_sh={"lr_final": 1e-6})
    assert (
        cfg.grid.upsample_steps == (2560,)
        and cfg.optim.lr_sh.lr_final == 1e-6
        and cfg.optim.lr_sh.lr_init == base.optim.lr_sh.lr_init
    )
    assert cfg.grid.resolution == base.grid.resolution and cfg.background.color == base.background.color
    assert cfg.background.lr_density.decay_steps == base.background.lr_density.decay_steps // 10  # rescaled too
    _, args = parse(opts, base, [])
    assert opts.build(args, base, apply=with_overrides) == base


def test_types_from_annotations():
    opts = ConfigOptions(FitConfig, exclude=("preset",), short=SHORT_FLAGS)
    base = PRESETS["quick"]
    _, args = parse(
        opts, base, ["--image-size", "native", "--upsample-steps", "100,200", "--background.color", "white"]
    )
    cfg = opts.build(args, base)
    assert cfg.views.image_size is None and cfg.grid.upsample_steps == (100, 200) and cfg.background.color == "white"
    assert cfg.background.layers == base.background.layers  # the rest of the nested config is the preset's
    _, args = parse(opts, base, ["--image-size", "320x240", "--upsample-steps", ""])
    cfg = opts.build(args, base)
    assert cfg.views.image_size == (320, 240) and cfg.grid.upsample_steps == ()
    with pytest.raises(argparse.ArgumentError):
        parse(opts, base, ["--background.color", "purple"])
    init = ConfigOptions(InitConfig)
    _, args = parse(init, InitConfig(), ["--tsdf-check", "--tsdf.voxel-size", "0.01"])
    cfg = init.build(args, InitConfig())
    assert (
        cfg.tsdf_check is True
        and cfg.tsdf.voxel_size == 0.01
        and cfg.tsdf.trunc_voxels == InitConfig().tsdf.trunc_voxels
    )
    _, args = parse(init, cfg, ["--no-tsdf-check"])
    assert init.build(args, cfg).tsdf_check is False


def test_a_value_out_of_range_names_the_option():
    init = ConfigOptions(InitConfig)
    _, args = parse(init, InitConfig(), ["--grid-resolution", "-5"])
    with pytest.raises(InputError, match=r"--grid-resolution -5: must be at least 2"):
        init.build(args, InitConfig())
    _, args = parse(init, InitConfig(), ["--tsdf.voxel-size", "0"])
    with pytest.raises(InputError, match=r"--tsdf\.voxel-size 0\.0: must be positive"):
        init.build(args, InitConfig())
    # Without the command line the field is named.
    with pytest.raises(ConfigError, match=r"grid_resolution = -5"):
        InitConfig(grid_resolution=-5)
    with pytest.raises(ConfigError, match="holdout"):
        preset("quick", holdout="every:0")
    with pytest.raises(ConfigError, match="upsample_steps"):
        preset("quick", upsample_steps=(5000,))


def test_the_source_config_is_shared_and_positional():
    src = ConfigOptions(SourceConfig, positional=("path",))
    _, args = parse(src, SourceConfig(Path(".")), ["some/scene", "--color-intrinsics", "525,525,320,240"])
    cfg = src.build(args, SourceConfig(Path(".")))
    assert cfg.path == Path("some/scene") and cfg.color_intrinsics == (525.0, 525.0, 320.0, 240.0)
    with pytest.raises(argparse.ArgumentError):
        parse(src, SourceConfig(Path(".")), ["x", "--color-intrinsics", "1,2,3"])


#: runs each launcher in apps/ with --help, in one fresh interpreter (the imports
#: of a whole program cost seconds; once for all of them, not once each)
_HELP_EVERY_APP = """
import contextlib, io, runpy, sys
for script in sys.argv[1:]:
    sys.argv, out = [script, "--help"], io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            runpy.run_path(script, run_name="__main__")
        except SystemExit as e:
            assert e.code in (0, None), (script, e.code)
    assert "usage:" in out.getvalue(), script
    print(script)
"""


@pytest.mark.slow
def test_every_app_builds_its_parser():
    import subprocess
    import sys

    scripts = sorted(str(p.relative_to(REPO)) for p in (REPO / "apps").glob("*.py"))
    assert len(scripts) >= 10
    proc = subprocess.run(
        [sys.executable, "-c", _HELP_EVERY_APP, *scripts], cwd=REPO, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == scripts  # the scripts themselves, each to its usage line


def test_console_entry_points_resolve_to_the_programs():
    import configparser
    import importlib

    from perfception.apps import PROGRAMS

    cfg = configparser.ConfigParser()
    cfg.read(Path(__file__).resolve().parents[1] / "setup.cfg")
    scripts = dict(
        line.split("=", 1)
        for line in cfg["options.entry_points"]["console_scripts"].strip().splitlines()
        if "=" in line
    )
    scripts = {k.strip(): v.strip() for k, v in scripts.items()}
    assert set(scripts) == {"perfception"} | {f"perfception-{n}" for n in PROGRAMS}
    for target in scripts.values():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func))
    for module in PROGRAMS.values():
        assert callable(importlib.import_module(f"perfception.apps.{module}").main)


@pytest.mark.slow
def test_the_perfception_command_dispatches_to_each_program():
    import subprocess
    import sys

    from perfception.apps import PROGRAMS

    proc = subprocess.run([sys.executable, "-m", "perfception", "--help"], capture_output=True, text=True, check=True)
    assert all(n in proc.stdout for n in PROGRAMS)
    proc = subprocess.run([sys.executable, "-m", "perfception", "fit", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "--batch-size" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "perfception", "nope"], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown program" in proc.stderr


def test_the_demo_finds_its_bundled_samples():
    import importlib

    demo = importlib.import_module("perfception.apps.demo")

    # the demo's real frames are bundled (MIT): the licence note and every frame's colour, depth and pose
    assert (demo.LABELFUSION / "SOURCE.md").is_file()
    frames = sorted(demo.LABELFUSION.glob("frame-*.color.png"))
    assert len(frames) >= 10
    for f in frames:
        stem = f.name[: -len(".color.png")]
        assert (f.parent / f"{stem}.depth.png").is_file() and (f.parent / f"{stem}.pose.txt").is_file()
