"""The ``dask`` executor on a real Dask cluster: a ``dask scheduler`` and ``dask worker``
processes started here (not a LocalCluster).  Artifact ids equal a serial run's, through
the API and the CLI; a worker SIGKILLed mid-chunk costs nothing but time; a worker that
cannot see the store stops the run with one line; progress lines reach the client and
Dask's INFO chatter does not."""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from capture_pipeline.engine import executors, registry
from capture_pipeline.engine import workspace as wsmod
from capture_pipeline.engine.events import EventLog
from capture_pipeline.engine.executors import STORE_NEEDED, DaskExecutor
from capture_pipeline.engine.runner import Runner
from capture_pipeline.errors import ConfigError
from capture_pipeline.store import Store, verify
from capture_pipeline.store.gc import gc
from tests.conftest import ROOT, toy_workspace

pytest.importorskip("distributed")

REFS = ["rig/r1/toy_rig", "subject/s1/toy_frames", "subject/s1/toy_source", "subject/s1/toy_sum"]
SLOW = "sleep = 0.3"          # per chunk: a worker can be killed in the middle of one
START_S = 60                  # for the scheduler and workers to come up


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _unshare() -> list[str] | None:
    """A command prefix that runs a program in its own mount namespace, or None here."""
    exe = shutil.which("unshare")
    if exe is None or not sys.platform.startswith("linux"):
        return None
    cmd = [exe, "--mount", "--propagation", "private"] + ([] if os.geteuid() == 0 else ["--map-root-user"])
    try:
        ok = subprocess.run([*cmd, "sh", "-c", "mount -t tmpfs tmpfs /mnt"], capture_output=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return cmd if ok.returncode == 0 else None


class Cluster:
    """A scheduler and workers, each a subprocess in its own process group."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        tmp.mkdir(parents=True, exist_ok=True)
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.procs: list[subprocess.Popen] = []
        self.client = None

    def _start(self, cmd: list[str], name: str, env: dict | None = None) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")
        p = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, **(env or {})), stdout=log, stderr=log,
                             start_new_session=True)
        log.close()
        self.procs.append(p)
        return p

    def start(self, workers: int = 2, env: dict | None = None) -> Cluster:
        self._start([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                     "--port", str(self.port), "--no-dashboard", "--idle-timeout", "600"], "scheduler")
        for i in range(workers):
            self.add_worker(f"worker{i}", env=env)
        from distributed import Client

        self.client = Client(self.address, timeout=START_S, set_as_default=False)
        self.wait_workers(workers)
        return self

    def add_worker(self, name: str, prefix: tuple[str, ...] = (), env: dict | None = None) -> subprocess.Popen:
        (self.tmp / name).mkdir(exist_ok=True)
        return self._start([*prefix, sys.executable, "-m", "distributed.cli.dask_worker", self.address,
                            "--name", name, "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                            "--death-timeout", "60",
                            "--local-directory", str(self.tmp / name)], name, env)

    def workers(self) -> dict[str, int]:
        """worker address -> pid of the process that runs its tasks."""
        return self.client.run(os.getpid)

    def address_of(self, name: str) -> str:
        return next(a for a, w in self.client.scheduler_info(n_workers=-1)["workers"].items() if w["name"] == name)

    def wait_workers(self, n: int) -> None:
        t0 = time.time()
        while len(self.client.scheduler_info(n_workers=-1)["workers"]) != n:
            for p in self.procs:
                assert p.poll() is None, f"a cluster process ended: {p.args}; see {self.tmp}/*.log"
            assert time.time() - t0 < START_S, f"{n} worker(s) not registered in {START_S} s; see {self.tmp}/*.log"
            time.sleep(0.1)

    def kill(self, p: subprocess.Popen) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        if p in self.procs:
            self.procs.remove(p)

    def close(self) -> None:
        if self.client is not None:
            with contextlib.suppress(Exception):
                self.client.close(timeout=5)
        for p in reversed(list(self.procs)):
            self.kill(p)


@contextlib.contextmanager
def _cluster(tmp: Path, workers: int = 2, env: dict | None = None):
    c = Cluster(tmp)
    try:
        yield c.start(workers, env)
    finally:
        c.close()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Scheduler + two workers for the module; the workers log in-task progress lines."""
    with _cluster(tmp_path_factory.mktemp("cluster"), env={"TOY_TRACK_S": "0"}) as c:
        yield c


@pytest.fixture(scope="module")
def toy_stages():
    with registry.isolated():
        import tests.toy_stages as ts

        importlib.reload(ts)
        yield ts


def _ws(tmp: Path, slow: bool = False) -> Path:
    d = toy_workspace(tmp, n_frames=60, chunk=10)
    if slow:
        t = (d / "workspace.toml").read_text().replace("chunk_frames = 10", f"chunk_frames = 10\n{SLOW}")
        (d / "workspace.toml").write_text(t)
    return d


def _run(d: Path, executor=None) -> tuple[Runner, dict[str, str]]:
    ws = wsmod.load(d)
    r = Runner(ws, executor=executor, events=EventLog(ws.log_dir / "events.jsonl", progress=False))
    try:
        done = r.run()
    finally:
        r.executor.close()
    return r, {n.ref: a for n, a in done.items()}


@pytest.fixture(scope="module")
def serial_ids(toy_stages, tmp_path_factory):
    _, ids = _run(_ws(tmp_path_factory.mktemp("serial")))
    assert sorted(ids) == REFS
    return ids


def _env():
    return dict(os.environ, CAPTURE_PIPELINE_STAGES="tests.toy_stages", CAPTURE_PIPELINE_NO_BUILTIN="1",
                PYTHONPATH=str(ROOT))


def _cli(d: Path, scheduler: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "capture_pipeline.cli", "run", "-w", str(d), "--executor", "dask",
                             "--scheduler", scheduler], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=ROOT)


