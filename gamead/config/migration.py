"""Config dicts saved before the configs were nested (the "flat" layout) read in today's nested layout.

Until then `modules` held on/off booleans beside every module's settings (`spa: true`, `spa_top_k_agents: 16`,
`risk_tau: 2.0`, ...) and `camera` held 29 flat fields (`embed_dims`, `det_queries`, `rta_bidirectional`, ...).
`migrate_config` moves each of them to its nested home (`modules.spa.top_k_agents`, `modules.mrsa.risk.tau`,
`camera.detection.bank.num_queries`, `modules.rta.bidirectional`, ...), turns a module switched off into null and
leaves a dict of today's layout as it is. The two readers of saved configs, `gamead.checkpoint.checkpoint_config` and
`gamead.config.get_config` (a .json file), call it; `ExperimentConfig.from_dict` itself reads today's layout only.
"""

from __future__ import annotations

import copy
from typing import Any, cast

FLAT_MODULE_FIELDS: dict[str, tuple[str, ...]] = {
    "top_m": ("mrsa", "top_m"),
    "beta": ("mrsa", "beta"),
    "risk_tau": ("mrsa", "risk", "tau"),
    "risk_sigma": ("mrsa", "risk", "sigma"),
    "risk_max_agents": ("mrsa", "risk", "max_agents"),
    "spa_top_k_agents": ("spa", "top_k_agents"),
    "spa_top_k_map": ("spa", "top_k_map"),
    "spa_layers": ("spa", "num_layers"),
    "rces_history": ("rces", "history"),
    "rces_distance": ("rces", "distance"),
    "rces_consistency_weight": ("rces", "consistency_weight"),
    "rces_temperature": ("rces", "temperature"),
}
"""Flat `modules` field -> its path under today's `modules`."""

MODULE_SWITCHES = ("spa", "mrsa", "rces", "rta")
"""The flat layout's on/off booleans (today: a config, or null for off)."""

FLAT_CAMERA_FIELDS: dict[str, tuple[str, ...]] = {
    "embed_dims": ("embed_dim",),
    "depth": ("backbone", "depth"),
    "frozen_bn": ("backbone", "frozen_bn"),
    "frozen_stages": ("backbone", "frozen_stages"),
    "grad_checkpoint": ("backbone", "grad_checkpoint"),
    "backbone_weights": ("backbone", "weights"),
    "backbone_lr_scale": ("backbone", "lr_scale"),
    "num_heads": ("decoder", "num_heads"),
    "num_layers": ("decoder", "num_layers"),
    "ffn_dims": ("decoder", "ffn_dim"),
    "num_groups": ("decoder", "num_groups"),
    "dropout": ("decoder", "dropout"),
    "det_queries": ("detection", "bank", "num_queries"),
    "det_temporal": ("detection", "bank", "num_temporal"),
    "det_learned_points": ("detection", "num_learned_points"),
    "detection_weight": ("detection", "loss", "weight"),
    "map_queries": ("map", "bank", "num_queries"),
    "map_temporal": ("map", "bank", "num_temporal"),
    "map_learned_points": ("map", "num_learned_points"),
    "map_num_heights": ("map", "num_heights"),
    "map_height_span": ("map", "height_span"),
    "map_weight": ("map", "loss", "weight"),
}
"""Flat `camera` field -> its path under today's `camera` (image_height, image_width, front_camera, planner_agents
and stage kept their place)."""

FLAT_RTA_FIELDS: dict[str, str] = {"rta_bidirectional": "bidirectional", "rta_stop_gradient": "stop_map_gradient"}
"""Flat `camera` field -> its name under today's `modules.rta`."""

NESTED_CAMERA_FIELDS = ("embed_dim", "backbone", "decoder", "detection", "map")
"""Today's `camera` fields that the flat layout did not have."""


def migrate_config(data: Any) -> Any:
    """A config dict in today's nested layout: a flat-layout dict (sections `modules` / `camera` of the layout before
    the nesting) moved field by field, a nested one returned as it is (a copy either way). A section that mixes both
    layouts is a ValueError naming it; anything that is not a dict comes back for `from_dict` to refuse."""
    if not isinstance(data, dict):
        return data
    data = copy.deepcopy(data)
    modules, camera = data.get("modules"), data.get("camera")
    flat_modules = isinstance(modules, dict) and _is_flat_modules(modules)
    flat_camera = isinstance(camera, dict) and _is_flat_camera(camera)
    if flat_modules:
        data["modules"] = _nested_modules(cast(dict, modules))
    if flat_camera:
        data["camera"], rta = _nested_camera(cast(dict, camera))
        if rta:
            _merge_rta(data, rta)
    return data


def _is_flat_modules(modules: dict[str, Any]) -> bool:
    flat = [k for k in modules if k in FLAT_MODULE_FIELDS or (k in MODULE_SWITCHES and isinstance(modules[k], bool))]
    nested = [k for k in modules if k in MODULE_SWITCHES and not isinstance(modules[k], bool)]
    if flat and nested:
        raise ValueError(
            f"config.modules: mixes the flat layout ({sorted(flat)}) with the nested one ({sorted(nested)}); "
            "expected one of them"
        )
    return bool(flat)


def _is_flat_camera(camera: dict[str, Any]) -> bool:
    flat = [k for k in camera if k in FLAT_CAMERA_FIELDS or k in FLAT_RTA_FIELDS]
    nested = [k for k in camera if k in NESTED_CAMERA_FIELDS]
    if flat and nested:
        raise ValueError(
            f"config.camera: mixes the flat layout ({sorted(flat)}) with the nested one ({sorted(nested)}); "
            "expected one of them"
        )
    return bool(flat)


def _nested_modules(flat: dict[str, Any]) -> dict[str, Any]:
    """Flat `modules` -> nested: a switch that is off becomes None (its settings are dropped), one that is on or
    absent becomes a dict of the settings given (the rest are the defaults); unknown keys stay for from_dict."""
    out: dict[str, Any] = {k: v for k, v in flat.items() if k not in FLAT_MODULE_FIELDS and k not in MODULE_SWITCHES}
    for name in MODULE_SWITCHES:
        if flat.get(name, True) is False:
            out[name] = None
        elif name in flat:
            out[name] = {}
    for key, path in FLAT_MODULE_FIELDS.items():
        if key in flat and out.get(path[0], {}) is not None:
            _put(out, path, flat[key])
    return out


def _nested_camera(flat: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Flat `camera` -> (nested camera, the RTA settings it held, by today's names)."""
    out: dict[str, Any] = {}
    rta: dict[str, Any] = {}
    for key, value in flat.items():
        if key in FLAT_RTA_FIELDS:
            rta[FLAT_RTA_FIELDS[key]] = value
        else:
            _put(out, FLAT_CAMERA_FIELDS.get(key, (key,)), value)
    return out, rta


def _merge_rta(data: dict[str, Any], rta: dict[str, Any]) -> None:
    """The flat camera's RTA settings into modules.rta, unless RTA is off there."""
    modules = data.setdefault("modules", {})
    if not isinstance(modules, dict) or modules.get("rta", {}) is None:
        return
    current = modules.get("rta")
    modules["rta"] = {**rta, **current} if isinstance(current, dict) else rta


def _put(tree: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    for name in path[:-1]:
        tree = tree.setdefault(name, {})
    tree[path[-1]] = value
