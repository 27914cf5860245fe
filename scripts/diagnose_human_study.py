"""Learning curves of one MADDPG human-study team, with the probes behind issue 20's diagnosis.

Every 100 rollout rounds (5,000 episodes) it prints, as one JSON line at the end:

* ``reward``: the round's mean training reward (exploring, with channel noise);
* ``critic``: how often the listener's critic prefers the right candidate at t = 1;
* ``ceiling``: a listener that knew the speaker's noiseless message for each candidate;
* ``min_gap`` / ``mean_gap``: the smallest and mean distance between class tokens;
* ``self``: the greedy listener on its speaker's noiseless messages (training images);
* ``use``: how often shuffling the messages changes the listener's pick.

Trainer variants that the project does not ship are patches applied here, by name:
``bn`` (input batch-norm in every network, as maddpg-pytorch's ``norm_in``) and
``mask_idle`` (an actor learns only from the step where its output reaches the world).
The trainer's own settings go through ``--set``, e.g. ``--set others_actions=policy`` for
maddpg-pytorch's actor update. Usage::

    python scripts/diagnose_human_study.py --seed 0 --set tau=0.01 --patch mask_idle

``--teams ID ...`` trains nothing: it prints each committed team's Self accuracy over all
ten classes, split into animal-vs-vehicle pairs and same-group pairs.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import torch
from torch import nn

from agents import evaluation, grounding, maddpg, nets, sweep
from agents import team as teams
from agents.config import fields, parse_options, replace
from agents.envs.reference import listener_observation

PROBE_EVERY = 100


def patch(names: set[str], learners: list[Any]) -> None:
    """Apply the named trainer variants (module docstring) and capture the learner."""
    init = maddpg._Learner.__init__

    def capture(self: Any, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        learners.append(self)

    maddpg._Learner.__init__ = capture  # type: ignore[method-assign]
    update = maddpg._Learner._update_actor

    def update_actor(self: Any, i: int, obs: Any, actions: Any, *rest: Any) -> None:
        if "mask_idle" in names:
            phase = obs[1][:, -1]  # the listener's phase flag: 0 at t = 0, 1 at t = 1
            keep = phase > 0.5 if i == 1 else phase < 0.5
            obs, actions = [o[keep] for o in obs], [a[keep] for a in actions]
        update(self, i, obs, actions, *rest)

    maddpg._Learner._update_actor = update_actor  # type: ignore[method-assign]
    if "bn" in names:
        base, mlp, rollout = nets.base, nets.mlp, maddpg.rollout
        nets.base = lambda d, h=nets.HIDDEN: nn.Sequential(nn.BatchNorm1d(d), *base(d, h))
        nets.mlp = lambda d, o, h=nets.HIDDEN, layers=3: nn.Sequential(
            nn.BatchNorm1d(d), *mlp(d, o, h, layers)
        )

        def eval_rollout(env: Any, actors: Any, *args: Any, **kwargs: Any) -> torch.Tensor:
            for actor in actors:  # running statistics in rollouts, as maddpg-pytorch
                actor.eval()
            try:
                return rollout(env, actors, *args, **kwargs)
            finally:
                for actor in actors:
                    actor.train()

        maddpg.rollout = eval_rollout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--patch", action="append", default=[], choices=["bn", "mask_idle"])
    parser.add_argument("--teams", nargs="+", metavar="ID", help="committed teams to split")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.teams:
        split_by_pair_group(args.teams)
        return
    learners: list[Any] = []
    patch(set(args.patch), learners)
    team_fields = fields(teams.TeamConfig)
    is_team = [option.partition("=")[0] in team_fields for option in args.set]
    team_options = [o for o, team in zip(args.set, is_team) if team]
    trainer_options = [o for o, team in zip(args.set, is_team) if not team]
    context = sweep.load_context(None, None)
    cfg = replace(
        teams.human_study_config(args.seed),
        **parse_options(teams.TeamConfig, team_options, "--set"),
    )
    mcfg = replace(
        cfg.maddpg_config, **parse_options(maddpg.MADDPGConfig, trainer_options, "--set")
    )
    setup = teams.prepare(cfg, *context.train)
    gcfg = cfg.grounding_config
    grounding.pretrain(setup.speaker, setup.grounding_set, gcfg, setup.generator)
    probe = Probe(setup, learners)
    curve: list[dict[str, float]] = []

    def on_round(index: int, reward: float) -> None:
        if (index + 1) % PROBE_EVERY == 0:
            curve.append({"round": index + 1, "reward": round(reward, 3), **probe()})

    started = time.perf_counter()
    maddpg.train(
        setup.game,
        [setup.speaker, setup.listener],
        mcfg,
        setup.generator,
        grounding.hook(setup.grounding_set, gcfg.weight),
        on_round,
    )
    print(
        json.dumps(
            {
                "seed": args.seed,
                "set": args.set,
                "patch": args.patch,
                "train_s": round(time.perf_counter() - started, 1),
                "tokens": probe.class_tokens().round(decimals=2).tolist(),
                "curve": curve,
            }
        )
    )


def split_by_pair_group(team_ids: list[str]) -> None:
    """One JSON line per team: Self accuracy on all, across-group and same-group pairs."""
    features, labels = sweep.load_context(None, None).test
    for team_id in team_ids:
        split = evaluation.self_accuracy_by_pair_group(
            teams.load_team(team_id), features, labels, trials=5000
        )
        print(json.dumps({"team": team_id, **{k: round(v, 3) for k, v in split.items()}}))


class Probe:
    """The figures of the module docstring, on fixed training images and pairs."""

    def __init__(self, setup: teams.Setup, learners: list[Any], n: int = 2000) -> None:
        self.setup, self.learners, self.n = setup, learners, n
        game = setup.game
        pick = torch.randperm(len(game.features), generator=torch.Generator().manual_seed(0))
        self.images, self.labels = game.features[pick[:5000]], game.labels[pick[:5000]]

    def class_tokens(self) -> torch.Tensor:
        """(10, c) each class's mean noiseless message."""
        with torch.no_grad():
            messages = self.setup.speaker(self.images, greedy=True)
        return torch.stack([messages[self.labels == k].mean(0) for k in range(10)])

    def __call__(self) -> dict[str, float]:
        speaker, listener, game = self.setup.speaker, self.setup.listener, self.setup.game
        for module in (speaker, listener):
            module.eval()
        with torch.no_grad():
            tokens = self.class_tokens()
            gaps = torch.pdist(tokens)
            obs = game.reset(self.n, torch.Generator().manual_seed(123))
            message = speaker(obs[0], greedy=True)
            heard = listener_observation(game.candidates, message)
            pick = listener(heard, greedy=True)[:, -2:].argmax(-1)
            shuffled = message[torch.randperm(self.n, generator=torch.Generator().manual_seed(1))]
            pick_shuffled = listener(listener_observation(game.candidates, shuffled), greedy=True)
            own = [speaker(game.candidates[:, k], greedy=True) for k in (0, 1)]
            d0, d1 = ((message - o).norm(dim=-1) for o in own)
            nearest = (d1 < d0).long()
            ceiling = torch.where(
                (d0 - d1).abs() < 1e-6, 0.5, (nearest == game.target_slot).float()
            )
            critic = self._critic_accuracy(obs[0], heard, message)
        for module in (speaker, listener):
            module.train()
        return {
            "critic": critic,
            "ceiling": round(float(ceiling.mean()), 3),
            "min_gap": round(float(gaps.min()), 3),
            "mean_gap": round(float(gaps.mean()), 3),
            "self": round(float((pick == game.target_slot).float().mean()), 3),
            "use": round(float((pick != pick_shuffled[:, -2:].argmax(-1)).float().mean()), 3),
        }

    def _critic_accuracy(
        self, speaker_obs: torch.Tensor, heard: torch.Tensor, message: torch.Tensor
    ) -> float:
        if not self.learners:
            return float("nan")
        critic = self.learners[0].critics[1]
        critic.eval()
        values = []
        for slot in (0, 1):
            choice = torch.zeros(self.n, 2)
            choice[:, slot] = 1.0
            values.append(
                critic(torch.cat([speaker_obs, heard], -1), torch.cat([message, choice], -1))
            )
        critic.train()
        best = (values[1] > values[0]).long()
        return round(float((best == self.setup.game.target_slot).float().mean()), 3)


if __name__ == "__main__":
    main()
