"""Pieces shared by the benchmark scripts (``scripts/bench_*.py``), not part of the library:
the benchmark frame and batch (:mod:`harness.frames`), the authors' network run from the
user's copy of their repository (:mod:`harness.official`), warm child processes taking turns
(:mod:`harness.rounds`) and the default training run end to end (:mod:`harness.default_run`).

The scripts put ``scripts/`` on ``sys.path`` and import ``harness.<module>``.
"""
