"""python -m animamimic_addon.bench --assets DIR --out DIR [--clip NAME|auto] [--frames N] [--fps F] [--res R]
[--quick] [--variants ...]"""
import os
import sys

from .harness import main

if __name__ == "__main__":
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)
