#!/usr/bin/env python3
"""RGB-D scan -> clean initial voxel grid for the Plenoxel fitter.

The program is perfception/apps/init_from_depth.py (also installed as `perfception init-from-depth`);
`--help` lists every option.
"""

from perfception.apps.init_from_depth import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
