"""Several workers on the same ports (`service.workers`): the count, a real `nhuman serve`
with two workers (both serve, the same answers, summed metrics, a killed worker replaced,
SIGTERM), and the ways it refuses to start."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest

from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.predictor import CallCount, decoder_share
from service.settings import Settings
from service.sockets import address
from service.testing import grpc_request, scene_body, wait_until
from service.workers import MAX_AUTO_WORKERS, Supervisor, usable_cpus, worker_count

ROOT = Path(__file__).resolve().parent.parent
_LISTENING = re.compile(
    r"serving HTTP on http://127\.0\.0\.1:(\d+) and gRPC on 127\.0\.0\.1:(\d+) \(.*, (\d+) workers\)"
)


# The count --------------------------------------------------------------------------


def test_the_automatic_count_is_one_worker_per_usable_cpu_up_to_the_cap() -> None:
    auto = Settings(workers=0)
    assert worker_count(auto, platform="linux", cpus=2) == 2
    assert worker_count(auto, platform="linux", cpus=64) == MAX_AUTO_WORKERS
    assert worker_count(auto, platform="darwin", cpus=8) == 1  # SO_REUSEPORT does not spread connections there
    assert worker_count(Settings(workers=3), platform="linux", cpus=1) == 3  # asked for: as asked
    with pytest.raises(ValueError, match=r"workers: 2 needs Linux"):
        worker_count(Settings(workers=2), platform="win32")


def test_addresses_put_an_ipv6_host_in_brackets() -> None:
    assert address("127.0.0.1", 8000) == "127.0.0.1:8000"
    assert address("::", 50051) == "[::]:50051"


def test_usable_cpus_follow_a_cgroup_quota(tmp_path: Path) -> None:
    affinity = len(os.sched_getaffinity(0))
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert usable_cpus(tmp_path) == affinity
    (tmp_path / "cpu.max").write_text("50000 100000\n")  # half a CPU: one worker
    assert usable_cpus(tmp_path) == 1
    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("100000\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert usable_cpus(v1) == 1
    assert usable_cpus(tmp_path / "absent") == affinity
    # A quota on this process's own cgroup or a parent of it (systemd's CPUQuota) counts too.
    (tmp_path / "cpu.max").write_text("max 100000\n")
    (tmp_path / "system.slice" / "nhuman.service").mkdir(parents=True)
    (tmp_path / "system.slice" / "cpu.max").write_text("100000 100000\n")
    own = tmp_path / "self-cgroup"
    own.write_text("0::/system.slice/nhuman.service\n")
    assert usable_cpus(tmp_path, own) == 1


def test_the_workers_count_their_model_calls_together() -> None:
    import multiprocessing

    shared = multiprocessing.get_context("spawn").RawArray("i", 2)
    first, second = CallCount(shared, 0), CallCount(shared, 1)
    assert first.enter() == 1  # alone: decoder_share gives it every decoder thread
    assert second.enter() == 2  # the other worker's call counts too
    assert decoder_share(2, 2) == 1
    first.leave()
    assert list(shared) == [0, 1] and second.enter() == 2
    alone = CallCount()  # one process: its own count
    assert alone.enter() == 1 and alone.enter() == 2


def test_workers_run_one_model_call_at_a_time_unless_set(artifact: Path) -> None:
    base = {"host": "127.0.0.1", "http_port": 0, "grpc_port": 0, "model": artifact}
    default = Supervisor(Settings(**base), 2)
    chosen = Supervisor(Settings(**base, model_concurrency=3), 2)
    try:
        assert default.settings.model_concurrency == 1 and chosen.settings.model_concurrency == 3
        assert default.settings.http_port != 0 and default.settings.grpc_port != 0  # reserved for the workers
    finally:
        for supervisor in (default, chosen):
            for sock in supervisor._sockets:
                sock.close()


def test_a_negative_worker_count_or_one_port_for_both_transports_is_refused_naming_the_settings() -> None:
    with pytest.raises(ValueError, match="workers"):
        Settings(workers=-1)
    with pytest.raises(ValueError, match="http_port and grpc_port: both 9000"):
        Settings(http_port=9000, grpc_port=9000)


# A real server ------------------------------------------------------------------------


def _children(pid: int) -> list[int]:
    """The worker processes of supervisor ``pid`` (multiprocessing's resource tracker excluded)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == pid and b"spawn_main" in cmdline:
            found.append(int(stat.parent.name))
    return sorted(found)


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _popen(artifact: Path, http_port: int = 0, **env: str) -> subprocess.Popen:
    """``nhuman serve`` (no warm-up) on 127.0.0.1, its stderr piped."""
    environ = {**os.environ, "NHUMAN_HOST": "127.0.0.1", **env}
    cmd = [sys.executable, "-m", "service.testing", "serve", "--set", "warmup=false"]
    cmd += ["--http-port", str(http_port), "--grpc-port", "0", "--model", str(artifact)]
    return subprocess.Popen(cmd, cwd=ROOT, env=environ, stderr=subprocess.PIPE, text=True)


def _start(artifact: Path, http_port: int = 0, **env: str) -> tuple[subprocess.Popen, list[str], re.Match | None]:
    """`_popen`, read until the serving line (None: it exited first)."""
    proc = _popen(artifact, http_port, **env)
    lines: list[str] = []
    while (match := _LISTENING.search("".join(lines))) is None:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
    return proc, lines, match


def _reader(proc: subprocess.Popen, lines: list[str]) -> threading.Thread:
    thread = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)  # keep the pipe drained
    thread.start()
    return thread


