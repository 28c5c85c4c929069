"""Checkpoint directories (DESIGN section 5): never unpickled. The only module that knows their files.

    DIR/model.safetensors          policy weights (EMA weights when EMA is on)
    DIR/config.json                navcmpo.checkpoint v1: lineage, method, config, stats,
                                   weights_format, iteration
    DIR/trainer_state.safetensors  optimizer moments, raw weights, RNG states (for --resume)
    DIR/trainer_state.json         the JSON part of the trainer state
    DIR/metrics.jsonl              the trainer's log, one JSON object per logged iteration
    DIR/events.out.tfevents.*      the same rows as TensorBoard curves (navcmpo.train.tb, with tensorboard)

    save_checkpoint(dir, policy, cfg, stats, trainer_state=None, *, weights=None, iteration=None,
                    parents=None, finished=True) -> dir
    read_checkpoint_meta(dir) -> config.json document    stored_config(doc, dir) -> NavcmpoConfig
    load_policy(dir, device) -> (policy, cfg)
    load_weights(dir) -> state dict                      load_trainer_state(dir) -> {"tensors", "meta"} | None
    blend_checkpoints(dir, tuned, init, share) -> dir    (1 - share) x tuned's weights + share x init's
    trained_iterations(dir) -> int | None                metrics_path(dir) -> Path
    existing_files(dir) -> [Path]

What the trainer state holds is `navcmpo.train.state`'s business; here it is
{"tensors": {name: tensor}, "meta": JSON-able dict}. Each file is written to a
temporary name and renamed; config.json goes last, so a directory whose
config.json names iteration i holds the weights of i.
`WEIGHTS_FORMAT` versions the tensor naming; `_MIGRATIONS[v]` turns a state
dict of format v into format v+1, so old checkpoints keep loading
(tests/models/test_models_checkpoint.py loads a saved fixture).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from navcmpo.artifacts import DIRECTORY_DOC, parent_ref, read_json, root_attrs, write_json
from navcmpo.artifacts.zarr_store import partial_path
from navcmpo.config import NavcmpoConfig, config_from_dict
from navcmpo.errors import ArtifactError, NavcmpoError

KIND = "navcmpo.checkpoint"
CONFIG = DIRECTORY_DOC  # config.json: the root document of a directory artifact
WEIGHTS = "model.safetensors"
STATE_TENSORS = "trainer_state.safetensors"
STATE_META = "trainer_state.json"
METRICS = "metrics.jsonl"
FILES = (CONFIG, WEIGHTS, STATE_TENSORS, STATE_META, METRICS)
EVENTS = "events.out.tfevents.*"  # SummaryWriter's file names
WEIGHTS_FORMAT = 1
_MIGRATIONS: dict[int, callable] = {}  # format v -> fn(state_dict) -> state_dict of format v + 1


def _save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    from safetensors.torch import save_file

    tmp = partial_path(path)
    save_file({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, path)


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except Exception as exc:
        raise ArtifactError(f"{path}: not a readable safetensors file ({exc})".splitlines()[0]) from exc


def save_checkpoint(directory, policy, cfg, stats: dict, trainer_state: dict | None = None, *,
                    weights: dict | None = None, iteration: int | None = None, parents: list | None = None,
                    finished: bool = True, method: str | None = None, extra: dict | None = None) -> Path:
    """Write a checkpoint directory; `weights` replaces the policy's own (e.g. EMA weights).

    `method` is the row of the paper's table it reports (default the generator's; Stage 2 writes navcmpo).

    `trainer_state` = {"tensors": {name: tensor}, "meta": JSON-able dict}; `extra`: more config.json keys.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if trainer_state is not None:
        _save_tensors(directory / STATE_TENSORS, trainer_state.get("tensors", {}))
        tmp = partial_path(directory / STATE_META)
        tmp.write_text(json.dumps(trainer_state.get("meta", {}), indent=1) + "\n")
        os.replace(tmp, directory / STATE_META)
    _save_tensors(directory / WEIGHTS, weights if weights is not None else policy.state_dict())
    doc = root_attrs(KIND, cfg.to_dict(), parents, method=method or cfg.generator.method, stats=dict(stats),
                     weights_format=WEIGHTS_FORMAT, iteration=iteration, finished=finished, **(extra or {}))
    doc["state"] = "complete"
    write_json(directory / CONFIG, doc, overwrite=True)
    return directory


