#!/usr/bin/env python3
"""Demo client: a robot assistant asking the planner for a plan and the simulator to run it.

1. waits for ``/planner_node/plan_insertion`` and ``/simulation_node/execute_plan``;
2. takes the target from the simulation node's latched scene markers (ns ``target``) unless
   ``--target Y Z`` is given, and calls ``PlanInsertion`` with only the target set;
3. prints the plan, asks the simulation node to execute it, and writes a PNG of the final
   markers it received on ``/simulation_node/markers`` (+ ``scene_markers``).

Exit code 0 only if the planner answered with a plan (SUCCESS, or INFEASIBLE with its best
plan: a plan whose tip or clearance cannot be guaranteed within the discretization error
bound is INFEASIBLE, and the demo says so and shows it), the execution completed, and the
last needle marker ends at the tip the simulation node reported.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import rclpy
from needle_planner_msgs.srv import ExecutePlan, PlanInsertion
from rclpy.node import Node
from visualization_msgs.msg import MarkerArray

from needle_planner.nodes import conversions as conv
from needle_planner.nodes import markers as mk
from needle_planner.nodes.marker_render import latest_markers, render_markers
from needle_planner.nodes.marker_stream import MARKER_QOS
from needle_planner.nodes.scene_node import LATCHED_QOS

BEVEL = conv.BEVEL_BY_CODE  # InsertionPlan.BEVEL_RIGHT (1) / BEVEL_LEFT (2)


def _wait(node: Node, future, timeout: float, what: str):
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        raise SystemExit(f"demo: no answer from {what} within {timeout:.0f} s")
    return future.result()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target", nargs=2, type=float, metavar=("Y", "Z"),
                        help="target [m] (default: the scene's, from the scene markers)")
    parser.add_argument("--out", default="out/demo_markers.png", help="PNG to write")
    parser.add_argument("--timeout", type=float, default=300.0, help="per-call timeout [s]")
    args = parser.parse_args(argv)

    rclpy.init()
    node = rclpy.create_node("robot_assistant")
    arrays: list[MarkerArray] = []
    scene_arrays: list[MarkerArray] = []
    node.create_subscription(MarkerArray, "/simulation_node/markers", arrays.append, MARKER_QOS)
    node.create_subscription(
        MarkerArray, "/simulation_node/scene_markers", scene_arrays.append, LATCHED_QOS
    )
    planner = node.create_client(PlanInsertion, "/planner_node/plan_insertion")
    simulator = node.create_client(ExecutePlan, "/simulation_node/execute_plan")
    t0 = time.perf_counter()
    for client, name in ((planner, "planner_node"), (simulator, "simulation_node")):
        if not client.wait_for_service(timeout_sec=args.timeout):
            print(f"demo: {name} is not up after {args.timeout:.0f} s", file=sys.stderr)
            return 1
    print(f"demo: both nodes up after {time.perf_counter() - t0:.1f} s")

    if args.target is not None:
        target = args.target
    else:
        deadline = time.perf_counter() + 30.0
        while time.perf_counter() < deadline:
            shown = latest_markers(scene_arrays)
            if ("target", 0) in shown:
                break
            rclpy.spin_once(node, timeout_sec=0.1)
        else:
            print("demo: no target marker on /simulation_node/scene_markers", file=sys.stderr)
            return 1
        p = shown[("target", 0)].pose.position
        target = [p.y, p.z]
    request = PlanInsertion.Request()
    request.target = conv.yz_to_point(target)
    print(f"demo: PlanInsertion target y = {target[0] * 1e3:.2f} mm, z = {target[1] * 1e3:.2f} mm")
    t = time.perf_counter()
    res = _wait(node, planner.call_async(request), args.timeout, "planner_node")
    print(f"demo: answer in {time.perf_counter() - t:.2f} s: error_code {res.error_code}"
          f" ({res.error_msg})")
    codes = PlanInsertion.Response
    if res.error_code not in (codes.SUCCESS, codes.INFEASIBLE) or res.plan.d <= 0.0:
        return 1
    if res.error_code == codes.INFEASIBLE:
        print(f"demo: NOT a verified plan (bound {res.tip_error_bound * 1e3:.3f} mm at "
              f"{res.verified_fidelity}): the best plan found is shown, not for use")
    plan = res.plan
    print(
        f"demo: plan y0 = {plan.y0 * 1e3:.3f} mm, theta = {math.degrees(plan.theta):.3f} deg, "
        f"bevel = {BEVEL.get(plan.bevel, plan.bevel)}, d = {plan.d * 1e3:.3f} mm; "
        f"tip error {res.tip_error * 1e3:.3f} +- {res.tip_error_bound * 1e3:.3f} mm, clearance "
        f"{res.min_clearance * 1e3:.3f} +- {res.clearance_bound * 1e3:.3f} mm (verified at "
        f"{res.verified_fidelity or 'no level'}), {res.simulations} simulations, planning time "
        f"{res.planning_time:.2f} s"
    )
    if res.robust_check != codes.ROBUST_NOT_CHECKED:
        print(f"demo: robust to the robot's precision: {'yes' if res.robust else 'NO'} "
              f"(worst corner tip error {res.worst_perturbed_tip_error * 1e3:.3f} mm, "
              f"{res.corner_simulations} simulations)")

    t = time.perf_counter()
    exe = _wait(node, simulator.call_async(ExecutePlan.Request(plan=plan)), args.timeout,
                "simulation_node")
    print(f"demo: executed in {time.perf_counter() - t:.2f} s: {exe.message}; {exe.frames} "
          f"frames over {exe.simulated_time:.2f} s simulated; tip error "
          f"{exe.tip_error * 1e3:.3f} mm")
    # collect the last frames still in flight
    end = time.perf_counter() + 2.0
    while time.perf_counter() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    # DELETEALL clears a topic's own markers only (as in RViz): merge per topic
    shown = {**latest_markers(scene_arrays), **latest_markers(arrays)}
    problems = mk.marker_problems(MarkerArray(markers=list(shown.values())))
    if problems:
        print("demo: invalid markers: " + "; ".join(problems), file=sys.stderr)
        return 1
    needle = shown.get(("needle", 0))
    if needle is None:
        print("demo: no needle marker received", file=sys.stderr)
        return 1
    last = needle.points[-1]
    gap = math.hypot(last.y - exe.tip.y, last.z - exe.tip.z)
    print(f"demo: {len(arrays)} marker arrays received; last needle point is {gap * 1e3:.3g} mm "
          "from the reported tip")
    out = render_markers(
        shown.values(), args.out,
        title=f"needle_planner demo: plan d = {plan.d * 1e3:.1f} mm, "
              f"tip error {exe.tip_error * 1e3:.2f} mm",
    )
    print(f"demo: wrote {out}")
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if exe.success and gap < 1e-6 else 1


if __name__ == "__main__":
    sys.exit(main())
