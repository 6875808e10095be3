"""`python -m prr_client attach|act`: the command line of prr-client."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence

from .errors import PrrError

EX_USAGE = 64


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m prr_client", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--addr", default="127.0.0.1:50051", help="daemon address (default 127.0.0.1:50051)")
        p.add_argument("--token-file", help="file holding the token (default: $PRR_TOKEN when set)")
        p.add_argument("--tls-ca", help="CA PEM to trust: the connection then uses TLS")
        p.add_argument("--tls", action="store_true", help="TLS with the system's roots")
        p.add_argument("--tls-domain", help="name to verify the daemon's certificate against")

    a = commands.add_parser("attach", help="run a Gymnasium environment as a job's remote environment")
    common(a)
    a.add_argument("--gym", required=True, metavar="ID", help="Gymnasium environment id, e.g. CartPole-v1")
    a.add_argument("--envs", type=int, default=8, help="instances on this connection (default 8)")
    a.add_argument("--async", dest="use_async", action="store_true", help="AsyncVectorEnv (a process per instance)")
    target = a.add_mutually_exclusive_group(required=True)
    target.add_argument("--job", help="the job id to feed")
    target.add_argument("--environment", help="the remote environment NAME (remote:NAME) a job waits for")
    a.add_argument("--task", help="the task, for a job of several tasks")
    a.add_argument("--seed", type=int, help="seed of the first reset")
    a.add_argument("--max-reconnects", type=int, default=10, help="reconnect attempts in a row (default 10)")
    a.add_argument("--max-steps", type=int, help="stop after this many instance steps")

    act = commands.add_parser("act", help="one action from a served model")
    common(act)
    act.add_argument("--model", required=True)
    act.add_argument("--task", required=True)
    act.add_argument("--obs", required=True, help="comma-separated observation")
    act.add_argument("--greedy", action="store_true")
    act.add_argument("--seed", type=int)
    act.add_argument("--version", type=int, default=0)
    return parser


def _token(args: argparse.Namespace) -> tuple[str | None, str | None]:
    if args.token_file:
        return None, args.token_file
    return os.environ.get("PRR_TOKEN") or None, None


def _tls(args: argparse.Namespace) -> bool | str:
    return str(args.tls_ca) if args.tls_ca else bool(args.tls)


def _attach(args: argparse.Namespace) -> int:
    try:
        import gymnasium
    except ImportError:
        print("attach --gym needs Gymnasium: pip install 'prr-client[gym]'", file=sys.stderr)
        return EX_USAGE
    from .remote import attach

    if args.envs < 1:
        print(f"--envs must be 1 or more, got {args.envs}", file=sys.stderr)
        return EX_USAGE
    env = gymnasium.make_vec(
        args.gym,
        num_envs=args.envs,
        vectorization_mode="async" if args.use_async else "sync",
        # SAME_STEP reports an episode's end and the next first observation in one step.
        vector_kwargs={"autoreset_mode": gymnasium.vector.AutoresetMode.SAME_STEP},
    )
    token, token_file = _token(args)
    try:
        stats = attach(
            args.addr,
            env,
            job=args.job,
            environment=args.environment,
            task=args.task,
            token=token,
            token_file=token_file,
            tls=_tls(args),
            tls_domain=args.tls_domain,
            seed=args.seed,
            client_name=f"prr-client-python {args.gym}",
            max_reconnects=args.max_reconnects,
            max_steps=args.max_steps,
        )
    finally:
        env.close()
    print(
        json.dumps(
            {
                "detached": stats.detached_reason,
                "steps": stats.steps,
                "episodes": stats.episodes,
                "mean_return_last_100": stats.mean_return,
                "env_seconds": round(stats.env_seconds, 3),
                "wait_seconds": round(stats.wait_seconds, 3),
                "total_seconds": round(stats.total_seconds, 3),
                "connections": stats.connections,
                "reconnects": stats.reconnects,
            }
        )
    )
    return 0


def _act(args: argparse.Namespace) -> int:
    from .policy import Policy

    try:
        observation = [float(x) for x in args.obs.split(",")]
    except ValueError as e:
        print(f"--obs: {e}", file=sys.stderr)
        return EX_USAGE
    token, token_file = _token(args)
    with Policy(args.addr, token, _tls(args), token_file=token_file, tls_domain=args.tls_domain) as policy:
        result = policy.act(args.model, args.task, observation, greedy=args.greedy, seed=args.seed, version=args.version)
    action = result.action if isinstance(result.action, int) else result.action.tolist()
    print(json.dumps({"action": action, "log_prob": result.log_prob, "version": result.version}))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit code."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return _attach(args) if args.command == "attach" else _act(args)
    except PrrError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
