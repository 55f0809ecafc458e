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
``<out>/plots`` from the bag (the bag is closed and the summary written whatever happened).

Exit codes: 0 the goal was reached and held (``converged: true``); 1 a node crashed or did
not start, or run_demo failed; 2 bad arguments or parameters; 3 the run ended (duration,
timeout, stall) without reaching the goal; 128 + N stopped by signal N (130: SIGINT).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.node_support.node_main import StopSignals
from ibvs_ilqg_ros.tools.bag_io import load_run
from ibvs_ilqg_ros.tools.bag_plots import make_plots, plot_context
from ibvs_ilqg_ros.tools.bag_recorder import STORAGES
from ibvs_ilqg_ros.tools.orchestration import (
    DEMO_NODES,
    ROBOT_CLOCK,
    SOURCE,
    START_ORDER,
    STOP_ORDER,
    Console,
    InProcess,
    Monitor,
    NodeProcess,
    node_params,
    parse_sets,
    ros_args,
    write_params,
)
from ibvs_ilqg_ros.tools.run_summary import Goal, summarize

# Exit codes (the module docstring and --help say the same).
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_NOT_REACHED = 3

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
    ap = argparse.ArgumentParser(
        description=__doc__.split('\n')[0],
        epilog='exit codes: 0 goal reached and held; 1 a node crashed or did not start; '
        '2 bad arguments or parameters; 3 goal not reached (duration, timeout or stall); '
        '128+N stopped by signal N',
    )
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
        '--robots',
        type=int,
        default=1,
        metavar='K',
        help='K > 1: a fleet, robot i in namespace ri (own sim, perception, controller, clock '
        '/ri/clock, frames ri/odom ...); one bag, a summary per robot and one for the fleet',
    )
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
    if not 1 <= args.robots <= 64:
        ap.error(f'--robots = {args.robots}: must be in [1, 64]')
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


@dataclass
class Robot:
    """One robot's nodes: a namespace ('' for the single robot), parameters, processes."""

    ns: str
    params: dict[str, dict]
    node_args: dict[str, list[str]]
    own_clock: bool  # a fleet's robot: its clock in its namespace (orchestration.ROBOT_CLOCK)
    monitor: Monitor | None = None
    procs: dict[str, NodeProcess] = field(default_factory=dict)

    def key(self, name: str) -> str:
        return f'{self.ns}/{name}' if self.ns else name


@dataclass
class Session:
    """What the phases of a run share: output, the robots, the ROS side."""

    args: argparse.Namespace
    out: Path
    goal: Goal
    console: Console
    sets: dict[str, dict]
    robots: list[Robot]
    stop: StopSignals
    context: Context | None = None
    monitor_node: Node | None = None
    executor: SingleThreadedExecutor | None = None
    inproc: InProcess | None = None
    wall_start: float = field(default_factory=time.monotonic)
    loop_start: float = math.nan

    @property
    def recorder(self):
        return self.robots[0].monitor.recorder

    def crashed(self) -> list[str]:
        procs = {r.key(n) for r in self.robots for n, p in r.procs.items() if p.crashed()}
        return sorted(procs | set(self.inproc.crashed() if self.inproc else ()))

    def interrupted(self) -> str:
        if self.crashed():
            return 'crash'
        if self.stop.received is not None:
            return f'signal {signal.Signals(self.stop.received).name}'
        return ''


def prepare(args: argparse.Namespace, stop: StopSignals) -> Session:
    """Parameters of every node of every robot merged and written to ``<out>/params``;
    ValueError/OSError on a bad ``--set`` or ``--params``. Removes the outputs of an earlier
    run in ``--out``."""
    specs = DEMO_NODES
    sets = parse_sets(args.set, specs)
    if args.robots > 1 and args.in_process:
        raise ValueError('--robots > 1 runs each node as its own process (no --in-process)')
    fleet = args.robots > 1
    out = Path(args.out)
    for name in OUTPUTS:  # a fresh run: only what this script writes is removed
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    robots = []
    for i in range(1, args.robots + 1):
        ns = '/'.join(x for x in (args.namespace.strip('/'), f'r{i}' if fleet else '') if x)
        params = {}
        for spec in specs:
            base = dict(RUN_DEFAULTS.get(spec.name, {}))
            if fleet and spec.name == SOURCE:
                base['frame_prefix'] = f'{ns}/'  # r1/odom, r1/base_link, ...
            params[spec.name] = node_params(
                spec, [Path(p) for p in args.params], sets.get(spec.name), base=base
            )
        sim_time = params[SOURCE].get('mode') != 'realtime'  # else simulated time everywhere
        folder = out / 'params' / (f'r{i}' if fleet else '')
        node_args = {
            spec.name: ros_args(
                write_params(folder / f'{spec.name}.yaml', params[spec.name]),
                use_sim_time=sim_time,
                namespace=ns,
                remaps=args.remap,
                own_clock=fleet,
            )
            for spec in specs
        }
        robots.append(Robot(ns, params, node_args, own_clock=fleet))
    goal = Goal(args.goal_px, args.goal_deg, args.hold)
    return Session(args, out, goal, Console(), sets, robots, stop)


