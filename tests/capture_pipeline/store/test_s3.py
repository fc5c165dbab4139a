"""The ``s3://`` store against a real S3-protocol server on loopback (moto's, issue 16).

A workspace run with its store in a bucket (serial and process executors) gives the ids of
a local-store run, and ``verify``, ``gc``, ``checkout`` (with ``--repair``) work on it
through the CLI; creates are conditional PUTs, so of two writers of one key exactly one
wins; a connection dropped in the middle of a PUT's body leaves no object; a damaged
object is caught by every verified read and rewritten by the next write; refs are single
PUTs.

moto checks ``If-None-Match`` and then stores the object without a lock between the two,
where S3 does both as one step: the server here serves one request at a time (as one
atomic step), so that what is tested is the client's side of the protocol.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("s3fs")
pytest.importorskip("moto.server")

from capture_pipeline.errors import CorruptError
from capture_pipeline.store import FsspecBackend, Store, verify
from tests.conftest import toy_workspace

pytestmark = pytest.mark.timeout(120)  # a stuck connection fails the test, not the session

REFS = ["rig/r1/toy_rig", "subject/s1/toy_frames", "subject/s1/toy_source", "subject/s1/toy_sum"]


# ------------------------------------------------------------------ the server
@dataclass(frozen=True)
class Request:
    method: str
    path: str
    headers: dict


class _OneAtATime:
    """WSGI middleware: one request at a time, each served whole (S3's per-request
    atomicity, which moto's threaded server lacks), and a log of what was asked."""

    def __init__(self, app):
        self.app = app
        self.lock = threading.Lock()
        self.log: list[Request] = []

    def __call__(self, environ, start_response):
        with self.lock:
            headers = {k[5:].replace("_", "-").lower(): v for k, v in environ.items() if k.startswith("HTTP_")}
            if environ.get("CONTENT_LENGTH"):
                headers["content-length"] = environ["CONTENT_LENGTH"]
            self.log.append(Request(environ["REQUEST_METHOD"], environ.get("PATH_INFO", ""), headers))
            return list(self.app(environ, start_response))


class S3Server:
    """moto's S3 on 127.0.0.1 (a free port), in a thread of this process."""

    def __init__(self):
        from moto.moto_server.werkzeug_app import DomainDispatcherApplication, MotoRequestHandler, create_backend_app
        from werkzeug.serving import make_server

        logging.getLogger("werkzeug").setLevel(logging.ERROR)
        self.app = _OneAtATime(DomainDispatcherApplication(create_backend_app))
        self._server = make_server("127.0.0.1", 0, self.app, threaded=True, request_handler=MotoRequestHandler)
        self.port = self._server.server_address[1]
        self.endpoint = f"http://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def bucket(self) -> str:
        """A new empty bucket's name."""
        import fsspec

        name = f"test-{uuid.uuid4().hex[:12]}"
        fsspec.filesystem("s3").mkdir(name)
        return name

    def writes(self, since: int = 0) -> list[Request]:
        return [r for r in self.app.log[since:] if r.method in ("PUT", "POST", "DELETE")]

    def stop(self) -> None:
        self._server.shutdown()
        self._thread.join(timeout=10)


@pytest.fixture(scope="session")
def s3(tmp_path_factory):
    """A running S3 server; fake credentials and ``AWS_ENDPOINT_URL`` (which botocore
    honours) in the environment, so that every ``s3://`` store, in this process and in
    the workers it spawns, talks to it; the developer's ~/.aws is not read."""
    with pytest.MonkeyPatch.context() as mp:
        for k in ("AWS_PROFILE", "AWS_ENDPOINT_URL_S3", "AWS_SESSION_TOKEN", "AWS_SECURITY_TOKEN"):
            mp.delenv(k, raising=False)
        server = S3Server()
        empty = tmp_path_factory.mktemp("aws") / "none"
        mp.setenv("AWS_ACCESS_KEY_ID", "testing")
        mp.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        mp.setenv("AWS_DEFAULT_REGION", "us-east-1")
        mp.setenv("AWS_CONFIG_FILE", str(empty))
        mp.setenv("AWS_SHARED_CREDENTIALS_FILE", str(empty))
        mp.setenv("AWS_EC2_METADATA_DISABLED", "true")
        mp.setenv("AWS_ENDPOINT_URL", server.endpoint)
        mp.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("xdg")))  # hash cache of s3 stores
        try:
            yield server
        finally:
            server.stop()


