#!/usr/bin/env python3
"""Pipeline figures of the whole ROS system: latency, real-time factor, losses, CPU.

    bash scripts/env.sh python scripts/bench_pipeline.py --json out/bench_pipeline.json
    bash scripts/env.sh python scripts/bench_pipeline.py --quick          # a short smoke run

Runs ``sim_node``, ``perception_node`` and ``controller_node`` (parameters from their
``config/*.yaml``, started as ``scripts/run_demo.py`` does, through ``orchestration``) once with
one process per node and once in this process on one executor (``orchestration.InProcess``), and a
probe node (its own executor thread) that timestamps what it hears:

- *stream run*: the simulator on the wall clock (``mode: realtime``) at ``--rate`` Hz (30, a
  camera's rate) for ``--frames`` frames. Latency = arrival of the ``cmd_vel`` that answers a
  frame minus that frame's stamp (the stamp is taken when the simulator steps, before it renders
  and publishes the image; the answer is paired through the stamp ``ibvs/error`` carries), so
  it spans rendering, image transport, perception, control and ``cmd_vel`` transport. Lost =
  frames (``sim/ground_truth``, same stamp as the image) with no feature, and with no answer.
  CPU = user + system time of each node process over the window / answered frames.
- *lock-step run*: ``mode: lockstep`` (one step per answered image, T = 1/rate of the config,
  0.15 s): real-time factor = simulated seconds / wall seconds over ``--sim-seconds``.

The controller keeps solving at the goal (``stop_at_goal: false``) so that every frame costs a
solve. Prints the figures, writes ``--json FILE`` and regenerates the pipeline section of
``docs/benchmarks.md``. Timing on a shared 2-core machine is noisy: the load is reported.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped, Twist
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.tools.bench_report import (
    finite_or_null,
    machine_info,
    section_head,
    write_section,
)
from ibvs_ilqg_ros.tools.orchestration import (
    DEMO_NODES,
    Console,
    InProcess,
    NodeProcess,
    node_params,
    ros_args,
    write_params,
)

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / 'docs' / 'benchmarks.md'
CLK_TCK = os.sysconf('SC_CLK_TCK')
WARMUP_FRAMES = 30  # frames after the first answer left out (start-up transients)
APPROACH_S = 30.0  # the first seconds of the window, reported apart (the robot still moving)
LATENCY_MARGIN_MS = 5.0  # target: latency p99 at most the solve p99 plus this


def stamp_ns(msg_stamp) -> int:
    return int(msg_stamp.sec) * 1_000_000_000 + int(msg_stamp.nanosec)


class Probe:
    """Timestamps of frames, features, commands, answers and clock, as this process hears them."""

    def __init__(self, node) -> None:
        self.node = node
        self.lock = threading.Lock()
        self.frames: dict[int, int] = {}  # frame stamp -> wall arrival (ns)
        self.features: dict[int, int] = {}  # feature stamp -> wall arrival (ns)
        # answers: (stamp_s as sent, a float, cmd_vel arrival ns, solve ms); matched to frames
        # afterwards (a float of seconds since 1970 keeps the stamp to ~0.2 us, not to 1 ns)
        self.answers: list[tuple[float, int, float]] = []
        self.cmd_count = 0
        self.clock: list[tuple[int, int]] = []  # (sim ns, wall ns)
        self._cmd_wall: int | None = None  # latest cmd_vel not yet paired with an answer
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(PointStamped, conventions.GROUND_TRUTH, self._on_frame, qos)
        node.create_subscription(PointStamped, conventions.FEATURE, self._on_feature, qos)
        node.create_subscription(Twist, conventions.CMD_VEL, self._on_cmd, qos)
        node.create_subscription(Float64MultiArray, conventions.ERROR, self._on_error, qos)
        node.create_subscription(Clock, conventions.CLOCK, self._on_clock, qos)

    def _on_frame(self, msg: PointStamped) -> None:
        t = time.time_ns()
        with self.lock:
            self.frames[stamp_ns(msg.header.stamp)] = t

    def _on_feature(self, msg: PointStamped) -> None:
        t = time.time_ns()
        with self.lock:
            self.features[stamp_ns(msg.header.stamp)] = t

    def _on_cmd(self, msg: Twist) -> None:
        t = time.time_ns()
        with self.lock:
            self.cmd_count += 1
            self._cmd_wall = t

    def _on_error(self, msg: Float64MultiArray) -> None:
        """The answer to the frame with this stamp: cmd_vel is published just before it."""
        t = time.time_ns()
        d = list(msg.data)
        if len(d) < len(conventions.ERROR_FIELDS):
            return
        row = dict(zip(conventions.ERROR_FIELDS, d, strict=False))
        with self.lock:
            cmd = self._cmd_wall
            # a cmd_vel older than this frame answered an earlier one (this answer's cmd_vel is
            # still on its way): the answer's own arrival stands in for it
            if cmd is None or cmd < row['stamp_s'] * 1e9:
                cmd = t
            self._cmd_wall = None
            self.answers.append((float(row['stamp_s']), cmd, float(row['solve_ms'])))

    def _on_clock(self, msg: Clock) -> None:
        t = time.time_ns()
        with self.lock:
            self.clock.append((stamp_ns(msg.clock), t))

    def n_answers(self) -> int:
        with self.lock:
            return len(self.answers)

    def n_frames(self) -> int:
        with self.lock:
            return len(self.frames)

    def matched_answers(self, tol_s: float = 2e-5) -> dict[int, tuple[int, float]]:
        """Frame stamp (ns) -> (first answering cmd_vel arrival ns, solve ms)."""
        with self.lock:
            frames = np.array(sorted(self.frames), dtype=np.int64)
            answers = list(self.answers)
        out: dict[int, tuple[int, float]] = {}
        if frames.size == 0:
            return out
        secs = frames * 1e-9
        for stamp_s, cmd, solve in answers:
            i = int(np.searchsorted(secs, stamp_s))
            best = min(
                (j for j in (i - 1, i) if 0 <= j < len(secs)), key=lambda j: abs(secs[j] - stamp_s)
            )
            if abs(secs[best] - stamp_s) <= tol_s:
                out.setdefault(int(frames[best]), (cmd, solve))
        return out


def nodes_missing(node, names: list[str]) -> list[str]:
    present = {n for n, ns in node.get_node_names_and_namespaces() if ns == '/'}
    return [n for n in names if n not in present]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (s), from /proc."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


class System:
    """The three nodes, as processes or in this process, plus the probe."""

    def __init__(
        self, out: Path, in_process: bool, overrides: dict[str, dict], console: Console
    ) -> None:
        self.in_process = in_process
        self.console = console
        sim_time = overrides.get('sim_node', {}).get('mode', 'realtime') != 'realtime'
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.probe_node = rclpy.create_node('bench_pipeline_probe', context=self.context)
        self.probe = Probe(self.probe_node)
        self.probe_exec = SingleThreadedExecutor(context=self.context)
        self.probe_exec.add_node(self.probe_node)
        self._stop = threading.Event()
        self._probe_thread = threading.Thread(target=self._spin_probe, daemon=True)
        self._probe_thread.start()
        self.procs: dict[str, NodeProcess] = {}
        self.inproc: InProcess | None = None
        if in_process:
            self.node_exec = SingleThreadedExecutor(context=self.context)
            self.inproc = InProcess(self.node_exec, console)
            self.inproc.start()
        for spec in DEMO_NODES:
            params = node_params(spec, sets=overrides.get(spec.name))
            args = ros_args(
                write_params(out / 'params' / f'{spec.name}.yaml', params), use_sim_time=sim_time
            )
            if in_process:
                assert self.inproc is not None
                self.inproc.add(spec, args, self.context)
            else:
                self.procs[spec.name] = NodeProcess(spec, args, out / 'logs', console)
            deadline = time.monotonic() + 60.0
            while nodes_missing(self.probe_node, [spec.name]):
                if time.monotonic() > deadline or self.crashed():
                    raise RuntimeError(f'{spec.name} did not come up: {self.crashed()}')
                time.sleep(0.05)

    def _spin_probe(self) -> None:
        while not self._stop.is_set():
            self.probe_exec.spin_once(timeout_sec=0.05)

    def crashed(self) -> list[str]:
        out = [n for n, p in self.procs.items() if p.crashed()]
        return out + (self.inproc.crashed() if self.inproc is not None else [])

    def cpu(self) -> dict[str, float]:
        """CPU seconds per node (processes) or of this whole process (in-process)."""
        if self.in_process:
            return {'process': time.process_time()}
        return {n: cpu_seconds(p.pid) for n, p in self.procs.items()}

    def stop(self) -> None:
        for p in self.procs.values():
            p.wait_stopped(5.0)
            time.sleep(0.2)
        if self.inproc is not None:
            self.inproc.join()
            self.inproc.stop()
            self.node_exec.shutdown()
        self._stop.set()
        self._probe_thread.join(timeout=2.0)
        self.probe_exec.shutdown()
        self.probe_node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def wait_until(cond, timeout_s: float, what: str, system: System) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if system.crashed():
            raise RuntimeError(f'crashed while waiting for {what}: {system.crashed()}')
        if time.monotonic() > end:
            raise RuntimeError(f'timeout ({timeout_s:.0f} s) waiting for {what}')
        time.sleep(0.01)


def controller_overrides(mode: str) -> dict:
    """Keep solving at the goal; the controller's ``mode`` when the node has that parameter."""
    spec = next(s for s in DEMO_NODES if s.name == 'controller_node')
    out: dict = {'stop_at_goal': False}
    if mode and 'mode' in node_params(spec):
        out['mode'] = mode
    return out


