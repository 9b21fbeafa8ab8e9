#!/usr/bin/env python3
"""Render a fitted scene file, without the source data.

The program is perfception/apps/render.py (also installed as `perfception render`);
`--help` lists every option.
"""

from perfception.apps.render import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
