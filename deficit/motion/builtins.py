"""The built-in clips packaged with deficit: their names (the one list) and where their files are.

Light on purpose (no numpy, no motion stack): experiment validation, the controller policies and the
CLI import the names from here; `clips.load_motion` reads the files.
"""
from __future__ import annotations

import os

BUILTIN_NAMES = ("walk", "balance", "jumping_jack")
MOTIONS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "motions")