def stream_run(
    out: Path, in_process: bool, rate: float, frames: int, console: Console, ctrl: dict
) -> dict:
    """The camera-rate run on the wall clock: latency, losses, CPU per step."""
    overrides = {'sim_node': {'mode': 'realtime', 'rate': rate}, 'controller_node': ctrl}
    system = System(out, in_process, overrides, console)
    pr = system.probe
    try:
        wait_until(lambda: pr.n_answers() > 0, 60.0, 'the first cmd_vel', system)
        n0 = pr.n_frames() + WARMUP_FRAMES
        wait_until(lambda: pr.n_frames() >= n0, 60.0, 'warm-up frames', system)
        with pr.lock:
            t_start = max(pr.frames)  # the window opens after this frame
        cpu0, w0 = system.cpu(), time.monotonic()
        n_end = n0 + frames
        deadline = w0 + 3.0 * frames / rate + 60.0  # the frames stop if the robot loses them
        last = 0.0
        while pr.n_frames() < n_end and time.monotonic() < deadline:
            if system.crashed():
                raise RuntimeError(f'crashed: {system.crashed()}')
            if time.monotonic() - last > 5.0:
                last = time.monotonic()
                console.status(
                    f'[bench_pipeline] {"in-process" if in_process else "processes"}'
                    f' stream: {pr.n_frames() - n0}/{frames} frames'
                )
            time.sleep(0.05)
        cpu1, w1 = system.cpu(), time.monotonic()
        with pr.lock:
            t_end = max(pr.frames)
        time.sleep(1.0)  # let the last answers arrive
        console.end_status()
    finally:
        system.stop()
    answers = pr.matched_answers()
    with pr.lock:
        window = sorted(s for s in pr.frames if t_start < s <= t_end)
        answered = [s for s in window if s in answers]
        featured = [s for s in window if s in pr.features]
        lat = [(answers[s][0] - s) * 1e-6 for s in answered]
        probe_delay = [(pr.frames[s] - s) * 1e-6 for s in window]
        to_feature = [(pr.features[s] - s) * 1e-6 for s in featured]
        solve = [answers[s][1] for s in answered]
    steps = max(len(answered), 1)
    cpu = {n: 1e3 * (cpu1[n] - cpu0[n]) / steps for n in cpu0}
    lat_ms, solve_ms = _lat_stats(lat), _lat_stats(solve)
    return {
        'mode': 'in-process' if in_process else 'processes',
        'rate_hz': rate,
        'frames': len(window),
        'features': len(featured),
        'answered': len(answered),
        'lost_at_perception': len(window) - len(featured),
        'lost_total': len(window) - len(answered),
        'lost_rate': (len(window) - len(answered)) / max(len(window), 1),
        'window_wall_s': w1 - w0,
        'latency_ms': lat_ms,
        'frame_to_probe_ms': _lat_stats(probe_delay),
        'frame_to_feature_ms': _lat_stats(to_feature),
        'solve_ms': solve_ms,
        'latency_minus_solve_p99_ms': lat_ms['p99'] - solve_ms['p99'],
        'cpu_ms_per_step': cpu,
        'approach': _approach(window, answers, APPROACH_S),
    }


