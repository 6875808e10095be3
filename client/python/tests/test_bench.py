"""bench_remote.py's loop against the fake Environments server (`make bench-remote` runs it against a real prrd)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from fake_environments import Conn, Server, actions, attached

HERE = Path(__file__).resolve().parents[1]


def endless(conn: Conn) -> None:
    """CartPole's spaces expected; actions until the game leaves."""
    request = conn.recv().attach
    assert request.observation_size == 4 and request.action_space.discrete.n == 2
    assert request.instances == 2 and request.job_id == "bench-job"
    conn.send(attached(request))
    reset = conn.recv()
    assert len(reset.reset.observations) == 4 * 2
    batch = 1
    while True:
        conn.send(actions(batch, [batch % 2, 1 - batch % 2]))
        try:
            step = conn.recv(timeout=10).step
        except AssertionError:
            return  # the game's time was up and it left
        assert step.batch == batch and len(step.steps) == 2
        batch += 1


def test_bench_loop_runs_each_shape_with_each_gym_mode() -> None:
    server = Server([endless] * 6)
    try:
        result = subprocess.run(
            [sys.executable, str(HERE / "bench_remote.py"), "--addr", server.addr, "--job", "bench-job",
             "--shapes", "1x2,2x2", "--seconds", "1", "--json"],
            capture_output=True, text=True, timeout=90,
        )
    finally:
        server.stop()
    assert result.returncode == 0, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert [(f["shape"], f["gym"]) for f in lines] == [
        ("1x2", "sync"), ("1x2", "vector"), ("2x2", "sync"), ("2x2", "vector")
    ]
    for figures in lines:
        assert figures["steps"] > 0 and figures["steps_per_second"] > 0
        assert 0 < figures["env_share"] < 1 and 0 < figures["wait_share"] < 1
        assert figures["episodes"] >= 0
    assert len(server.fake.connections) == 6
    assert not server.fake.failures, server.fake.failures


def test_cli_attach_prints_the_run(tmp_path: Path) -> None:
    from fake_environments import detached

    def script(conn: Conn) -> None:
        request = conn.recv().attach
        assert request.instances == 3 and request.job_id == "12" and request.task == "cartpole"
        assert request.observation_size == 4 and request.action_space.discrete.n == 2
        assert "CartPole-v1" in request.client_name
        assert conn.metadata.get("authorization") == "Bearer from-a-file"
        conn.send(attached(request))
        conn.recv()
        for b in range(1, 31):
            conn.send(actions(b, [0, 1, 1]))
            assert conn.recv().step.batch == b
        conn.send(detached("job 12 succeeded"))

    server = Server([script])
    token = tmp_path / "token"
    try:
        token.write_text("from-a-file\n")
        result = subprocess.run(
            [sys.executable, "-m", "prr_client", "attach", "--gym", "CartPole-v1", "--envs", "3", "--job", "12",
             "--task", "cartpole", "--addr", server.addr, "--token-file", str(token), "--seed", "1"],
            capture_output=True, text=True, timeout=60,
        )
    finally:
        server.stop()
    assert result.returncode == 0, result.stderr
    assert not server.fake.failures, server.fake.failures
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["detached"] == "job 12 succeeded" and out["steps"] == 90 and out["connections"] == 1