def _done(p: subprocess.Popen) -> tuple[int, str]:
    """Wait for a CLI run: its exit status and stderr."""
    try:
        _out, err = p.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        p.kill()
        raise
    return p.returncode, err


def test_remote_scheduler_gives_serial_ids(toy_stages, serial_ids, cluster, tmp_path, caplog):
    """Runner + DaskExecutor(scheduler=...): every chunk on the cluster's workers, ids as
    serial, store clean; the workers' in-task progress lines arrive in this process."""
    caplog.set_level(logging.INFO)
    d = _ws(tmp_path / "ws")
    r, ids = _run(d, DaskExecutor(scheduler=cluster.address))
    assert ids == serial_ids
    assert verify(r.store).ok
    msgs = [rec.getMessage() for rec in caplog.records]
    assert "subject/s1/toy_frames: 6/6 chunks" in msgs
    assert any(m.startswith("toy_frames frames 50-59: 10/10 frames (") for m in msgs), msgs
    forwarded = [rec for rec in caplog.records if rec.name == "capture_pipeline.engine.progress"]
    assert {getattr(rec, "worker", None) for rec in forwarded} <= set(cluster.workers())
    assert not [rec for rec in caplog.records if rec.name.startswith("distributed") and rec.levelno < logging.WARNING]


def test_cli_scheduler_exit_0_same_refs_progress_and_no_dask_chatter(serial_ids, cluster, tmp_path):
    """`capture-pipeline run --executor dask --scheduler tcp://...` exits 0 with the serial
    run's refs; stderr has the per-chunk and the in-task progress lines, not Dask's INFO."""
    d = _ws(tmp_path / "ws")
    rc, err = _done(_cli(d, cluster.address))
    assert rc == 0, err
    assert Store(str(d / "store")).refs() == serial_ids
    assert "subject/s1/toy_frames: 6 chunk(s) to compute" in err
    assert "subject/s1/toy_frames: 6/6 chunks" in err
    assert "toy_frames frames 0-9: 10/10 frames (" in err
    for chatter in ("Receive client connection", "Remove client", "Starting established connection",
                    " - INFO - "):
        assert chatter not in err, err


def test_local_cluster_progress_without_dask_info(toy_stages, serial_ids, tmp_path, caplog, monkeypatch):
    """A LocalCluster too: the pipeline's progress lines (also from inside the worker
    processes) and no INFO from `distributed` while it runs; its level is restored after."""
    monkeypatch.setenv("TOY_TRACK_S", "0")
    caplog.set_level(logging.INFO)
    before = logging.getLogger("distributed").level
    d = _ws(tmp_path / "ws")
    r, ids = _run(d, DaskExecutor(1))
    assert ids == serial_ids
    msgs = [rec.getMessage() for rec in caplog.records]
    assert "subject/s1/toy_frames: 6/6 chunks" in msgs
    assert any(m.startswith("toy_frames frames 0-9: 10/10 frames (") for m in msgs), msgs
    assert not [rec for rec in caplog.records if rec.name.startswith("distributed") and rec.levelno < logging.WARNING]
    assert logging.getLogger("distributed").level == before


