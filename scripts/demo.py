#!/usr/bin/env python3
"""`make demo`: start both nodes from the colcon install, run the demo client, stop the nodes.

Runs in the environment of scripts/env.sh. Claims a free ROS domain id for this run and keeps
DDS on localhost. Usage: scripts/demo.py [--scene FILE] [client arguments...]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from pathlib import Path

from needle_planner.nodes.dds_isolation import claim_domain_id

ROOT = Path(__file__).resolve().parents[1]
INSTALL = ROOT / "install" / "needle_planner"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="", help="scene YAML (default: the shipped default)")
    args, client_args = parser.parse_known_args()
    domain = claim_domain_id()
    print(f"demo: ROS_DOMAIN_ID={domain}, "
          f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}")
    share = INSTALL / "share" / "needle_planner" / "config"
    lib = INSTALL / "lib" / "needle_planner"
    log_dir = ROOT / "out"
    log_dir.mkdir(exist_ok=True)
    nodes = []
    for name, params in (("planner_node", "planner.yaml"), ("simulation_node", "simulation.yaml")):
        cmd = [str(lib / name), "--ros-args", "--params-file", str(share / params)]
        if args.scene:
            cmd += ["-p", f"scene_file:={Path(args.scene).resolve()}"]
        if name == "simulation_node":
            cmd += ["-p", "plan_topic:=''"]  # the client asks for the execution explicitly
        log = open(log_dir / f"demo_{name}.log", "w", encoding="utf-8")  # noqa: SIM115
        print(f"demo: starting {name} (log in out/demo_{name}.log)")
        nodes.append((name, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), log))
    try:
        client = [sys.executable, str(ROOT / "scripts" / "demo_client.py"), *client_args]
        proc = subprocess.Popen(client, env=os.environ.copy())
        code = None
        while code is None:
            try:
                code = proc.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                dead = [(n, p.returncode) for n, p, _ in nodes if p.poll() is not None]
                if dead:
                    print(f"demo: node(s) exited early: {dead}", file=sys.stderr)
                    proc.kill()
                    proc.wait()
                    code = 1
    finally:
        for _, proc, _ in nodes:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for name, proc, log in nodes:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()
            if code != 0:
                print(f"--- last lines of out/demo_{name}.log ---")
                lines = (log_dir / f"demo_{name}.log").read_text(encoding="utf-8").splitlines()
                print("\n".join(lines[-15:]))
    return code


if __name__ == "__main__":
    sys.exit(main())
