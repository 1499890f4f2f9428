"""Algorithms 1 and 2 of the paper as pure functions: networks, the partitioned replay, the
methods as data, the update, the learning loop and zero-shot evaluation. Knows nothing of files,
signals, devices or caches (the running wing hands those in).
"""
