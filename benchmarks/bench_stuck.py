"""How the stuck episodes of an eval run ended, and where the obstacle lay at each contact. Prints figures only.

    python benchmarks/bench_stuck.py RESULTS.h5 [--plans 30] [--low 15] [--labels STORE]

For every episode that ended `stuck`: its collisions; how often the heading
reversed its turning direction over the last `--plans` planning steps
(dithering on the spot); and, at the final pose, the clearance (the scene's
ESDF minus the robot radius) and whether 5 cm straight ahead is blocked by the
contact rule (sim.control.step_unicycle: closer than the radius and closer than
before). "Pinned from the side" is blocked ahead with no obstacle on the
heading line within 1 m (the ESDF stays above 5 cm along it): what holds the
robot is beside its body, outside a forward camera's view (navcmpo.eval.outcomes,
the classes every `navcmpo eval` records; scene-file evaluations included). For
the pinned ones, how far the heading turned and whether the robot backed off
over those last plans; for those stuck in free space, how far the heading turned net in one direction
(spinning on the spot: the plan keeps asking for a turn that the next plan asks for again). `--labels STORE` adds what the expert does in the
store's frames that touch an obstacle: how often its trajectory backs off.
For the episodes that ended at a contact (the no-goal task's `collision`): the bearing
from the camera of the nearest obstacle at the final pose, how many lie outside the
camera's horizontal field of view, and how far the robot drove over its last 2 s.

    python benchmarks/bench_stuck.py RESULTS.h5 --trace CKPT [--trace-episodes 2] [--trace-plans 15] [--trace-family F]

replays the first stuck episodes with the checkpoint that ran them (the same per-step noise seeds and turn
hold as `navcmpo eval`, the plan settings the results file records) and prints, for their last plans, the clearance, the
bearings of the nearest obstacle and of the goal, and the target bearing (first waypoint 0.4 m out) of the
chosen plan, of the expert's plan from the same pose and the range over the candidates.
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results")
    ap.add_argument("--plans", type=int, default=30, help="last planning steps looked at")
    ap.add_argument("--low", type=int, default=15, help="fewer collisions than this: a low-contact episode")
    ap.add_argument("--labels", metavar="STORE", help="an episodes store: how often its expert labels back off")
    ap.add_argument("--trace", metavar="CKPT", help="replay stuck episodes with this checkpoint, plan by plan")
    ap.add_argument("--trace-episodes", type=int, default=2)
    ap.add_argument("--trace-family", help="trace only stuck episodes of this family")
    ap.add_argument("--trace-plans", type=int, default=15, help="last plans printed per traced episode")
    args = ap.parse_args()
    from navcmpo.config import load_config
    from navcmpo.eval.outcomes import end_outcome
    from navcmpo.eval.results import read_results
    from navcmpo.sim.robots import get_robot

    records, attrs = read_results(args.results)
    cfg = load_config("default")
    robot = get_robot(str(attrs.get("robot") or "dingo"))
    window = int(round(args.plans * cfg.sim.plan_interval_s * cfg.sim.control_hz))
    stuck = [r for r in records if r["termination"] == "stuck"]
    geometry = _geometries(attrs, cfg, robot, args.results)
    contacts(args.results, records, geometry, robot, cfg)
    rows = []
    for r in stuck:
        geo, pose = geometry(r), np.asarray(r["path"][-1], dtype=np.float64)
        last = np.asarray(r["path"][-window:], dtype=np.float64)
        yaw = np.unwrap(last[:, 2])
        dyaw = np.diff(yaw)
        turning = np.sign(dyaw[np.abs(dyaw) > 1e-4])
        reversals = int((np.diff(turning) != 0).sum())
        kind = end_outcome("stuck", geo, robot, pose)  # what `navcmpo eval` records since the taxonomy
        rows.append((r["collisions"], reversals, float(geo.esdf_point(pose[0], pose[1])) - robot.radius,
                     kind != "stuck_free", kind == "stuck_ahead", float(np.ptp(yaw)), _backed_off(last),
                     float(yaw[-1] - yaw[0])))
    n = len(rows)
    low = [x for x in rows if x[0] < args.low]
    pinned = [x for x in rows if x[3] and not x[4]]
    print(f"{args.results}: {n} of {len(records)} episodes stuck ({robot.name}, last {args.plans} plans = {window} "
          "control steps)")
    if not n:
        return
    rev = sorted(x[1] for x in low)
    print(f"  fewer than {args.low} collisions: {len(low)}; heading reversals among them: "
          f"{rev[0] if rev else '-'}-{rev[-1] if rev else '-'} (median {np.median(rev) if rev else '-'})")
    print(f"  blocked 5 cm straight ahead at the final pose: {sum(x[3] for x in rows)}; of those pinned from the side "
          f"(no obstacle within 1 m ahead): {len(pinned)}")
    clear = sorted(x[2] for x in pinned)
    if clear:
        print(f"  clearance of the pinned ones: {clear[0]:.3f}-{clear[-1]:.3f} m (median {np.median(clear):.3f})")
        turned = [x[5] for x in pinned]
        print(f"  over those plans the pinned ones turned {min(turned):.2f}-{max(turned):.2f} rad (median "
              f"{np.median(turned):.2f}; more than 90 degrees: {sum(t > np.pi / 2 for t in turned)}); backed off "
              f"more than 5 cm: {sum(x[6] > 0.05 for x in pinned)}")
    free = [x for x in rows if not x[3]]
    if free:
        net = np.degrees(np.abs([x[7] for x in free]))
        print(f"  stuck in free space: {len(free)}; over those plans they turned {net.min():.0f}-{net.max():.0f} "
              f"degrees net in one direction (median {np.median(net):.0f}); a full turn or more: {int((net >= 360).sum())}")
    if args.labels:
        from navcmpo.errors import NavcmpoError

        try:
            backing_off(args.labels)
        except NavcmpoError as exc:
            raise SystemExit(f"error: --labels: {exc}") from None
    if args.trace:
        trace(args, records, attrs)


def contacts(results, records, geometry, robot, cfg) -> None:
    """Where the obstacle lay when an episode ended at a contact: the bearing from the camera (`camera_forward`
    ahead of the base) of the lowest ESDF on a ring 5 cm outside the body (every 5 degrees) at the final pose,
    against the camera's horizontal field of view."""
    ended = [r for r in records if r["termination"] == "collision"]
    if not ended:
        return
    ring = np.radians(np.arange(-180, 180, 5))
    bearings, driven = [], []
    for r in ended:
        geo, path = geometry(r), np.asarray(r["path"], dtype=np.float64)
        x, y, yaw = path[-1]
        px, py = x + (robot.radius + 0.05) * np.cos(yaw + ring), y + (robot.radius + 0.05) * np.sin(yaw + ring)
        i = int(np.argmin([float(geo.esdf_point(a, b)) for a, b in zip(px, py)]))
        cx, cy = x + robot.camera_forward * np.cos(yaw), y + robot.camera_forward * np.sin(yaw)
        bearing = np.arctan2(py[i] - cy, px[i] - cx) - yaw
        bearings.append(float(np.degrees(np.arctan2(np.sin(bearing), np.cos(bearing)))))
        last = path[-(int(round(2.0 * cfg.sim.control_hz)) + 1):]  # 2 s of control steps
        driven.append(float(np.linalg.norm(np.diff(last[:, :2], axis=0), axis=1).sum()))
    side = np.abs(bearings)
    outside = int((side > robot.hfov_deg / 2).sum())
    print(f"{results}: {len(ended)} of {len(records)} episodes ended at a contact; the nearest obstacle "
          f"{side.min():.0f}-{side.max():.0f} degrees off the camera's axis (median {np.median(side):.0f}), beyond "
          f"its half field of view ({robot.hfov_deg / 2:.0f} degrees) in {outside}; driven over the last 2 s: "
          f"{min(driven):.2f}-{max(driven):.2f} m")


