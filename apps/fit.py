#!/usr/bin/env python3
"""Fit a Plenoxel radiance field to a capture and save a self-contained scene file.

The program is perfception/apps/fit.py (also installed as `perfception fit`);
`--help` lists every option.
"""

from perfception.apps.fit import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