def test_unreachable_scheduler_is_one_config_error(monkeypatch):
    """Nothing listening at --scheduler: a ConfigError (exit 2) naming the address, one line."""
    monkeypatch.setattr(executors, "CONNECT_S", 1.0)
    addr = f"tcp://127.0.0.1:{_free_port()}"
    ex = DaskExecutor(scheduler=addr)
    try:
        with pytest.raises(ConfigError) as err:
            list(ex.map(str, [1]))
    finally:
        ex.close()
    msg = str(err.value)
    assert msg.startswith(f"--scheduler {addr}: no Dask scheduler answered (") and "\n" not in msg, msg
    assert msg.endswith("expected the tcp://HOST:PORT that `dask scheduler` prints"), msg


def test_worker_sigkilled_mid_chunk_run_completes_identical_ids(toy_stages, cluster, tmp_path):
    """SIGKILL the worker that is computing a chunk: Dask gives the chunk to the other
    worker (or the restarted one), the run ends with the serial run's ids, `verify` is
    clean and the only leftovers are temp files that `gc` removes."""
    _, ref = _run(_ws(tmp_path / "ref", slow=True))
    d = _ws(tmp_path / "ws", slow=True)
    log = d / "logs" / "events.jsonl"
    pids = cluster.workers()
    killed: list[tuple[str, object]] = []
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            if log.exists() and '"stage": "toy_frames"' in log.read_text():
                busy = cluster.client.run(lambda dask_worker: len(dask_worker.state.executing))
                addr = next((a for a, n in sorted(busy.items()) if n), None)
                if addr is not None:  # a chunk of 0.3 s started there a moment ago
                    os.kill(pids[addr], signal.SIGKILL)
                    killed.append((addr, pids[addr]))
                    return
            time.sleep(0.02)

    def killer():
        try:
            watch()
        except BaseException as exc:  # seen by the assertion below
            killed.append(("error", repr(exc)))

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    try:
        r, ids = _run(d, DaskExecutor(scheduler=cluster.address))
    finally:
        stop.set()
        t.join(10)
    assert killed and killed[0][0] != "error", killed or "no worker was killed: the chunks ran too fast"
    assert killed[0][0] not in cluster.workers()  # gone; its nanny starts a new one
    cluster.wait_workers(len(pids))
    assert ids == ref
    st = Store(str(d / "store"))
    assert st.refs() == ref
    assert verify(st).ok
    left = list(st.backend.list_temp())
    rep = gc(st, dry_run=False)
    assert rep.objects == 0 and rep.temp_files == len(left)
    assert not list(st.backend.list_temp())
    assert verify(st).ok and st.refs() == ref


def test_workers_that_cannot_see_the_store_stop_the_run_with_one_line(cluster, tmp_path):
    """Two workers in mount namespaces of their own: one with workspace A hidden under a
    tmpfs (A's store folder does not exist there), one with an empty tmpfs at B's store
    path (a folder, but not B's store).  A run of each workspace through the CLI exits 3
    with one line naming that worker, the store and what workers need; no task ran (no
    action entry, no ref)."""
    pre = _unshare()
    if pre is None:
        pytest.skip("needs `unshare --mount` (Linux mount namespaces)")
    a, b = _ws(tmp_path / "a"), _ws(tmp_path / "b")
    for d in (a, b):
        (d / "store").mkdir()
    n = len(cluster.workers())
    blind = {}
    for name, hide in (("blind-missing", a), ("blind-other", b / "store")):
        mount = f'mount -t tmpfs tmpfs "{hide}" && exec "$0" "$@"'
        blind[name] = cluster.add_worker(name, prefix=(*pre, "sh", "-c", mount))
    try:
        cluster.wait_workers(n + 2)
        runs = {d: _cli(d, cluster.address) for d in (a, b)}
        results = {d: _done(p) for d, p in runs.items()}
        addr = {name: cluster.address_of(name) for name in blind}
    finally:
        for w in blind.values():
            cluster.kill(w)
        cluster.wait_workers(n)
    for d, name, why in ((a, "blind-missing", "the folder does not exist there"),
                         (b, "blind-other", "what it finds there is not the client's store (the client's"
                                            " probe file is not in it)")):
        rc, err = results[d]
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc == 3 and len(lines) == 1, err
        want = f"error: store {d / 'store'}: worker {addr[name]} cannot use it: {why}; {STORE_NEEDED}"
        assert lines[0] == want, lines[0]
        st = Store(str(d / "store"))
        assert not st.refs() and not list(st.actions()) and not list(st.backend.list_temp())