def open_ros(s: Session) -> None:
    """This process's context, a monitor per robot (the first records the bag for all) and
    the executor's thread."""
    s.context = Context()
    rclpy.init(context=s.context, signal_handler_options=SignalHandlerOptions.NO)
    s.monitor_node = rclpy.create_node('run_demo', context=s.context)
    s.executor = SingleThreadedExecutor(context=s.context)
    s.executor.add_node(s.monitor_node)
    for i, robot in enumerate(s.robots):
        robot.monitor = Monitor(
            s.monitor_node,
            s.out / 'bag' if i == 0 else None,
            s.goal,
            storage=s.args.storage,
            namespace=robot.ns,
            exclude=s.args.exclude,
            cmd_stamped=bool(robot.params['controller_node'].get('cmd_vel_stamped', False)),
            clock_topic=ROBOT_CLOCK if robot.own_clock else conventions.CLOCK,
            record=[r.ns for r in s.robots],
        )
    s.console.line(f'[run_demo] recording every topic to {s.out / "bag"} ({s.args.storage})')
    s.inproc = InProcess(s.executor, s.console)
    s.inproc.start()  # the one executor (monitor, recorder, and the nodes with --in-process)


def start_nodes(s: Session) -> str:
    """Start the nodes one at a time, robot after robot, each up and matched by the recorder
    before the next.

    A lock-step simulator starts as soon as it sees an image subscriber (the recorder is one)
    and a cmd_vel publisher (the controller), while DDS matching between other processes may
    still be under way: first messages would be lost, to the bag or to a node (seen: up to a
    second of them on a loaded machine). So the simulator is frozen (SIGSTOP) while the last
    node starts and is matched by everyone, then let go. In one process there is no such
    race. Returns why the run ends here ('' when every node is up).
    """
    args = s.args
    order = sorted(DEMO_NODES, key=lambda n: START_ORDER.index(n.name))
    for robot in s.robots:
        held = None
        for spec in order:
            name = robot.key(spec.name)
            if spec is order[-1] and SOURCE in robot.procs:
                time.sleep(SETTLE_S)  # the other side of each match of the running nodes
                held = robot.procs[SOURCE]
                held.pause()
                s.console.line(
                    f'[run_demo] holding {robot.key(SOURCE)} (SIGSTOP) while {name} starts'
                )
            if args.in_process:
                s.inproc.add(spec, robot.node_args[spec.name], s.context)
                where = 'in this process'
            else:
                logs = s.out / 'logs' / robot.ns if robot.own_clock else s.out / 'logs'
                robot.procs[spec.name] = NodeProcess(
                    spec, robot.node_args[spec.name], logs, s.console
                )
                where = f'pid {robot.procs[spec.name].pid}'
            s.console.line(f'[run_demo] started {name} ({where})')
            deadline = time.monotonic() + args.startup_timeout
            while not (reason := s.interrupted()):
                missing = robot.monitor.nodes_missing([spec.name], robot.ns)
                if not missing and s.recorder.caught_up():
                    break
                if time.monotonic() > deadline:
                    return f'start-up timeout: {name} not up after {args.startup_timeout} s'
                time.sleep(0.02)
            if reason:
                return reason
        if held is not None:
            time.sleep(SETTLE_S)
            held.resume()
    names = ', '.join(r.key(n.name) for r in s.robots for n in DEMO_NODES)
    s.console.line(f'[run_demo] all nodes up: {names}')
    s.loop_start = time.monotonic()
    return ''


