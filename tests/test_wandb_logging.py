"""Weights & Biases logging (the ``wandb`` extra), in offline mode without a network: a run with ``wandb=true``
writes W&B records that carry the resolved config and, at each row's step, every finite numeric scalar of
``progress.csv``; the records are read back from the run's ``.wandb`` file. Without the package, ``wandb=true`` is
refused before any work starts."""

from __future__ import annotations

import importlib.util
import json
import math
import struct
from pathlib import Path

import pytest
import wandb  # the wandb extra is installed by scripts/setup.sh
from wandb.proto import wandb_internal_pb2 as pb

from metarelabel.cli import main
from metarelabel.config import ConfigError
from metarelabel.config.validate import validate
from metarelabel.logger import read_progress
from tests.test_config_cli import TINY, tiny_config


def wandb_records(path: Path):
    """The records of a ``.wandb`` file: a 7-byte header, then LevelDB-log chunks (crc32, length, type) in 32 KiB
    blocks, whose payloads are ``wandb_internal_pb2.Record`` messages."""
    b = path.read_bytes()
    assert b[:4] == b":W&B"
    pos, block, buf = 7, 32768, b""
    while pos + 7 <= len(b):
        left = block - pos % block
        if left < 7:  # a block's tail too short for a chunk header is padding
            pos += left
            continue
        _crc, n, kind = struct.unpack("<IHB", b[pos : pos + 7])
        data, pos = b[pos + 7 : pos + 7 + n], pos + 7 + n
        if kind == 0:
            continue
        buf = data if kind in (1, 2) else buf + data  # FULL / FIRST start a record, MIDDLE / LAST continue it
        if kind in (1, 4):
            rec = pb.Record()
            rec.ParseFromString(buf)
            yield rec


def test_offline_wandb_run_carries_the_csv_scalars_and_the_config(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_BASE_URL", "http://127.0.0.1:9")  # nothing listens there: no network is reached
    monkeypatch.setenv("WANDB_PROJECT", "metarelabel-test")
    run = tmp_path / "run"
    args = [f"{k}={v}" for k, v in TINY.items()]
    assert (
        main(["train", "--family", "point-robot", "--algo", "pearl", "--run-dir", str(run), *args, "wandb=true"]) == 0
    )
    assert wandb.run is None  # finished with the logger
    (log,) = run.glob("wandb/offline-run-*/run-*.wandb")
    history: dict[int, dict[str, float]] = {}
    config: dict[str, object] = {}
    project = None
    for rec in wandb_records(log):
        kind = rec.WhichOneof("record_type")
        if kind == "run":
            project = rec.run.project
            config.update({i.key: json.loads(i.value_json) for i in rec.run.config.update})
        elif kind == "config":
            config.update({i.key: json.loads(i.value_json) for i in rec.config.update})
        elif kind == "history":
            items = {i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in rec.history.item}
            row = {k: v for k, v in items.items() if not k.startswith("_")}
            history.setdefault(int(rec.history.step.num), {}).update(row)
    assert project == "metarelabel-test" and rec.WhichOneof("record_type") is not None
    saved = json.loads((run / "config.json").read_text())
    assert {k: v for k, v in config.items() if k != "_wandb"} == saved and saved["wandb"] is True
    cols = read_progress(run / "progress.csv")
    steps = cols["Number of env steps total"]
    assert sorted(history) == sorted(int(s) for s in steps)
    for i, step in enumerate(steps):
        expected = {k: float(v[i]) for k, v in cols.items() if v.dtype.kind == "f" and math.isfinite(v[i])}
        assert history[int(step)] == pytest.approx(expected, rel=1e-12)
    assert (run / "wandb_id.txt").read_text().strip() in log.name


def test_wandb_without_the_package_is_refused_up_front(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ConfigError, match=r"wandb=true needs the wandb package: pip install 'metarelabel\[wandb\]'"):
        validate(tiny_config(wandb="true"))
    validate(tiny_config())  # off by default: nothing needed
