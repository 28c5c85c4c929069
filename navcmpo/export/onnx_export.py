"""`navcmpo export`: a checkpoint's planner as ONNX graphs plus a manifest, verified against PyTorch.

    export_onnx(checkpoint, out, opset=18, chain="unrolled", quantize=None, overwrite=False) -> manifest

OUT holds (navcmpo.export.graphs says what each graph computes):

    export.json                the manifest (navcmpo.export v1): the checkpoint's id and weights hash, the plan
                               settings baked in, every graph's inputs and outputs with shapes and units, the
                               opset, the verification's figures
    encode.onnx                the observation encoders and the goal embedding
    chain.onnx                 chain "unrolled": the T steps, CGTR and the critic in one graph
    step<k>.onnx, guide.onnx,  chain "looped": one graph per step index, CGTR and the final scoring, run in turn
    score.onnx                 by the runtime (navcmpo.export.runtime), which loops outside the graphs
    encode.int8.onnx           with quantize "int8": the encoders with dynamically quantized int8 weights

The plan settings (steps, candidates, CGTR, eta, delta) are fixed at export; the batch of environments is
dynamic. Ranking, the turn hold and the fallback run outside the graphs, in the same function as PyTorch's
planner (navcmpo.models.policy.rank).

Verification (`verify`): the exported planner and PyTorch's plan the same recorded observations (an expert
drive in a scene of the benchmark's families, on the checkpoint's robot) with the same noise; export refuses
(removes what it wrote) when a waypoint differs by more than `tolerance` metres. An int8 encoder is measured,
not held to it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from navcmpo.errors import NavcmpoError
from navcmpo.export.manifest import KIND, MANIFEST, require_onnx, weights_sha256

CHAINS = ("unrolled", "looped")
QUANTIZE = ("int8",)
TOLERANCE_M = 1e-4
DEFAULT_OPSET = 18


def _io(name: str, shape: list, dtype: str, units: str) -> dict:
    return {"name": name, "shape": shape, "dtype": dtype, "units": units}


def graph_specs(cfg, plan: dict, chain: str, channels: int) -> dict:
    """Each graph's file, inputs and outputs (shapes with B the dynamic batch; units)."""
    s, W, K, D = cfg.sim, cfg.labels.waypoints, plan["candidates"], cfg.model.d_model
    obs = [_io("rgb", ["B", s.rgb_history, s.image_height, s.image_width, 3], "uint8", "RGB 0-255, oldest first"),
           _io("depth", ["B", s.image_height, s.image_width], "float32", "metres, 0 = invalid"),
           _io("goal", ["B", 2], "float32", "metres, robot frame (+x forward, +y left)")]
    if s.odometry:
        obs.append(_io("odom", ["B", s.odometry, 3], "float32", "the last poses (x, y m, yaw rad), robot frame"))
    if s.memory:
        obs.append(_io("grid", ["B", 2, s.memory_cells, s.memory_cells], "float32",
                       "local grid, 0/1: occupied, seen floor; cell [i, j] at x = (i - G/2) c, y = (j - G/2) c "
                       f"(c = {s.memory_cell} m), robot frame (navcmpo.sim.memory)"))
    mem = [_io("memory", ["B", cfg.model.num_queries, D], "float32", "features"),
           _io("goal_token", ["B", 1, D], "float32", "features")]
    z = _io("z", ["B", K, W, channels], "float32", f"trajectory representation {cfg.model.trajectory}")
    z_next = {**z, "name": "z_next"}
    out = [_io("candidates", ["B", K, W, 3], "float32", "waypoints x, y (m), yaw (rad), robot frame"),
           _io("scores", ["B", K], "float32", "critic score")]
    specs = {"encode": {"file": "encode.onnx", "inputs": obs, "outputs": mem}}
    if chain == "unrolled":
        noise = _io("noise", ["B", K, W, channels], "float32", "N(0, 1): each candidate's initial state")
        specs["chain"] = {"file": "chain.onnx", "inputs": mem + [noise], "outputs": out}
    else:
        for k in range(plan["steps"]):
            specs[f"step{k}"] = {"file": f"step{k}.onnx", "inputs": [z] + mem, "outputs": [z_next]}
        if plan["cgtr"] and plan["eta"] > 0:
            specs["guide"] = {"file": "guide.onnx", "inputs": [z] + mem, "outputs": [z_next]}
        specs["score"] = {"file": "score.onnx", "inputs": [z] + mem, "outputs": out}
    return specs