def follow(s: Session) -> str:
    """Until every robot holds its goal, the duration or a timeout passes, or a signal or a
    crash; returns why."""
    args = s.args
    monitors = [r.monitor for r in s.robots]
    last_status = 0.0
    period = 0.25 if s.console.tty else 2.0
    while True:
        time.sleep(0.02)
        if reason := s.interrupted():
            return reason
        if all(m.held for m in monitors) and not args.no_stop_at_goal:
            return 'goal reached and held' + (' by every robot' if len(monitors) > 1 else '')
        if min(m.sim_elapsed for m in monitors) >= args.duration:
            return f'--duration {args.duration} s of simulated time'
        if time.monotonic() - s.wall_start > args.timeout:
            return f'--timeout {args.timeout} s of wall time'
        silent = [
            m.namespace or 'the controller' for m in monitors if m.silent_s() > args.stall_timeout
        ]
        if silent:
            return (
                f'no ibvs/error for {args.stall_timeout} s of wall time from '
                f'{", ".join(silent)} (feature lost? see the logs)'
            )
        if time.monotonic() - last_status >= period:
            last_status = time.monotonic()
            s.console.status(progress(s))


def progress(s: Session) -> str:
    if len(s.robots) == 1:
        return s.robots[0].monitor.progress()
    return '  '.join(r.monitor.brief() for r in s.robots)


def stop_nodes(s: Session) -> dict[str, int]:
    """Stop the loops, then the nodes, source first; close the bag and the context.

    The last node started (the controller) is frozen first, so a lock-step simulator waits for
    its answer and what is in flight reaches the recorder while its publishers still live (a
    message not yet delivered when its publisher exits is lost: seen for the last /clock
    messages). Then the simulator: once the data stops flowing the other nodes are idle and
    stop cleanly (a node signalled in a callback may not). Returns each node's exit code.
    """
    nodes_exit = {}
    answering = [r.procs.get(START_ORDER[-1]) for r in s.robots]
    paused = [p for p in answering if p is not None and p.poll() is None]
    for p in paused:
        p.pause()
    if paused:
        time.sleep(DRAIN_S)
    for robot in s.robots:
        for name in sorted(robot.procs, key=STOP_ORDER.index):
            proc = robot.procs[name]
            if proc in paused:
                proc.resume()
                time.sleep(0.3)  # its backlog, with nobody to answer
            nodes_exit[robot.key(name)] = proc.wait_stopped(s.args.grace)
            time.sleep(0.2)
    order = [r.key(n.name) for r in s.robots for n in DEMO_NODES]
    nodes_exit = {k: nodes_exit[k] for k in order if k in nodes_exit}
    if s.inproc is not None:
        s.inproc.join()
        nodes_exit.update(s.inproc.stop())
    if s.robots[0].monitor is not None and s.recorder is not None:
        s.recorder.close()
    if s.executor is not None:
        s.executor.shutdown()
    if s.monitor_node is not None:
        s.monitor_node.destroy_node()
    if s.context is not None:
        rclpy.try_shutdown(context=s.context)
    return nodes_exit


def robot_summary(
    s: Session, robot: Robot, reason: str, dead: list[str], nodes_exit: dict[str, int]
) -> dict:
    """One robot's summary.json (msg_conventions.md) and plots, from the bag."""
    args, out = s.args, s.out
    wall = time.monotonic() - s.wall_start
    clock = ROBOT_CLOCK if robot.own_clock else conventions.CLOCK
    run_data = load_run(out / 'bag', robot.ns, clock)
    own_exit = {
        n.name: nodes_exit[robot.key(n.name)] for n in DEMO_NODES if robot.key(n.name) in nodes_exit
    }
    summary = summarize(
        run_data, s.goal, wall_time_s=wall, nodes_exit=own_exit, bag='bag', namespace=robot.ns
    )
    ctl = robot.params['controller_node']
    lo, hi = np.asarray(ctl['u_min'], dtype=float), np.asarray(ctl['u_max'], dtype=float)
    cmd = run_data.cmd[:, 1:]
    summary.update(
        {
            'mode': 'in-process' if args.in_process else 'processes',
            'stop_reason': reason,
            'crashed': [d for d in dead if d in {robot.key(n.name) for n in DEMO_NODES}],
            'loop_wall_time_s': time.monotonic() - s.loop_start,  # all nodes up to the end
            'cmd_within_bounds': bool(np.all((cmd >= lo - 1e-9) & (cmd <= hi + 1e-9))),
            'u_bounds': [lo.tolist(), hi.tolist()],
            'overrides': {
                n.name: {**RUN_DEFAULTS.get(n.name, {}), **s.sets.get(n.name, {})}
                for n in DEMO_NODES
            },
            'params_files': list(args.params),
        }
    )
    if robot.own_clock:
        summary['namespace'] = robot.ns
        summary['frame_prefix'] = robot.params[SOURCE].get('frame_prefix', '')
    if not args.no_plots:
        plots = out / 'plots' / (robot.ns if robot.own_clock else '')
        try:
            make_plots(run_data, plots, plot_context(robot.params, s.goal))
        except ImportError as e:
            s.console.line(f'[run_demo] no plots ({e})')
    return summary


