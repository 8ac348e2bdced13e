"""How long a mission takes to reach the planner over a lossy link: one publication, or one every few seconds.

Two hosts joined by the emulated link (:mod:`vhmpc_ros.tools.netlink`, root). On the
``planner`` host a listener subscribes to ``waypoints`` with the planner's QoS; on the
``plant`` host a talker with the demo's publisher QoS waits for the match, as the demo
does, and publishes a mission (the copy number in the stamp), once or again every
``--resend-s``. Both read the same monotonic clock, so each trial says how long after the
match the first copy arrived, and which. Writes a JSON, e.g.::

    sudo .venv/bin/python -m bench.mission_delivery --delay-ms 50 --loss 0.3 --trials 8 \\
        --out bench/results/mission-delivery.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

LISTENER = """
import sys, time, rclpy
from geometry_msgs.msg import PoseArray
from vhmpc_ros.ros.qos import WAYPOINTS_SUBSCRIPTION
rclpy.init()
node = rclpy.create_node("listener")
node.create_subscription(PoseArray, "waypoints",
    lambda m: print(f"got {m.header.stamp.sec} {time.monotonic():.3f}", flush=True), WAYPOINTS_SUBSCRIPTION)
print("up", flush=True)
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
"""


def trial(seed: int, delay_ms: float, loss: float, resend_s: float, window_s: float) -> dict[str, Any]:
    """Run one trial on a fresh pair of hosts; return the match time and each copy sent and received."""
    import rclpy
    from geometry_msgs.msg import Pose, PoseArray

    from vhmpc_ros.ros.qos import WAYPOINTS_PUBLISHER
    from vhmpc_ros.tools.netlink import LinkSpec, TwoHosts
    from vhmpc_ros.tools.ros_isolation import isolated_env, isolated_process, lease_domain_id

    lease = lease_domain_id()
    scratch = Path(tempfile.mkdtemp(prefix="vhmpc_delivery_"))
    try:
        with TwoHosts(LinkSpec(delay_ms * 1e-3, loss, seed)) as hosts:
            env = hosts.environment(isolated_env(lease.domain_id, scratch))
            script = scratch / "listener.py"
            script.write_text(LISTENER)
            listener = subprocess.Popen(
                [*hosts.exec_prefix("planner"), sys.executable, str(script), str(window_s + 5.0)],
                env=env, stdout=subprocess.PIPE, text=True, start_new_session=True,
            )  # fmt: skip
            sent: list[float] = []
            with hosts.enter("plant"), isolated_process(env):
                context = rclpy.Context()
                rclpy.init(context=context)
                try:
                    node = rclpy.create_node("talker", context=context)
                    pub = node.create_publisher(PoseArray, "waypoints", WAYPOINTS_PUBLISHER)
                    executor = rclpy.executors.SingleThreadedExecutor(context=context)
                    executor.add_node(node)
                    start = time.monotonic()
                    while pub.get_subscription_count() == 0 and time.monotonic() < start + window_s:
                        executor.spin_once(timeout_sec=0.05)
                    matched = time.monotonic()
                    while time.monotonic() < matched + window_s:
                        if not sent or (resend_s > 0 and time.monotonic() >= sent[-1] + resend_s):
                            msg = PoseArray(poses=[Pose()])
                            msg.header.frame_id = "odom"
                            msg.header.stamp.sec = len(sent) + 1
                            pub.publish(msg)
                            sent.append(time.monotonic())
                        executor.spin_once(timeout_sec=0.05)
                    node.destroy_node()
                finally:
                    rclpy.try_shutdown(context=context)
            text, _ = listener.communicate(timeout=window_s + 30.0)
            link = hosts.stats()
    finally:
        lease.release()
        shutil.rmtree(scratch, ignore_errors=True)
    received = []
    for line in text.splitlines():
        if line.startswith("got "):
            _, copy, when = line.split()
            received.append({"copy": int(copy), "after_match_s": float(when) - matched})
    return {
        "seed": seed,
        "match_after_start_s": matched - start,
        "sent_after_match_s": [t - matched for t in sent],
        "received": received,
        "first_arrival_after_match_s": received[0]["after_match_s"] if received else None,
        "copies_lost": sorted(set(range(1, len(sent) + 1)) - {r["copy"] for r in received}),
        "link": link,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the trials; return 0."""
    p = argparse.ArgumentParser(prog="python -m bench.mission_delivery", description=__doc__.splitlines()[0])
    p.add_argument("--delay-ms", type=float, default=50.0)
    p.add_argument("--loss", type=float, default=0.3)
    p.add_argument("--trials", type=int, default=8)
    p.add_argument("--resend-s", default="0,3", help="publication periods to compare (0: publish once)")
    p.add_argument("--window-s", type=float, default=30.0, help="how long after the match to listen")
    p.add_argument("--out", type=Path, default=Path("bench/results/mission-delivery.json"))
    args = p.parse_args(argv)
    load_start = list(os.getloadavg())
    runs: dict[str, Any] = {}
    for resend_s in (float(v) for v in args.resend_s.split(",")):
        trials = [trial(k, args.delay_ms, args.loss, resend_s, args.window_s) for k in range(args.trials)]
        first = [t["first_arrival_after_match_s"] for t in trials]
        arrived = [f for f in first if f is not None]
        runs[f"{resend_s:g}"] = {
            "resend_s": resend_s,
            "trials": trials,
            "arrived": len(arrived),
            "first_arrival_median_s": statistics.median(arrived) if arrived else None,
            "first_arrival_max_s": max(arrived) if arrived else None,
        }
        print(f"resend {resend_s:g} s: {len(arrived)}/{len(trials)} arrived, first arrivals after the match "
              f"[s]: {', '.join('-' if f is None else f'{f:.2f}' for f in first)}", flush=True)  # fmt: skip
    summary = {
        "command": "python -m bench.mission_delivery " + " ".join(argv if argv is not None else sys.argv[1:]),
        "delay_ms": args.delay_ms,
        "loss": args.loss,
        "window_s": args.window_s,
        "load_average_start": load_start,
        "load_average_end": list(os.getloadavg()),
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
