# The frozen image's `board`: the emulated board (firmware/manifest.py, board="emu").
from boards.emu import Board, device_id, reset  # noqa: F401
