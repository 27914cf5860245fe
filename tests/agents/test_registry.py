"""Artifacts round-trip through safetensors + JSON, and corrupt ones are refused."""

from __future__ import annotations

import json

import pytest
import torch

from agents import registry
from agents.cli import main


def test_round_trip_keeps_tensors_config_and_metrics(tmp_path):
    tensors = {"T": torch.rand(10, 3), "bias": torch.zeros(4)}
    saved = registry.save("teams", "demo", tensors, {"z": 10}, {"reward": 0.9}, tmp_path, note="x")
    meta, loaded = registry.load("teams/demo", {"T": (10, -1)}, tmp_path)
    assert meta.id == "teams/demo" and meta.config == {"z": 10} and meta.metrics == {"reward": 0.9}
    assert meta.tensors == {"T": [10, 3], "bias": [4]} and meta.sha256 == saved.sha256
    assert meta.extra == {"note": "x"}
    torch.testing.assert_close(loaded["T"], tensors["T"])
    assert [a.id for a in registry.list_artifacts(root=tmp_path)] == ["teams/demo"]
    assert registry.list_artifacts("features", tmp_path) == []


def test_tampered_weights_are_refused(tmp_path):
    saved = registry.save("teams", "demo", {"T": torch.rand(2, 2)}, {}, root=tmp_path)
    weights = saved.path / registry.WEIGHTS
    weights.write_bytes(weights.read_bytes()[:-1] + b"\x00")
    with pytest.raises(registry.ArtifactError, match="does not match the hash"):
        registry.load("teams/demo", root=tmp_path)


def test_shape_mismatch_is_refused(tmp_path):
    registry.save("teams", "demo", {"T": torch.rand(2, 2)}, {}, root=tmp_path)
    with pytest.raises(registry.ArtifactError, match=r"must have shape \(10, 3\)"):
        registry.load("teams/demo", {"T": (10, 3)}, tmp_path)
    config = tmp_path / "teams" / "demo" / registry.CONFIG
    meta = json.loads(config.read_text())
    meta["tensors"]["T"] = [3, 3]
    config.write_text(json.dumps(meta))
    with pytest.raises(registry.ArtifactError, match="does not have the shape"):
        registry.load("teams/demo", root=tmp_path)


def test_unknown_and_unsafe_ids_are_refused(tmp_path):
    for bad in ("teams/none", "../etc", "teams/../../x", "nokind"):
        with pytest.raises(registry.ArtifactError):
            registry.find(bad, tmp_path)
    with pytest.raises(registry.ArtifactError, match="plain names"):
        registry.save("teams", "../x", {}, {}, root=tmp_path)


def test_models_list_cli(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(tmp_path))
    assert main(["models", "list"]) == 0
    assert "no models in" in capsys.readouterr().out
    registry.save("teams", "demo", {"T": torch.rand(2, 2)}, {}, {"label_in": 0.93}, tmp_path)
    assert main(["models", "list"]) == 0
    out = capsys.readouterr().out
    assert "teams/demo" in out and "label_in=0.93" in out
    assert main(["models", "list", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["metrics"] == {"label_in": 0.93}


def test_models_list_cli_by_kind(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(tmp_path))
    registry.save("teams", "demo", {"T": torch.rand(2, 2)}, {}, {}, tmp_path)
    registry.save("language", "pca", {"T": torch.rand(2, 2)}, {}, {}, tmp_path)
    assert main(["models", "list", "--kind", "teams", "--json"]) == 0
    assert [row["id"] for row in json.loads(capsys.readouterr().out)] == ["teams/demo"]
    assert main(["models", "list", "--kind", "team"]) == 2
    err = capsys.readouterr().err
    assert (
        err
        == f"protocomm: error: no artifacts of kind 'team' in {tmp_path}; kinds: language, teams\n"
    )
