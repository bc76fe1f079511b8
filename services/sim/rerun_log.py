"""rerun view of the simulator: robot meshes with per-link transforms, obstacles, goal, metrics.

Entities (all in the robot's base frame, metres; timeline ``sim_time`` in seconds):

* ``world/robot/<object>`` — each collision object (the geometry the ground truth uses): its
  mesh (coal BVH triangles) or box, logged once (static), and a ``Transform3D`` per frame;
* ``world/robot_spheres`` — the conservative sphere model MPPI's self-collision term uses
  (``idf.spheres``: balls covering every object that can touch another link), translucent, per
  frame;
* ``world/obstacles/spheres`` — sphere centers with radii (red, per frame);
  ``world/obstacles/<cloud>`` — point clouds (logged when a scenario is loaded);
* ``world/goal`` — goal position (green) and the tool z axis it asks for;
* ``metrics/min_clearance`` (m), ``metrics/in_collision`` (0/1), ``metrics/collisions``
  (events so far), ``clearance/<link>`` (m, per link), ``metrics/position_error`` (m),
  ``metrics/self_clearance`` (m, between the robot's own links) and ``metrics/self_collisions``.

Logging is decimated to ``rate_hz`` of *sim* time (default 30 Hz), so a lockstep run gives the
same recording on any machine and the sim is not slowed down. One :class:`RerunLog` owns its own
``RecordingStream`` (no global state); sinks: ``save`` (an ``.rrd`` file) and/or ``spawn`` (a
live viewer).
"""

from __future__ import annotations

import logging

import coal
import numpy as np
import rerun as rr

from idf.distances import mesh_arrays
from idf.sim.simulator import Simulator
from idf.spheres import COARSE_BULGE, robot_spheres

log = logging.getLogger("idf.sim.rerun")

ROBOT_COLOR = (200, 200, 210, 255)
SPHERE_COLOR = (230, 40, 40, 200)
MODEL_COLOR = (90, 160, 230, 60)  # the robot's sphere model: translucent blue
CLOUD_COLOR = (120, 120, 255, 255)
GOAL_COLOR = (40, 200, 60, 255)


def mesh_of(geometry) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices (V, 3) m float32, triangles (T, 3) uint32) of a coal BVH mesh, in its own frame."""
    mesh = mesh_arrays(geometry)
    return None if mesh is None else (mesh[0].astype(np.float32), mesh[1].astype(np.uint32))


class RerunLog:
    """Streams one simulator's episodes to rerun (see the module docstring)."""

    def __init__(self, sim: Simulator, save: str | None = None, spawn: bool = False, rate_hz: float = 30.0,
                 application_id: str = "idf-sim"):
        if not (save or spawn):
            raise ValueError("RerunLog needs a sink: save=PATH and/or spawn=True")
        self.sim = sim
        self.period = 1.0 / float(rate_hz)
        self.rec = rr.RecordingStream(application_id)
        self.rec.set_log_time_enabled(False)  # sim_time is the clock; keeps lockstep runs reproducible
        if save and spawn:
            self.rec.spawn(connect=False)  # start a viewer, then stream to it and to the file
            self.rec.set_sinks(rr.FileSink(str(save)), rr.GrpcSink())
        elif save:
            self.rec.save(save)
        else:
            self.rec.spawn()
        self._next_t = -np.inf
        self.frames = 0
        self._log_robot()
        self.log_scenario()

    # ------------------------------------------------------------------------------ static
    def _log_robot(self) -> None:
        robot = self.sim.robot
        self._paths = []
        for ids, link in zip(robot.link_geometry_ids, robot.link_names):
            for gid in ids:
                obj = robot.geom_model.geometryObjects[gid]
                path = f"world/robot/{link}/{obj.name}"
                mesh = mesh_of(obj.geometry)
                if mesh is not None:
                    self.rec.log(path, rr.Mesh3D(vertex_positions=mesh[0], triangle_indices=mesh[1],
                                                 albedo_factor=ROBOT_COLOR), static=True)
                elif isinstance(obj.geometry, coal.Box):
                    self.rec.log(path, rr.Boxes3D(half_sizes=[np.array(obj.geometry.halfSide)],
                                                  colors=[ROBOT_COLOR], fill_mode="solid"), static=True)
                else:
                    log.warning("rerun: no view for %s (%s)", obj.name, type(obj.geometry).__name__)
                self._paths.append((gid, path))
        self._spheres = robot_spheres(robot, (COARSE_BULGE,))[0] if robot.self_collision_pairs else None

    def log_scenario(self) -> None:
        """Log what a scenario fixes: clouds and goal (call after a load or a seed change)."""
        sc = self.sim.scenario
        self.rec.set_time("sim_time", duration=self.sim.t)
        for cloud in sc.point_clouds:
            self.rec.log(f"world/obstacles/{cloud.name}",
                         rr.Points3D(cloud.points, radii=0.004, colors=[CLOUD_COLOR]))
        goal = sc.goal
        self.rec.log("world/goal", rr.Points3D([goal.position], radii=max(goal.position_tolerance, 0.01),
                                               colors=[GOAL_COLOR], labels=["goal"]))
        rot = goal.rotation()
        if rot is not None:
            self.rec.log("world/goal/tool_z", rr.Arrows3D(vectors=[0.1 * rot[:, 2]], origins=[goal.position],
                                                          colors=[GOAL_COLOR]))
        self.rec.log("metrics/episode", rr.TextLog(f"scenario {sc.name!r} seed {sc.seed}"))
        self._next_t = -np.inf

    # ------------------------------------------------------------------------------ per frame
    def maybe_log(self) -> bool:
        """Log a frame if ``rate_hz`` of sim time has passed since the last one."""
        t = self.sim.t
        if t + 1e-12 < self._next_t:
            return False
        self._next_t = t + self.period
        self.log_frame()
        return True

    def log_frame(self) -> None:
        sim, rec = self.sim, self.rec
        st = sim.state()
        rec.set_time("sim_time", duration=st.t)
        placements = sim.robot.geometry_placements(st.q)
        for gid, path in self._paths:
            pose = placements[gid]
            rec.log(path, rr.Transform3D(translation=pose.translation, mat3x3=pose.rotation))
        if self._spheres is not None:
            rec.log("world/robot_spheres", rr.Points3D(self._spheres.world_centers(sim.robot, st.q),
                                                       radii=self._spheres.radius, colors=[MODEL_COLOR]))
        obs = sim.obstacles()
        if len(obs.sphere_names):
            rec.log("world/obstacles/spheres", rr.Points3D(obs.sphere_centers, radii=obs.sphere_radii,
                                                           colors=[SPHERE_COLOR], labels=list(obs.sphere_names)))
        c = sim.clearance
        m = sim.metrics()
        if np.isfinite(c.minimum):
            rec.log("metrics/min_clearance", rr.Scalars(c.minimum))
            for name, d in zip(sim.robot.link_names, c.links):
                rec.log(f"clearance/{name}", rr.Scalars(float(d)))
        rec.log("metrics/in_collision", rr.Scalars(float(c.collision)))
        rec.log("metrics/collisions", rr.Scalars(float(m.collisions)))
        sc = sim.self_clearance
        if np.isfinite(sc.minimum):
            rec.log("metrics/self_clearance", rr.Scalars(sc.minimum))
            rec.log("metrics/self_collisions", rr.Scalars(float(m.self_collisions)))
        if np.isfinite(m.position_error):
            rec.log("metrics/position_error", rr.Scalars(m.position_error))
        self.frames += 1

    def close(self) -> None:
        """Flush and close the sinks (the .rrd is complete afterwards)."""
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