def read_checkpoint_meta(directory) -> dict:
    """config.json of a checkpoint directory, checked; NavcmpoError naming the missing file when there is no model."""
    directory = Path(directory)
    missing = [name for name in (CONFIG, WEIGHTS) if not (directory / name).is_file()]
    if missing:
        raise NavcmpoError(f"{directory} holds no model (no {' or '.join(missing)}); "
                           "give a checkpoint directory written by `navcmpo train stage1`")
    return read_json(directory / CONFIG, KIND)


def trained_robot(method: str, cfg: NavcmpoConfig) -> str:
    """The robot a checkpoint's weights were last trained for: Stage 2's (method navcmpo) or its data's."""
    return cfg.stage2.robot if method == "navcmpo" else cfg.data.robot


def existing_files(directory) -> list[Path]:
    """The checkpoint files present in `directory` (to refuse or clear an old checkpoint there)."""
    directory = Path(directory)
    return [directory / name for name in FILES if (directory / name).exists()] + sorted(directory.glob(EVENTS))


def metrics_path(directory) -> Path:
    return Path(directory) / METRICS


def _migrate(state: dict, fmt: int, where: Path) -> dict:
    if fmt > WEIGHTS_FORMAT:
        raise ArtifactError(f"{where}: weights_format {fmt} is newer than this navcmpo reads (v{WEIGHTS_FORMAT}); upgrade navcmpo")
    while fmt < WEIGHTS_FORMAT:
        state = _MIGRATIONS[fmt](state)
        fmt += 1
    return state


# sections that define the network: a key this version does not know there is an error, not dropped
_MODEL_SECTIONS = ("model", "generator")
# network keys added after v1 checkpoints were written: the value that reproduces the older network
_LEGACY_VALUES = {"model": {"compact_variant": "cnn", "critic_goal": False, "trajectory": "pooled_deltas"}}
# network keys that moved to another section since: (section, key) -> (section, key)
_MOVED = {("model", "waypoints"): ("labels", "waypoints")}


def stored_config(doc: dict, where) -> NavcmpoConfig:
    """The config of a checkpoint's config.json document `doc`, as this version reads it (see _known_config)."""
    return config_from_dict(_known_config(doc["config"], Path(where)))


def _known_config(stored: dict, where: Path) -> dict:
    """The stored config read by this version: keys dropped since (outside the network sections)
    are removed, network keys moved since go to their new place, network keys added since take
    the value that gives the old network.

    A checkpoint stores the whole config; a later version removing, say, a
    loader option, or changing a default, must not break old checkpoints.
    """
    stored = {k: dict(v) if isinstance(v, dict) else v for k, v in stored.items()}
    for (section, key), (to_section, to_key) in _MOVED.items():
        if key in stored.get(section, {}):
            stored.setdefault(to_section, {})[to_key] = stored[section].pop(key)
    plan = stored.get("plan")
    if isinstance(plan, dict) and "guard_margin" in plan and "nogoal_guard_margin" not in plan:
        plan["nogoal_guard_margin"] = plan["guard_margin"]  # before the key, every plan had guard_margin
    current = NavcmpoConfig().to_dict()
    out = {}
    for section, value in stored.items():
        if section not in current:
            continue
        if isinstance(value, dict) and isinstance(current[section], dict):
            unknown = sorted(set(value) - set(current[section]))
            if unknown and section in _MODEL_SECTIONS:
                raise ArtifactError(f"{where}: its {section} config has keys this navcmpo does not know "
                                    f"({', '.join(unknown)}); load it with the navcmpo version that trained it")
            value = {**_LEGACY_VALUES.get(section, {}), **{k: v for k, v in value.items() if k in current[section]}}
        out[section] = value
    return out