def verdict_line(summary: dict, label: str = '') -> str:
    epx, epy = summary['final_error_px']
    held = summary['goal_held']
    at_goal = (
        f'goal held at step {held["step"]}: ({held["error_px"][0]:.7f}, '
        f'{held["error_px"][1]:.7f}) px {held["error_deg"]:.7f} deg  '
        if held
        else ''
    )
    return (
        f'[run_demo] {label}converged: {str(summary["converged"]).lower()}  '
        f'sim {summary["sim_time_s"]:.2f} s  steps {summary["steps"]}  '
        f'{at_goal}final error ({epx:.3f}, {epy:.3f}) px {summary["final_error_deg"]:.3f} deg'
    )


def report(s: Session, reason: str, dead: list[str], nodes_exit: dict[str, int]) -> dict:
    """summary.json (for a fleet: one per robot and one for the fleet) and the plots, from
    the bag; the verdict on the console. Returns {'converged': every robot's}."""
    for name in dead:
        s.console.line(f'[run_demo] {name} crashed (exit code {nodes_exit.get(name)})')
    summaries = {r.ns: robot_summary(s, r, reason, dead, nodes_exit) for r in s.robots}
    wall = time.monotonic() - s.wall_start
    if len(s.robots) == 1:
        (summary,) = summaries.values()
        s.console.line(verdict_line(summary) + f'  wall {wall:.1f} s -> {s.out / "summary.json"}')
    else:
        for ns, one in summaries.items():
            s.console.line(verdict_line(one, f'{ns} '))
        px = [float(np.hypot(*x['final_error_px'])) for x in summaries.values()]
        summary = {
            'fleet': {
                'robots': len(s.robots),
                'converged': all(x['converged'] for x in summaries.values()),
                'robots_converged': sum(x['converged'] for x in summaries.values()),
                'worst_final_error_px': max(px),
                'worst_final_error_deg': max(x['final_error_deg'] for x in summaries.values()),
                'latency_ms_median_worst': max(
                    x['latency_ms']['median'] for x in summaries.values()
                ),
                'wall_time_s': wall,
                'loop_wall_time_s': time.monotonic() - s.loop_start,
                'stop_reason': reason,
                'crashed': dead,
                'nodes_exit': nodes_exit,
            },
            'robots': summaries,
        }
        f = summary['fleet']
        s.console.line(
            f'[run_demo] fleet: {f["robots_converged"]}/{f["robots"]} converged, worst final '
            f'error {f["worst_final_error_px"]:.3f} px {f["worst_final_error_deg"]:.3f} deg, '
            f'wall {wall:.1f} s -> {s.out / "summary.json"}'
        )
        summary['converged'] = f['converged']
    (s.out / 'summary.json').write_text(json.dumps(_json_safe(summary), indent=2) + '\n')
    return summary


def exit_code(s: Session, summary: dict, reason: str, failed: bool, dead: list[str]) -> int:
    """The documented exit code (EXIT_* above), with the reason on the console."""
    if dead:
        s.console.line(f'[run_demo] FAILED: crashed node(s): {", ".join(dead)}')
        return EXIT_FAILED
    if failed:
        s.console.line(f'[run_demo] FAILED: {reason}')
        return EXIT_FAILED
    if s.stop.received is not None:
        return 128 + s.stop.received
    if not summary['converged']:
        s.console.line(f'[run_demo] goal not reached ({reason})')
        return EXIT_NOT_REACHED
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    """One run in its phases: prepare, start the nodes, follow the loop, stop, report."""
    with StopSignals() as stop:
        try:
            s = prepare(args, stop)
        except (ValueError, OSError) as e:
            print(f'run_demo: {e}', file=sys.stderr)
            return EXIT_USAGE
        failed = False
        try:  # a bug here must not leave the nodes running or the bag open
            open_ros(s)
            reason = start_nodes(s)
            failed = reason.startswith('start-up timeout')
            if not reason:
                reason = follow(s)
        except Exception:
            s.console.line(traceback.format_exc())
            reason, failed = 'run_demo error (traceback above)', True
        if s.robots[0].monitor is not None:
            s.console.status(progress(s))
        s.console.end_status()
        s.console.line(f'[run_demo] stopping: {reason}')
        dead = s.crashed()  # before the stop: a node that exits when asked has not crashed
        nodes_exit = stop_nodes(s)
    dead = sorted(set(dead) | set(s.inproc.crashed() if s.inproc else ()))
    summary = report(s, reason, dead, nodes_exit)
    return exit_code(s, summary, reason, failed, dead)


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
