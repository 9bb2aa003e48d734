"""The pipeline's config file: values checked against the fields' types at load time."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from stickwarp.io import ShotFormatError
from stickwarp.pipeline.config import load_config


def test_start_profiles_are_checked_by_name(tmp_path: Path) -> None:
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"run": {"surface_fit_start_profiles": ["between", "cantilever"]}}))
    assert load_config(good).run.surface_fit_start_profiles == ("between", "cantilever")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"run": {"surface_fit_start_profiles": ["cantilevre"]}}))
    with pytest.raises(ShotFormatError, match="surface_fit_start_profiles") as err:
        load_config(bad)
    assert "bad.json" in str(err.value) and "three_point" in str(err.value)