def export_onnx(checkpoint, out, *, opset: int = DEFAULT_OPSET, chain: str = "unrolled", quantize: str | None = None,
                overwrite: bool = False, verify_observations: int = 32, tolerance: float = TOLERANCE_M,
                plan: dict | None = None, log=None) -> dict:
    """Export the planner of `checkpoint` into `out`, planning with its plan settings or those of `plan`
    (steps, candidates, cgtr, eta, delta: NavPolicy.plan's overrides, fixed in the graphs); returns the manifest."""
    from navcmpo.artifacts import stamp, write_json
    from navcmpo.methods import resolve_plan
    from navcmpo.models.checkpoint import load_policy, read_checkpoint_meta

    require_onnx()
    if chain not in CHAINS:
        raise NavcmpoError(f"--chain {chain}: choose {' or '.join(CHAINS)}")
    if quantize is not None and quantize not in QUANTIZE:
        raise NavcmpoError(f"--quantize {quantize}: the one choice is int8")
    checkpoint, out = Path(checkpoint), Path(out)
    if not checkpoint.is_dir():
        raise NavcmpoError(f"--policy {checkpoint}: no such checkpoint directory")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise NavcmpoError(f"--out {out} is not empty; pass --overwrite to replace its export")
        shutil.rmtree(out)
    doc = read_checkpoint_meta(checkpoint)
    policy, cfg = load_policy(checkpoint)
    if not hasattr(policy.generator, "step") or policy.generator.cfg.spec.generator == "ddpm":
        raise NavcmpoError(f"{checkpoint} is a {cfg.generator.method} checkpoint: its DDPM chain draws noise at every "
                           "step, which the export does not carry; export a MeanFlow or flow-matching checkpoint "
                           "(navcmp, navcmpo, mp1, flownav)")
    overrides = {k: v for k, v in (plan or {}).items() if v is not None}
    plan = resolve_plan(cfg, **overrides)
    for m in policy.modules():
        if hasattr(m, "check_times"):
            m.check_times = False
    specs = graph_specs(cfg, plan, chain, policy.generator.channels)
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write_graphs(policy, cfg, plan, chain, specs, tmp, opset, log)
        if quantize:
            _quantize_encoder(tmp, specs)
        manifest = {**stamp(KIND), "checkpoint": {"path": str(checkpoint), "id": doc.get("id"),
                                                 "method": doc.get("method") or cfg.generator.method,
                                                 "weights_sha256": weights_sha256(checkpoint)},
                    "opset": int(opset), "chain": chain, "quantize": quantize,
                    "waypoints": cfg.labels.waypoints, "channels": policy.generator.channels,
                    "plan": {k: plan[k] for k in ("steps", "candidates", "cgtr", "eta", "delta", "hold_turn")},
                    "graphs": specs, "onnxruntime": _ort_version()}
        write_json(tmp / MANIFEST, manifest)
        manifest["verify"] = verify_export(checkpoint, tmp, observations=verify_observations, tolerance=tolerance,
                                           plan=overrides)
        write_json(tmp / MANIFEST, manifest, overwrite=True)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _ort_version() -> str:
    import onnxruntime

    return onnxruntime.__version__


def _write_graphs(policy, cfg, plan, chain, specs, out: Path, opset: int, log) -> None:
    from navcmpo.eval.profile import synthetic_observation
    from navcmpo.export import graphs
    from navcmpo.models.policy import INPUT_KEYS

    B, K, W, C = 2, plan["candidates"], cfg.labels.waypoints, policy.generator.channels
    obs = synthetic_observation(cfg, batch=B)
    inputs = {k: torch.from_numpy(obs[k]) for k in INPUT_KEYS if k in obs}
    args = list(inputs.values())  # Encode's order: rgb, depth, goal[, odom][, grid]
    with torch.no_grad():
        cond = policy.encode(**inputs)
    mem = (cond.memory, cond.goal)
    z = torch.randn(B, K, W, C, generator=torch.Generator().manual_seed(0))
    pieces = {"encode": (graphs.Encode(policy, plan), tuple(args))}
    if chain == "unrolled":
        pieces["chain"] = (graphs.Chain(policy, plan), (*mem, z))
    else:
        for k in range(plan["steps"]):
            pieces[f"step{k}"] = (graphs.Step(policy, plan, k), (z, *mem))
        if "guide" in specs:
            pieces["guide"] = (graphs.Guide(policy, plan), (z, *mem))
        pieces["score"] = (graphs.Score(policy, plan), (z, *mem))
    for name, (module, example) in pieces.items():
        if log is not None:
            log(f"[export] {name} -> {out / specs[name]['file']}")
        spec = specs[name]
        graphs.export_graph(module.eval(), example, out / spec["file"], [i["name"] for i in spec["inputs"]],
                            [o["name"] for o in spec["outputs"]], opset)


