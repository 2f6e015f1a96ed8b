"""support/: the plumbing the chapters need but a reader of the method can skip.

The chapters (00_world.py ... 05_rollout.py) teach VP-VLA top to bottom. What they need that is not part of
the method lives here: the command line shared by every script, provenance for result files, file locks and
caches, the CPU's precision probe and old-checkpoint compatibility. support/ imports no chapter.
"""
