"""The application layer: one sequence end to end, maps of many sessions, export, the demo.

It wires `sequences`, `vo_frontend`, `appearance` and `backend` together; nothing below it
imports it. The command line (`fabslam.cli`) is a thin shell over these functions.
"""