def _approach(window: list[int], answers: dict, seconds: float) -> dict:
    """The same figures over the window's first ``seconds``: the robot still moving to the
    target, where solves are longest (the rest of a long run regulates at the goal)."""
    if not window:
        return {'seconds': seconds, 'frames': 0}
    part = [s for s in window if s < window[0] + int(seconds * 1e9)]
    ans = [s for s in part if s in answers]
    return {
        'seconds': seconds,
        'frames': len(part),
        'lost_total': len(part) - len(ans),
        'latency_ms': _lat_stats([(answers[s][0] - s) * 1e-6 for s in ans]),
        'solve_ms': _lat_stats([answers[s][1] for s in ans]),
    }


def _lat_stats(v: list[float]) -> dict:
    a = np.asarray(v, dtype=float)
    if a.size == 0:
        return {'median': math.nan, 'p99': math.nan, 'max': math.nan, 'n': 0}
    return {
        'median': float(np.median(a)),
        'p99': float(np.percentile(a, 99)),
        'max': float(np.max(a)),
        'n': int(a.size),
    }


def lockstep_run(
    out: Path, in_process: bool, sim_seconds: float, console: Console, ctrl: dict
) -> dict:
    """Lock-step on simulated time: simulated seconds per wall second."""
    overrides = {'sim_node': {'mode': 'lockstep'}, 'controller_node': ctrl}
    system = System(out, in_process, overrides, console)
    pr = system.probe
    try:
        wait_until(lambda: len(pr.clock) > 5, 60.0, '/clock', system)
        with pr.lock:
            s0, w0 = pr.clock[-1]
        cpu0 = system.cpu()
        target = s0 + int(sim_seconds * 1e9)
        wait_until(
            lambda: pr.clock[-1][0] >= target,
            20.0 * sim_seconds + 60.0,
            f'{sim_seconds} simulated s',
            system,
        )
        with pr.lock:
            s1, w1 = pr.clock[-1]
            n_steps = sum(1 for s, _ in pr.clock if s0 < s <= s1)
        cpu1 = system.cpu()
    finally:
        system.stop()
    sim_s, wall_s = (s1 - s0) * 1e-9, (w1 - w0) * 1e-9
    return {
        'mode': 'in-process' if in_process else 'processes',
        'sim_s': sim_s,
        'wall_s': wall_s,
        'steps': n_steps,
        'real_time_factor': sim_s / wall_s,
        'wall_ms_per_step': 1e3 * wall_s / max(n_steps, 1),
        'cpu_ms_per_step': {n: 1e3 * (cpu1[n] - cpu0[n]) / max(n_steps, 1) for n in cpu0},
    }


