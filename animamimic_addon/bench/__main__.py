"""python -m animamimic_addon.bench --assets DIR --out DIR [--clip NAME|auto] [--frames N] [--fps F] [--res R]
[--quick] [--variants ...]"""
import os
import sys

from ..threads import reuse_freed_memory
from .harness import main

if __name__ == "__main__":
    reuse_freed_memory()  # as batch.py: freed temporaries stay in the heap for the next iteration
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)
