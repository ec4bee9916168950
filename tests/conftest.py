"""Shared test setup: headless SDL, so ``render_mode="human"`` runs without a display."""

import os

# Set before pygame is first imported (by a test or by an environment's human renderer).
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
