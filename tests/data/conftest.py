"""Fixtures the data tests share."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The generated nuScenes fixture (gamead.testing.nuscenes_fixture), once per test module: (its info, a devkit
    NuScenes on it)."""
    from nuscenes.nuscenes import NuScenes

    from gamead.testing import nuscenes_fixture as fx

    root = tmp_path_factory.mktemp("nuscenes")
    info = fx.make_nuscenes_fixture(root)
    return info, NuScenes(info.version, str(root), verbose=False)
