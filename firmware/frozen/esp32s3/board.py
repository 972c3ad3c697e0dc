# The frozen image's `board`: the shipping board (firmware/manifest.py, board="esp32s3").
from boards.esp32s3 import Board, device_id, reset  # noqa: F401
