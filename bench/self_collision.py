"""What the simulator's self-collision watch costs (idf/self_collision.py).

    python -m bench.self_collision [--configs 2000] [--out bench/results/self-collision-cpu.json]

Two ratios, each against its baseline measured in the same run:

* one evaluation: the bound-ordered search (exact coal distances until the next pair's
  bounding-ball bound is no smaller than the best found) against the brute force over every
  SRDF pair, on configurations drawn uniformly within the joint limits and on the fig2 start;
* an episode: the simulator's own schedule against evaluating at every physics step, for the
  arm swept at constant joint velocity from the ready pose into contact and back (the test's
  sweep), and the cost of the watch on a plain 1 kHz run of the fig2 scene (the simulator's wall
  time with it on against off).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from bench.results_io import checked_out, write_result

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def _per_call(fn, items) -> float:
    t0 = time.perf_counter()
    for x in items:
        fn(x)
    return (time.perf_counter() - t0) / max(len(items), 1)


def _sweep(sim, start, target, steps):
    v = (target - start) / (steps * sim.config.dt)
    for _ in range(steps):
        sim.command("velocity", v)
        sim.step(1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", type=int, default=2000, help="random configurations for the per-evaluation ratio")
    ap.add_argument("--out", type=Path, default=Path("bench/results/self-collision-cpu.json"))
    args = ap.parse_args()
    out = checked_out(ap, args.out)
    from idf.robot import load_robot
    from idf.sim import SimConfig, Simulator, load_scenario
    from idf.self_collision import SelfCollisionCheck

    robot = load_robot("panda")
    check = SelfCollisionCheck(robot)
    qs = robot.random_configurations(args.configs, np.random.default_rng(0))
    evals = [check.evaluate(q) for q in qs]  # warm, and the statistics
    pruned_s = _per_call(check.evaluate, qs)
    brute_s = _per_call(check.brute_force, qs)
    start = load_scenario("fig2").start
    start_pruned = _per_call(check.evaluate, [start] * 200)
    start_brute = _per_call(check.brute_force, [start] * 200)

    # the test's target (tests/test_self_collision.py): the first of 400 draws (seed 7) in contact
    target = next(q for q in robot.random_configurations(400, np.random.default_rng(7)) if check.evaluate(q).collision)
    sweep = {}
    for mode, every in (("adaptive", 20), ("fixed", 1)):
        sim = Simulator(robot, load_scenario("fig2-free"), SimConfig(check_mode=mode, check_every=every))
        sim.reset(READY)
        before = sim.self_evaluations
        t0 = time.perf_counter()
        _sweep(sim, READY, target, 800)
        _sweep(sim, target, READY, 800)
        m = sim.metrics()
        sweep[mode] = {"wall_s": time.perf_counter() - t0, "self_evaluations": sim.self_evaluations - before,
                       "self_collisions": m.self_collisions, "self_collision_steps": m.self_collision_steps,
                       "min_self_clearance_m": m.min_self_clearance}
    episode = {"off": {"wall_s": np.inf}, "on": {"wall_s": np.inf}}
    for _ in range(3):  # alternated, the best of three each: a shared machine's noise
        for on in (False, True):
            sim = Simulator(robot, load_scenario("fig2"), SimConfig(self_collision=on))
            t0 = time.perf_counter()
            for _ in range(3000):  # 3 s of sim time, the arm at rest among the moving spheres
                sim.step(1)
            e = episode["on" if on else "off"]
            e["wall_s"] = min(e["wall_s"], time.perf_counter() - t0)
            e["self_evaluations"] = sim.self_evaluations
    doc = {
        "bench": "self-collision", "date": date.today().isoformat(), "host": platform.node(), "cpus": os.cpu_count(),
        "machine": platform.processor() or platform.machine(), "pairs": int(len(check.pairs)),
        "configs": args.configs,
        "random": {"pruned_ms": pruned_s * 1e3, "brute_force_ms": brute_s * 1e3, "speedup": brute_s / pruned_s,
                   "mean_pairs_evaluated": float(np.mean([e.pairs_evaluated for e in evals])),
                   "in_contact_fraction": float(np.mean([e.collision for e in evals]))},
        "fig2_start": {"pruned_ms": start_pruned * 1e3, "brute_force_ms": start_brute * 1e3,
                       "speedup": start_brute / start_pruned, "clearance_m": check.evaluate(start).minimum},
        "sweep_into_contact": sweep | {"evaluations_saved": sweep["fixed"]["self_evaluations"] / sweep["adaptive"]["self_evaluations"],
                                       "same_result": all(sweep["adaptive"][k] == sweep["fixed"][k] for k in
                                                          ("self_collisions", "self_collision_steps", "min_self_clearance_m"))},
        "fig2_3s_at_rest": episode | {"overhead": episode["on"]["wall_s"] / episode["off"]["wall_s"]},
    }
    write_result(out, doc)
    r, s = doc["random"], doc["sweep_into_contact"]
    print(f"per evaluation: {r['pruned_ms']:.3f} ms vs brute force {r['brute_force_ms']:.3f} ms ({r['speedup']:.1f}x), "
          f"{r['mean_pairs_evaluated']:.1f} of {doc['pairs']} pairs; sweep: {s['evaluations_saved']:.1f}x fewer evaluations, "
          f"same result {s['same_result']}; fig2 at rest: {doc['fig2_3s_at_rest']['overhead']:.3f}x the sim's wall time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
