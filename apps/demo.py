#!/usr/bin/env python3
"""The README's first command: the whole pipeline on the embedded samples.

The program is perfception/apps/demo.py (also installed as `perfception demo`);
`--help` lists every option.
"""

from perfception.apps.demo import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
