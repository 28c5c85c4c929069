"""The exported planner under ONNX Runtime, behind NavPolicy.plan's interface (eval, serve and profile).

    load_onnx_planner(checkpoint, export_dir, threads=None, providers=None, int8=False) -> OnnxPlanner
    OnnxPlanner.plan(obs, seed=..., last_turn=...) -> PlanResult

It plans as PyTorch's planner: the candidates' initial noise is drawn from the same torch generator for the
same seed, the graphs compute the candidates and the critic's scores, and the ranking and turn hold are
NavPolicy's own function (navcmpo.models.policy.rank). The plan settings are those exported
(export.json "plan"); asking for others is refused in one line. A missing, foreign or mismatched export
(another checkpoint's weights, an opset this ONNX Runtime cannot read, missing files) is refused in one line.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from navcmpo.errors import NavcmpoError
from navcmpo.export.manifest import KIND, MANIFEST, require_onnx, weights_sha256
from navcmpo.methods import resolve_plan
from navcmpo.models.policy import PlanResult, check_goals, guard_margins, guard_mask, nogoal_scores, rank


def read_manifest(export_dir) -> dict:
    export_dir = Path(export_dir)
    path = export_dir / MANIFEST
    if not path.is_file():
        raise NavcmpoError(f"--export {export_dir}: no {MANIFEST}; write one with `navcmpo export --policy CKPT --out "
                           f"{export_dir}`")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise NavcmpoError(f"{path}: not valid JSON ({exc}); export again") from None
    if doc.get("schema") != KIND:
        raise NavcmpoError(f"{path}: not a navcmpo export manifest (schema {doc.get('schema')!r})")
    return doc


def load_onnx_planner(checkpoint, export_dir, *, threads: int | None = None, providers: list[str] | None = None,
                      int8: bool = False) -> "OnnxPlanner":
    """The export in `export_dir` of `checkpoint`, checked to be that checkpoint's and complete."""
    from navcmpo.models.checkpoint import load_policy

    require_onnx()
    checkpoint, export_dir = Path(checkpoint), Path(export_dir)
    doc = read_manifest(export_dir)
    if not checkpoint.is_dir():
        raise NavcmpoError(f"--policy {checkpoint}: no such checkpoint directory")
    if weights_sha256(checkpoint) != doc["checkpoint"]["weights_sha256"]:
        raise NavcmpoError(f"--export {export_dir} was exported from another checkpoint ({doc['checkpoint']['path']}, "
                           f"other weights than {checkpoint}); export this one with `navcmpo export --policy "
                           f"{checkpoint} --out DIR`")
    if int8 and doc.get("quantize") != "int8":
        raise NavcmpoError(f"--export {export_dir} has no int8 encoder; export with --quantize int8")
    _, cfg = load_policy(checkpoint)
    return OnnxPlanner(export_dir, doc, cfg, threads=threads, providers=providers, int8=int8)


