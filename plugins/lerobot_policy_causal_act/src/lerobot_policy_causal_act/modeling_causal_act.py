"""`CausalACTPolicy`: LeRobot's `PreTrainedPolicy` around causal-act's own policy (`self.model`, an
`ACTPolicy` / `CausalACTPolicy` of causal_act.policies): no second copy of the network. Its state dict is ours
under "model."; `causal-act eval` reads a folder it saved (causal_act.interop.lerobot_policy)."""

from __future__ import annotations

import json
from collections import deque

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from causal_act.data.erasing import ImageErasing
from causal_act.interop.lerobot_policy import (
    extra_from_dataset,
    features_of,
    inference_graph,
    make_network_policy,
    network_batch,
    network_config,
    settings_of,
    static_objects_from_lerobot,
)
from causal_act.training.optim import optim_param_groups
from lerobot_policy_causal_act.configuration_causal_act import CausalACTConfig


class CausalACTPolicy(PreTrainedPolicy):
    """Causal-ACT for LeRobot: training draws a graph per batch (or sample) as our trainer does, inference acts
    under the config's graph (`inference_graph`, else `graph_file`'s, else all ones), `n_action_steps` actions a
    query."""

    config_class = CausalACTConfig
    name = "causal_act"

    def __init__(self, config: CausalACTConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.features = features_of(config.input_features, config.output_features)
        settings = settings_of(config)
        net = network_config(settings, self.features)
        self.model = make_network_policy(net, dataset_stats, self.features,
                                         load_backbone_weights=config.pretrained_path is None)
        config.network_config = json.dumps(self.model.config.to_dict())  # resolved: saved with the weights
        root = getattr(dataset_meta, "root", None)
        if config.causal_act_extra is None and root is not None:
            config.causal_act_extra = json.dumps(extra_from_dataset(root))
        objects = None
        if (getattr(self.model.config, "static_erasing", 0) or getattr(self.model.config, "static_paste", 0)) \
                and root is not None:
            # found in the dataset's own frames (every 10th of the first episodes), cameras side by side
            objects = static_objects_from_lerobot(root, self.features, settings.static_objects_episodes)
        self.erasing = ImageErasing.for_policy(self.model.config, objects)  # of the training images, as our trainer's
        graph = inference_graph(settings, self.model.config)
        self.register_buffer("graph_mask", None if graph is None else self.model.graph_mask(graph), persistent=False)
        self.reset()

    def get_optim_params(self) -> list[dict]:
        return optim_param_groups(self.model)  # the backbone at lr_backbone, the rest at lr

    def reset(self) -> None:
        self._action_queue: deque[Tensor] = deque([], maxlen=self.config.action_steps)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Raw action chunk (B, chunk_size, action_dim) under the inference graph, z = 0."""
        self.eval()
        return self.model.predict_chunk(network_batch(batch, self.features), feature_mask=self.graph_mask)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action (B, action_dim): a new chunk every `n_action_steps` steps, played in order."""
        self.eval()
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.action_steps]  # (B, n, A)
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training / validation loss: our loss (L1 or MSE over the unpadded chunk + kl_weight * KL) under a
        graph drawn as the config says."""
        ours = network_batch(batch, self.features)
        if self.training and self.erasing is not None:
            ours = self.erasing(ours, self.model)
        loss, info = self.model.compute_loss(ours)
        return loss, info