# ------------------------------------------------------------------ a cutting proxy
class CuttingProxy:
    """A TCP proxy on loopback in front of the server.  While ``armed`` (a count of PUTs
    still to cut; -1: every one) it forwards a PUT of at least ``min_body`` bytes only up
    to half its body and then drops both connections."""

    def __init__(self, port: int, min_body: int = 64 * 1024):
        self.upstream = ("127.0.0.1", port)
        self.min_body = min_body
        self.armed = 0
        self.cuts = 0
        self._sock = socket.create_server(("127.0.0.1", 0))
        self.endpoint = f"http://127.0.0.1:{self._sock.getsockname()[1]}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while chunk := src.recv(65536):
                dst.sendall(chunk)
        except OSError:
            pass
        finally:
            _close(src, dst)

    def _serve(self, client: socket.socket) -> None:
        up = socket.create_connection(self.upstream)
        threading.Thread(target=self._pump, args=(up, client), daemon=True).start()
        buf = b""
        try:
            while True:
                while b"\r\n\r\n" not in buf:
                    chunk = client.recv(65536)
                    if not chunk:
                        return
                    buf += chunk
                head, buf = buf.split(b"\r\n\r\n", 1)
                lines = head.decode("latin-1").split("\r\n")
                hdrs = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
                assert "chunked" not in hdrs.get("transfer-encoding", ""), "the proxy expects Content-Length bodies"
                n = int(hdrs.get("content-length", 0))
                cut = self.armed != 0 and lines[0].startswith("PUT ") and n >= self.min_body
                left = n // 2 if cut else n
                up.sendall(head + b"\r\n\r\n")
                while left > 0:
                    if not buf:
                        buf = client.recv(65536)
                        if not buf:
                            return
                    piece, buf = buf[:left], buf[left:]
                    up.sendall(piece)
                    left -= len(piece)
                if cut:
                    self.cuts += 1
                    self.armed -= 1 if self.armed > 0 else 0
                    return
        except OSError:
            pass
        finally:
            _close(client, up)

    def close(self) -> None:
        self._sock.close()


def _close(*socks: socket.socket) -> None:
    for s in socks:
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        s.close()


# ------------------------------------------------------------------ helpers
def _okey(d: str) -> str:
    return f"objects/{d[:2]}/{d[2:]}"


def _cli(*args) -> str:
    from typer.testing import CliRunner

    from capture_pipeline.cli import app

    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, (args, res.output, res.exception)
    return res.output


def _on_store(ws: Path, url: str) -> Path:
    t = ws / "workspace.toml"
    t.write_text(t.read_text().replace('store = "store"', f'store = "{url}"'))
    return ws


