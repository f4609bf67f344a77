"""Helpers shared by stages (artifact I/O, camera maths). Stages import these, never each other."""
