"""Two runs sharing one store with different caption backends: decode is shared,
caption..project are rebuilt, and both runs' entries stay side by side."""

from __future__ import annotations

from pathlib import Path

from tests.caption_plugin import jpeg, project, runner, synthetic_scene
from tests.openai_stub import OpenAIStub


def _statuses(root: Path, overrides: list[str]) -> dict[str, str]:
    r = runner(root, overrides)
    plan = r.plan("project")
    statuses = {n.stage: n.status for n in plan.nodes}
    r.run(plan)
    return statuses


def test_swapping_caption_backend_rebuilds_downstream_only(tmp_path: Path, monkeypatch) -> None:
    root = project(tmp_path, [jpeg(synthetic_scene(i)) for i in range(5)])
    first = _statuses(root, [])
    assert set(first.values()) == {"MISS"}
    monkeypatch.setenv("STUB_KEY", "k")
    with OpenAIStub(responder=lambda body: "a red chair is left of an orange table.") as stub:
        swapped = _statuses(
            root,
            [
                "caption.backend=openai",
                f'caption.openai.base_url="{stub.base_url}"',
                "caption.openai.api_key_env=STUB_KEY",
                "caption.openai.model=test-vlm",
            ],
        )
    assert swapped == {"decode": "HIT", "caption": "MISS", "triples": "MISS", "graph": "MISS", "embed": "MISS", "project": "MISS"}
    store = runner(root).store
    counts = {s: sum(1 for _ in store.iter_entries(s)) for s in ("decode", "caption", "triples", "graph", "embed", "project")}
    assert counts == {"decode": 1, "caption": 2, "triples": 2, "graph": 2, "embed": 2, "project": 2}
    (llm_caption,) = [e for e in store.iter_entries("caption") if e.manifest["config"]["backend"] == "openai"]
    assert set(llm_caption.read(["caption"]).column("caption").to_pylist()) == {"a red chair is left of an orange table."}
    (llm_triples,) = [e for e in store.iter_entries("triples") if e.manifest["inputs"]["caption"] == llm_caption.key]
    assert llm_triples.read(["triples"]).column("triples").to_pylist()[0] == [
        {"subject": "chair", "predicate": "left of", "object": "table"}
    ]
    # the first run's config still finds all its entries
    assert set(_statuses(root, []).values()) == {"HIT"}