def load_policy(directory, device: str | torch.device = "cpu"):
    """(policy in eval mode on `device`, its config) from a checkpoint directory."""
    from navcmpo.models.policy import build_policy

    directory = Path(directory)
    doc = read_checkpoint_meta(directory)
    cfg = stored_config(doc, directory)
    # weights come from the checkpoint: do not read the original pretrained files again
    build_cfg = cfg.model_copy(deep=True)
    build_cfg.model.rgb_weights = None
    build_cfg.model.depth_weights = None
    policy = build_policy(build_cfg, doc["stats"])
    policy.cfg = cfg
    missing, unexpected = policy.load_state_dict(_weights(directory, doc), strict=False)
    if missing or unexpected:
        raise ArtifactError(f"{directory}: weights do not match the {cfg.generator.method} model of its config "
                            f"(missing {list(missing)[:3]}, unexpected {list(unexpected)[:3]})")
    return policy.to(device).eval(), cfg


def _weights(directory: Path, doc: dict) -> dict[str, torch.Tensor]:
    return _migrate(_load_tensors(directory / WEIGHTS), int(doc.get("weights_format", 1)), directory)


def load_weights(directory) -> dict[str, torch.Tensor]:
    """The saved model weights (the EMA weights when EMA was on), in this version's tensor naming."""
    directory = Path(directory)
    return _weights(directory, read_checkpoint_meta(directory))


def load_trainer_state(directory) -> dict | None:
    """{"tensors", "meta"} written by `save_checkpoint`, or None when the directory has none."""
    meta = _trainer_meta(directory)
    if meta is None or not (Path(directory) / STATE_TENSORS).is_file():
        return None
    return {"tensors": _load_tensors(Path(directory) / STATE_TENSORS), "meta": meta}


def _trainer_meta(directory) -> dict | None:
    path = Path(directory) / STATE_META
    return json.loads(path.read_text()) if path.is_file() else None


def trained_iterations(directory) -> int | None:
    """Iterations done by the trainer whose state is saved in `directory`; None when it holds no trainer state."""
    meta = _trainer_meta(directory)
    return None if meta is None else int(meta.get("iteration", 0))


def blend_checkpoints(directory, tuned, init, share: float) -> Path:
    """A checkpoint whose weights are (1 - share) x `tuned`'s + share x `init`'s, `tuned` being a fine-tune of
    `init` (the same network): a weight-space ensemble (WiSE-FT, Wortsman et al. 2022) that keeps part of
    what the init knew where the fine-tune forgot it. Config, stats, method and iteration are `tuned`'s; the
    parents are both; config.json records the share."""
    if not 0.0 <= share <= 1.0:
        raise NavcmpoError(f"blend share {share} is outside [0, 1]; 0 keeps the fine-tune, 1 the init")
    tuned, init = Path(tuned), Path(init)
    docs = [read_checkpoint_meta(tuned), read_checkpoint_meta(init)]
    nets = [{k: stored_config(d, w).to_dict()[k] for k in _MODEL_SECTIONS} for d, w in zip(docs, (tuned, init))]
    if nets[0] != nets[1]:
        raise NavcmpoError(f"{tuned} and {init} are different networks (model or generator config); blend a "
                           "fine-tune with the checkpoint it started from")
    a, b = load_weights(tuned), load_weights(init)
    if a.keys() != b.keys() or any(a[k].shape != b[k].shape for k in a):
        raise NavcmpoError(f"{tuned} and {init} hold different tensors; blend a fine-tune with the checkpoint it "
                           "started from")
    weights = {k: ((1.0 - share) * a[k].double() + share * b[k].double()).to(a[k].dtype)
               if a[k].is_floating_point() else a[k] for k in a}
    doc = docs[0]
    return save_checkpoint(directory, None, stored_config(doc, tuned), doc["stats"], weights=weights,
                           iteration=doc.get("iteration"), method=doc.get("method"),
                           parents=[parent_ref(str(tuned), doc), parent_ref(str(init), docs[1])],
                           extra={"blend": {"init_share": share}})
