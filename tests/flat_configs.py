"""The configs saved in the flat layout of before the nesting (tests/data/config_v1_*.json, written by that code), and
the defaults of that time they hold where today's differ."""

from __future__ import annotations

import json
from pathlib import Path

from gamead.config import CameraConfig, RCESConfig

DATA = Path(__file__).resolve().parent / "data"

OLD_DEFAULTS = {"modules__rces": RCESConfig(consistency_weight=1.0), "modules__mrsa__top_m": 8}
"""ExperimentConfig.replace changes from today's defaults to the flat files' values: RCES's consistency weight was 1.0
(metres; today 0) and MRSA kept 8 agents per mode (today 32). A saved value is kept, never replaced by today's
default."""


BEFORE_SEEING = {"camera": CameraConfig(), "train__min_lr_ratio": 0.0}
"""ExperimentConfig.replace changes that turn today's tiny-camera into the preset before issue 30's recipe (every
camera lever off, no cosine floor): what a config saved before then loads as."""


def saved(name: str) -> dict:
    """The flat config tests/data/config_v1_<name>.json as it was saved."""
    return json.loads((DATA / f"config_v1_{name}.json").read_text())
