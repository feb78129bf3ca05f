"""Shared fixtures: one tiny-profile store (stage cache + MLflow sqlite) for the end-to-end
tests, so world, demonstrations and the IL checkpoint are computed once per session.

The suite runs in 2 pytest-xdist workers (pyproject's addopts). A session fixture is made once
per worker, so every test on the tiny store goes to one worker, in file order (`--dist
loadgroup`); both workers share the rest of the suite.

Every test process computes on one torch thread, as navllm's jobs do (`threads: 1`): two
workers on 2 cores, each with torch's default of a thread per core, kept both cores busy with
OpenMP threads spinning for each other (the in-process model tests took 1.2-2.1x the CPU
time, 2.4x beside other jobs).
OMP_NUM_THREADS is set before torch is imported, so processes the tests start inherit it."""
import contextlib
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest
import torch

torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("tiny_store")


def store_overrides(store: Path) -> list[str]:
    return ["profile=tiny", f"cache_dir={store}/cache", f"tracking.uri=sqlite:///{store}/mlflow.db"]


def _uses_module_fixture(item) -> bool:
    defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    return any(d.scope == "module" for ds in defs.values() for d in ds)


def pytest_collection_modifyitems(items):
    for item in items:
        if "tiny_store" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("tiny_store"))
        elif _uses_module_fixture(item):
            # a module fixture is built once per worker: one worker for all its tests builds it
            # once (test_demos' demonstrations took 12-13 s on each worker)
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    # Longest first: xdist hands out the tiny-store group (the largest unit) first, then the
    # other tests in this order, a test at a time to whichever worker is nearly out of work.
    # A long test late in the order can land after the group on the group's worker and finish
    # the suite alone; so modules with a slow test go first, whole (module fixtures).
    slow_modules = {item.module.__name__ for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.module.__name__ not in slow_modules)


# --- PostgreSQL and an MLflow tracking server, on loopback only --------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fast_dir(prefix: str) -> Path:
    """A fresh directory on tmpfs when there is one: databases fsync, and on this kind of VM
    disk that costs ~30 ms each."""
    shm = Path("/dev/shm")
    base = shm if shm.is_dir() and os.access(shm, os.W_OK) else None
    return Path(tempfile.mkdtemp(prefix=prefix, dir=base))


def _pg_bindir() -> Path | None:
    for d in sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True):
        if (d / "initdb").exists():
            return d
    found = shutil.which("initdb")
    return Path(found).parent if found else None


@pytest.fixture(scope="session")
def postgres_url():
    """A throw-away PostgreSQL cluster on 127.0.0.1 (stopped and deleted afterwards), with an
    empty database `sweeps`; `create_database(postgres_url, name)` makes more. Skipped
    without the server binaries (.ci/postgres.sh installs them), except that
    NAVLLM_REQUIRE_POSTGRES=1 (CI) makes their absence a failure."""
    bindir = _pg_bindir()
    if bindir is None:
        msg = "PostgreSQL server binaries not found: run .ci/postgres.sh"
        if os.environ.get("NAVLLM_REQUIRE_POSTGRES"):
            pytest.fail(msg)
        pytest.skip(msg)
    as_user: list[str] = []
    data = fast_dir("navllm-pg-")
    if os.geteuid() == 0:  # postgres refuses to run as root
        shutil.chown(data, "postgres", "postgres")
        as_user = ["runuser", "-u", "postgres", "--"]

    def pg(*args: str) -> None:
        subprocess.run(as_user + list(args), check=True, capture_output=True, timeout=60)

    port = free_port()
    pg(str(bindir / "initdb"), "-D", str(data / "db"), "-U", "navllm", "--auth=trust",
       "-E", "UTF8", "--no-sync")
    opts = f"-p {port} -c listen_addresses=127.0.0.1 -k {data} -c fsync=off"
    pg(str(bindir / "pg_ctl"), "-D", str(data / "db"), "-l", str(data / "server.log"),
       "-o", opts, "-w", "-t", "60", "start")
    try:
        url = f"postgresql+psycopg2://navllm@127.0.0.1:{port}/sweeps"
        create_database(url, "sweeps")
        yield url
    finally:
        subprocess.run(as_user + [str(bindir / "pg_ctl"), "-D", str(data / "db"), "-m", "fast",
                                  "-w", "-t", "60", "stop"], capture_output=True, timeout=90)
        shutil.rmtree(data, ignore_errors=True)


def create_database(postgres_url: str, name: str) -> str:
    """Create database `name` on the server of `postgres_url`; returns its URL."""
    import psycopg2
    from sqlalchemy.engine import make_url

    url = make_url(postgres_url)
    conn = psycopg2.connect(host=url.host, port=url.port, user=url.username, dbname="postgres")
    conn.autocommit = True
    conn.cursor().execute(f'CREATE DATABASE "{name}"')
    conn.close()
    return url.set(database=name).render_as_string(hide_password=False)


@contextlib.contextmanager
def running_mlflow_server(backend_uri: str, workdir: Path, env: dict):
    """`mlflow server --backend-store-uri BACKEND` on 127.0.0.1 and a free port; yields its URL
    once /health answers (bounded wait), and stops it (its whole process group) at the end.
    Artifacts go to workdir/artifacts, a path every client writes itself (as a shared
    filesystem on a cluster): a proxied `mlflow-artifacts:/` root would be out of reach of the
    clients that write to the database directly (tracking.uri=postgresql+psycopg2://...)."""
    port = free_port()
    exe = Path(sys.executable).with_name("mlflow")
    log_path = workdir / "mlflow-server.log"
    log = open(log_path, "w")
    proc = subprocess.Popen(
        [str(exe), "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
         "--backend-store-uri", backend_uri, "--default-artifact-root", str(workdir / "artifacts")],
        # no job-execution consumers (8 extra processes, unused by tracking)
        cwd=workdir, env={**env, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            if proc.poll() is not None:
                pytest.fail("mlflow server exited:\n" + log_path.read_text())
            try:
                with urllib.request.urlopen(url + "/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail("mlflow server not healthy after 90 s:\n" + log_path.read_text())
            time.sleep(0.5)
        yield url
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        log.close()
