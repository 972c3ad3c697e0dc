# Boot entry: the board module installed as board.py, then the application forever.
import board

from core import app

app.run(board.Board())
