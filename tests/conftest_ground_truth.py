"""Independent references for the ground-truth tests (no pinocchio, no coal).

* forward kinematics by composing the URDF's joint origins by hand (xml + numpy);
* collision geometry read straight from the URDF and the binary STL files;
* brute-force point-to-triangle distances (Ericson, Real-Time Collision Detection 5.1.5),
  analytic point-to-box distances and a ray-parity inside test (Moller-Trumbore).

Shared by tests/test_robot.py, tests/test_distances.py and tests/test_dataset.py.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from idf.robot import RobotConfig, share_dir

READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])


def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def origin(el: ET.Element | None) -> np.ndarray:
    T = np.eye(4)
    if el is not None:
        T[:3, :3] = rpy_matrix(np.array([float(v) for v in el.get("rpy", "0 0 0").split()]))
        T[:3, 3] = [float(v) for v in el.get("xyz", "0 0 0").split()]
    return T


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@dataclass
class Collision:
    link: str  # URDF link
    placement: np.ndarray  # (4, 4) in the link frame
    kind: str  # "mesh" | "box"
    triangles: np.ndarray | None  # (T, 3, 3) in the object frame (mesh)
    half: np.ndarray | None  # (3,) half sizes (box)


class UrdfChain:
    """The URDF of a robot config, evaluated by hand."""

    def __init__(self, config: RobotConfig):
        self.config = config
        self.root = ET.parse(share_dir() / config.urdf).getroot()
        self.joints = {j.get("name"): j for j in self.root.findall("joint")}
        self.child_joint = {j.find("child").get("link"): j for j in self.joints.values()}

    def limits(self, joint: str) -> tuple[float, float, float]:
        lim = self.joints[joint].find("limit")
        return float(lim.get("lower")), float(lim.get("upper")), float(lim.get("velocity"))

    def link_pose(self, link: str, q: np.ndarray) -> np.ndarray:
        values = dict(zip(self.config.joints, q)) | self.config.locked_joints
        chain = []
        while link in self.child_joint:
            j = self.child_joint[link]
            chain.append(j)
            link = j.find("parent").get("link")
        T = np.eye(4)
        for j in reversed(chain):
            T = T @ origin(j.find("origin"))
            kind = j.get("type")
            if kind in ("revolute", "continuous", "prismatic"):
                axis = np.array([float(v) for v in j.find("axis").get("xyz").split()])
                M = np.eye(4)
                if kind == "prismatic":
                    M[:3, 3] = axis * values[j.get("name")]
                else:
                    M[:3, :3] = axis_angle(axis, values[j.get("name")])
                T = T @ M
        return T

    def collisions(self, link: str) -> list[Collision]:
        out = []
        el = next(e for e in self.root.findall("link") if e.get("name") == link)
        for c in el.findall("collision"):
            geo = c.find("geometry")
            mesh, box = geo.find("mesh"), geo.find("box")
            if mesh is not None:
                path = share_dir() / mesh.get("filename").removeprefix("package://")
                scale = np.array([float(v) for v in mesh.get("scale", "1 1 1").split()])
                out.append(Collision(link, origin(c.find("origin")), "mesh", read_stl(path) * scale, None))
            elif box is not None:
                size = np.array([float(v) for v in box.get("size").split()])
                out.append(Collision(link, origin(c.find("origin")), "box", None, size / 2))
        return out


@lru_cache(maxsize=4)
def chain(name: str = "panda") -> UrdfChain:
    return UrdfChain(RobotConfig.named(name))


def read_stl(path: Path) -> np.ndarray:
    """Triangles (T, 3, 3) of a binary STL file."""
    raw = Path(path).read_bytes()
    n = int(np.frombuffer(raw, dtype="<u4", count=1, offset=80)[0])
    rec = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    assert len(raw) == 84 + 50 * n, f"{path}: not a binary STL"
    return np.frombuffer(raw, dtype=rec, count=n, offset=84)["v"].astype(np.float64)


def point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Unsigned distance from each point p (P, 3) to the triangle soup tri (T, 3, 3) → (P,)."""
    out = np.empty(len(p))
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, bc = b - a, c - a, c - b
    for i, x in enumerate(p):
        ap, bp, cp = x - a, x - b, x - c
        d1, d2 = np.einsum("tk,tk->t", ab, ap), np.einsum("tk,tk->t", ac, ap)
        d3, d4 = np.einsum("tk,tk->t", ab, bp), np.einsum("tk,tk->t", ac, bp)
        d5, d6 = np.einsum("tk,tk->t", ab, cp), np.einsum("tk,tk->t", ac, cp)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = va + vb + vc
            v_in, w_in = vb / denom, vc / denom
            t_ab = d1 / (d1 - d3)
            t_ac = d2 / (d2 - d6)
            t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        closest = a + v_in[:, None] * ab + w_in[:, None] * ac  # interior (default)
        regions = [  # (condition, closest point), the first matching region wins
            ((d1 <= 0) & (d2 <= 0), a),
            ((d3 >= 0) & (d4 <= d3), b),
            ((d6 >= 0) & (d5 <= d6), c),
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + t_ab[:, None] * ab),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + t_ac[:, None] * ac),
            ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b + t_bc[:, None] * bc),
        ]
        done = np.zeros(len(a), dtype=bool)
        for cond, pt in regions:
            sel = cond & ~done
            closest[sel] = pt[sel]
            done |= sel
        out[i] = np.sqrt(np.nanmin(np.sum((closest - x) ** 2, axis=1)))
    return out


