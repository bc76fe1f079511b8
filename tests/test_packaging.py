"""The installed package, as ``docker/Dockerfile`` builds it, run as ``docker/compose.yaml`` runs it.

Everything else in the suite runs the source tree (an editable install). A container runs a
non-editable install of the Dockerfile's build context instead, so a data file left out of the
wheel (the shipped weights, the scenarios, the protocol's vectors) or code that finds files
through the checkout would pass every other test and break every deployment. There is no Docker
engine on the CI machine, so this test does what the image does without one:

* copies the Dockerfile's ``COPY`` sources into a fresh build context and installs it with pip,
  non-editable, into a directory of its own (no dependencies: the venv has them);
* starts compose's four services (router, idf-server, sim, controller) as real processes with
  their compose commands — the router's host name mapped to loopback, a free port for 7447 — from
  an empty working directory, with only the installed copy on ``PYTHONPATH``;
* checks that every service imports from the installed copy, that the server answers a query
  through the router with the shipped model (equal to the weights evaluated here), and that the
  controller drives the simulated arm to the scenario's goal, as ``docker compose up`` should
  (in real time: whether it kept clear of the spheres on a loaded box is not this test's
  question).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from idf.model.weights import load_weights
from protocol import IdfClient, Topics, ZenohOptions, open_session
from services.orchestrate import ServiceProcess, free_port

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "docker" / "Dockerfile"
COMPOSE = ROOT / "docker" / "compose.yaml"
SHIPPED = ROOT / "services" / "idf_server" / "models" / "panda.npz"
ENTRY_POINTS = ("idf-server", "idf-sim", "idf-controller", "idf-data", "idf-train", "idf-eval")
READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])

pytestmark = pytest.mark.timeout(420)


def _copy_sources(dockerfile: Path) -> list[str]:
    """The build-context paths the Dockerfile's ``COPY`` lines take (``--from`` stages skipped)."""
    sources: list[str] = []
    for line in dockerfile.read_text().splitlines():
        parts = line.split("#", 1)[0].split()
        if not parts or parts[0].upper() != "COPY" or any(p.startswith("--from") for p in parts):
            continue
        sources += [p for p in parts[1:-1] if not p.startswith("--")]
    return sources


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The Dockerfile's build context installed non-editable; returns the install directory."""
    base = tmp_path_factory.mktemp("packaging")
    context, site = base / "context", base / "site"
    context.mkdir()
    sources = _copy_sources(DOCKERFILE)
    assert {"pyproject.toml", "idf", "protocol", "services"} <= set(sources), sources
    for src in sources:
        path = ROOT / src
        if path.is_dir():
            shutil.copytree(path, context / src, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(path, context / src)
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--no-compile", "--disable-pip-version-check", "--target", str(site), str(context)],
                   check=True, capture_output=True, text=True, timeout=300)
    return site


def _env(site: Path) -> dict[str, str]:
    """Only the installed copy on the path: the venv's editable finder comes after PYTHONPATH."""
    return {"PYTHONPATH": str(site), "PYTHONNOUSERSITE": "1", "IDF_SCENARIOS": ""}


