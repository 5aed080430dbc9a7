"""Runners: one module per task (detect, slam, close, evaluation, experiments, train, demo).

A runner takes a loaded model and keyword-only options, does the work through the library and returns a
``RunResult``: the report tree, ``summary()`` for the terminal and ``write(out_dir)`` for the report. File
writing and figures live here, never in the algorithm modules below.
"""
