# The frozen image's `board`: the emulated board (firmware/manifest.py, board="emu").
from boards.emu import Board  # noqa: F401
