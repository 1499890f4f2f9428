"""The impure driver: a sweep's compiled programs, progress, checkpoints and resume, run
folders (status, results files), signals, several processes, compile caches, timelines, and
the paper's grid.
"""
