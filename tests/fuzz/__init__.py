"""Fuzzing every decoder and parser that faces the outside world (`make fuzz`)."""
