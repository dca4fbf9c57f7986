"""A recording opens in the reader Foxglove itself uses: npm @mcap/core, streaming and indexed."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader

from gcs.config import Config
from gcs.eval.run import fly
from tests.conftest import npm_packages

pytestmark = pytest.mark.slow
SCRIPT = Path(__file__).with_name("js") / "read_mcap.mjs"
FOXGLOVE = {"/camera/front": "foxglove.CompressedVideo", "/ekf/pose": "foxglove.PoseInFrame",
            "/tf": "foxglove.FrameTransform", "/ekf/map": "foxglove.SceneUpdate", "/sim/truth": "foxglove.PoseInFrame"}


def test_foxgloves_readers_find_our_channels_schemas_and_counts(tmp_path):
    modules = npm_packages("@mcap/core@2", "@mcap/support@1", "@mcap/nodejs@1")
    path = tmp_path / "flight.mcap"
    run = fly(Config(), "corridor", 2, 3.0, record=path)
    script = tmp_path / SCRIPT.name  # beside its node_modules, where Node looks for them
    shutil.copy(SCRIPT, script)
    (tmp_path / "node_modules").symlink_to(modules)
    result = subprocess.run(["node", str(script), str(path)], capture_output=True, text=True, timeout=120, check=True)
    found = json.loads(result.stdout)
    with open(path, "rb") as file:
        summary = make_reader(file).get_summary()
    expected = {c.topic: summary.statistics.channel_message_counts.get(i, 0) for i, c in summary.channels.items()}
    for reader in ("streamed", "indexed"):
        assert {t: v["messages"] for t, v in found[reader].items()} == {t: n for t, n in expected.items() if n}
        for topic, schema in FOXGLOVE.items():
            assert found[reader][topic]["schema"] == schema, (reader, topic)
    assert found["streamed"]["/camera/front"]["messages"] == run.frames_in
    assert found["statistics"] == sum(expected.values()) and found["done"]
    assert sorted(found["metadata"]) == ["config", "gcs", "target", "truth"]