def test_the_wheel_carries_its_data_files_and_imports_from_itself(installed, tmp_path):
    for name in ENTRY_POINTS:
        assert (installed / "bin" / name).is_file(), f"entry point {name} not installed"
    probe = (
        "import json, idf, protocol, services\n"
        "from services.idf_server.server import DEFAULT_MODEL\n"
        "from idf.model.weights import load_weights\n"
        "from idf.sim.scenario import available_scenarios, load_scenario\n"
        "from idf.robot import load_robot\n"
        "from protocol.make_vectors import VECTORS_DIR\n"
        "print(json.dumps({'files': [m.__file__ for m in (idf, protocol, services)],\n"
        "  'model': str(DEFAULT_MODEL), 'model_id': load_weights(DEFAULT_MODEL).model_id,\n"
        "  'scenarios': [n for n in available_scenarios() if load_scenario(n)],\n"
        "  'dof': load_robot('panda').dof, 'vectors': len(list(VECTORS_DIR.glob('*.bin')))}))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=os.environ | _env(installed),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    for f in got["files"] + [got["model"]]:
        assert Path(f).resolve().is_relative_to(installed.resolve()), f"{f} is not the installed copy"
    assert got["model_id"] == load_weights(SHIPPED).model_id
    shipped_scenarios = sorted(p.stem for p in (ROOT / "services" / "sim" / "scenarios").glob("*.toml"))
    assert got["scenarios"] == shipped_scenarios
    assert got["dof"] == 7
    assert got["vectors"] == len(list((ROOT / "protocol" / "vectors").glob("*.bin"))) > 0


def _compose_argv(command: list[str], site: Path, port: int) -> list[str]:
    """A compose command with the container's names made local: ``python`` and the entry points
    → this interpreter (running the installed scripts), the router's endpoints → loopback."""
    argv = [str(a) for a in command]
    if argv[0] == "python":
        argv = [sys.executable, *argv[1:]]
    elif argv[0] in ENTRY_POINTS:
        argv = [sys.executable, str(site / "bin" / argv[0]), *argv[1:]]
    else:
        raise AssertionError(f"compose command {argv[0]!r}: not python nor an idf entry point")
    return [re.sub(r"^tcp/(0\.0\.0\.0|router):7447$", f"tcp/127.0.0.1:{port}", a) for a in argv]


def test_compose_services_run_from_the_installed_package(installed, tmp_path):
    compose = yaml.safe_load(COMPOSE.read_text())["services"]
    assert set(compose) == {"router", "idf-server", "sim", "controller"}
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logs, workdir = tmp_path / "logs", tmp_path / "work"
    logs.mkdir(), workdir.mkdir()
    env = _env(installed) | {"OMP_NUM_THREADS": "1"}
    procs: dict[str, ServiceProcess] = {}
    session = None
    try:
        for name in ("router", "idf-server", "sim", "controller"):  # compose's depends_on order
            argv = _compose_argv(compose[name]["command"], installed, port)
            procs[name] = ServiceProcess(name, argv, logs, env=env, cwd=workdir)
            if name == "router":
                time.sleep(1.0)  # let it listen before the clients connect (they retry anyway)
        session = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        client = IdfClient(session)
        status = None
        end = time.monotonic() + 240.0  # a first CPU start compiles the Warp kernels
        while status is None and time.monotonic() < end:
            for p in procs.values():
                p.check_alive()
            try:
                status = client.status(timeout=1.0)
            except Exception:  # noqa: BLE001 - not up yet
                time.sleep(0.5)
        assert status is not None, "idf-server never answered through the router:\n" + procs["idf-server"].tail()
        weights = load_weights(SHIPPED)
        assert status.model_id == weights.model_id

        rng = np.random.default_rng(0)
        q = READY + rng.uniform(-0.3, 0.3, (4, 7))
        points = rng.uniform([-0.6, -0.6, 0.0], [0.6, 0.6, 1.0], (32, 3))
        res = client.query(q, points, mode="grid", timeout=30.0)
        ref = weights.forward(np.repeat(q, len(points), 0), np.tile(points, (len(q), 1))).reshape(res.distances.shape)
        np.testing.assert_allclose(res.distances, ref, atol=1e-4)

        metrics = Topics(session).metrics_subscriber()
        reached = None
        end = time.monotonic() + 60.0
        while time.monotonic() < end:
            for p in procs.values():
                p.check_alive()
            m = metrics.latest()
            if m is not None and m.reached:
                reached = m
                break
            time.sleep(0.2)
        assert reached is not None, ("the controller never reached the goal; last metrics "
                                     f"{metrics.latest()}\n{procs['controller'].tail()}")
        # (no collision assertion: compose runs the sim in real time, and on a loaded 2-core box
        # a late tick can cost millimetres; avoidance is tested in lockstep elsewhere)
        assert reached.self_collision_count == 0 and reached.min_self_clearance_m > 0.05, reached  # 1.5 from the wheel
        for name, p in procs.items():
            assert p.alive, f"{name} exited:\n{p.tail()}"
    finally:
        if session is not None:
            session.close()
        for p in reversed(list(procs.values())):
            p.stop(grace_s=10.0)
