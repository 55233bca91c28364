"""Typed configs: presets, YAML loading, validation, overrides, hashing, generated schema."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from pipeline import config as C
from pipeline.config_schema import render
from pipeline.errors import UserError

ROOT = Path(__file__).resolve().parent.parent


def test_defaults_are_the_paper_values():
    cfg = C.BuildConfig()
    assert cfg.calibration.fallback_tau == 15.0
    assert cfg.calibration.fallback_d_vpr == 1.7
    assert cfg.graph.tau_add_factor == 1.5
    assert cfg.graph.kmeans_k == 10
    assert C.LocalizeConfig().hops == 3
    assert C.NavigateConfig().deviation_hops == 3


def test_presets_and_chaining():
    fast = C.build_config("fast")
    assert fast.verify.matcher is C.Matcher.MNN
    assert fast.preset == "fast"
    sift = C.build_config("sift")
    assert sift.features.extractor is C.Extractor.SIFT
    chained = C.build_config("fast+no-msf")
    assert chained.verify.matcher is C.Matcher.MNN and chained.graph.msf is False
    compact = C.build_config("fast+compact")
    assert compact.descriptors.pca_dim == 256 and compact.verify.matcher is C.Matcher.MNN
    with pytest.raises(UserError, match="unknown preset"):
        C.build_config("nope")


def test_section_overrides_preset_and_rejects_unknown_keys():
    cfg = C.build_config("fast", {"features": {"max_keypoints": 64}})
    assert cfg.features.max_keypoints == 64
    with pytest.raises(UserError, match="unknown key"):
        C.build_config("fast", {"features": {"max_kp": 64}})
    with pytest.raises(UserError, match="not one of"):
        C.build_config("fast", {"verify": {"matcher": "bogus"}})
    with pytest.raises(UserError, match="expected an integer"):
        C.build_config("fast", {"features": {"max_keypoints": "many"}})


def test_hash_is_stable_and_sensitive():
    a = C.config_hash(C.build_config("fast"))
    b = C.config_hash(C.build_config("fast"))
    c = C.config_hash(C.build_config("fast", {"features": {"max_keypoints": 64}}))
    assert a == b and a != c and len(a) == 16


def test_yaml_configs_validate(tmp_path):
    configs = sorted(p for p in (ROOT / "workflows" / "config").glob("*.yaml") if p.name != "config.schema.yaml")
    assert {"default.yaml", "demo.yaml", "paper.yaml", "localization-dev.yaml"} <= {p.name for p in configs}
    for path in configs:  # every committed workflow config passes the schema and builds its sections
        data = C.load_yaml(path)
        C.build_config(None, data.get("build", {}))
        C.from_dict(C.SimConfig, data.get("sim", {}), "sim")
        C.from_dict(C.LocalizeConfig, data.get("localize", {}), "localize")
    bad = tmp_path / "bad.yaml"
    bad.write_text("worlds: [kitchen]\n")
    with pytest.raises(UserError, match=r"bad\.yaml"):
        C.load_yaml(bad)
    with pytest.raises(UserError, match="not found"):
        C.load_yaml(tmp_path / "missing.yaml")


def test_set_overrides():
    data = C.apply_overrides({}, ["build.verify.workers=1", "sim.scale=0.5"])
    assert data == {"build": {"verify": {"workers": 1}}, "sim": {"scale": 0.5}}
    with pytest.raises(UserError):
        C.apply_overrides({}, ["novalue"])


def test_generated_schema_is_current():
    committed = (ROOT / "workflows" / "config" / "config.schema.yaml").read_text()
    assert committed == render(), "run: python -m pipeline.config_schema > workflows/config/config.schema.yaml"
    schema = yaml.safe_load(committed)
    assert "description" in schema["properties"]["build"]["properties"]["features"]["properties"]["max_keypoints"]
