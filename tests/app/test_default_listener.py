"""The listener API's default team: the direct trainer's all-class proto-bert team first."""

from __future__ import annotations

from agents.team import Team
from app.services.agent_api.listener import default_rank


def _team(name: str, method: str, holdout: tuple[str, str] | None, trainer: str | None) -> Team:
    config = {"trainer": trainer} if trainer else {}
    return Team(f"teams/{name}", "", method, holdout, 3, None, config=config)


def test_default_rank_prefers_direct_then_all_classes_then_prototypes():
    teams = [
        _team("cont-bert-cat-truck-s0", "cont-bert", ("cat", "truck"), None),
        _team("proto-bert-cat-truck-s0", "proto-bert", ("cat", "truck"), None),
        _team("cont-bert-direct-all-s0", "cont-bert", None, "direct"),
        _team("proto-bert-direct-cat-truck-s0", "proto-bert", ("cat", "truck"), "direct"),
        _team("proto-bert-direct-all-s0", "proto-bert", None, "direct"),
    ]
    ranked = sorted(teams, key=default_rank, reverse=True)
    assert [t.id for t in ranked[:3]] == [
        "teams/proto-bert-direct-all-s0",
        "teams/cont-bert-direct-all-s0",
        "teams/proto-bert-direct-cat-truck-s0",
    ]
    assert max(teams[:2], key=default_rank).method == "proto-bert"