class OnnxPlanner:
    """ONNX Runtime sessions of one export; `plan` is NavPolicy.plan's for the exported settings."""

    def __init__(self, export_dir: Path, manifest: dict, cfg, *, threads=None, providers=None, int8: bool = False):
        import onnxruntime as ort

        self.cfg, self.manifest, self.int8 = cfg, manifest, int8
        self.settings = manifest["plan"]
        self.own_plan = resolve_plan(cfg)  # the checkpoint's guard and margin, as PyTorch's planner resolves them
        self.chain = manifest["chain"]
        self.device = torch.device("cpu")
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        providers = providers or [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider")
                                  if p in ort.get_available_providers()]
        self.providers = providers
        self.sessions = {}
        for name, spec in manifest["graphs"].items():
            file = spec.get("int8_file") if (int8 and name == "encode") else spec["file"]
            path = export_dir / file
            if not path.is_file():
                raise NavcmpoError(f"--export {export_dir}: {file} is missing; export again")
            _check_opset(path, manifest["opset"])
            try:
                self.sessions[name] = ort.InferenceSession(str(path), options, providers=providers)
            except Exception as exc:  # an opset or operator this runtime does not implement
                raise NavcmpoError(f"{path}: ONNX Runtime {ort.__version__} cannot load it "
                                   f"({str(exc).splitlines()[0][:200]}); export with another --opset") from None
        self.obs_names = [i["name"] for i in manifest["graphs"]["encode"]["inputs"]]
        self.waypoints, self.channels = int(manifest["waypoints"]), int(manifest["channels"])

    def to(self, device):
        """ONNX Runtime picks its provider at load: a no-op beside NavPolicy's, for the profiler."""
        if torch.device(device).type != "cpu" and "CUDAExecutionProvider" not in self.providers:
            raise NavcmpoError("--runtime onnx has no CUDA provider here (pip install onnxruntime-gpu); use --device cpu")
        return self

    def eval(self):
        return self

    def _run(self, name: str, feeds: dict) -> list[np.ndarray]:
        return self.sessions[name].run(None, feeds)

    def check_settings(self, steps=None, candidates=None, cgtr=None, eta=None, delta=None, **_) -> None:
        """A one-line NavcmpoError where asked-for plan settings differ from those baked into the graphs."""
        s = self.settings
        asked = {"steps": steps, "candidates": candidates, "cgtr": cgtr, "eta": eta, "delta": delta}
        other = {k: v for k, v in asked.items() if v is not None and v != s[k]}
        if other:
            k, v = next(iter(other.items()))
            raise NavcmpoError(f"the ONNX export plans with {k} {s[k]}, asked for {v}; export with that setting "
                               f"(navcmpo export ... --{k} {v}) or plan with --runtime torch")

    def plan(self, obs: dict, candidates=None, steps=None, cgtr=None, eta=None, delta=None, profile: bool = False,
             seed: int | None = None, fallback=None, hold_turn=None, last_turn=None, guard=None, radius=None,
             guard_margin=None, nogoal_guard_margin=None, generator: torch.Generator | None = None, details: bool = False,
             noise=None, **unsupported) -> PlanResult:
        """NavPolicy.plan for the exported settings: obs (B, ...) -> PlanResult (trajectory, candidates, scores,
        index; timings_ms with `profile`). Stage 2's arguments (sigma, chains) are PyTorch's only."""
        if unsupported:
            raise NavcmpoError(f"the ONNX planner does not take {', '.join(sorted(unsupported))}; use --runtime torch")
        self.check_settings(steps, candidates, cgtr, eta, delta)
        K, hold = self.settings["candidates"], self.settings["hold_turn"] if hold_turn is None else hold_turn
        fallback = self.cfg.plan.fallback if fallback is None else fallback
        t0 = time.perf_counter()
        for key, what in (("goal_image", "goal images"), ("goal_pixel", "pixel goals")):
            if obs.get(key) is not None:  # the export's graphs encode point goals and none
                raise NavcmpoError(f"the ONNX planner plans to point goals or none, not to {what}; plan {what} "
                                   "with --runtime torch")
        check_goals(np.asarray(obs["goal"], np.float64), self.cfg.model.goal_kinds)
        feeds = {}
        for name in self.obs_names:
            if obs.get(name) is None:
                raise NavcmpoError(f"this export reads {name}; the observation has none")
            dtype = np.uint8 if name == "rgb" else np.float32
            feeds[name] = np.ascontiguousarray(np.asarray(obs[name], dtype=dtype))
        memory, goal = self._run("encode", feeds)
        t1 = time.perf_counter()
        B = memory.shape[0]
        if noise is None:
            gen = generator if generator is not None else (
                torch.Generator().manual_seed(seed) if seed is not None else None)
            # the draw NavPolicy.plan makes for B * K candidates, so both planners start from the same states
            noise = torch.randn(B * K, self.waypoints, self.channels, generator=gen)
        noise = np.ascontiguousarray(np.asarray(noise, np.float32).reshape(B, K, self.waypoints, self.channels))
        steps_ms, cgtr_ms = [], 0.0
        if self.chain == "unrolled":
            cands, scores = self._run("chain", {"memory": memory, "goal_token": goal, "noise": noise})
        else:
            z = noise
            for k in range(self.settings["steps"]):
                if k == self.settings["steps"] - 1 and "guide" in self.sessions:
                    tg = time.perf_counter()
                    (z,) = self._run("guide", {"z": z, "memory": memory, "goal_token": goal})
                    cgtr_ms = 1e3 * (time.perf_counter() - tg)
                ts = time.perf_counter()
                (z,) = self._run(f"step{k}", {"z": z, "memory": memory, "goal_token": goal})
                steps_ms.append(1e3 * (time.perf_counter() - ts))
            cands, scores = self._run("score", {"z": z, "memory": memory, "goal_token": goal})
        t2 = time.perf_counter()
        scores = nogoal_scores(cands, scores, np.asarray(obs["goal"], np.float64))
        res = self.own_plan if guard is None and guard_margin is None and nogoal_guard_margin is None else \
            resolve_plan(self.cfg, guard=guard, guard_margin=guard_margin,
                         nogoal_guard_margin=nogoal_guard_margin)  # range-checked as PyTorch's
        blocked = guard_mask(self.cfg, obs, cands, radius, guard_margins(res, np.asarray(obs["goal"], np.float64))) \
            if res["guard"] else None
        index = rank(cands, scores, last_turn if hold else None, blocked)
        best = cands[np.arange(B), index]
        turn = np.zeros(B, bool)
        if fallback is not None:
            from navcmpo.models.policy import turn_in_place

            turn = scores.max(1) < fallback
            home = turn_in_place(torch.as_tensor(np.asarray(obs["goal"], np.float32)), best.shape[1],
                                 plans=torch.as_tensor(best)).numpy()
            best = np.where(turn[:, None, None], home, best)
        t3 = time.perf_counter()
        timings = {"encode": 1e3 * (t1 - t0), "generate": 1e3 * (t2 - t1) - cgtr_ms, "cgtr": cgtr_ms,
                   "rank": 1e3 * (t3 - t2), "generate_steps": steps_ms} if profile else {}
        return PlanResult(best, cands, scores, timings, turn, index, None, None)


def _check_opset(path: Path, opset: int) -> None:
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    found = {o.version for o in model.opset_import if o.domain in ("", "ai.onnx")}
    if found and opset not in found:
        raise NavcmpoError(f"{path}: opset {sorted(found)[0]}, the manifest says {opset}; the export is mixed, "
                           "export again")