def markdown(res: dict, command: str) -> str:
    lines = section_head('Pipeline: latency, real-time factor, losses, CPU', command, res)
    lines += [
        f'Stream run: the simulator on the wall clock at {res["rate_hz"]:g} Hz, '
        f'{res["frames_requested"]} frames after {WARMUP_FRAMES} warm-up frames; latency = '
        "arrival of the answering `cmd_vel` minus the frame's stamp (taken when the simulator "
        'steps: rendering, image transport, perception, control and `cmd_vel` transport); lost = '
        'frames without a feature / without an answer. Lock-step run: one simulated step (0.15 s) '
        f'per answered image over {res["sim_seconds"]:g} simulated s. CPU = user + system time '
        'per answered frame (processes: each node; in-process: the whole process, probe '
        'included). Controller parameters changed from its config: '
        f'`{res["controller_overrides"]}` (it keeps solving at the goal). A frame whose '
        'feature is outside the image gets no feature and no answer: counted as lost. '
        'Every node, the probe and the in-process run spin on SingleThreadedExecutors. '
        "Feature = arrival of the frame's "
        '`feature` at the probe minus its stamp (rendering, image transport, perception and '
        "the feature's transport); latency - solve = latency p99 minus solve p99.",
        '',
        '| run | latency median ms | latency p99 ms | latency max ms | solve median / p99 ms '
        '| latency - solve p99 ms | feature median / p99 ms | frames | lost at perception '
        '| lost in total | CPU ms per step |',
        '|---|---|---|---|---|---|---|---|---|---|---|',
    ]
    for r in res['stream']:
        cpu = ', '.join(f'{n} {v:.2f}' for n, v in r['cpu_ms_per_step'].items())
        lat, solve = r['latency_ms'], r['solve_ms']
        feat = r.get('frame_to_feature_ms', {'median': math.nan, 'p99': math.nan})
        lines.append(
            f'| {r["mode"]}, {r["rate_hz"]:g} Hz | {lat["median"]:.2f} | {lat["p99"]:.2f} '
            f'| {lat["max"]:.2f} | {solve["median"]:.2f} / {solve["p99"]:.2f} '
            f'| {r["latency_minus_solve_p99_ms"]:.2f} '
            f'| {feat["median"]:.2f} / {feat["p99"]:.2f} '
            f'| {r["frames"]} | {r["lost_at_perception"]} '
            f'| {r["lost_total"]} ({100 * r["lost_rate"]:.2f} %) | {cpu} |'
        )
    lines += [
        '',
        f'The same over the first {APPROACH_S:g} s of the stream window (the robot still '
        'approaching the target, where solves are longest; a long run spends the rest '
        'regulating at the goal):',
        '',
        '| run | frames | latency median ms | latency p99 ms | latency max ms | lost '
        '| solve median ms | solve p99 ms |',
        '|---|---|---|---|---|---|---|---|',
    ]
    for r in res['stream']:
        a = r['approach']
        if not a.get('frames'):
            continue
        lines.append(
            f'| {r["mode"]}, {r["rate_hz"]:g} Hz | {a["frames"]} | {a["latency_ms"]["median"]:.2f} '
            f'| {a["latency_ms"]["p99"]:.2f} | {a["latency_ms"]["max"]:.2f} '
            f'| {a["lost_total"]} ({100 * a["lost_total"] / a["frames"]:.1f} %) '
            f'| {a["solve_ms"]["median"]:.2f} | {a["solve_ms"]["p99"]:.2f} |'
        )
    lines += [
        '',
        '| lock-step run | real-time factor | wall ms per step | steps | CPU ms per step |',
        '|---|---|---|---|---|',
    ]
    for r in res['lockstep']:
        cpu = ', '.join(f'{n} {v:.2f}' for n, v in r['cpu_ms_per_step'].items())
        lines.append(
            f'| {r["mode"]} | {r["real_time_factor"]:.2f} '
            f'| {r["wall_ms_per_step"]:.2f} | {r["steps"]} | {cpu} |'
        )
    lines.append('')
    for r in res['stream']:
        gap = r['latency_minus_solve_p99_ms']
        lines.append(
            f'- {r["mode"]}: latency p99 {r["latency_ms"]["p99"]:.2f} ms against a solve p99 of '
            f'{r["solve_ms"]["p99"]:.2f} ms + {LATENCY_MARGIN_MS:g} ms '
            f'(target: {"met" if gap <= LATENCY_MARGIN_MS else "NOT met"}).'
        )
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--quick', action='store_true', help='smoke mode: 150 frames, 15 sim s')
    ap.add_argument('--frames', type=int, default=10_000, help='frames of the stream run')
    ap.add_argument('--rate', type=float, default=30.0, help='camera rate of the stream run (Hz)')
    ap.add_argument(
        '--sim-seconds', type=float, default=60.0, help='simulated seconds of the lock-step run'
    )
    ap.add_argument(
        '--modes', default='processes,in-process', help='comma list: processes, in-process'
    )
    ap.add_argument(
        '--controller-mode',
        default='robust',
        help='controller_node mode (when it has one; "" = its default): robust keeps '
        'the feature in view, the paper mode loses it for a while',
    )
    ap.add_argument(
        '--out',
        type=Path,
        default=Path('out/bench_pipeline'),
        help="folder for the runs' params and logs",
    )
    ap.add_argument('--json', type=Path, default=None, help='write the figures here')
    ap.add_argument(
        '--markdown',
        type=Path,
        default=DOC,
        help='markdown file whose pipeline section is regenerated ("-": none)',
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.sim_seconds = 150, 15.0
    if args.frames < 1 or not args.rate > 0 or not args.sim_seconds > 0:
        ap.error('--frames must be >= 1, --rate and --sim-seconds > 0')
    modes = [m.strip() for m in args.modes.split(',') if m.strip()]
    if not modes or any(m not in ('processes', 'in-process') for m in modes):
        ap.error(f'--modes {args.modes!r}: a comma list of processes, in-process')
    console = Console(sys.stderr)
    res: dict = {
        'machine': machine_info(ROOT),
        'rate_hz': args.rate,
        'frames_requested': args.frames,
        'sim_seconds': args.sim_seconds,
        'stream': [],
        'lockstep': [],
    }
    ctrl = controller_overrides(args.controller_mode)
    res['controller_overrides'] = ctrl
    t0 = time.perf_counter()
    for m in modes:
        inp = m == 'in-process'
        console.line(f'[bench_pipeline] {m}: stream run, {args.frames} frames at {args.rate:g} Hz')
        res['stream'].append(
            stream_run(args.out / f'{m}-stream', inp, args.rate, args.frames, console, ctrl)
        )
        console.line(f'[bench_pipeline] {m}: lock-step run, {args.sim_seconds:g} simulated s')
        res['lockstep'].append(
            lockstep_run(args.out / f'{m}-lockstep', inp, args.sim_seconds, console, ctrl)
        )
    res['elapsed_s'] = time.perf_counter() - t0
    for r in res['stream']:
        lat = r['latency_ms']
        print(
            f'{r["mode"]:<11} stream {r["rate_hz"]:g} Hz: latency median {lat["median"]:.2f} '
            f'ms p99 {lat["p99"]:.2f} ms; frames {r["frames"]}, lost {r["lost_total"]} '
            f'(at perception {r["lost_at_perception"]}); CPU ms/step {r["cpu_ms_per_step"]}'
        )
    for r in res['lockstep']:
        print(
            f'{r["mode"]:<11} lock-step: real-time factor {r["real_time_factor"]:.2f} '
            f'({r["steps"]} steps, {r["wall_ms_per_step"]:.2f} ms per step); '
            f'CPU ms/step {r["cpu_ms_per_step"]}'
        )
    command = 'bash scripts/env.sh python scripts/bench_pipeline.py ' + ' '.join(
        sys.argv[1:] if argv is None else argv
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(finite_or_null(res), indent=1, allow_nan=False))
        console.line(f'[bench_pipeline] wrote {args.json}')
    if str(args.markdown) != '-':
        write_section(args.markdown, 'pipeline', markdown(res, command.strip()))
        console.line(f'[bench_pipeline] wrote the pipeline section of {args.markdown}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