def _files(d: Path) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------ a workspace on s3
def test_workspace_run_on_s3_matches_a_local_store_and_store_commands_work(toy, s3, tmp_path):
    """Serial and process runs into a bucket give the local run's ids; verify is clean; gc
    deletes only what no ref needs (a rerun is all cache hits); checkout writes the local
    checkout's bytes and refuses a damaged member, writing nothing; the report renders."""
    local = toy_workspace(tmp_path / "local", n_frames=40, chunk=20)
    _cli("run", "-w", local)
    want = Store(str(local / "store")).refs()
    assert sorted(want) == REFS
    bucket = s3.bucket()
    for ex in ("serial", "process"):
        url = f"s3://{bucket}/{ex}"
        ws = _on_store(toy_workspace(tmp_path / ex, n_frames=40, chunk=20), url)
        out = _cli("run", "-w", ws, "--executor", ex, "--workers", "2")
        assert "(0 cached)" in out, out
        assert Store(url).refs() == want, ex
    st = Store(url)
    assert not st.is_local and st.backend.atomic_create

    assert "0 missing, 0 corrupt" in _cli("verify", "-w", ws)
    junk = st.put_blob(b"no ref needs this")
    before = {d for d, _k in st.objects()}
    assert _cli("gc", "-w", ws).startswith("would delete 1 object(s)")
    assert {d for d, _k in st.objects()} == before  # a dry run deletes nothing
    assert _cli("gc", "-w", ws, "--yes").startswith("deleted 1 object(s)")
    assert {d for d, _k in st.objects()} == before - {junk}
    assert "(4 cached)" in _cli("run", "-w", ws)  # nothing live was deleted

    _cli("checkout", "subject/s1/toy_frames", tmp_path / "co_local", "-w", local)
    _cli("checkout", "subject/s1/toy_frames", tmp_path / "co_s3", "-w", ws)
    got = _files(tmp_path / "co_s3")
    assert got == _files(tmp_path / "co_local") and "frames/000020.npy" in got
    _cli("report", "-w", ws, "--out", tmp_path / "rep")  # members read through copy_verified
    assert (tmp_path / "rep" / "index.html").exists() and "toy_sum" in (tmp_path / "rep" / "index.html").read_text()

    # a member damaged in the bucket (same size: a cache hit does not notice, checkout does)
    aid = st.get_ref("subject/s1/toy_frames")
    d = st.get_manifest(aid)["members"]["frames/000020"]["digest"]
    good = st.backend.read(_okey(d))
    st.backend.replace(_okey(d), good[:-1] + bytes([good[-1] ^ 0xFF]), readonly=True)
    from typer.testing import CliRunner

    from capture_pipeline.cli import app

    res = CliRunner().invoke(app, ["checkout", "subject/s1/toy_frames", str(tmp_path / "co_bad"), "-w", str(ws)])
    assert isinstance(res.exception, CorruptError), res.output
    assert "frames/000020" in str(res.exception) and f"expected digest {d}" in str(res.exception)
    assert not (tmp_path / "co_bad").exists()


# ------------------------------------------------------------------ create-only under two writers
class _MeetAfterHead:
    """An s3fs filesystem whose HEAD waits for the other writer's: both writers then pass
    the create's check, and the conditional PUT alone decides."""

    def __init__(self, fs, barrier: threading.Barrier):
        self._fs, self._barrier = fs, barrier

    def call_s3(self, method, **kw):
        out = None
        try:
            out = self._fs.call_s3(method, **kw)
        finally:
            if method == "head_object":
                self._barrier.wait(timeout=10)
        return out

    def __getattr__(self, name):
        return getattr(self._fs, name)


def test_two_writers_creating_one_key_exactly_one_wins(s3):
    url = f"s3://{s3.bucket()}/store"
    meet = threading.Barrier(2)
    writers = [FsspecBackend(url, skip_instance_cache=True) for _ in range(2)]
    for w in writers:
        assert w.atomic_create
        w.fs = _MeetAfterHead(w.fs, meet)
    reader = FsspecBackend(url)
    since = len(s3.app.log)
    for rnd in range(4):
        key = f"objects/ra/ce{rnd}"
        datas = [bytes([i + 1]) * 300_000 + os.urandom(32) for i in range(2)]
        won: list[bool | None] = [None, None]

        def write(i, key=key, datas=datas, won=won):
            won[i] = writers[i].create(key, datas[i])

        ts = [threading.Thread(target=write, args=(i,)) for i in range(2)]
        for t in ts:
            t.start()
        for t in ts:
            t.join(timeout=30)
        assert sorted(won) == [False, True], (rnd, won)
        assert reader.read(key) == datas[won.index(True)]  # the winner's bytes, whole
    puts = [r for r in s3.writes(since) if "/objects/ra/" in r.path]
    assert len(puts) == 8 and all(r.method == "PUT" and r.headers.get("if-none-match") == "*" for r in puts)


