"""Convert PandaSet's pickled frames once into a pickle-free layout that the reader prefers.

    python -m experiments.convert_pandaset --data_root=DIR [--out=DIR] [--overwrite] [--quiet]

PandaSet ships its frames as Python pickles (``<seq>/lidar/NN.pkl.gz`` and
``<seq>/annotations/semseg/NN.pkl.gz``, or ``.pkl``): unpickling one runs any code stored in it.
This command reads each of them once and writes ``NN.npz`` beside it (or under ``--out``, with
the sequences' ``poses.json`` and ``classes.json`` copied, so that ``--out`` holds no pickle):
one array per DataFrame column, written to a temporary file and renamed into place. From then on
the PandaSet reader (``--dataset=pandaset``) reads the ``.npz`` with
``np.load(allow_pickle=False)``, which executes nothing, and never unpickles those frames; it
needs no pandas. The conversion itself unpickles every frame: run it once, on copies you trust
(or in a throw-away sandbox). A frame whose ``.npz`` is newer than its pickle is skipped
(``--overwrite`` rewrites it), so an interrupted run resumes. See docs/datasets.md.
"""

from __future__ import annotations

import sys
import time

from absl import flags

from sfpnet_jax.cli import parse_command
from sfpnet_jax.errors import UserInputError


def define_flags(fv: flags.FlagValues) -> None:
    flags.DEFINE_string("data_root", None, "the PandaSet root (one folder per sequence)", required=True,
                        flag_values=fv)
    flags.DEFINE_string("out", None, "write the converted root here (default: the .npz files beside "
                        "the pickles, in --data_root)", flag_values=fv)
    flags.DEFINE_bool("overwrite", False, "rewrite .npz files that are newer than their pickle", flag_values=fv)
    flags.DEFINE_bool("quiet", False, "no progress lines", flag_values=fv)


def main(argv=None) -> int:
    a = parse_command(define_flags, argv, doc=__doc__)
    from sfpnet_jax.data.pandaset import convert_to_npz

    t0 = time.perf_counter()
    progress = None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    try:
        counts = convert_to_npz(a.data_root, a.out, overwrite=a.overwrite, progress=progress)
    except ImportError as e:                   # pandas missing: one line, as for other bad input
        raise UserInputError(str(e)) from e
    out = a.out or a.data_root
    print(f"converted {counts['converted']} pickled frame file(s) to .npz under {out} "
          f"({counts['up_to_date']} already up to date, {counts['copied']} JSON file(s) copied) "
          f"in {time.perf_counter() - t0:.1f}s; the PandaSet reader now reads them without unpickling")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)