def test_two_workers_share_the_ports_answer_alike_sum_their_metrics_and_survive_a_killed_worker(
    artifact: Path,
) -> None:
    proc, lines, match = _start(artifact, NHUMAN_WORKERS="2", NHUMAN_SHUTDOWN_GRACE_S="10")
    try:
        assert match is not None, "".join(lines)
        assert match.group(3) == "2"
        drain = _reader(proc, lines)
        http, target = f"http://127.0.0.1:{match.group(1)}", f"127.0.0.1:{match.group(2)}"
        workers = _children(proc.pid)
        assert len(workers) == 2
        # Every worker loaded its model before the serving line: every connection is ready.
        cpu_before = {pid: _cpu_seconds(pid) for pid in workers}
        body = scene_body(agents=4, num_samples=20, seed=5)
        answers = set()
        for _ in range(80):  # a new connection each: the kernel spreads them between the workers
            r = httpx.post(f"{http}/predict", json=body, timeout=30)
            assert r.status_code == 200, r.text
            answers.add(str(r.json()["predictions"]))
        for _ in range(10):
            with grpc.insecure_channel(target) as channel:
                reply = pb_grpc.PredictorStub(channel).Predict(grpc_request(body), timeout=30)
                assert reply.seed == 5 and reply.predictions
        assert len(answers) == 1  # the same model and seed in every worker: the same answer
        busy = [_cpu_seconds(pid) - cpu_before[pid] for pid in workers]
        assert min(busy) > 0.02, busy  # both workers served (each about 40 requests of 1 ms or more)
        metrics = httpx.get(f"{http}/metrics").text
        assert re.search(r'^nhuman_requests_total\{code="200",transport="http"\} 80\.0$', metrics, re.M), metrics
        assert re.search(r'^nhuman_requests_total\{code="OK",transport="grpc"\} 10\.0$', metrics, re.M)
        assert re.search(r"^nhuman_ready 1\.0$", metrics, re.M)

        os.kill(workers[1], signal.SIGKILL)
        port = int(match.group(1))
        # Until the kernel has closed the killed worker's socket, connections it had queued are reset.
        wait_until(lambda: _listening_pids(port) == 1, timeout=30)
        for _ in range(30):  # the other worker goes on answering meanwhile
            assert httpx.post(f"{http}/predict", json=body, timeout=30).status_code == 200
        wait_until(lambda: len(_children(proc.pid)) == 2 and workers[1] not in _children(proc.pid), timeout=60)
        wait_until(lambda: _listening_pids(port) == 2, timeout=60)
        for _ in range(30):  # the replacement listens only once ready: never a 503
            assert httpx.post(f"{http}/predict", json=body, timeout=30).status_code == 200
        metrics = httpx.get(f"{http}/metrics").text  # the killed worker's counts stay in the sums
        assert re.search(r'^nhuman_requests_total\{code="200",transport="http"\} 140\.0$', metrics, re.M), metrics
        # Both at once: each is replaced on its own schedule.
        for pid in _children(proc.pid):
            os.kill(pid, signal.SIGKILL)
        wait_until(lambda: _listening_pids(port) == 0, timeout=30)
        wait_until(lambda: _listening_pids(port) == 2, timeout=60)
        assert httpx.post(f"{http}/predict", json=body, timeout=30).status_code == 200
        last = _children(proc.pid)
        assert len(last) == 2
        assert any("worker 1 exited (code -9); another in 1 s" in line for line in lines)

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
        drain.join(10)
        assert not any(Path(f"/proc/{pid}").exists() for pid in last)  # none left behind
        assert "Traceback" not in "".join(lines), "".join(lines)
        with pytest.raises(httpx.ConnectError):  # nobody listens once the server has exited
            httpx.get(f"{http}/healthz")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()


