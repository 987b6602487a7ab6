"""The GameAD modules' settings (paper Method): SPA, MRSA (with its risk kernel), RCES and RTA.

`ModulesConfig` holds one config per module, None where the module is off; every one None is the SparseDrive
baseline. Each config holds what only its module reads: the widths a module shares with the head it sits in (C,
attention heads, FFN width, dropout, plan steps) come from that head (`PlannerConfig`, camera mode's
`CameraConfig.embed_dim` and `DecoderConfig.num_heads`), passed as plain arguments when the module is built.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from gamead import geometry
from gamead.types import KEYFRAME_DT


@dataclasses.dataclass(frozen=True)
class SPAConfig:
    """Strategic Payload Adapter (planning/payload_adapter.py): refines the k-means plan templates.

    Attributes:
        top_k_agents: K agent tokens kept by score in the scene sequence.
        top_k_map: K' map tokens kept by score.
        num_layers: scene self-attention layers, and as many template-to-scene cross-attention layers.
    """

    top_k_agents: int = 16
    top_k_map: int = 8
    num_layers: int = 1


@dataclasses.dataclass(frozen=True)
class RiskConfig:
    """The minimax risk kernel (planning/risk.py), whose matrix is MRSA's prior. The defaults are geometry's, the
    same the PRE metric uses.

    Attributes:
        tau: TTC decay in seconds (the paper leaves it open; default 2.0).
        sigma: distance decay in metres (the paper leaves it open; default 5.0).
        eps: added to the closing speed in the TTC denominator (paper: 1e-3).
        ttc_max: TTC cap in seconds (paper: 8.0; the paper's TTC equation calls it sigma).
        dt: seconds between trajectory steps, used for the finite-difference velocities.
        max_agents: the matrix is evaluated for at most this many most confident agents, the others get 0 (the
            kernel costs B*P*N*A*T evaluations; SparseDrive's ego-agent attention keeps the top 50 detections);
            0 = every agent.
    """

    tau: float = geometry.RISK_TAU
    sigma: float = geometry.RISK_SIGMA
    eps: float = geometry.TTC_EPS
    ttc_max: float = geometry.TTC_MAX
    dt: float = KEYFRAME_DT
    max_agents: int = 0

    def __post_init__(self) -> None:
        if self.max_agents < 0:
            raise ValueError(f"RiskConfig.max_agents: expected >= 0 (0 = every agent), got {self.max_agents}")


@dataclasses.dataclass(frozen=True)
class MRSAConfig:
    """Minimax Risk-aware Sparse Attention (planning/sparse_attention.py) for the plan queries.

    Attributes:
        top_m: agents M kept per plan mode (the sparse game graph; the paper gives no M). 32 by default, chosen on
            validation seeds in the crowded world (results/study_crowd/mrsa_decision.md): with M = 8 of ~40
            agents per keyframe, MRSA cost collisions (21.6 % vs 16.0 % without MRSA), with M = 32 it did not
            (15.2 %). There M = 32 prunes only where a frame holds more than 32 agents (city, highway).
        beta: weight of the normalised risk prior in the attention logits (paper: risk_beta = 2.0). Kept at 2: on
            the study's validation seeds (results/study_choice/, M = 32, 125 pairs) beta 0, 0.5, 1 and 2 collided
            19.2, 30.4, 31.2 and 23.2 %, and no beta beat 2 with a CI below zero (beta 0: -4.0 [-12.8, +4.8]
            points), the rule for moving a default; beta 0 then collided 4.8 points more than 2 on the test seeds.
        norm_eps: below this, max - min of the kept risks counts as "all equal" (normalised risk 0).
        normalise: how the kept risks become R_bar before beta multiplies them (the paper: "the resulting risk matrix
            is then normalized", axis not given). "per_mode" (default): min-max per sample and plan mode over its
            kept agents; scale-free, so each mode's top kept agent gets +beta even when nothing is closing.
            "per_sample": min-max over the whole kept modes x agents matrix of a sample, so a mode far from every
            threat gets little bias when another mode meets one. "absolute": the risk as it is (the kernel is in
            [0, 1]), no min-max: a threat-free scene gets almost no bias. "per_mode" stays the default because
            neither other reading beat it on validation seeds: "absolute" 24.0 vs 21.6 % (M = 8, crowded world),
            "per_sample" 20.8 vs 23.2 %, -2.4 [-10.4, +5.6] points (M = 32, results/study_choice/).
        risk: the risk kernel; the planner evaluates the 64 most confident agents by default.
        cv_motion: layer 0's risk sees each agent's constant-velocity roll-out (its estimated velocity) instead of
            its class's k-means motion anchors. Off by default: on validation it raised collisions (29.6 vs 21.6 %
            at M = 8). Later layers use the predicted motion either way.
    """

    top_m: int = 32
    beta: float = 2.0
    norm_eps: float = 1e-6
    normalise: Literal["per_mode", "per_sample", "absolute"] = "per_mode"
    risk: RiskConfig = RiskConfig(max_agents=64)
    cv_motion: bool = False

    def __post_init__(self) -> None:
        if self.top_m < 1:
            raise ValueError(f"MRSAConfig.top_m: expected >= 1, got {self.top_m}")
        if self.normalise not in ("per_mode", "per_sample", "absolute"):
            raise ValueError(
                f"MRSAConfig.normalise: expected 'per_mode', 'per_sample' or 'absolute', got {self.normalise!r}"
            )


@dataclasses.dataclass(frozen=True)
class RCESConfig:
    """Risk-Consistent Equilibrium Stabilisation (planning/equilibrium.py) after the planner layers.

    Attributes:
        history: number of past chosen plans kept per batch slot (paper's best: 3).
        distance: "hausdorff" (paper, default) or "euclidean" (mean pointwise) over the overlapping steps.
        consistency_weight: weight of the consistency term in the mode choice; 0 (default) = no score term, RCES
            only matches and fuses history (the paper gives no score term; the old default 1.0 x metres swamped the
            logits and locked the choice onto the previous mode).
        consistency_scale: "metres" (-weight x the distance to the closest usable past plan, in metres; the default,
            so that saved configs with the old weight 1.0 keep their meaning) or "logit_spread" (the distance min-max
            scaled per sample to the logits' spread, so weight 1 means the farthest candidate loses the whole spread
            of the logits).
        temperature: metres; scale of the softmax over history and of the match strength exp(-d / temperature).
        dt: seconds between keyframes and between plan steps (the time alignment's unit).
        detach_distance: compute distances on detached trajectories, so the consistency term steers the mode choice
            but the score loss does not pull the regressed trajectories towards old plans.
    """

    history: int = 3
    distance: Literal["hausdorff", "euclidean"] = "hausdorff"
    consistency_weight: float = 0.0
    consistency_scale: Literal["metres", "logit_spread"] = "metres"
    temperature: float = 1.0
    dt: float = KEYFRAME_DT
    detach_distance: bool = True

    def __post_init__(self) -> None:
        if self.distance not in ("hausdorff", "euclidean"):
            raise ValueError(f"RCESConfig.distance: expected 'hausdorff' or 'euclidean', got {self.distance!r}")
        if self.consistency_scale not in ("metres", "logit_spread"):
            raise ValueError(
                f"RCESConfig.consistency_scale: expected 'metres' or 'logit_spread', got {self.consistency_scale!r}"
            )
        if self.history < 1 or self.temperature <= 0 or self.dt <= 0:
            raise ValueError(f"RCESConfig: history >= 1, temperature > 0 and dt > 0 expected, got {self}")


@dataclasses.dataclass(frozen=True)
class RTAConfig:
    """Risk-aware Topology Anchoring (perception/topology_anchoring.py) between the map and detection heads; camera
    mode only. Its channels and heads are camera mode's (`CameraConfig.embed_dim`, `DecoderConfig.num_heads`).

    Attributes:
        bidirectional: the paper's bidirectional ablation (map -> detection and detection -> map, gradients flowing
            both ways) instead of map -> detection.
        stop_map_gradient: the unidirectional RTA detaches the map embeddings (no gradient from detection into the map
            branch).
        delta_layers: pointwise conv layers producing the modulation delta (each but the last followed by a ReLU).
        delta_final_activation: a ReLU after the last delta layer as well. Off by default: a final ReLU would make
            delta >= 0 and, with zero_init_delta, stall the last layer (ReLU's gradient at 0 is 0).
        zero_init_delta: zero-initialise the last delta layer, so that RTA starts as the identity.
        dropout: dropout of the gate's attention.
    """

    bidirectional: bool = False
    stop_map_gradient: bool = True
    delta_layers: int = 2
    delta_final_activation: bool = False
    zero_init_delta: bool = True
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.delta_layers < 1:
            raise ValueError(f"RTAConfig.delta_layers: expected >= 1, got {self.delta_layers}")


@dataclasses.dataclass(frozen=True)
class ModulesConfig:
    """Which GameAD modules are built, and their settings: None = off (paper Method).

    Attributes:
        spa: Strategic Payload Adapter refines the k-means plan templates (off: the templates as they are).
        mrsa: Minimax Risk-aware Sparse Attention for the plan queries (off: plain cross-attention to every agent,
            and no risk matrix).
        rces: Risk-Consistent Equilibrium Stabilisation after the planner layers (off: no plan history).
        rta: Risk-aware Topology Anchoring inside perception (camera mode only; ignored in object mode).
    """

    spa: SPAConfig | None = SPAConfig()
    mrsa: MRSAConfig | None = MRSAConfig()
    rces: RCESConfig | None = RCESConfig()
    rta: RTAConfig | None = RTAConfig()

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value, kind = getattr(self, field.name), type(field.default)
            if value is not None and not isinstance(value, kind):
                raise ValueError(
                    f"config.modules.{field.name}: expected a {kind.__name__} or None (off), got {value!r}"
                )

    def baseline(self) -> ModulesConfig:
        """Every module off: the SparseDrive baseline."""
        return ModulesConfig(spa=None, mrsa=None, rces=None, rta=None)
