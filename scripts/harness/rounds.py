"""Interleaved rounds (``bench_train.py --official DIR --rounds R``): two warm benchmark
children take turns, so that a shared machine's drift falls on both sides alike.

The two networks' step times drift with the load of a shared machine (measured: our paper step
7.45-10.52 s within four minutes), so ours and theirs run in two warm child processes that take
turns, ``--steps`` steps each per round, and each round's ratio compares steps measured minutes
apart at most. Protocol on the children's stdin / stdout: a child is started with ``--_serve``
appended to its command, prints READY after its warm-up step, runs one round per RUN line
(printing ``TIMES <json list>``) and prints ``RESULT <json>`` at DONE.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
from typing import Callable

REPO = pathlib.Path(__file__).resolve().parents[2]


def serve_rounds(run_steps: Callable[[int], list[float]], steps: int) -> list[list[float]]:
    """In a child: answer RUN lines with a round of ``steps`` timed steps until DONE; returns
    the rounds' step times."""
    rounds = []
    print("READY", flush=True)
    for line in sys.stdin:
        if line.strip() == "DONE":
            break
        times = run_steps(steps)
        rounds.append(times)
        print("TIMES " + json.dumps(times), flush=True)
    return rounds


class WarmChild:
    """A warm benchmark child process serving rounds (see :func:`serve_rounds`); ``name`` says
    whose it is in errors."""

    def __init__(self, cmd: list[str], name: str, cwd: pathlib.Path = REPO):
        self.name = name
        self.err = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(cmd + ["--_serve"], cwd=cwd, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.err, text=True,
                                     env=dict(os.environ))

    def _expect(self, tag: str) -> str:
        for line in self.proc.stdout:
            if line.startswith(tag):
                return line[len(tag):].strip()
        self.proc.wait()
        self.err.seek(0)
        raise RuntimeError(f"{self.name} benchmark child exited (code {self.proc.returncode}) "
                           f"before {tag!r}:\n{self.err.read()[-3000:]}")

    def ready(self) -> None:
        self._expect("READY")

    def round(self) -> list[float]:
        self.proc.stdin.write("RUN\n")
        self.proc.stdin.flush()
        return json.loads(self._expect("TIMES"))

    def result(self) -> dict:
        self.proc.stdin.write("DONE\n")
        self.proc.stdin.flush()
        out = json.loads(self._expect("RESULT"))
        self.proc.wait()
        return out


def interleaved_rounds(ours_cmd: list[str], theirs_cmd: list[str], rounds: int) -> tuple[dict, dict, list]:
    """Ours and theirs, warm, taking turns for ``rounds`` rounds; returns both results and the
    per-round ratios (median of our round over median of theirs). A child that exits early
    raises ``RuntimeError`` with the end of its stderr."""
    import numpy as np

    ours, theirs = WarmChild(ours_cmd, "sfpnet-jax"), WarmChild(theirs_cmd, "authors'")
    try:
        ours.ready()
        theirs.ready()
        ratios = []
        for r in range(rounds):
            a, b = ours.round(), theirs.round()
            ratios.append(float(np.median(a) / np.median(b)))
            print(f"round {r + 1}/{rounds}: ours {', '.join(f'{t:.2f}' for t in a)} s | theirs "
                  f"{', '.join(f'{t:.2f}' for t in b)} s | ratio {ratios[-1]:.2f}x", flush=True)
        return ours.result(), theirs.result(), ratios
    finally:
        for c in (ours, theirs):
            if c.proc.poll() is None:
                c.proc.kill()
