#!/usr/bin/env python3
"""PNG plots of a closed-loop run, made from its bag (any bag scripts/record.py or run_demo wrote).

    bash scripts/env.sh python scripts/plot_bag.py out/demo/bag --out out/demo/plots

The figures are those of ``ibvs_ilqg_ros.tools.bag_plots.make_plots``: ``image_plane.png``,
``world_path.png``, ``error.png`` and ``inputs.png``; a figure whose topic is absent is skipped
with a note. Exits 1 when no figure was written. Needs matplotlib (an optional extra).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ibvs_ilqg_ros.tools.bag_io import load_run
from ibvs_ilqg_ros.tools.bag_plots import make_plots


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('bag', help='bag directory')
    ap.add_argument('--out', default=None, help='output folder (default: <bag>/../plots)')
    ap.add_argument('--namespace', default='', help='namespace the nodes ran in')
    args = ap.parse_args(argv)
    bag = Path(args.bag)
    run = load_run(bag, args.namespace)
    out = Path(args.out) if args.out else bag.parent / 'plots'
    written = make_plots(run, out)
    for p in written:
        print(p)
    return 0 if written else 1


if __name__ == '__main__':
    sys.exit(main())
