#!/usr/bin/env python3
"""The closed loop end to end: simulator, perception and controller, recorded, summarised, plotted.

    bash scripts/env.sh python scripts/run_demo.py                 # the paper's scenario
    bash scripts/env.sh python scripts/run_demo.py --in-process    # one process, one executor
    bash scripts/env.sh python scripts/run_demo.py --set controller_node.N=30 --duration 20

Starts ``sim_node``, ``perception_node`` and ``controller_node`` (separate processes by default,
as launch would) with parameters from each package's ``config/*.yaml``, ``--params`` files and
``--set node.param=value``; waits until every node is up; records every topic to ``<out>/bag``;
runs until the goal is reached and held, or ``--duration`` simulated seconds; stops the nodes
(SIGINT, then SIGTERM, then SIGKILL); writes ``<out>/summary.json`` and the plots in
``<out>/plots`` from the bag. Exits 1 naming the node when one crashed (the bag is closed
and the summary written all the same), 0 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import signal
import sys
import threading
import time
import traceback
from pathlib import Path
from types import TracebackType

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from ibvs_ilqg_ros.tools.bag_io import load_run
from ibvs_ilqg_ros.tools.bag_recorder import STORAGES
from ibvs_ilqg_ros.tools.orchestration import (
    DEMO_NODES,
    SOURCE,
    START_ORDER,
    STOP_ORDER,
    Console,
    Monitor,
    NodeProcess,
    NodeSpec,
    create_in_process,
    node_params,
    parse_sets,
    ros_args,
    write_params,
)
from ibvs_ilqg_ros.tools.run_summary import Goal, summarize

OUTPUTS = ('bag', 'logs', 'params', 'plots', 'summary.json')
# What the demo changes from the packages' defaults (before --params and --set):
# - lock-step simulated time, so the run is reproducible and independent of the machine's speed;
# - (the controller's robust mode is its package default: the paper's controller
#   reaches the target only by letting the feature leave the 640 x 480 image (docs/spec.md §6),
#   where a camera loses it: `--set controller_node.mode=paper` shows that run);
# - the controller waits up to 1 s of wall time (not 0.1) for the odometry of each image's
#   step: on a loaded machine a miss means a step solved with the previous heading, i.e. a
#   different run. Waiting costs nothing in lock-step.
RUN_DEFAULTS = {
    'sim_node': {'mode': 'lockstep'},
    'controller_node': {'sync_timeout': 1.0},
}
SETTLE_S = 0.5  # wall s for DDS matching to settle on both sides
DRAIN_S = 0.5  # wall s for the messages in flight to reach the recorder at the end


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--out', default='out/demo', help='output folder (default: out/demo)')
    ap.add_argument(
        '--in-process', action='store_true', help='run the nodes in this process with one executor'
    )
    ap.add_argument(
        '--params',
        action='append',
        default=[],
        metavar='FILE',
        help='params file(s) (<node_name>: ros__parameters: ...), applied in order',
    )
    ap.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='NODE.PARAM=VALUE',
        help='one parameter, value read as YAML (e.g. controller_node.N=30)',
    )
    ap.add_argument('--namespace', default='', help='namespace of every node')
    ap.add_argument(
        '--remap',
        action='append',
        default=[],
        metavar='FROM:=TO',
        help='a remapping given to every node',
    )
    ap.add_argument(
        '--duration',
        type=float,
        default=120.0,
        help='stop after this many simulated seconds (default 120)',
    )
    ap.add_argument(
        '--timeout',
        type=float,
        default=900.0,
        help='stop after this many wall seconds whatever happens (default 900)',
    )
    ap.add_argument(
        '--startup-timeout',
        type=float,
        default=60.0,
        help='wall seconds for every node to appear (default 60)',
    )
    ap.add_argument('--goal-px', type=float, default=1.0, help='goal: pixel error below (px)')
    ap.add_argument('--goal-deg', type=float, default=0.5, help='goal: heading error below (deg)')
    ap.add_argument(
        '--hold',
        type=float,
        default=2.0,
        help='goal: held for this many simulated seconds (default 2)',
    )
    ap.add_argument(
        '--no-stop-at-goal',
        action='store_true',
        help='run the whole --duration even after the goal is held',
    )
    ap.add_argument('--storage', choices=tuple(STORAGES), default='mcap')
    ap.add_argument(
        '--exclude',
        nargs='+',
        default=[],
        metavar='TOPIC',
        help='topics not to record (default: record every topic)',
    )
    ap.add_argument(
        '--stall-timeout',
        type=float,
        default=15.0,
        help='stop when the controller has been silent for this many wall seconds '
        '(e.g. the feature left the image; default 15)',
    )
    ap.add_argument(
        '--grace',
        type=float,
        default=5.0,
        help='wall seconds between SIGINT and SIGTERM at shutdown (default 5)',
    )
    ap.add_argument('--no-plots', action='store_true', help='skip the plots')
    args = ap.parse_args(argv)
    for name in ('duration', 'timeout', 'startup_timeout', 'stall_timeout', 'grace'):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            ap.error(f'--{name.replace("_", "-")} = {v}: must be a finite number > 0')
    try:
        Goal(args.goal_px, args.goal_deg, args.hold)
    except ValueError as e:
        ap.error(str(e))
    return args


def _json_safe(x):
    """NaN and infinity are not JSON: null instead."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


