# Boot entry: the board module installed as board.py, then the application forever.
import micropython

# Ctrl-C is a data byte from the first statement on, not the REPL's break key: a shipping
# device has no REPL (maintenance mode hands it back: boards/*.repl)
micropython.kbd_intr(-1)

import board  # noqa: E402

from core import app  # noqa: E402

app.run(board.Board())
