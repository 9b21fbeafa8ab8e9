#!/usr/bin/env python3
"""Build a PeRFception dataset: many captures in, one folder of fitted scenes out, resumable.

The program is perfception/apps/build_dataset.py (also installed as `perfception build-dataset`);
`--help` lists every option.
"""

from perfception.apps.build_dataset import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
