"""`navcmpo serve`: a planning server that speaks NavDP's HTTP protocol."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import handle_errors


@handle_errors
def serve_command(
    policy: Path = typer.Option(..., "--policy", help="Checkpoint directory to serve."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to bind; anything but loopback reaches other machines and needs --token (or --insecure)."),
    port: int = typer.Option(8888, "--port", help="TCP port (NavDP's default 8888; 0 picks a free one)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Sampling steps (default: the checkpoint's)."),
    candidates: Optional[int] = typer.Option(None, "--candidates", help="Candidates per planning step (K)."),
    cgtr: Optional[bool] = typer.Option(None, "--cgtr/--no-cgtr", help="Critic-guided refinement on or off."),
    eta: Optional[float] = typer.Option(None, "--eta", help="CGTR step size."),
    guard: Optional[bool] = typer.Option(None, "--guard/--no-guard", help="With the local grid: pass over candidates that push the body onto what the grid holds, unless all do (default: the checkpoint's plan.guard)."),
    guard_margin: Optional[float] = typer.Option(None, "--guard-margin", help="Metres the guard adds to the body's radius, for plans with a goal and without (default: the checkpoint's plan.guard_margin and plan.nogoal_guard_margin)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch intra-op threads (default: torch's)."),
    token: Optional[str] = typer.Option(None, "--token", envvar="NAVCMPO_SERVE_TOKEN", show_envvar=True,
                                        help="Shared secret every request must send as 'Authorization: Bearer TOKEN'."),
    insecure: bool = typer.Option(False, "--insecure", help="Serve a non-loopback --host without a token (anyone who reaches it can use it)."),
    allowed_host: Optional[list[str]] = typer.Option(None, "--allowed-host", help="Another name clients may put in the Host header (repeatable; default: the bound address, and localhost names on loopback)."),
    allowed_origin: Optional[list[str]] = typer.Option(None, "--allowed-origin", help="A web origin (scheme://host[:port]) whose pages may call the server (repeatable; default: none)."),
    robot: Optional[str] = typer.Option(None, "--robot", help="The clients' robot, dingo or go2 (default: the training robot): its kinematics estimate the motion of clients that send no pose_data, its camera offset the trajectories' origin."),
    camera_forward: Optional[float] = typer.Option(None, "--camera-forward", help="Metres the client's camera sits ahead of the base centre (default: the robot's); trajectories are returned from the camera."),
    max_mb: float = typer.Option(32.0, "--max-mb", help="Largest request body in MiB (larger: 413, refused from its Content-Length)."),
    max_pixels: int = typer.Option(4_000_000, "--max-pixels", help="Largest image per request (all frames stacked), checked before decoding (larger: 413)."),
    workers: int = typer.Option(4, "--workers", help="Threads that decode and plan requests (planning itself runs one at a time)."),
    connection_limit: int = typer.Option(1000, "--connection-limit", help="Open connections at most (idle ones hold no thread); beyond it new ones wait."),
    timeout: int = typer.Option(30, "--timeout", help="Seconds an idle or half-open connection is kept."),
    max_sessions: int = typer.Option(16, "--max-sessions", help="Client sessions held at most (429 beyond)."),
    session_idle_s: float = typer.Option(600.0, "--session-idle-s", help="Seconds after which an idle named session is dropped."),
    seed: int = typer.Option(0, "--seed", help="Seed of the sampling noise for requests that send no seed."),
    runtime: str = typer.Option("torch", "--runtime", help="What plans: torch (PyTorch), onnx (ONNX Runtime on the graphs of `navcmpo export`, given by --export; the onnx extra) or onnx-int8 (its int8 encoders)."),
    export: Optional[Path] = typer.Option(None, "--export", help="With --runtime onnx: the checkpoint's export directory."),
) -> None:
    """Serve a checkpoint over NavDP's protocol (/navigator_reset, /pointgoal_step, ...) plus GET /health."""
    import logging
    import math

    from navcmpo.errors import NavcmpoError
    from navcmpo.serve import is_loopback

    if not 0 <= port <= 65535:
        raise NavcmpoError(f"--port {port}: use 0..65535")
    for name, value, lo in (("--max-pixels", max_pixels, 1), ("--workers", workers, 1),
                            ("--connection-limit", connection_limit, 8), ("--timeout", timeout, 1),
                            ("--max-sessions", max_sessions, 1)):
        if value < lo:
            raise NavcmpoError(f"{name} {value}: must be at least {lo}")
    for name, value in (("--max-mb", max_mb), ("--session-idle-s", session_idle_s)):
        if not (math.isfinite(value) and value > 0):
            raise NavcmpoError(f"{name} {value}: must be a positive number")
    if runtime not in ("torch", "onnx", "onnx-int8"):
        raise NavcmpoError(f"--runtime {runtime}: torch, onnx or onnx-int8")
    if (runtime != "torch") != (export is not None):
        raise NavcmpoError("--runtime onnx plans on an export: pass --export DIR (from `navcmpo export`), and --export "
                           "only with --runtime onnx")
    if token is not None and not token.strip():
        raise NavcmpoError("--token is empty; pass a secret or leave it out")
    if not is_loopback(host) and token is None and not insecure:
        raise NavcmpoError(f"--host {host} reaches other machines: pass --token (or set NAVCMPO_SERVE_TOKEN), or "
                           "--insecure to serve it without one")
    import torch

    from navcmpo.eval.profile import check_device
    from navcmpo.serve import load_service, start_line
    from navcmpo.serve.app import BackgroundServer, create_app

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    service = load_service(policy, {"steps": steps, "candidates": candidates, "cgtr": cgtr, "eta": eta, "guard": guard,
                                    "guard_margin": guard_margin,
                                    "nogoal_guard_margin": guard_margin},
                           device=check_device(device), camera_forward=camera_forward, robot=robot,
                           max_sessions=max_sessions, session_idle_s=session_idle_s, export=export,
                           threads=threads, int8=runtime == "onnx-int8")
    app = create_app(service, token, int(max_mb * 2**20), max_pixels=max_pixels, allowed_hosts=allowed_host or (),
                     allowed_origins=allowed_origin or ())
    try:
        server = BackgroundServer(app, host, port, workers=workers, connection_limit=connection_limit, timeout=timeout)
    except OSError as exc:
        raise NavcmpoError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); pick another --port or --host") from exc
    handler = logging.StreamHandler()  # failed requests (one line each), tracebacks of server faults, waitress
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    for name in ("navcmpo.serve", "waitress"):
        logging.getLogger(name).addHandler(handler)
        logging.getLogger(name).setLevel(logging.WARNING)
    typer.echo(start_line(server, service, token is not None), err=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
        typer.echo("navcmpo serve: stopped", err=True)
