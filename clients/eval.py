"""Evaluate a served TRFP policy on a Gymnasium env.

    python clients/eval.py --env Walker2d-v5 [--url http://127.0.0.1:8000] [--episodes 10]
    python clients/eval.py --env Walker2d-v5 --transport grpc [--url 127.0.0.1:8001]

Prints the mean and std of the return, episode lengths, and the client-side latency of
each call (p50, p99) with the NFE per action; ``--json`` prints one JSON object instead.
Needs only httpx, numpy and gymnasium (and grpcio with ``--transport grpc``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from clients.remote import TRANSPORTS, RemotePolicyError, remote_policy
from envs import UsageError, summarize

# MuJoCo's locomotion models (Hopper, Walker2d, HalfCheetah, ...) have a camera of this
# name that follows the body. Gymnasium's default view is a free camera that stays where
# the episode started, so a walker leaves the frame within a few seconds.
TRACKING_CAMERA = "track"


def tracking_camera(env) -> str | None:
    """``TRACKING_CAMERA`` if the env is a MuJoCo env whose model has that camera."""
    model = getattr(env.unwrapped, "model", None)
    if model is None:
        return None
    try:
        import mujoco
    except ImportError:
        return None
    if not isinstance(model, mujoco.MjModel):
        return None
    return TRACKING_CAMERA if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, TRACKING_CAMERA) >= 0 else None


def make_eval_env(env_id: str, num_envs: int, record_video: Path | None):
    """The env (or vector env) to evaluate on (``envs.make_env``: clear errors for bad ids)."""
    import gymnasium as gym

    from envs import make_env, make_vector_env

    if num_envs > 1:
        return make_vector_env(env_id, num_envs)
    if record_video is None:
        return make_env(env_id)
    try:
        env = make_env(env_id, render_mode="rgb_array")
    except UsageError as exc:
        raise UsageError(f"{exc}; drop --record-video") from None
    camera = tracking_camera(env)
    if camera is not None:
        try:
            tracked = make_env(env_id, render_mode="rgb_array", camera_name=camera)
        except Exception:  # an env that takes no camera_name (or its own camera) keeps its default view
            tracked = None
        if tracked is not None:
            env.close()
            env = tracked
    try:  # headless machines may lack OpenGL: find out before any episode runs
        env.reset(seed=0)
        env.render()
    except Exception as exc:
        env.close()
        raise UsageError(
            f"cannot render frames here ({type(exc).__name__}: {exc}); try MUJOCO_GL=egl or osmesa, "
            "or drop --record-video"
        ) from None
    try:
        return gym.wrappers.RecordVideo(env, str(record_video), episode_trigger=lambda _: True, disable_logger=True)
    except OSError as exc:  # a folder that cannot be made there
        raise UsageError(f"--record-video {record_video}: {exc.strerror or exc}") from None


def evaluate_served_policy(args: argparse.Namespace) -> dict:
    """Run the episodes and summarise them."""
    from tqdm import tqdm

    from clients.rollout import run_episodes, run_vector_episodes

    env = make_eval_env(args.env, args.num_envs, args.record_video)
    encoding = {"encoding": args.encoding} if args.transport == "http" else {}  # gRPC's tensors are raw
    try:
        with remote_policy(
            args.url,
            args.transport,
            model=args.model or args.env,
            steps=args.steps,
            candidates=args.candidates,
            deterministic=not args.stochastic,
            api_key=args.api_key,
            env=env,
            retries=args.retries,
            backoff_s=args.retry_backoff,
            **encoding,
        ) as policy:
            with tqdm(total=args.episodes, desc=f"{policy.model} @ {args.url}", unit="ep", file=sys.stderr) as bar:

                def progress(result):
                    bar.update(1)
                    bar.set_postfix(ret=f"{result.ret:.1f}")

                runner = run_vector_episodes if args.num_envs > 1 else run_episodes
                results = runner(env, policy, args.episodes, args.seed, on_episode=progress)
            latencies_ms = np.array(policy.latencies_s) * 1e3
            card, nfe, served = policy.card, policy.nfe, policy.served
            retries = dict(policy.retries_made)
    finally:
        env.close()
    spec = getattr(env, "spec", None)  # a vector env may have none
    time_limit = spec.max_episode_steps if spec else None
    multigoal = args.env == "MultiGoal-v0"
    result = summarize(results, served["steps"], served["candidates"], args.seed, time_limit, multigoal)
    returns = np.array([r.ret for r in results])
    lengths = np.array([r.length for r in results])
    summary = {
        "env": args.env,
        "model": card["name"],
        "url": args.url,
        "transport": args.transport,
        "episodes": len(results),
        "seed": args.seed,
        "steps": served["steps"],
        "candidates": served["candidates"],
        "deterministic": not args.stochastic,
        "nfe": nfe,
        "return_mean": result["return_mean"],
        "return_std": result["return_std"],
        "full_length": result["full_length"],
        "length_mean": float(lengths.mean()),
        "returns": returns.round(3).tolist(),
        "lengths": lengths.tolist(),
        "act_requests": int(latencies_ms.size),
        "latency_ms_p50": float(np.percentile(latencies_ms, 50)),
        "latency_ms_p99": float(np.percentile(latencies_ms, 99)),
        "retries": retries,
    }
    if result["goals"] is not None:
        summary["goals_reached"] = result["goals"]
    if args.record_video is not None:
        summary["videos"] = sorted(str(p) for p in args.record_video.glob("*.mp4"))
    return summary


def print_summary(s: dict) -> None:
    """Human-readable report."""
    print(f"{s['model']} on {s['env']}: {s['episodes']} episodes, seed {s['seed']}")
    mode = "deterministic" if s["deterministic"] else "stochastic"
    print(f"  sampler   K={s['steps']} N={s['candidates']} {mode}, NFE {s['nfe']} per action")
    print(f"  return    {s['return_mean']:.1f} +- {s['return_std']:.1f}")
    print(f"  length    {s['length_mean']:.1f} (min {min(s['lengths'])}, max {max(s['lengths'])})")
    print(
        f"  {s['transport']:<9} p50 {s['latency_ms_p50']:.2f} ms, p99 {s['latency_ms_p99']:.2f} ms "
        f"over {s['act_requests']} calls"
    )
    if s.get("retries"):
        print("  retries   " + ", ".join(f"{kind}: {n}" for kind, n in sorted(s["retries"].items())))
    if "goals_reached" in s:
        print("  goals     " + ", ".join(f"{g}: {n}" for g, n in s["goals_reached"].items()))
    if s.get("videos"):
        print(f"  videos    {len(s['videos'])} in {Path(s['videos'][0]).parent}")


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(prog="python clients/eval.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", required=True, help="Gymnasium env id, e.g. Walker2d-v5")
    p.add_argument(
        "--url",
        default=None,
        help="service URL (default TRFP_URL or http://127.0.0.1:8000); with --transport grpc, host:port "
        "(default TRFP_GRPC_TARGET or 127.0.0.1:8001)",
    )
    p.add_argument(
        "--transport", choices=tuple(TRANSPORTS), default="http", help="grpc: Open Inference Protocol ModelInfer calls"
    )
    p.add_argument("--model", default=None, help="model name (default: the env id)")
    p.add_argument("--episodes", type=int, default=10, help="episodes to run")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode and the noise (same seed, same run)")
    p.add_argument("--steps", type=int, default=None, help="K transport steps (default: the model's)")
    p.add_argument("--candidates", type=int, default=None, help="N candidates (default: the service's)")
    p.add_argument("--stochastic", action="store_true", help="sample the full hybrid sampler (tail on)")
    p.add_argument("--num-envs", type=int, default=1, help="sub-envs of a vector env (one /act per step)")
    p.add_argument("--api-key", default=os.environ.get("TRFP_API_KEY"), help="API key (or TRFP_API_KEY)")
    p.add_argument(
        "--encoding", choices=("json", "raw"), default="json", help="raw: float32 bodies on /act/raw instead of JSON"
    )
    p.add_argument(
        "--retries",
        type=int,
        default=3,
        help="send a call that got no answer (refused, reset, timed out, HTTP 502/503, gRPC UNAVAILABLE) again "
        "up to this many times (0: never); a 4xx or another gRPC status is never retried",
    )
    p.add_argument(
        "--retry-backoff",
        type=float,
        default=0.1,
        metavar="S",
        help="wait before the first retry, doubling for each next one (up to 1 s)",
    )
    p.add_argument("--record-video", type=Path, default=None, metavar="DIR", help="write an mp4 per episode")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point: one clear line and exit code 2 on any user-facing failure."""
    args = build_parser().parse_args(argv)
    if args.url is None:
        grpc = args.transport == "grpc"
        args.url = (
            os.environ.get("TRFP_GRPC_TARGET", "127.0.0.1:8001")
            if grpc
            else os.environ.get("TRFP_URL", "http://127.0.0.1:8000")
        )
    try:
        if args.transport == "grpc" and args.encoding != "json":
            raise UsageError("--encoding is for HTTP; gRPC always sends raw float32 tensors")
        if args.episodes < 1 or args.num_envs < 1:
            raise UsageError("--episodes and --num-envs must be at least 1")
        if args.retries < 0 or args.retry_backoff < 0:
            raise UsageError("--retries and --retry-backoff must be 0 or more")
        if args.seed < 0:
            raise UsageError("--seed must be 0 or more (it seeds the envs and the candidates' noise)")
        if args.record_video is not None:
            if args.num_envs > 1:
                raise UsageError("--record-video works with --num-envs 1")
            if args.record_video.exists() and not args.record_video.is_dir():
                raise UsageError(f"--record-video {args.record_video} is a file; name a folder for the videos")
            os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering
        summary = evaluate_served_policy(args)
    except (UsageError, RemotePolicyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        print_summary(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