class InProcess:
    """The nodes in this process on the monitor's executor; an exception names its node."""

    def __init__(self, executor: SingleThreadedExecutor, console: Console) -> None:
        self.executor = executor
        self.console = console
        self.nodes: dict[str, Node] = {}
        self.failed: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name='executor', daemon=True)

    def add(self, spec: NodeSpec, args: list[str], context: Context) -> None:
        try:
            node = create_in_process(spec, args, context)
        except (Exception, SystemExit) as e:
            self.console.line(f'[{spec.name}] failed to start: {e}')
            self.failed[spec.name] = 2
            return
        self.nodes[spec.name] = node
        self.executor.add_node(node)

    def start(self) -> None:
        self._thread.start()

    def _culprit(self, tb: TracebackType | None) -> str:
        name = 'run_demo'
        while tb is not None:
            owner = tb.tb_frame.f_locals.get('self')
            for n, node in self.nodes.items():
                if owner is node:
                    name = n
            tb = tb.tb_next
        return name

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as e:
                name = self._culprit(e.__traceback__)
                self.console.line(f'[{name}] crashed: {e!r}\n{traceback.format_exc()}')
                self.failed.setdefault(name, 1)

    def crashed(self) -> list[str]:
        return sorted(self.failed)

    def stop(self) -> dict[str, int]:
        """Destroy the nodes; exit code 0, or 1 for a node that raised (2: did not start)."""
        codes = {}
        for name, node in self.nodes.items():
            self.executor.remove_node(node)
            try:
                node.destroy_node()
            except Exception as e:
                self.console.line(f'[{name}] destroy_node raised {e!r}')
                self.failed.setdefault(name, 1)
            codes[name] = self.failed.get(name, 0)
        for name, code in self.failed.items():
            codes.setdefault(name, code)
        return codes

    def join(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)


