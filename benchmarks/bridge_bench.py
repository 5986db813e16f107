"""Robot-bridge benchmark: 1 kHz telemetry loss, gait-command latency, simulator speed.

Three measurements on loopback (bridge = zenoh router on a free 127.0.0.1 port; the simulated
robot, the learner and an independent probe are clients, each with its own session):

1. Telemetry: one trial of ``--telemetry-s`` (default 60 s) of 1 kHz frames, paced in real time
   (``--real-time-factor 1``); an independent listener and the bridge both count frames and
   sequence gaps. Reports frames expected / received / lost and the achieved frame rate
   (frames / wall time from the first to the last batch).
2. Gait-command delivery latency: ``--commands`` (default 250) gait commands, learner -> bridge
   -> robot key ``robot/gait``, timed at a probe subscribed beside the robot from the sender's
   ``sent_at_unix_s`` (same host clock). Reports median, p99 and max; then the same for as many
   emergency stops (``control`` -> ``robot/control``).
3. Simulator speed: a 10 s trial of the a* gait on the numerical core alone and through the
   robot node at full speed (telemetry encoded and published); reports the real-time factor.

The bridge and the robot run as their own processes (``gaitpref bridge`` and ``gaitpref
sim-robot``, from :func:`services.local.harness.robot_processes`), as deployed; they are stopped
by pid.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bridge_bench.py`` (about 90 s).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from services.local.harness import TelemetryProbe, robot_processes, wait_alive  # noqa: E402
from services.robot_bridge.gaits import command_from_released  # noqa: E402
from shared import keys, released_gaits  # noqa: E402
from shared.robot_client import RobotClient  # noqa: E402
from shared.robot_sim import AmberSim  # noqa: E402
from shared.schemas.bridge import (  # noqa: E402
    EVENT_END,
    GaitCommand,
    TrialControl,
    TrialSummary,
)
from shared.transport import open_session  # noqa: E402
from shared.zenoh_settings import ZenohSettings  # noqa: E402


def percentile(xs: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(xs), p))


def bench_sim_speed(cmd: GaitCommand, trial_s: float) -> dict[str, float]:
    """Real-time factor of the numerical core alone (after a 0.5 s warm-up trial)."""
    warm = AmberSim()
    warm.load(cmd.model_copy(update={"n_steps": None, "duration_s": 0.5}))
    while not warm.step().events & EVENT_END:
        pass
    sim = AmberSim()
    sim.load(cmd.model_copy(update={"n_steps": None, "duration_s": trial_s}))
    t0, c0 = time.perf_counter(), time.process_time()
    while not sim.step().events & EVENT_END:
        pass
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    assert sim.state is not None
    return {"sim_s": sim.state.t_s, "wall_s": wall, "x_real_time": sim.state.t_s / wall,
            "cpu_s": cpu, "x_real_time_per_cpu": sim.state.t_s / cpu,
            "fell": float(sim.state.fallen)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--telemetry-s", type=float, default=60.0)
    ap.add_argument("--real-time-factor", type=float, default=1.0)
    ap.add_argument("--commands", type=int, default=250)
    ap.add_argument("--command-period-s", type=float, default=0.02)
    ap.add_argument("--sim-trial-s", type=float, default=10.0)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)

    a_star = command_from_released(released_gaits.entry("amber_p", 19), trial_id="bench",
                                   n_steps=None, duration_s=args.telemetry_s)
    figures: dict[str, Any] = {"load_average_before": os.getloadavg()}
    print(f"load average before: {figures['load_average_before']} on {os.cpu_count()} cores")

    # ---- 3. simulator speed (numerical core alone) ------------------------------------------
    core = bench_sim_speed(a_star, args.sim_trial_s)
    figures["sim_core"] = core
    print(f"sim core: {core['sim_s']:.1f} s simulated in {core['wall_s']:.2f} s wall = "
          f"{core['x_real_time']:.1f}x real time ({core['cpu_s']:.2f} s CPU = "
          f"{core['x_real_time_per_cpu']:.1f}x per core)")

    with robot_processes("bench", real_time_factor=args.real_time_factor) as endpoint:
        client_cfg = ZenohSettings(mode="client", connect=[endpoint])
        with open_session(client_cfg) as s_learner, open_session(client_cfg) as s_probe, \
                RobotClient(s_learner, "bench") as client:
            wait_alive(s_probe, "bench")
            time.sleep(1.0)  # the bridge learns the robot's model id from robot/info

            # ---- 1. telemetry ---------------------------------------------------------------
            with TelemetryProbe(s_probe, "bench", trial_id="bench", settle_s=0.3) as tel_probe:
                summary = client.run_trial(a_star, timeout_s=args.telemetry_s * 2 + 60)
                time.sleep(0.2)
            listener = tel_probe.log
            assert isinstance(summary, TrialSummary), summary
            expected = round(args.telemetry_s * 1000)
            span = tel_probe.wall_span_s
            t_frames = np.asarray(listener.concat("t_s"))
            first_batch = listener.batches[0].n if listener.batches else 0
            tel = {
                "frames_expected": expected,
                "listener_received": listener.frames_received,
                "listener_lost": listener.frames_lost + max(0, expected - listener.next_seq),
                "bridge_received": summary.frames_received,
                "bridge_lost": summary.frames_lost,
                "wall_span_s": span,
                "frame_rate_hz": (listener.frames_received - first_batch) / span,
                "frame_spacing_max_ms": float(np.max(np.diff(t_frames)) * 1e3),
                "walked": summary.walked,
                "steps": summary.steps_taken,
            }
            figures["telemetry"] = tel
            print(f"telemetry: {tel['listener_received']}/{expected} frames at the listener, "
                  f"{tel['listener_lost']} lost; bridge {tel['bridge_received']} received, "
                  f"{tel['bridge_lost']} lost; {tel['frame_rate_hz']:.1f} frames/s over "
                  f"{span:.2f} s wall; trial walked={summary.walked} "
                  f"({summary.steps_taken} steps)")

            # ---- 2. gait-command latency ----------------------------------------------------
            latencies: list[float] = []
            one_hop: list[float] = []
            lock = threading.Lock()

            def timer(store: list[float], model: type[GaitCommand | TrialControl]) -> Any:
                """A subscriber callback that appends each message's age since its
                ``sent_at_unix_s`` [s] to ``store``."""

                def on_message(sample: Any) -> None:
                    now = time.time()
                    msg = model.model_validate_json(sample.payload.to_bytes())
                    if msg.sent_at_unix_s is not None:
                        with lock:
                            store.append(now - msg.sent_at_unix_s)

                return on_message

            probe = s_probe.declare_subscriber(
                keys.robot_key("bench", keys.ROBOT_GAIT_LEAF), timer(latencies, GaitCommand)
            )
            # the learner's own key, routed by the bridge's zenoh router without the bridge's
            # Python handler: the transport's share of the latency
            probe_hop = s_probe.declare_subscriber(
                keys.robot_key("bench", keys.GAIT_LEAF), timer(one_hop, GaitCommand)
            )
            time.sleep(0.3)
            base = a_star.model_copy(update={"n_steps": 1, "duration_s": None})
            for i in range(args.commands):
                client.send_gait(base.model_copy(update={"trial_id": f"lat-{i}"}))
                time.sleep(args.command_period_s)
            deadline = time.monotonic() + 5
            while len(latencies) < args.commands and time.monotonic() < deadline:
                time.sleep(0.01)
            probe.undeclare()
            probe_hop.undeclare()
            ms = sorted(x * 1e3 for x in latencies)
            hop = sorted(x * 1e3 for x in one_hop)
            lat = {
                "commands_sent": args.commands,
                "commands_delivered": len(ms),
                "median_ms": statistics.median(ms),
                "p99_ms": percentile(ms, 99),
                "max_ms": ms[-1],
                "router_only_median_ms": statistics.median(hop),
                "router_only_p99_ms": percentile(hop, 99),
            }
            figures["gait_command_latency"] = lat
            print(f"gait commands learner->bridge->robot: {lat['commands_delivered']}/"
                  f"{args.commands} delivered; median {lat['median_ms']:.2f} ms, "
                  f"p99 {lat['p99_ms']:.2f} ms, max {lat['max_ms']:.2f} ms "
                  f"(router hop alone: median {lat['router_only_median_ms']:.2f} ms, "
                  f"p99 {lat['router_only_p99_ms']:.2f} ms)")

            # ---- 2b. emergency-stop relay latency (same path, real-time priority) -----------
            estops: list[float] = []
            probe_ctl = s_probe.declare_subscriber(
                keys.robot_key("bench", keys.ROBOT_CONTROL_LEAF), timer(estops, TrialControl)
            )
            time.sleep(0.3)
            for _ in range(args.commands):
                client.control("estop", reason="benchmark")
                time.sleep(args.command_period_s)
            deadline = time.monotonic() + 5
            while len(estops) < args.commands and time.monotonic() < deadline:
                time.sleep(0.01)
            probe_ctl.undeclare()
            ems = sorted(x * 1e3 for x in estops)
            figures["estop_latency"] = {
                "sent": args.commands, "delivered": len(ems),
                "median_ms": statistics.median(ems), "p99_ms": percentile(ems, 99),
                "max_ms": ems[-1],
            }
            print(f"estop learner->bridge->robot: {len(ems)}/{args.commands} delivered; "
                  f"median {statistics.median(ems):.2f} ms, p99 {percentile(ems, 99):.2f} ms, "
                  f"max {ems[-1]:.2f} ms")

    # ---- 3b. simulator speed through the node (telemetry encoded + published) ---------------
    with robot_processes("speed", real_time_factor=0.0) as endpoint, \
            open_session(ZenohSettings(mode="client", connect=[endpoint])) as s_learner, \
            RobotClient(s_learner, "speed") as client:
        wait_alive(s_learner, "speed")
        time.sleep(1.0)  # the bridge learns the robot's model id from robot/info
        cmd = a_star.model_copy(update={"trial_id": "speed", "duration_s": args.sim_trial_s})
        client.send_gait(cmd)
        client.wait_state("speed", "accepted")
        t0 = time.perf_counter()
        client.control("start", "speed")
        s = client.wait_summary("speed", timeout_s=120)
        wall = time.perf_counter() - t0
    node = {"sim_s": s.duration_s, "wall_s": wall, "x_real_time": s.duration_s / wall,
            "frames_lost": s.frames_lost}
    figures["sim_node"] = node
    print(f"sim robot node (1 kHz telemetry on, separate process): {s.duration_s:.1f} s "
          f"simulated in {wall:.2f} s wall = {node['x_real_time']:.1f}x real time, "
          f"{s.frames_lost} frames lost")

    figures["load_average_after"] = os.getloadavg()
    print(f"load average after: {figures['load_average_after']}")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2))
    ok = (
        figures["telemetry"]["listener_lost"] == 0
        and figures["telemetry"]["bridge_lost"] == 0
        and figures["gait_command_latency"]["commands_delivered"] == args.commands
        and figures["gait_command_latency"]["p99_ms"] <= 5.0
    )
    print("PASS" if ok else "FAIL", "(zero telemetry loss, all commands delivered, p99 <= 5 ms)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
