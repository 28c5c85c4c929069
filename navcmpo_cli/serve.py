"""`navcmpo serve`: a planning server that speaks NavDP's HTTP protocol."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import handle_errors


@handle_errors
def serve_command(
    policy: Path = typer.Option(..., "--policy", help="Checkpoint directory to serve."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to bind; anything but loopback reaches other machines (pair it with --token)."),
    port: int = typer.Option(8888, "--port", help="TCP port (NavDP's default 8888; 0 picks a free one)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Sampling steps (default: the checkpoint's)."),
    candidates: Optional[int] = typer.Option(None, "--candidates", help="Candidates per planning step (K)."),
    cgtr: Optional[bool] = typer.Option(None, "--cgtr/--no-cgtr", help="Critic-guided refinement on or off."),
    eta: Optional[float] = typer.Option(None, "--eta", help="CGTR step size."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch intra-op threads (default: torch's)."),
    token: Optional[str] = typer.Option(None, "--token", envvar="NAVCMPO_SERVE_TOKEN", show_envvar=True,
                                        help="Shared secret every request must send as 'Authorization: Bearer TOKEN'."),
    camera_forward: Optional[float] = typer.Option(None, "--camera-forward", help="Metres the client's camera sits ahead of the base centre (default: the training robot's); trajectories are returned from the camera."),
    max_mb: float = typer.Option(32.0, "--max-mb", help="Largest request body in MiB (larger: 413)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the sampling noise for requests that send no seed."),
) -> None:
    """Serve a checkpoint over NavDP's protocol (/navigator_reset, /pointgoal_step, ...) plus GET /health."""
    from navcmpo.errors import NavcmpoError

    if not 0 <= port <= 65535:
        raise NavcmpoError(f"--port {port}: use 0..65535")
    if max_mb <= 0:
        raise NavcmpoError(f"--max-mb {max_mb}: must be positive")
    if token is not None and not token.strip():
        raise NavcmpoError("--token is empty; pass a secret or leave it out")
    import torch

    from navcmpo.eval.profile import check_device
    from navcmpo.serve import load_service, start_line
    from navcmpo.serve.app import BackgroundServer, create_app

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    service = load_service(policy, {"steps": steps, "candidates": candidates, "cgtr": cgtr, "eta": eta},
                           device=check_device(device), camera_forward=camera_forward)
    try:
        server = BackgroundServer(create_app(service, token, int(max_mb * 2**20)), host, port)
    except OSError as exc:
        raise NavcmpoError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); pick another --port or --host") from exc
    typer.echo(start_line(server, service, token is not None), err=True)
    try:
        server.server.serve_forever()
    except KeyboardInterrupt:
        typer.echo("navcmpo serve: stopped", err=True)
    finally:
        server.server.server_close()
