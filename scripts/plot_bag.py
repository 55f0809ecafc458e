#!/usr/bin/env python3
"""PNG plots of a closed-loop run, made from its bag (any bag scripts/record.py or run_demo wrote).

    bash scripts/env.sh python scripts/plot_bag.py out/demo/bag --out out/demo/plots

Writes ``image_plane.png``, ``world_path.png``, ``error.png`` and ``inputs.png``
(ibvs_ilqg_ros/tools/bag_plots.py says what each shows). The limits drawn (u_min/u_max,
acceleration limits, target, goal tolerance) come from the run's parameter files when the bag
has them beside it (``<bag>/../params/<node>.yaml``, as run_demo writes), else ``--params``
files, else the packages' defaults. A figure whose topic is absent is skipped with a note.
Needs matplotlib (a development dependency: requirements-dev.txt).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ibvs_ilqg_ros.tools.bag_io import load_run
from ibvs_ilqg_ros.tools.bag_plots import make_plots, plot_context
from ibvs_ilqg_ros.tools.orchestration import DEMO_NODES, node_params
from ibvs_ilqg_ros.tools.run_summary import Goal


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('bag', help='bag directory')
    ap.add_argument('--out', default=None, help='output folder (default: <bag>/../plots)')
    ap.add_argument('--namespace', default='', help='namespace the nodes ran in')
    ap.add_argument(
        '--params', action='append', default=[], metavar='FILE', help='params file(s) of the run'
    )
    ap.add_argument('--goal-px', type=float, default=1.0, help='goal: pixel error below (px)')
    ap.add_argument('--goal-deg', type=float, default=0.5, help='goal: heading error below (deg)')
    ap.add_argument('--hold', type=float, default=2.0, help='goal: held for (simulated s)')
    args = ap.parse_args(argv)
    bag = Path(args.bag)
    files = {s.name: [Path(p) for p in args.params] for s in DEMO_NODES}
    beside = bag.parent / 'params'
    if not args.params and beside.is_dir():  # run_demo's: one file per node, '/**' sections
        files = {s.name: [f] for s in DEMO_NODES if (f := beside / f'{s.name}.yaml').is_file()}
    params = {s.name: node_params(s, files.get(s.name, [])) for s in DEMO_NODES}
    used = sorted({str(f) for fs in files.values() for f in fs})
    source = ', '.join(used) or "the packages' defaults"
    ctx = plot_context(params, Goal(args.goal_px, args.goal_deg, args.hold), source)
    print(f'plot_bag: limits from {source}', file=sys.stderr)
    written = make_plots(load_run(bag, args.namespace), Path(args.out or bag.parent / 'plots'), ctx)
    for p in written:
        print(p)
    return 0 if written else 1


if __name__ == '__main__':
    sys.exit(main())