def run(args: argparse.Namespace) -> int:
    console = Console()
    out = Path(args.out)
    goal = Goal(args.goal_px, args.goal_deg, args.hold)
    specs = DEMO_NODES
    try:
        sets = parse_sets(args.set, specs)
        params = {
            s.name: node_params(
                s, [Path(p) for p in args.params], sets.get(s.name), base=RUN_DEFAULTS.get(s.name)
            )
            for s in specs
        }
    except (ValueError, OSError) as e:
        print(f'run_demo: {e}', file=sys.stderr)
        return 2
    # Simulated time everywhere unless the simulator runs on the wall clock.
    sim_time = params['sim_node'].get('mode') != 'realtime'
    for name in OUTPUTS:  # a fresh run: only what this script writes is removed
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    node_args = {
        s.name: ros_args(
            write_params(out / 'params' / f'{s.name}.yaml', params[s.name]),
            use_sim_time=sim_time,
            namespace=args.namespace,
            remaps=args.remap,
        )
        for s in specs
    }

    stop = {'signal': None}

    def on_signal(signum: int, _frame: object) -> None:
        stop['signal'] = signum

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    monitor_node = rclpy.create_node('run_demo', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(monitor_node)
    monitor = Monitor(
        monitor_node,
        out / 'bag',
        goal,
        storage=args.storage,
        namespace=args.namespace,
        exclude=args.exclude,
    )
    console.line(f'[run_demo] recording every topic to {out / "bag"} ({args.storage})')

    wall_start = time.monotonic()
    procs: dict[str, NodeProcess] = {}
    inproc = InProcess(executor, console)
    inproc.start()  # the one executor (monitor, recorder, and the nodes with --in-process)

    def crashed() -> list[str]:
        return sorted({n for n, p in procs.items() if p.crashed()} | set(inproc.crashed()))

    def interrupted() -> str:
        if crashed():
            return 'crash'
        if stop['signal'] is not None:
            return f'signal {signal.Signals(stop["signal"]).name}'
        return ''

    # One node at a time, each up and its topics matched by the recorder before the next. A
    # lock-step simulator starts as soon as it sees an image subscriber (the recorder is one)
    # and a cmd_vel publisher (the controller), while DDS matching between other processes may
    # still be under way: first messages would be lost, to the bag or to a node (seen: up to
    # a second of them on a loaded machine). So the simulator is frozen (SIGSTOP) while the
    # last node starts and is matched by everyone, then let go. In one process there is no
    # such race.
    reason = ''
    run_failed = False
    loop_start = math.nan
    try:
        held = None
        order = sorted(specs, key=lambda s: START_ORDER.index(s.name))
        for s in order:
            if s is order[-1] and SOURCE in procs:
                time.sleep(SETTLE_S)  # the other side of each match of the running nodes
                held = procs[SOURCE]
                held.pause()
                console.line(f'[run_demo] holding {SOURCE} (SIGSTOP) while {s.name} starts')
            if args.in_process:
                inproc.add(s, node_args[s.name], context)
                where = 'in this process'
            else:
                procs[s.name] = NodeProcess(s, node_args[s.name], out / 'logs', console)
                where = f'pid {procs[s.name].pid}'
            console.line(f'[run_demo] started {s.name} ({where})')
            deadline = time.monotonic() + args.startup_timeout
            while not (reason := interrupted()):
                missing = monitor.nodes_missing([s.name], args.namespace)
                if not missing and monitor.recorder.caught_up():
                    break
                if time.monotonic() > deadline:
                    reason = f'start-up timeout: {s.name} not up after {args.startup_timeout} s'
                    run_failed = True
                    break
                time.sleep(0.02)
            if reason:
                break
        if not reason:
            if held is not None:
                time.sleep(SETTLE_S)
                held.resume()
            console.line('[run_demo] all nodes up: ' + ', '.join(s.name for s in specs))
            loop_start = time.monotonic()

        last_status = 0.0
        period = 0.25 if console.tty else 2.0
        while not reason:
            time.sleep(0.02)
            if reason := interrupted():
                break
            if monitor.held and not args.no_stop_at_goal:
                reason = 'goal reached and held'
            elif monitor.sim_elapsed >= args.duration:
                reason = f'--duration {args.duration} s of simulated time'
            elif time.monotonic() - wall_start > args.timeout:
                reason = f'--timeout {args.timeout} s of wall time'
            elif monitor.silent_s() > args.stall_timeout:
                reason = (
                    f'no ibvs/error for {args.stall_timeout} s of wall time (feature lost? '
                    'see the logs)'
                )
            if time.monotonic() - last_status >= period:
                last_status = time.monotonic()
                console.status(monitor.progress())
    except Exception:  # a bug here must not leave the nodes running or the bag open
        console.line(traceback.format_exc())
        reason = 'run_demo error (traceback above)'
        run_failed = True
    console.status(monitor.progress())
    console.end_status()
    console.line(f'[run_demo] stopping: {reason}')
    dead = crashed()  # before the stop: a node that exits when asked has not crashed
    loop_wall = time.monotonic() - loop_start  # all nodes up to the end of the run

    # Stop the loop before the nodes: the last node started (the controller) is frozen, so a
    # lock-step simulator waits for its answer and what is in flight reaches the recorder while
    # its publishers still live (a message not yet delivered when its publisher exits is lost:
    # seen for the last /clock messages). Then the simulator first: once the data stops flowing
    # the other nodes are idle and stop cleanly (a node signalled in a callback may not).
    nodes_exit = {}
    answering = procs.get(START_ORDER[-1])
    if answering is not None and answering.poll() is None:
        answering.pause()
        time.sleep(DRAIN_S)
    for name in sorted(procs, key=STOP_ORDER.index):
        if procs[name] is answering:
            answering.resume()
            time.sleep(0.3)  # its backlog, with nobody to answer
        nodes_exit[name] = procs[name].wait_stopped(args.grace)
        time.sleep(0.2)
    nodes_exit = {s.name: nodes_exit[s.name] for s in specs if s.name in nodes_exit}
    inproc.join()
    nodes_exit.update(inproc.stop())
    wall = time.monotonic() - wall_start
    monitor.recorder.close()
    executor.shutdown()
    monitor_node.destroy_node()
    rclpy.try_shutdown(context=context)

    dead = sorted(set(dead) | set(inproc.crashed()))
    for name in dead:
        console.line(f'[run_demo] {name} crashed (exit code {nodes_exit.get(name)})')
    run_data = load_run(out / 'bag', args.namespace)
    summary = summarize(
        run_data, goal, wall_time_s=wall, nodes_exit=nodes_exit, bag='bag', namespace=args.namespace
    )
    ctl = params['controller_node']
    lo, hi = np.asarray(ctl['u_min'], dtype=float), np.asarray(ctl['u_max'], dtype=float)
    cmd = run_data.cmd[:, 1:]
    summary.update(
        {
            'mode': 'in-process' if args.in_process else 'processes',
            'stop_reason': reason,
            'crashed': dead,
            'loop_wall_time_s': loop_wall,
            'cmd_within_bounds': bool(np.all((cmd >= lo - 1e-9) & (cmd <= hi + 1e-9))),
            'u_bounds': [lo.tolist(), hi.tolist()],
            'overrides': {
                s.name: {**RUN_DEFAULTS.get(s.name, {}), **sets.get(s.name, {})} for s in specs
            },
            'params_files': list(args.params),
        }
    )
    (out / 'summary.json').write_text(json.dumps(_json_safe(summary), indent=2) + '\n')
    if not args.no_plots:
        try:
            from plot_bag import make_plots  # scripts/ is on sys.path when run as a script

            make_plots(run_data, out / 'plots')
        except ImportError as e:
            console.line(f'[run_demo] no plots ({e})')
    epx, epy = summary['final_error_px']
    console.line(
        f'[run_demo] converged: {str(summary["converged"]).lower()}  '
        f'sim {summary["sim_time_s"]:.2f} s  wall {wall:.1f} s  steps {summary["steps"]}  '
        f'final error ({epx:.3f}, {epy:.3f}) px {summary["final_error_deg"]:.3f} deg  '
        f'-> {out / "summary.json"}'
    )
    if dead:
        console.line(f'[run_demo] FAILED: crashed node(s): {", ".join(dead)}')
        return 1
    if run_failed:
        console.line(f'[run_demo] FAILED: {reason}')
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
