"""The study service's speed on this machine, through the real app on a fresh SQLite file.

Prints the median milliseconds of a participant's trial page and of an answer (both
commit to the database), and, when a team that reads captions is installed, the
listener API's milliseconds per caption for single requests and for one batch, as a
ratio measured in this run. Uses the installed CIFAR-10 cache and models.

    HF_HUB_OFFLINE=1 .venv/bin/python bench/study_service.py [--participants 5] [--trials 10]
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

from fastapi.testclient import TestClient

from app.config import Settings
from app.main import create_app

TOKEN = "bench-admin-token-0123456789"
ACTION = re.compile(r'action="(/p/[^"]+/trial/[^"]+)"')
CHOICE = re.compile(r'name="choice" value="([^"]+)"')


def timed(call):  # type: ignore[no-untyped-def]
    began = time.perf_counter()
    result = call()
    return result, (time.perf_counter() - began) * 1000


def participant_flow(client: TestClient, participants: int, trials: int) -> tuple[float, float]:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    body = {
        "name": "bench",
        "kind": "token",
        "trials_per_participant": trials,
        "completion_code": "B",
        "conditions": [{"name": "BERT", "baseline": True}],
    }
    study = client.post("/api/v1/studies", json=body, headers=headers)
    if study.status_code != 201:
        sys.exit(f"cannot create a baseline study: {study.json()['detail']}")
    slug = study.json()["slug"]
    pages, answers = [], []
    for i in range(participants):
        page = client.get(f"/s/{slug}", params={"participant": f"bench-{i}"}).url.path
        client.post(f"{page}/consent", data={"agree": "yes"})
        client.post(f"{page}/start")
        for _ in range(trials):
            response, ms = timed(lambda page=page: client.get(page))
            pages.append(ms)
            html = response.text
            key = CHOICE.search(html).group(1)  # type: ignore[union-attr]
            action = ACTION.search(html).group(1)  # type: ignore[union-attr]
            _, ms = timed(
                lambda a=action, k=key: client.post(a, data={"choice": k}, follow_redirects=False)
            )
            answers.append(ms)
    return statistics.median(pages), statistics.median(answers)


def listener_speed(client: TestClient, n: int) -> tuple[float, float] | None:
    teams = [t for t in client.get("/api/v1/teams").json() if t["comm_dim"] == 3]
    if not teams:
        return None
    cats = client.get("/api/v1/images", params={"class": "cat", "limit": n}).json()["images"]
    trucks = client.get("/api/v1/images", params={"class": "truck", "limit": n}).json()["images"]
    items = [
        {
            "caption": f"a small animal number {i}",
            "image_ids": [c["id"], t["id"]],
            "team": teams[0]["id"],
        }
        for i, (c, t) in enumerate(zip(cats, trucks))
    ]
    client.post("/api/v1/listener/predict", json=items[0])  # warm up
    singles = [
        timed(lambda item=item: client.post("/api/v1/listener/predict", json=item))[1]
        for item in items
    ]
    _, batch = timed(lambda: client.post("/api/v1/listener/predict/batch", json={"items": items}))
    return statistics.median(singles), batch / len(items)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=5)
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--captions", type=int, default=64, help="items in the listener batch")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(database_url=f"sqlite:///{Path(tmp) / 'bench.db'}", admin_token=TOKEN)
        app = create_app(settings)
        missing = [m.what for m in app.state.resources.missing.values()]
        print(f"missing: {', '.join(missing) or 'nothing'}")
        with TestClient(app) as client:
            page_ms, answer_ms = participant_flow(client, args.participants, args.trials)
            print(
                f"trial page   {page_ms:7.1f} ms median ({args.participants * args.trials} pages)"
            )
            print(f"answer+commit{answer_ms:7.1f} ms median")
            speed = listener_speed(client, args.captions)
            if speed is None:
                print("listener: no installed team reads captions (comm_dim 3); skipped")
            else:
                single, batched = speed
                print(
                    f"listener single {single:7.2f} ms/caption, batch {batched:7.2f} ms/caption "
                    f"({single / batched:.1f}x)"
                )
        app.state.engine.dispose()


if __name__ == "__main__":
    main()