def _backed_off(path: np.ndarray) -> float:
    """The farthest the base moved back along its first heading over `path` (poses x, y, yaw), metres."""
    heading = np.array([np.cos(path[0, 2]), np.sin(path[0, 2])])
    return float(-min(0.0, ((path[:, :2] - path[0, :2]) @ heading).min()))


def backing_off(store) -> None:
    """How often the expert's label trajectory backs off (a waypoint more than 5 cm behind the start) in the frames
    whose nearest obstacle is within 5 cm of the store's robot (OPP, from the centre), against the other frames."""
    from navcmpo.artifacts import open_zarr
    from navcmpo.sim.robots import get_robot

    root = open_zarr(store, "navcmpo.episodes")
    robot = get_robot(str(root.attrs.get("robot") or "dingo"))
    labels = root["labels"]
    behind = np.asarray(labels["traj_expert"][:])[..., 0].min(axis=1) < -0.05
    touching = np.asarray(labels["opp"][:]).min(axis=1) < robot.radius + 0.05
    print(f"{store}: {len(behind)} frames; within 5 cm of an obstacle: {touching.sum()} ({100 * touching.mean():.1f}%); "
          f"the expert backs off in {100 * behind[touching].mean():.1f}% of those, {100 * behind[~touching].mean():.1f}% "
          "of the others")