def inside_by_ray_parity(p: np.ndarray, tri: np.ndarray, seed: int = 0) -> np.ndarray:
    """Inside a closed triangle mesh (T, 3, 3): majority vote of the crossing parity of 3 random
    rays per point (Moller-Trumbore)."""
    rng = np.random.default_rng(seed)
    votes = np.zeros(len(p), dtype=int)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    for _ in range(3):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        h = np.cross(d, e2)
        det = np.einsum("tk,tk->t", e1, h)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        for i, x in enumerate(p):
            s = x - tri[:, 0]
            u = inv * np.einsum("tk,tk->t", s, h)
            qv = np.cross(s, e1)
            v = inv * (qv @ d)
            t = inv * np.einsum("tk,tk->t", e2, qv)
            hits = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
            votes[i] += int(np.sum(hits)) % 2
    return votes >= 2


def box_signed_distance(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Signed distance of points (P, 3) in the box frame to the box of half sizes ``half``."""
    d = np.abs(p) - half
    return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)


def brute_force_distances(q: np.ndarray, y: np.ndarray, name: str = "panda") -> np.ndarray:
    """Signed distances (P, K) of points y (P, 3) (base frame) to every link at q (dof,)."""
    ch = chain(name)
    out = np.empty((len(y), len(ch.config.links)))
    for k, urdf_links in enumerate(ch.config.links.values()):
        best = np.full(len(y), np.inf)
        for link in urdf_links:
            T_link = ch.link_pose(link, q)
            for col in ch.collisions(link):
                T = T_link @ col.placement
                local = (y - T[:3, 3]) @ T[:3, :3]
                if col.kind == "box":
                    d = box_signed_distance(local, col.half)
                else:
                    d = point_triangle_distance(local, col.triangles)
                    d[inside_by_ray_parity(local, col.triangles)] *= -1
                best = np.minimum(best, d)
        out[:, k] = best
    return out


def surface_points(q: np.ndarray, n_per_link: int, rng: np.random.Generator, name: str = "panda"):
    """Random points on every link's collision surface (base frame) with outward normals:
    returns (points (K*n, 3), normals (K*n, 3), link index (K*n,)). Meshes only (+ box faces)."""
    ch = chain(name)
    pts, nrm, lk = [], [], []
    for k, urdf_links in enumerate(ch.config.links.values()):
        link = urdf_links[0]
        col = ch.collisions(link)[0]
        T = ch.link_pose(link, q) @ col.placement
        tri = col.triangles
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        idx = rng.choice(len(tri), size=n_per_link, p=area / area.sum())
        u, v = rng.random((2, n_per_link))
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        t = tri[idx]
        p = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        pts.append(p @ T[:3, :3].T + T[:3, 3])
        nrm.append(n @ T[:3, :3].T)
        lk.append(np.full(n_per_link, k))
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(lk)
