"""Our policies as LeRobot policies: what the `lerobot_policy_causal_act` plugin (plugins/) is made of, without LeRobot.

The plugin's LeRobot classes are thin: this module holds everything they do that LeRobot is not needed for, so
that it is tested with our package alone, and so that `causal-act` reads and writes the plugin's folders with no
LeRobot installed:

- `PluginSettings`: the plugin config's own fields (the plugin's `CausalACTConfig` is LeRobot's
  `PreTrainedConfig` plus these), and `network_config`: the config of our network they describe for the
  features of a LeRobot dataset (`Features`: any state and action sizes, any cameras);
- `network_batch`: a LeRobot batch as our policy's batch (cameras side by side in one image, see below);
- `export_lerobot_policy` (`causal-act export --format lerobot-policy`): one of our checkpoints as a LeRobot
  ``pretrained_model/`` folder; `load_lerobot_policy`: such a folder (exported, or trained by ``lerobot-train``) as
  our policy, for `causal-act eval` / `search`.

How the plugin's policy relates to ours: its `model` submodule *is* our policy (`ACTPolicy` / `CausalACTPolicy`),
so its state dict is ours under ``model.``, and normalisation stays inside it (z-scores with the statistics of
the dataset, set once at construction; images scaled and ImageNet-normalised): the plugin's processors only
rename, batch and move tensors (no LeRobot normaliser, so LeRobot's and our code see the same numbers).

Several cameras: the images of the cameras (in the order of the config's image features, all of one shape) are
put side by side, left to right, into one image of W times the number of cameras, which the network reads as one;
a graph's cells then cover every camera's view. Static-object erasing finds its objects in the dataset's own
frames (`static_objects_from_lerobot`), every 10th frame of the first episodes, as our trainer does.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from causal_act.policies.keys import ACTION, ACTION_IS_PAD, OBS_IMAGE, OBS_QPOS

PLUGIN_TYPE = "causal_act"  # --policy.type
MODEL_PREFIX = "model."  # the plugin's submodule holding our policy
MODEL_FILE, CONFIG_FILE = "model.safetensors", "config.json"
PREPROCESSOR_FILE, POSTPROCESSOR_FILE = "policy_preprocessor.json", "policy_postprocessor.json"
LEROBOT_STATE, LEROBOT_ACTION, LEROBOT_IMAGES = "observation.state", "action", "observation.images."
POLICIES = ("causal_act", "act")
# Fields of our config a plugin field of the same name sets (None there: the preset's value).
MODEL_FIELDS = ("chunk_size", "graph_granularity", "graph_encoding", "graph_sampling", "graph_site", "graph_p",
                "graph_p_max", "graph_anchor_mode", "static_erasing", "image_erasing")


class PluginError(ValueError):
    """A LeRobot config, batch or folder the plugin cannot use (the message names the field or file)."""


@dataclass
class PluginSettings:
    """The plugin config's own fields (`--policy.NAME=...` of lerobot-train / lerobot-eval).

    policy: our policy type: "causal_act" (Causal-ACT, the default) or "act" (ACT; with `static_erasing`, the
        static-object erasing of issue 27 without a graph).
    preset: our preset whose model the network is (`causal-act train --preset`): "cpu" (1.4 M parameters,
        120 x 160 images), "cpu-6k", "cpu-3k", "paper".
    chunk_size .. image_erasing: each, when set, replaces the preset's value of our config's field of that name
        (`CausalACTConfig`'s docstring); `model_overrides`: a JSON object of further fields of it.
    n_action_steps: actions played per query (default: the chunk size, as `causal-act eval`).
    graph_file: a .npy graph (compact, of the granularity's shape): every training graph keeps its bits (our
        `graph_anchor`, issue 27's adaptation to a searched g*), and the policy acts under it.
    inference_graph: the graph the policy acts under, packed (`graph.pack_graph`); "full": all ones. Default:
        graph_file's, else all ones. `causal-act export --format lerobot-policy --graph best` sets it.
    static_objects_episodes: episodes of the dataset whose frames (every 10th) find the static objects.
    network_config: set at construction: our network's whole config as JSON, so that a saved folder rebuilds
        the same network whatever the preset says later. Not to be set by hand.
    causal_act_extra: set at construction / export: our checkpoint metadata (the dataset's image pipeline and
        seeds, from its meta/causal_act.json when the dataset is one of our exports), JSON.
    """

    policy: str = "causal_act"
    preset: str = "cpu"
    chunk_size: int | None = None
    n_action_steps: int | None = None
    graph_granularity: str | None = None
    graph_encoding: str | None = None
    graph_sampling: str | None = None
    graph_site: str | None = None
    graph_p: float | None = None
    graph_p_max: float | None = None
    graph_anchor_mode: str | None = None
    static_erasing: float | None = None
    image_erasing: int | None = None
    model_overrides: str | None = None
    graph_file: str | None = None
    inference_graph: str | None = None
    static_objects_episodes: int = 50
    network_config: str | None = None
    causal_act_extra: str | None = None


def settings_of(config: Any) -> PluginSettings:
    """The `PluginSettings` fields of a plugin config (any object or dict with those attributes / keys)."""
    get = config.get if isinstance(config, Mapping) else lambda k, d=None: getattr(config, k, d)
    return PluginSettings(**{f.name: get(f.name, f.default) for f in fields(PluginSettings)})


def resolved_chunk_size(settings: PluginSettings) -> int:
    """The chunk size before any network is built (LeRobot asks for it to load the action chunks)."""
    if settings.network_config:
        return int(json.loads(settings.network_config)["chunk_size"])
    if settings.chunk_size is not None:
        return int(settings.chunk_size)
    from causal_act.presets import get_preset

    return int(get_preset(settings.preset).act.get("chunk_size", 100))


# ---------------------------------------------------------------------------------------------------------
# Features


@dataclass(frozen=True)
class Features:
    """What a LeRobot config's input / output features give our network."""

    state_key: str
    state_dim: int
    action_key: str
    action_dim: int
    cameras: tuple[str, ...]  # image feature keys, in the order their images are put side by side
    camera_shape: tuple[int, int, int]  # (3, H, W) of each

    @property
    def image_size(self) -> tuple[int, int]:
        _, h, w = self.camera_shape
        return h, w * len(self.cameras)


def _kind(feature: Any) -> str:
    kind = feature.get("type") if isinstance(feature, Mapping) else getattr(feature, "type", None)
    return str(getattr(kind, "name", kind))  # FeatureType.VISUAL or "VISUAL"


def _shape(feature: Any) -> tuple[int, ...]:
    shape = feature.get("shape") if isinstance(feature, Mapping) else getattr(feature, "shape", None)
    return tuple(int(v) for v in shape)


def features_of(input_features: Mapping[str, Any], output_features: Mapping[str, Any]) -> Features:
    """`Features` of LeRobot's feature dicts (PolicyFeature objects, or their JSON: {"type", "shape"})."""
    states = [k for k, f in input_features.items() if _kind(f) == "STATE"]
    cameras = [k for k, f in input_features.items() if _kind(f) == "VISUAL"]
    actions = [k for k, f in output_features.items() if _kind(f) == "ACTION"]
    if LEROBOT_STATE not in states:
        raise PluginError(f"the policy reads the robot's state: no STATE input feature '{LEROBOT_STATE}' "
                          f"(inputs: {sorted(input_features)})")
    if LEROBOT_ACTION not in actions:
        raise PluginError(f"no ACTION output feature '{LEROBOT_ACTION}' (outputs: {sorted(output_features)})")
    if not cameras:
        raise PluginError(f"the policy reads images: no VISUAL input feature (inputs: {sorted(input_features)})")
    shapes = {k: _shape(input_features[k]) for k in cameras}
    first = shapes[cameras[0]]
    if len(first) != 3 or first[0] != 3:
        raise PluginError(f"image feature '{cameras[0]}' has shape {first}; the policy reads RGB images (3, H, W)")
    others = {k: s for k, s in shapes.items() if s != first}
    if others:
        raise PluginError(f"the cameras are put side by side, so they must share one shape: '{cameras[0]}' is "
                          f"{first}, but {others}")
    (state_dim,), (action_dim,) = _shape(input_features[LEROBOT_STATE]), _shape(output_features[LEROBOT_ACTION])
    return Features(LEROBOT_STATE, state_dim, LEROBOT_ACTION, action_dim, tuple(cameras), first)


def features_json(features: Features) -> tuple[dict, dict]:
    """(input_features, output_features) as a LeRobot config.json writes them."""
    inputs = {features.state_key: {"type": "STATE", "shape": [features.state_dim]}}
    inputs.update({k: {"type": "VISUAL", "shape": list(features.camera_shape)} for k in features.cameras})
    return inputs, {features.action_key: {"type": "ACTION", "shape": [features.action_dim]}}


# ---------------------------------------------------------------------------------------------------------
# The network's config


def network_config(settings: PluginSettings, features: Features):
    """Our config (`ACTConfig` / `CausalACTConfig`) for `settings` and a dataset's `features` (validated)."""
    from causal_act.policies.causal_act.graph import pack_graph
    from causal_act.policies.causal_act.graph_io import as_graph_array
    from causal_act.policies.factory import policy_config, policy_config_class

    if settings.policy not in POLICIES:
        raise PluginError(f"--policy.policy must be one of {list(POLICIES)}; got {settings.policy!r}")
    if settings.network_config:
        config = policy_config_class(settings.policy).from_dict(json.loads(settings.network_config))
    else:
        overrides = {k: getattr(settings, k) for k in MODEL_FIELDS if getattr(settings, k) is not None}
        if settings.model_overrides:
            try:
                more = json.loads(settings.model_overrides)
            except ValueError as exc:
                raise PluginError(f"--policy.model_overrides is not a JSON object: {exc}") from None
            if not isinstance(more, dict):
                raise PluginError(f"--policy.model_overrides must be a JSON object; got {settings.model_overrides!r}")
            overrides.update(more)
        graph_keys = sorted(k for k in overrides if k.startswith("graph_"))
        if settings.policy == "act" and (graph_keys or settings.graph_file or settings.inference_graph):
            raise PluginError(f"--policy.policy=act takes no graph; drop {graph_keys or ['graph_file']}")
        overrides.update(image_size=features.image_size, state_dim=features.state_dim,
                         action_dim=features.action_dim)
        if settings.graph_file:
            overrides["graph_anchor"] = pack_graph(as_graph_array(settings.graph_file))
        try:
            config = policy_config(settings.policy, settings.preset, overrides)
        except (ValueError, TypeError) as exc:
            raise PluginError(f"the policy's settings do not make a {settings.policy} network: {exc}") from None
    want = (features.image_size, features.state_dim, features.action_dim)
    have = (tuple(config.image_size), config.state_dim, config.action_dim)
    if have != want:
        raise PluginError(f"network_config reads images of {have[0]}, states of {have[1]} and actions of {have[2]}; "
                          f"the features give {want}")
    return config


def inference_graph(settings: PluginSettings, config) -> np.ndarray | None:
    """The compact graph the policy acts under (None for ACT): inference_graph, else the anchor, else all ones."""
    from causal_act.policies.causal_act.graph import unpack_graph

    if settings.policy == "act":
        return None
    if settings.inference_graph and settings.inference_graph != "full":
        try:
            return unpack_graph(settings.inference_graph, config.graph_shape())
        except ValueError as exc:
            raise PluginError(f"--policy.inference_graph: {exc}") from None
    if settings.inference_graph is None and config.graph_anchor is not None:
        return config.anchor_graph()
    return np.ones(config.graph_shape(), np.uint8)


def make_network_policy(config, dataset_stats: Mapping | None, features: Features, load_backbone_weights=True):
    """Our policy for `config`, its statistics set from LeRobot's `dataset_stats` (mean / std of the state and
    action features) when given (a fresh policy to train), else left for a state dict to fill."""
    from causal_act.policies.factory import make_policy, policy_class

    config_policy = "causal_act" if hasattr(config, "graph_granularity") else "act"
    policy = make_policy(config_policy, config) if load_backbone_weights else \
        policy_class(config_policy)(config, load_backbone_weights=False)
    if dataset_stats:
        stats = {}
        for ours, theirs in ((OBS_QPOS, features.state_key), (ACTION, features.action_key)):
            entry = dataset_stats.get(theirs) or {}
            if "mean" not in entry or "std" not in entry:
                raise PluginError(f"dataset_stats lack mean / std of '{theirs}' (have {sorted(dataset_stats)})")
            stats[ours] = {k: torch.as_tensor(np.asarray(entry[k], dtype=np.float32)).flatten()
                           for k in ("mean", "std")}
        policy.set_normalization(stats)
    return policy


# ---------------------------------------------------------------------------------------------------------
# Batches


def tile_cameras(images: list[torch.Tensor]) -> torch.Tensor:
    """The cameras' images (each (B, 3, H, W)) side by side: (B, 3, H, W * n)."""
    return images[0] if len(images) == 1 else torch.cat(images, dim=-1)


def network_batch(batch: Mapping[str, Any], features: Features) -> dict[str, torch.Tensor]:
    """A LeRobot batch (state, cameras float in [0, 1] or uint8, action chunk and its padding) as our batch."""
    missing = [k for k in (features.state_key, *features.cameras) if k not in batch]
    if missing:
        raise PluginError(f"the batch lacks {missing} (has {sorted(batch)})")
    out = {OBS_QPOS: batch[features.state_key], OBS_IMAGE: tile_cameras([batch[k] for k in features.cameras])}
    if features.action_key in batch:
        out[ACTION] = batch[features.action_key]
        if ACTION_IS_PAD in batch:
            out[ACTION_IS_PAD] = batch[ACTION_IS_PAD]
    return out


# ---------------------------------------------------------------------------------------------------------
# Static objects from a LeRobot dataset's own frames


def lerobot_frames(root: str | Path, camera: str, episodes: int, every: int) -> np.ndarray:
    """Every `every`-th frame of the first `episodes` episodes of a video feature of a LeRobotDataset v3 folder,
    (N, H, W, 3) uint8, decoded with PyAV."""
    import av

    from causal_act.data.hdf5 import DatasetError
    from causal_act.data.lerobot import _episodes_table, read_info

    root = Path(root)
    info = read_info(root)
    feature = info["features"].get(camera)
    if feature is None or feature.get("dtype") != "video":
        raise DatasetError(f"{root}: '{camera}' is not a video feature; static objects are found in video frames")
    fps = float(info["fps"])
    wanted: dict[Path, set[int]] = {}
    for ep in _episodes_table(root)[:episodes]:
        video = root / info["video_path"].format(video_key=camera, chunk_index=ep[f"videos/{camera}/chunk_index"],
                                                 file_index=ep[f"videos/{camera}/file_index"])
        start = round(ep[f"videos/{camera}/from_timestamp"] * fps)
        wanted.setdefault(video, set()).update(range(start, start + int(ep["length"]), every))
    frames = []
    for video, numbers in wanted.items():
        with av.open(str(video)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            last = max(numbers)
            for frame in container.decode(stream):
                n = round(float(frame.time) * fps)
                if n in numbers:
                    frames.append(frame.to_ndarray(format="rgb24"))
                if n >= last:
                    break
    if not frames:
        raise DatasetError(f"{root}: no frames of '{camera}' decoded for the static objects")
    return np.stack(frames)


def static_objects_from_lerobot(root: str | Path, features: Features, episodes: int, every: int = 10):
    """The static objects (`data.static_objects`) of the dataset's frames, cameras side by side."""
    from causal_act.data.static_objects import static_objects_of

    per_camera = [lerobot_frames(root, camera, episodes, every) for camera in features.cameras]
    n = min(len(f) for f in per_camera)
    return static_objects_of(np.concatenate([f[:n] for f in per_camera], axis=2))


def extra_from_dataset(root: str | Path | None) -> dict:
    """Our checkpoint metadata of a dataset that is one of our exports (meta/causal_act.json), else {}."""
    from causal_act.data.lerobot import PROVENANCE_PATH

    if root is None:
        return {}
    try:
        provenance = json.loads((Path(root) / PROVENANCE_PATH).read_text())
    except (OSError, ValueError):
        return {}
    episodes = [e for e in provenance.get("episodes") or [] if isinstance(e, dict)]
    dataset: dict[str, Any] = {"path": str(root), "episodes": len(episodes)}
    if episodes and all("seed" in e for e in episodes):
        dataset["seeds"] = [int(e["seed"]) for e in episodes]
    for key in ("scene", "image_pipeline"):  # one recording's: the same in every episode
        if episodes and key in episodes[0]:
            dataset[key] = episodes[0][key]
    return {"dataset": dataset, "trained_with": "lerobot-train"}


# ---------------------------------------------------------------------------------------------------------
# Folders


def processor_json(device: str = "cpu") -> tuple[dict, dict]:
    """The plugin's pre- and post-processor pipelines as LeRobot saves them (rename, batch, device; no
    normaliser: the network normalises)."""
    device_step = {"registry_name": "device_processor", "config": {"device": device, "float_dtype": None}}
    pre = {"name": "policy_preprocessor", "steps": [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}}, device_step]}
    post = {"name": "policy_postprocessor", "steps": [dict(device_step, config={"device": "cpu", "float_dtype": None})]}
    return pre, post


def plugin_config_json(settings: PluginSettings, features: Features, device: str = "cpu") -> dict:
    """A plugin config.json (what the plugin's config saves: LeRobot's base fields that matter and ours)."""
    inputs, outputs = features_json(features)
    return {"type": PLUGIN_TYPE, "n_obs_steps": 1, "input_features": inputs, "output_features": outputs,
            "device": device, "use_amp": False, "push_to_hub": False, **asdict(settings)}


@dataclass(frozen=True)
class LeRobotExport:
    path: Path
    policy_type: str
    seconds: float


def load_lerobot_policy(folder: str | Path):
    """(our policy in eval mode, its config, extra) of a plugin folder: exported, or saved by lerobot-train
    (RUN/checkpoints/STEP/pretrained_model)."""
    import safetensors.torch

    from causal_act.policies.checkpoint import CheckpointError

    folder = Path(folder)
    path = folder / CONFIG_FILE
    meta = json.loads(path.read_text())
    if meta.get("type") != PLUGIN_TYPE:
        raise CheckpointError(f"{path}: a LeRobot '{meta.get('type')}' policy; causal-act reads the "
                              f"'{PLUGIN_TYPE}' plugin's policies only")
    settings = settings_of(meta)
    if not settings.network_config:
        raise CheckpointError(f"{path} lacks 'network_config' (a plugin config saved before its policy was built)")
    try:
        features = features_of(meta.get("input_features") or {}, meta.get("output_features") or {})
        config = network_config(settings, features)
    except (PluginError, ValueError) as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    policy = make_network_policy(config, None, features, load_backbone_weights=False)
    model_path = folder / MODEL_FILE
    if not model_path.is_file():
        raise CheckpointError(f"checkpoint file {model_path} is missing")
    state = safetensors.torch.load_file(str(model_path), device="cpu")
    ours = {k[len(MODEL_PREFIX):]: v for k, v in state.items() if k.startswith(MODEL_PREFIX)}
    missing = sorted(set(policy.state_dict()) - set(ours))
    unexpected = sorted(set(ours) - set(policy.state_dict()))
    if missing or unexpected:
        raise CheckpointError(f"{model_path}: lacks {missing[:5]} / has unexpected {unexpected[:5]} tensors under "
                              f"'{MODEL_PREFIX}' for the network of {path}")
    policy.load_state_dict(ours, strict=True)
    policy.eval()
    extra = json.loads(settings.causal_act_extra) if settings.causal_act_extra else {}
    extra.setdefault("lerobot", {"folder": str(folder), "inference_graph": settings.inference_graph is not None})
    return policy, config, extra