def _geometries(attrs, cfg, robot, results):
    """record -> the SceneGeometry it ran in: generated scenes by (family, seed), scene files from the results
    file's own config (its scene_files, prepared as eval prepared them)."""
    from navcmpo.config import NavcmpoConfig
    from navcmpo.sim.mesh_scenes import cache_root, prepare_scene_files, scene_geometry
    from navcmpo.sim.scenes import CUSTOM, generate_scene

    cache, files = {}, None

    def geometry(r):
        nonlocal files
        key = (r["family"], int(r["scene"]))
        if key not in cache:
            if r["family"] == CUSTOM:
                if files is None:
                    run_cfg = NavcmpoConfig.model_validate(attrs["config"])
                    files = {int(s.seed): s for s in prepare_scene_files(run_cfg, cache_root(results), robot)}
                spec = files[key[1]]
            else:
                spec = generate_scene(*key)
            cache[key] = scene_geometry(spec, cfg.sim.grid_resolution)
        return cache[key]

    return geometry


def _bearing(traj) -> float:
    """Degrees to a trajectory's first waypoint 0.4 m out (else its last)."""
    xy = np.asarray(traj, dtype=np.float64)[:, :2]
    far = np.linalg.norm(xy, axis=1) >= 0.4
    x, y = xy[int(far.argmax()) if far.any() else -1]
    return float(np.degrees(np.arctan2(y, x)))


def trace(args, records, attrs) -> None:
    from navcmpo.eval.agents import PolicyAgent
    from navcmpo.eval.episodes import benchmark_episodes
    from navcmpo.eval.replay import recorded_plan
    from navcmpo.models.checkpoint import load_policy
    from navcmpo.sim.env import NavEnv

    policy, cfg = load_policy(args.trace)
    agent = PolicyAgent(policy, recorded_plan(attrs))  # as navcmpo eval planned: its settings, per-step seeds
    robot = str(attrs.get("robot") or "dingo")
    ecfg = cfg.model_copy(update={"eval": cfg.eval.model_copy(update={
        "scenes_per_family": int(attrs["settings_scenes_per_family"])})})
    specs = benchmark_episodes(ecfg, list(attrs["families"]), int(attrs["seed"]),
                               int(attrs["settings_episodes_per_family"]), robot)
    stuck = [i for i, r in enumerate(records) if r["termination"] == "stuck"
             and args.trace_family in (None, r["family"])][:args.trace_episodes]
    for i in stuck:
        spec, rec = specs[i], records[i]
        env = NavEnv(cfg, robot, spec.family, spec.scene)
        obs, _ = env.reset(seed=spec.seed, options={"scene": (spec.family, spec.scene), "start": np.asarray(spec.start),
                                                    "goal": np.asarray(spec.goal)})
        agent.reset(spec.seed)
        rows, info = [], {}
        for step in range(rec["steps"]):
            pose, geo = env.pose.copy(), env.geometry
            traj = agent.act(obs, env)
            res = agent.last_result
            h = 0.02  # the ESDF's gradient points away from the nearest obstacle
            gx = geo.esdf_point(pose[0] + h, pose[1]) - geo.esdf_point(pose[0] - h, pose[1])
            gy = geo.esdf_point(pose[0], pose[1] + h) - geo.esdf_point(pose[0], pose[1] - h)
            obstacle = (np.degrees(np.arctan2(-gy, -gx) - pose[2]) + 180) % 360 - 180
            cands = [_bearing(c) for c in res.candidates[0]]
            rows.append((step, geo.esdf_point(pose[0], pose[1]) - env.robot.radius, obstacle,
                         np.degrees(np.arctan2(obs["goal"][1], obs["goal"][0])), _bearing(traj),
                         _bearing(env.expert_action()), min(cands), max(cands)))
            obs, _, terminated, truncated, info = env.step(traj)
            if terminated or truncated:
                break
        same = info.get("termination") == rec["termination"] and len(rows) == rec["steps"]
        print(f"episode {i} ({spec.family}): replayed {len(rows)} plans, ended {info.get('termination')} "
              f"({'as recorded' if same else 'NOT as recorded: ' + rec['termination']})")
        print("  plan  clearance  obstacle  goal  chosen  expert  candidates (degrees from the heading)")
        for row in rows[-args.trace_plans:]:
            print("  %4d  %9.3f  %8.0f  %4.0f  %6.0f  %6.0f  %5.0f..%.0f" % row)


if __name__ == "__main__":
    main()
