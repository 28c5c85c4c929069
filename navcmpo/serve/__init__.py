"""Deployment: a planning server that speaks NavDP's HTTP protocol (`navcmpo serve`).

    service = load_service("runs/ckpt", plan={"steps": 5})     # PlanningService
    server = BackgroundServer(create_app(service, token), "127.0.0.1", 8888)

protocol.py holds the encodings (client and server side), service.py the
state and planning, app.py the Flask endpoints. `navcmpo eval --policy
http://HOST:PORT` drives any server of this protocol (navcmpo.eval.http_agent).
"""

from __future__ import annotations

import ipaddress

from navcmpo.errors import NavcmpoError


def load_service(policy_dir, plan: dict | None = None, *, device: str = "cpu", camera_forward: float | None = None):
    """A PlanningService over the checkpoint `policy_dir`; camera_forward None = that of the robot it was trained on."""
    from navcmpo.artifacts import read_json
    from navcmpo.eval.policy_spec import load_agent
    from navcmpo.serve.service import PlanningService
    from navcmpo.sim.robots import get_robot

    agent, cfg = load_agent(str(policy_dir))
    if cfg is None:
        raise NavcmpoError(f"--policy {policy_dir}: serve a checkpoint directory (expert and straight need the simulator)")
    policy = agent.policy.to(device).eval()
    if camera_forward is None:
        camera_forward = get_robot(cfg.data.robot).camera_forward
    ckpt_id = read_json(f"{policy_dir}/config.json", "navcmpo.checkpoint").get("id")
    return PlanningService(policy, cfg, plan, name=f"navcmpo-{cfg.generator.method}", ckpt_id=ckpt_id,
                           camera_forward=camera_forward)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def start_line(server, service, token: bool) -> str:
    """The one line `navcmpo serve` prints when it listens."""
    h = service.health()
    where = "loopback only" if is_loopback(server.host) else "reachable from other machines"
    guard = "a token guards every request" if token else "no token: anyone who reaches it can use it"
    p = h["plan"]
    return (f"navcmpo serve: {h['method']} checkpoint {h['id']} on {server.url} ({where}; {guard}); "
            f"input {h['input']['height']}x{h['input']['width']}, {p['steps']} steps, K={p['candidates']}, "
            f"CGTR {'on' if p['cgtr'] else 'off'}, camera {service.camera_forward:.2f} m ahead of the base")