def _listening_pids(port: int) -> int:
    """Sockets listening on ``port`` on 127.0.0.1 (from /proc/net/tcp: state 0A)."""
    rows = Path("/proc/net/tcp").read_text().splitlines()[1:]
    return sum(1 for row in rows if row.split()[1] == f"0100007F:{port:04X}" and row.split()[3] == "0A")


@pytest.mark.parametrize("reuse_port", [False, True], ids=["plain", "so_reuseport"])
def test_a_port_in_use_stops_the_start_with_the_address(artifact: Path, reuse_port: bool) -> None:
    with socket.socket() as taken:  # with SO_REUSEPORT: as another nhuman of the same user holds it
        if reuse_port:
            taken.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        for workers in ("1", "2"):
            proc, lines, match = _start(artifact, port, NHUMAN_WORKERS=workers)
            assert match is None
            assert proc.wait(timeout=60) != 0
            out = "".join(lines) + proc.stderr.read()
            proc.stderr.close()
            assert f"cannot listen for HTTP on 127.0.0.1:{port}" in out or f"cannot listen on 127.0.0.1:{port}" in out
            assert "Traceback" not in out, out


def test_a_worker_that_dies_before_it_listens_stops_the_server(artifact: Path, tmp_path: Path, caplog) -> None:
    # Past the supervisor's own checks (Supervisor directly): each worker fails to read the keys.
    settings = Settings(
        host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, warmup=False, api_keys_file=tmp_path / "none"
    )
    supervisor = Supervisor(settings, 2)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        started = time.monotonic()
        assert supervisor.run() == 1
        assert time.monotonic() - started < 60
        assert not any(Path(f"/proc/{w.process.pid}").exists() for w in supervisor._workers.values())
        assert "ConfigError" in caplog.text and "none" in caplog.text  # why, from the worker's pipe
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
    assert "PROMETHEUS_MULTIPROC_DIR" not in os.environ  # set for the workers only


@pytest.mark.parametrize("moment", ["once the workers exist", "once a model is loaded"])
def test_sigterm_while_the_workers_start_ends_the_server_cleanly_and_soon(artifact: Path, moment: str) -> None:
    proc = _popen(artifact, NHUMAN_WORKERS="2")
    lines: list[str] = []
    try:
        if moment == "once the workers exist":  # they are still importing torch
            wait_until(lambda: len(_children(proc.pid)) == 2, timeout=30)
        else:  # one worker is past loading, the other may be about to listen
            while not any(" loaded from " in line for line in lines):
                line = proc.stderr.readline()
                assert line, "".join(lines)
                lines.append(line)
        workers = _children(proc.pid)
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
        assert time.monotonic() - started < 8.0  # nobody waited out a grace period, nobody was killed
        lines += proc.stderr.readlines()
        out = "".join(lines)
        assert "Traceback" not in out and "did not stop in time" not in out, out
        assert not any(Path(f"/proc/{pid}").exists() for pid in workers)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
