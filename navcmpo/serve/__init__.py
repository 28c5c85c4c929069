"""Deployment: a planning server that speaks NavDP's HTTP protocol (`navcmpo serve`).

    service = load_service("runs/ckpt", plan={"steps": 5})     # PlanningService
    server = BackgroundServer(create_app(service, token), "127.0.0.1", 8888)

protocol.py holds the encodings and the request limits (client and server
side), service.py the sessions and planning, app.py the Flask endpoints and
the waitress server. `navcmpo eval --policy
http://HOST:PORT` drives any server of this protocol (navcmpo.eval.http_agent).
"""

from __future__ import annotations

import ipaddress

from navcmpo.errors import NavcmpoError


def load_service(policy_dir, plan: dict | None = None, *, device: str = "cpu", camera_forward: float | None = None,
                 robot: str | None = None, export=None, threads: int | None = None, int8: bool = False,
                 **sessions):
    """A PlanningService over the checkpoint `policy_dir` for clients driving `robot` (None = the robot it was
    trained on): its kinematics estimate the motion of clients that send no poses, its camera offset
    (unless camera_forward is given) moves the trajectories to the camera. `sessions`: max_sessions,
    session_idle_s, max_envs of PlanningService. `export`: plan with ONNX Runtime on this export directory of
    the checkpoint (navcmpo export), `threads` of its sessions, `int8` with its int8 encoders."""
    from navcmpo.eval.policy_spec import load_agent
    from navcmpo.models.checkpoint import read_checkpoint_meta, trained_robot
    from navcmpo.serve.service import PlanningService
    from navcmpo.sim.robots import get_robot

    agent, cfg = load_agent(str(policy_dir))
    if cfg is None:
        raise NavcmpoError(f"--policy {policy_dir}: serve a checkpoint directory (expert and straight need the simulator)")
    policy = agent.policy.to(device).eval()
    if export is not None:
        from navcmpo.export.runtime import load_onnx_planner

        policy = load_onnx_planner(policy_dir, export, threads=threads, int8=int8).to(device)
        policy.check_settings(**(plan or {}))  # before serving: the graphs fix the plan settings
    doc = read_checkpoint_meta(policy_dir)
    body = get_robot(robot or trained_robot(doc.get("method", ""), cfg))
    if camera_forward is None:
        camera_forward = body.camera_forward
    return PlanningService(policy, cfg, plan, name=f"navcmpo-{cfg.generator.method}", ckpt_id=doc.get("id"),
                           camera_forward=camera_forward, robot=body, **sessions)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _guard(plan: dict, nogoal_plans: bool) -> str:
    """The start line's guard, with the margin of plans without a goal where the policy makes those."""
    margin, nogoal = plan.get("guard_margin") or 0.0, plan.get("nogoal_guard_margin") or 0.0
    if not nogoal_plans or margin == nogoal:
        return f", guard on (+{margin:g} m)" if margin else ", guard on"
    return f", guard on (+{margin:g} m, +{nogoal:g} m without a goal)"


def start_line(server, service, token: bool) -> str:
    """The one line `navcmpo serve` prints when it listens."""
    h = service.health()
    where = "loopback only" if is_loopback(server.host) else "reachable from other machines"
    odo, grid = h["input"]["odometry"], h["input"]["memory"]
    reads = [f"{odo} odometry poses"] * bool(odo) + [f"a local grid of {grid + 1} depth frames"] * bool(grid)
    poses = (f"; reads {' and '.join(reads)} (poses estimated from its own plans for clients that send no "
             "pose_data)" if reads else "")
    guard = "a token guards every request" if token else "no token: anyone who reaches it can use it"
    p = h["plan"]
    return (f"navcmpo serve: {h['method']} checkpoint {h['id']} on {server.url} ({where}; {guard}); "
            f"input {h['input']['height']}x{h['input']['width']}, {p['steps']} steps, K={p['candidates']}, "
            f"CGTR {'on' if p['cgtr'] else 'off'}{_guard(p, 'none' in h['goal_kinds']) if p['guard'] and grid else ''}, camera {service.camera_forward:.2f} m ahead of the base{poses}; "
            f"{server.workers} workers, {server.connection_limit} connections, {server.timeout} s timeout")