# ------------------------------------------------------------------ a connection dropped mid-upload
def test_a_put_cut_halfway_leaves_no_object_and_a_rerun_stores_it(s3):
    """S3 stores a PUT only once its whole body (Content-Length bytes) has arrived."""
    bucket = s3.bucket()
    url = f"s3://{bucket}/store"
    proxy = CuttingProxy(s3.port)
    try:
        direct = Store(url)
        # one try each (s3fs's retries and botocore's): the cut is seen, not retried away
        via = Store(FsspecBackend(url, skip_instance_cache=True, endpoint_url=proxy.endpoint,
                                  config_kwargs={"retries": {"mode": "standard", "max_attempts": 1}}))
        via.backend.fs.retries = 1
        data = np.random.default_rng(0).bytes(1_000_000)
        since = len(s3.app.log)
        proxy.armed = -1
        with pytest.raises(Exception) as exc:
            via.put_blob(data)
        assert not isinstance(exc.value, (CorruptError, AssertionError))
        assert proxy.cuts >= 1, repr(exc.value)
        from capture_pipeline.store.hashing import digest_bytes

        d = digest_bytes(data)
        put = [r for r in s3.writes(since) if r.path.endswith(_okey(d))]
        assert [int(r.headers["content-length"]) for r in put] == [len(data)] * proxy.cuts  # each PUT, cut
        if direct.backend.exists(_okey(d)):  # (S3 and moto store nothing; a store would still not serve it)
            with pytest.raises(CorruptError):
                direct.read_verified(d, "cut blob", len(data))
        assert not direct.backend.exists(_okey(d))
        assert not direct.has_blob(d)

        # a cut that the retries see through: the retried PUT stores the whole body
        healing = Store(FsspecBackend(url, skip_instance_cache=True, endpoint_url=proxy.endpoint))
        data2 = data[::-1]
        proxy.armed = 1
        cuts = proxy.cuts
        d2 = healing.put_blob(data2)
        assert proxy.cuts == cuts + 1 and direct.read_verified(d2, "retried blob", len(data2)) == data2

        # the rerun of the cut write
        proxy.armed = 0
        assert via.put_blob(data) == d
        assert direct.read_verified(d, "rerun blob", len(data)) == data
        assert verify(direct).ok
    finally:
        proxy.close()


# ------------------------------------------------------------------ damaged objects and refs
def test_a_damaged_object_is_refused_by_verified_reads_and_rewritten_by_a_write(s3):
    st = Store(f"s3://{s3.bucket()}/store")
    data = os.urandom(50_000)
    d = st.put_blob(data)
    assert st.put_blob(data) == d and st.read_verified(d, "blob", len(data)) == data
    for damaged in (data[:-1] + bytes([data[-1] ^ 1]), data[: len(data) // 2]):
        st.backend.replace(_okey(d), damaged, readonly=True)
        with pytest.raises(CorruptError, match=f"expected digest {d}"):
            st.read_verified(d, "blob", len(data))
        assert verify(st).corrupt == [d]
        assert st.put_blob(data) == d  # the write finds the object damaged and replaces it
        assert st.read_verified(d, "blob", len(data)) == data
        assert verify(st).ok


def test_refs_and_action_entries_are_single_puts(s3):
    bucket = s3.bucket()
    st = Store(f"s3://{bucket}/store")
    a, b = st.put_blob(b"a"), st.put_blob(b"b")
    since = len(s3.app.log)
    st.set_ref("subject/s1/toy_sum", a)
    st.set_ref("subject/s1/toy_sum", b)
    st.record_action("c" * 64, b)
    assert [(r.method, r.path) for r in s3.writes(since)] == [
        ("PUT", f"/{bucket}/store/refs/subject/s1/toy_sum"),
        ("PUT", f"/{bucket}/store/refs/subject/s1/toy_sum"),
        ("PUT", f"/{bucket}/store/actions/cc/{'c' * 62}")]
    assert st.get_ref("subject/s1/toy_sum") == b and st.refs() == {"subject/s1/toy_sum": b}
    assert dict(st.actions()) == {"c" * 64: b}