def _quantize_encoder(out: Path, specs: dict) -> None:
    """encode.int8.onnx: the encoders with int8 weights (ONNX Runtime's dynamic quantization of MatMul/Gemm)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    src, dst = out / specs["encode"]["file"], out / "encode.int8.onnx"
    quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)
    specs["encode"]["int8_file"] = dst.name


def recorded_observations(cfg, n: int, seed: int = 0) -> list[dict]:
    """n observations of an expert drive (one env, scenes of the benchmark's families in turn, the checkpoint's
    robot and sensors): what verification and the ONNX benchmark plan on."""
    from navcmpo.config import FAMILIES
    from navcmpo.sim.env import NavEnv

    env = NavEnv(cfg, robot=cfg.data.robot, family=FAMILIES[0], scene_seed=1000 + seed)
    out, episode = [], 0
    try:
        while len(out) < n:
            family = FAMILIES[episode % len(FAMILIES)]
            obs, _ = env.reset(seed=seed * 1000 + episode, options={"scene": (family, 1000 + seed + episode)})
            for _ in range(12):
                out.append({k: np.array(v) for k, v in obs.items()})
                obs, _, term, trunc, _ = env.step(env.expert_action())
                if term or trunc or len(out) >= n:
                    break
            episode += 1
    finally:
        env.close()
    return out


def verify_export(checkpoint, export_dir, *, observations: int = 32, tolerance: float = TOLERANCE_M,
                  records: list[dict] | None = None, plan: dict | None = None) -> dict:
    """Plan `observations` recorded observations one at a time with PyTorch and with the export, same noise:
    {observations, max_waypoint_m, max_score, same_choice, tolerance_m} (and the same as `int8` for an int8
    encoder, measured only); NavcmpoError where the float graphs differ by more than `tolerance` metres."""
    from navcmpo.export.runtime import load_onnx_planner
    from navcmpo.models.checkpoint import load_policy

    policy, cfg = load_policy(checkpoint)
    records = records or recorded_observations(cfg, observations)
    plan = plan or {}
    report = {**compare_planners(policy, load_onnx_planner(checkpoint, export_dir), records, plan),
              "tolerance_m": tolerance}
    if report["max_waypoint_m"] > tolerance:
        raise NavcmpoError(f"the exported planner differs from PyTorch's by {report['max_waypoint_m']:.2e} m "
                           f"(tolerance {tolerance:g} m) on {len(records)} recorded observations; not exported")
    manifest = json.loads((Path(export_dir) / MANIFEST).read_text())
    if manifest.get("quantize") == "int8":
        report["int8"] = compare_planners(policy, load_onnx_planner(checkpoint, export_dir, int8=True), records, plan)
    return report


def compare_planners(policy, other, records: list[dict], plan: dict | None = None) -> dict:
    """Both planners on each observation alone, the same noise (seed = its index), PyTorch's with the plan
    overrides `plan`: the largest waypoint (m) and score differences over all candidates, and how often they
    chose the same candidate."""
    worst_wp, worst_score, same = 0.0, 0.0, 0
    for i, obs in enumerate(records):
        batch = {k: np.asarray(v)[None] for k, v in obs.items()}
        a, b = policy.plan(batch, seed=i, **(plan or {})), other.plan(batch, seed=i)
        worst_wp = max(worst_wp, float(np.abs(a.candidates[..., :2] - b.candidates[..., :2]).max()))
        worst_score = max(worst_score, float(np.abs(a.scores - b.scores).max()))
        same += int(a.index[0] == b.index[0])
    return {"observations": len(records), "max_waypoint_m": worst_wp, "max_score": worst_score, "same_choice": same}
