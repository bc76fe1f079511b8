"""What the simulator's self-collision watch costs (idf/self_collision.py).

    python -m bench.self_collision [--configs 2000] [--out bench/results/self-collision-cpu.json]

Two ratios, each against its baseline measured in the same run:

* one evaluation: the bound-ordered search (exact coal distances until the next pair's
  bounding-ball bound is no smaller than the best found) against the brute force over every
  SRDF pair, on configurations drawn uniformly within the joint limits and on the fig2 start;
* an episode: the simulator's own schedule against evaluating at every physics step, for the
  arm swept at constant joint velocity from the ready pose into contact and back (the test's
  sweep), and the cost of the watch on a plain 1 kHz run of the fig2 scene (the simulator's wall
  time with it on against off);
* MPPI's self-collision term (the sphere lower bound, idf/control/self_distance.py): per rollout
  state, the batched spheres at N·H = 15 000 states — the coarse model alone, refined by the
  fine one where the coarse bound is inside MPPI's margin (what MPPI runs), and refined
  everywhere — against the exact bound-ordered evaluation (the baseline above) on a subset; each
  bound's tightness against coal at close range; and one MPPI step (N = 500, H = 30, no
  obstacles) with the term against without.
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
from bench.self_distance import READY, mppi_steps, per_state_us, rollout_like_states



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


def _plot(robot, levels, doc: dict, path: Path) -> None:
    """Both sphere models over the collision meshes at the ready pose, and each bound's gap to coal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from idf.distances import mesh_arrays

    fig = plt.figure(figsize=(16, 5.2))
    placements = robot.geometry_placements(READY)
    u, w = np.mgrid[0 : 2 * np.pi : 16j, 0 : np.pi : 9j]
    unit = np.stack([np.cos(u) * np.sin(w), np.sin(u) * np.sin(w), np.cos(w)])
    meshes = [mesh_arrays(robot.geom_model.geometryObjects[gid].geometry) for ids in robot.link_geometry_ids for gid in ids]
    gids = [gid for ids in robot.link_geometry_ids for gid in ids]
    surface = np.concatenate([m[0] @ placements[g].rotation.T + placements[g].translation
                              for g, m in zip(gids, meshes) if m is not None])
    for i, (spheres, name) in enumerate(zip(levels, ("coarse", "fine"))):
        ax = fig.add_subplot(1, 3, i + 1, projection="3d")
        ax.scatter(*surface.T, s=1, color="0.4")
        for c, r, k in zip(spheres.world_centers(robot, READY), spheres.radius, spheres.link):
            x, y, z = (c[:, None, None] + r * unit)
            ax.plot_wireframe(x, y, z, color=f"C{k % 10}", lw=0.3, alpha=0.5)
        ax.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]", title=f"{name}: {spheres.count} balls (ready pose)")
        ax.set_box_aspect((1, 1, 1.3))
    m = doc["mppi_sphere_term"]
    ax2 = fig.add_subplot(1, 3, 3)
    bins = np.linspace(0, 8, 33)
    for key, label in (("coarse", "coarse"), ("refined", "refined everywhere")):
        g = m["gaps"][key]
        ax2.hist(np.array(g["gaps_m"]) * 100, bins=bins, alpha=0.6, label=f"{label}: median {g['median_m'] * 100:.1f} cm")
    ax2.set(xlabel="coal distance − sphere bound [cm]", ylabel="link pairs",
            title=f"the bound's gap, clear pairs closer than 10 cm\n({len(m['gaps']['coarse']['gaps_m'])} pairs; "
                  f"violations {m['bound_violations']})")
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _mppi_term(robot, check, configs: int) -> dict:
    import torch

    from idf.control.mppi import CostConfig
    from idf.control.self_distance import SelfDistance

    sd = SelfDistance(robot)
    margin = CostConfig().self_collision_margin
    states = rollout_like_states(15000, robot.dof)
    qt = torch.tensor(states, dtype=torch.float32)
    per_state = per_state_us(sd, qt, margin, reps=6)  # µs a state (bench.self_distance: the same on a GPU)
    refined_fraction = float((sd.link_pair_distances(qt, refine_below=-np.inf) < margin).float().mean())
    exact_s = _per_call(check.evaluate, states[:300])
    # tightness per link pair against coal (uniform configurations): clear pairs closer than 10 cm
    qs = robot.random_configurations(min(configs, 500), np.random.default_rng(2))
    q64 = torch.tensor(qs, dtype=torch.float64)
    bounds = {"coarse": sd.link_pair_distances(q64, refine_below=-np.inf).numpy(),
              "refined": sd.link_pair_distances(q64).numpy()}
    gaps = {k: [] for k in bounds}
    violations = 0
    for i, q in enumerate(qs):
        per_link = check.link_pair_minima(q)
        for p, key in enumerate(map(tuple, sd.link_pairs)):
            for k, b in bounds.items():
                violations += int(b[i, p] > max(per_link[key], 0.0) + 1e-9)
                if 0 < per_link[key] < 0.1:
                    gaps[k].append(float(per_link[key] - b[i, p]))
    step = mppi_steps(robot, "cpu")
    return {"balls": {"coarse": sd.levels[0].spheres.count, "fine": sd.levels[1].spheres.count},
            "link_pairs": len(sd.link_pairs), "states": len(states), "margin_m": margin,
            "refined_fraction_at_margin": refined_fraction,
            "us_per_state": per_state,
            "exact_us_per_state": exact_s * 1e6, "speedup_at_margin": exact_s * 1e6 / per_state["refined_at_margin"],
            "gaps": {k: {"median_m": float(np.median(g)), "p90_m": float(np.percentile(g, 90)), "max_m": float(np.max(g)),
                         "gaps_m": g} for k, g in gaps.items()},
            "bound_violations": violations,
            **{k: step[k] for k in ("step_on_ms", "step_off_ms", "step_ratio", "term_ms")}}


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
    mppi = _mppi_term(robot, check, args.configs)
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
        "mppi_sphere_term": mppi,
    }
    write_result(out, doc)
    from idf.spheres import robot_spheres

    _plot(robot, robot_spheres(robot), doc, out.with_suffix(".png"))
    r, s = doc["random"], doc["sweep_into_contact"]
    print(f"per evaluation: {r['pruned_ms']:.3f} ms vs brute force {r['brute_force_ms']:.3f} ms ({r['speedup']:.1f}x), "
          f"{r['mean_pairs_evaluated']:.1f} of {doc['pairs']} pairs; sweep: {s['evaluations_saved']:.1f}x fewer evaluations, "
          f"same result {s['same_result']}; fig2 at rest: {doc['fig2_3s_at_rest']['overhead']:.3f}x the sim's wall time")
    us, g = mppi["us_per_state"], mppi["gaps"]
    print(f"MPPI sphere term: {us['coarse']:.2f} us/state coarse, {us['refined_at_margin']:.2f} refined inside the "
          f"margin ({mppi['refined_fraction_at_margin'] * 100:.1f} % of entries), {us['refined']:.1f} refined everywhere; "
          f"exact {mppi['exact_us_per_state']:.0f} us/state ({mppi['speedup_at_margin']:.0f}x); gap to coal below 10 cm: "
          f"median {g['coarse']['median_m'] * 100:.1f} cm coarse, {g['refined']['median_m'] * 100:.1f} cm refined (max "
          f"{g['refined']['max_m'] * 100:.1f}), violations {mppi['bound_violations']}; MPPI step {mppi['step_on_ms']:.1f} "
          f"vs {mppi['step_off_ms']:.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
