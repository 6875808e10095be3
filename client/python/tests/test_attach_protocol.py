"""`attach` against a fake Environments server: order, batches, flags, reconnects, endings."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from fake_environments import Abort, Conn, Server, actions, attached, detached
from prr_client import PROTOCOL_VERSION, ProtocolError, StatusError, attach
from prr_client._proto.prr.v1 import environments_pb2 as pb
from scripted import OBS_SIZE, expected, make_fns

N = 3
BATCHES = 12
FAST = dict(backoff_initial=0.05, backoff_max=0.2, handshake_timeout=5.0, action_timeout=5.0)


def plan(batches: int) -> list[list[int]]:
    return [[(b + 2 * i) % 3 for i in range(N)] for b in range(batches)]


def check_handshake(conn: Conn, job: str = "7") -> pb.AttachRequest:
    first = conn.recv()
    assert first.WhichOneof("kind") == "attach", f"first message is {first.WhichOneof('kind')}"
    request = first.attach
    assert request.protocol_version == PROTOCOL_VERSION
    assert request.job_id == job and request.environment == ""
    assert request.observation_size == OBS_SIZE
    assert request.action_space.WhichOneof("kind") == "discrete" and request.action_space.discrete.n == 3
    assert request.instances == N
    assert request.client_name
    return request


def check_reset(conn: Conn) -> pb.Reset:
    message = conn.recv()
    assert message.WhichOneof("kind") == "reset", f"after Attached came {message.WhichOneof('kind')}"
    reset = message.reset
    rows = np.asarray(reset.observations, np.float32).reshape(N, OBS_SIZE)
    # Every connection starts fresh episodes: the scripted env counts its resets in obs[1].
    assert (rows[:, 2] == 0).all() and (rows[:, 3] == 0).all()
    assert len(reset.episode_ids) == N and len(set(reset.episode_ids)) == N
    return reset


def lockstep(conn: Conn, batches: int, start_episode_ids: list[int], first_batch: int = 1) -> list[pb.StepBatch]:
    """Sends ActionBatches and checks every StepBatch against the scripted env's expectation."""
    want = expected(N, [[float(a) for a in row] for row in plan(batches)])
    episode_ids = list(start_episode_ids)
    seen_ids = set(episode_ids)
    got = []
    for b in range(batches):
        number = first_batch + b
        conn.send(actions(number, plan(batches)[b], policy_version=b // 4))
        message = conn.recv()
        assert message.WhichOneof("kind") == "step"
        step = message.step
        assert step.batch == number, f"StepBatch {step.batch} answers ActionBatch {number}"
        assert len(step.steps) == N
        w = want[b]
        for i, s in enumerate(step.steps):
            where = f"batch {number} instance {i}"
            np.testing.assert_array_equal(s.observation, w["observations"][i], err_msg=where)
            assert s.reward == pytest.approx(float(w["rewards"][i])), where
            assert s.terminated == bool(w["terminated"][i]), where
            assert s.truncated == bool(w["truncated"][i]), where
            assert s.episode_id == episode_ids[i], where
            if s.truncated:
                np.testing.assert_array_equal(s.final_observation, w["finals"][i], err_msg=where)
            else:
                assert len(s.final_observation) == 0, where
            if s.terminated or s.truncated:
                episode_ids[i] = max(seen_ids) + 1
                seen_ids.add(episode_ids[i])
        got.append(step)
    return got


def env() -> SyncVectorEnv:
    return SyncVectorEnv(make_fns(N))


def test_full_session_ends_on_detached() -> None:
    record: dict[str, object] = {}

    def script(conn: Conn) -> None:
        request = check_handshake(conn)
        conn.send(attached(request))
        reset = check_reset(conn)
        steps = lockstep(conn, BATCHES, list(reset.episode_ids))
        record["ends"] = sum(s.terminated or s.truncated for b in steps for s in b.steps)
        record["truncations"] = sum(s.truncated for b in steps for s in b.steps)
        record["returns"] = None
        conn.send(detached("job 7 succeeded"))

    server = Server([script])
    try:
        episodes: list[tuple[int, float, int]] = []
        stats = attach(server.addr, env(), job="7", token="t0k", on_episode=lambda *e: episodes.append(e), **FAST)
    finally:
        server.stop()
    assert not server.fake.failures, server.fake.failures
    assert stats.detached_reason == "job 7 succeeded"
    assert stats.steps == BATCHES * N and stats.batches == BATCHES
    assert stats.connections == 1 and stats.reconnects == 0
    assert stats.episodes == record["ends"] == len(episodes) and stats.episodes >= 2 * N
    assert record["truncations"] >= 2
    assert stats.policy_version == (BATCHES - 1) // 4
    # policy_version grows every 4th batch: those waits count as the daemon's updates.
    assert stats.updates_waited == (BATCHES - 1) // 4
    assert 0 < stats.update_wait_seconds < stats.wait_seconds
    assert stats.env_seconds > 0 and stats.wait_seconds > 0
    assert stats.total_seconds >= stats.env_seconds + stats.wait_seconds * 0.5
    assert server.fake.connections[0].metadata.get("authorization") == "Bearer t0k"
    # Instance 0's first episode is 1 step long (scripted): return 10*0 + 1 + action 0.
    assert episodes[0][0] == 0 and episodes[0][1] == pytest.approx(1.0)


def test_environment_name_and_task_are_sent() -> None:
    seen: list[pb.AttachRequest] = []

    def script(conn: Conn) -> None:
        request = conn.recv().attach
        seen.append(request)
        conn.send(attached(request))
        check_reset(conn)
        conn.send(detached("job 3 was cancelled"))

    server = Server([script])
    try:
        stats = attach(server.addr, env(), environment="duel", task="hx-vs-ty", **FAST)
    finally:
        server.stop()
    assert not server.fake.failures, server.fake.failures
    assert seen[0].environment == "duel" and seen[0].job_id == "" and seen[0].task == "hx-vs-ty"
    assert stats.detached_reason == "job 3 was cancelled" and stats.steps == 0


def test_reconnect_after_the_server_drops_the_stream() -> None:
    ids: list[list[int]] = []

    def dropped(conn: Conn) -> None:
        request = check_handshake(conn)
        conn.send(attached(request))
        reset = check_reset(conn)
        ids.append(list(reset.episode_ids))
        lockstep(conn, 3, list(reset.episode_ids))
        raise Abort(grpc.StatusCode.UNAVAILABLE, "fake: connection lost")

    def second(conn: Conn) -> None:
        request = check_handshake(conn)
        conn.send(attached(request, connection_id="c2"))
        message = conn.recv()
        assert message.WhichOneof("kind") == "reset"
        rows = np.asarray(message.reset.observations).reshape(N, OBS_SIZE)
        assert (rows[:, 2] == 0).all(), "after a reconnect every instance starts a new episode"
        ids.append(list(message.reset.episode_ids))
        # Batch numbers start again at 1 on the new stream.
        conn.send(actions(1, [0] * N))
        step = conn.recv().step
        assert step.batch == 1 and len(step.steps) == N
        conn.send(detached("job 7 succeeded"))

    server = Server([dropped, second])
    try:
        stats = attach(server.addr, env(), job="7", **FAST)
    finally:
        server.stop()
    assert not server.fake.failures, server.fake.failures
    assert len(server.fake.connections) == 2
    assert stats.connections == 2 and stats.reconnects == 1
    assert stats.steps == (3 + 1) * N and stats.detached_reason == "job 7 succeeded"
    assert not set(ids[0]) & set(ids[1]), f"episode ids reused after the reconnect: {ids}"


def test_reconnect_after_the_server_process_goes_away() -> None:
    # A real connection loss: the first server is stopped mid-stream, a new one takes its port.
    first_batches = threading.Event()

    def cut(conn: Conn) -> None:
        request = check_handshake(conn)
        conn.send(attached(request))
        reset = check_reset(conn)
        lockstep(conn, 2, list(reset.episode_ids))
        first_batches.set()
        time.sleep(10)  # the server is stopped under it

    def after(conn: Conn) -> None:
        request = check_handshake(conn)
        conn.send(attached(request))
        check_reset(conn)
        conn.send(detached("job 7 succeeded"))

    server = Server([cut])
    result: list[object] = []
    thread = threading.Thread(
        target=lambda: result.append(attach(server.addr, env(), job="7", max_reconnects=8, **FAST)), daemon=True
    )
    thread.start()
    assert first_batches.wait(10)
    port = server.port
    server.stop()
    replacement = Server([after], port=port)
    try:
        thread.join(20)
        assert not thread.is_alive(), "attach did not end after the reconnect"
    finally:
        replacement.stop()
    stats = result[0]
    assert not replacement.fake.failures, replacement.fake.failures
    assert getattr(stats, "detached_reason") == "job 7 succeeded"
    assert getattr(stats, "connections") == 2 and getattr(stats, "reconnects") >= 1


def test_refusal_raises_with_code_and_message_without_retrying() -> None:
    def refuse(conn: Conn) -> None:
        conn.recv()
        raise Abort(
            grpc.StatusCode.FAILED_PRECONDITION,
            "observation_size: the job's is 27, the game's is 4",
        )

    server = Server([refuse, refuse])
    try:
        with pytest.raises(StatusError) as caught:
            attach(server.addr, env(), job="7", **FAST)
    finally:
        server.stop()
    assert caught.value.code == grpc.StatusCode.FAILED_PRECONDITION
    assert "the job's is 27, the game's is 4" in caught.value.details
    assert len(server.fake.connections) == 1


@pytest.mark.parametrize("code", [grpc.StatusCode.NOT_FOUND, grpc.StatusCode.UNAUTHENTICATED])
def test_other_refusals_raise(code: grpc.StatusCode) -> None:
    def refuse(conn: Conn) -> None:
        conn.recv()
        raise Abort(code, "fake refusal")

    server = Server([refuse])
    try:
        with pytest.raises(StatusError) as caught:
            attach(server.addr, env(), job="7", **FAST)
    finally:
        server.stop()
    assert caught.value.code == code and caught.value.details == "fake refusal"


def test_reconnects_are_bounded() -> None:
    def unavailable(conn: Conn) -> None:
        conn.recv()
        raise Abort(grpc.StatusCode.UNAVAILABLE, "fake: shutting down")

    server = Server([unavailable] * 5)
    try:
        started = time.monotonic()
        with pytest.raises(StatusError) as caught:
            attach(server.addr, env(), job="7", max_reconnects=2, **FAST)
        elapsed = time.monotonic() - started
    finally:
        server.stop()
    assert caught.value.code == grpc.StatusCode.UNAVAILABLE
    assert "gave up after 2 reconnect attempts" in caught.value.details
    assert len(server.fake.connections) == 3  # the first attempt and 2 reconnects
    assert elapsed < 5


def test_no_daemon_at_all_gives_up_with_unavailable() -> None:
    server = Server([])
    addr = server.addr
    server.stop()
    with pytest.raises(StatusError) as caught:
        attach(addr, env(), job="7", max_reconnects=1, **FAST)
    assert caught.value.code == grpc.StatusCode.UNAVAILABLE


@pytest.mark.parametrize(
    "bad, message",
    [
        (lambda req: actions(2, [0] * N), "ActionBatch 2 arrived, 1 was next"),
        (lambda req: actions(1, [0] * (N - 1)), "2 actions for 3 instances"),
        (lambda req: actions(1, [0, 3, 0]), "action 1 is 3, the space has 3"),
    ],
)
def test_protocol_violations_by_the_daemon_are_named(bad: object, message: str) -> None:
    def script(conn: Conn) -> None:
        request = conn.recv().attach
        conn.send(attached(request))
        check_reset(conn)
        conn.send(bad(request))  # type: ignore[operator]
        time.sleep(0.5)

    server = Server([script])
    try:
        with pytest.raises(ProtocolError, match=message):
            attach(server.addr, env(), job="7", **FAST)
    finally:
        server.stop()


def test_silent_daemon_times_out() -> None:
    def silent(conn: Conn) -> None:
        conn.recv()
        time.sleep(3)

    server = Server([silent])
    try:
        started = time.monotonic()
        with pytest.raises(StatusError) as caught:
            attach(server.addr, env(), job="7", **{**FAST, "handshake_timeout": 0.5})
    finally:
        server.stop()
    assert caught.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "waiting for Attached" in caught.value.details
    assert time.monotonic() - started < 3


def test_max_steps_stops_the_game() -> None:
    def script(conn: Conn) -> None:
        request = conn.recv().attach
        conn.send(attached(request))
        check_reset(conn)
        for b in range(1, 100):
            conn.send(actions(b, [1] * N))
            conn.recv()

    server = Server([script])
    try:
        stats = attach(server.addr, env(), job="7", max_steps=5 * N, **FAST)
    finally:
        server.stop()
    assert stats.steps == 5 * N and stats.detached_reason == ""


def test_same_step_and_next_step_envs_send_the_same_stream() -> None:
    streams: list[list[pb.StepBatch]] = []

    def script(conn: Conn) -> None:
        request = conn.recv().attach
        conn.send(attached(request))
        reset = check_reset(conn)
        streams.append(lockstep(conn, BATCHES, list(reset.episode_ids)))
        conn.send(detached("done"))

    for mode in (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP):
        server = Server([script])
        try:
            attach(server.addr, SyncVectorEnv(make_fns(N), autoreset_mode=mode), job="7", **FAST)
        finally:
            server.stop()
        assert not server.fake.failures, server.fake.failures
    assert [b.SerializeToString() for b in streams[0]] == [b.SerializeToString() for b in streams[1]]


def test_exactly_one_target() -> None:
    from prr_client import InputError

    with pytest.raises(InputError, match="exactly one of job"):
        attach("127.0.0.1:1", env())
    with pytest.raises(InputError, match="exactly one of job"):
        attach("127.0.0.1:1", env(), job="1", environment="x")
