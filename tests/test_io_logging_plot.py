"""Tests for metarelabel.io, metarelabel.logger and metarelabel.experiments.plot."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from metarelabel import io as mio
from metarelabel.experiments.plot import plot_runs
from metarelabel.io import atomic_torch_save, atomic_write_bytes, atomic_write_json, atomic_write_text
from metarelabel.logger import RunLogger, read_progress


def _leftovers(directory: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name not in keep)


# ------------------------------------------------------------------------------------------------ io


def test_atomic_writes_roundtrip(tmp_path: Path) -> None:
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01abc")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01abc"
    atomic_write_text(tmp_path / "t.txt", "héllo\n")
    assert (tmp_path / "t.txt").read_text(encoding="utf-8") == "héllo\n"
    obj = {"z": np.float32(1.5), "a": np.arange(3), "i": np.int64(7), "nested": {"p": Path("x/y")}}
    atomic_write_json(tmp_path / "c.json", obj)
    text = (tmp_path / "c.json").read_text()
    assert json.loads(text) == {"z": 1.5, "a": [0, 1, 2], "i": 7, "nested": {"p": "x/y"}}
    assert text.index('"z"') < text.index('"a"')  # insertion order kept
    assert '\n  "z"' in text  # indent 2
    atomic_torch_save({"w": torch.arange(4)}, tmp_path / "ckpt.pt")
    assert torch.equal(torch.load(tmp_path / "ckpt.pt")["w"], torch.arange(4))
    assert _leftovers(tmp_path, {"b.bin", "t.txt", "c.json", "ckpt.pt"}) == []


def test_atomic_json_unserializable_keeps_old_file(tmp_path: Path) -> None:
    target = tmp_path / "cfg.json"
    atomic_write_json(target, {"ok": 1})
    with pytest.raises(TypeError):
        atomic_write_json(target, {"bad": object()})
    assert json.loads(target.read_text()) == {"ok": 1}
    assert _leftovers(tmp_path, {"cfg.json"}) == []


def test_atomic_write_replace_failure_keeps_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "data.bin"
    target.write_bytes(b"old")

    def boom(src: str, dst: str) -> None:
        assert Path(src).exists() and Path(src).read_bytes() == b"new"  # temp fully written first
        raise OSError("disk on fire")

    monkeypatch.setattr(mio.os, "replace", boom)
    with pytest.raises(OSError, match="disk on fire"):
        atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old"
    assert _leftovers(tmp_path, {"data.bin"}) == []


def test_atomic_torch_save_writer_raises_midway(tmp_path: Path) -> None:
    target = tmp_path / "ckpt.pt"
    atomic_torch_save({"v": 1}, target)
    before = target.read_bytes()

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("cannot pickle me")

    with pytest.raises(RuntimeError, match="cannot pickle me"):
        atomic_torch_save({"t": torch.zeros(1000), "x": Unpicklable()}, target)
    assert target.read_bytes() == before
    assert _leftovers(tmp_path, {"ckpt.pt"}) == []


# ------------------------------------------------------------------------------------------------ logger


def test_logger_header_rows_missing_and_nonfinite(tmp_path: Path) -> None:
    with RunLogger(tmp_path, tensorboard=False) as lg:
        lg.log({"step": 1, "train/qf_loss": 0.5, "name": "a"}, step=1)
        lg.log({"step": 2, "train/qf_loss": float("nan")}, step=2)
        lg.log({"step": 3, "train/qf_loss": float("inf"), "name": "c"}, step=3)
        assert lg.n_rows == 3
    lines = (tmp_path / "progress.csv").read_text().splitlines()
    assert lines == ["step,train/qf_loss,name", "1,0.5,a", "2,nan,", "3,inf,c"]
    data = read_progress(tmp_path / "progress.csv")
    assert list(data) == ["step", "train/qf_loss", "name"]
    np.testing.assert_array_equal(data["step"], [1.0, 2.0, 3.0])
    assert data["train/qf_loss"][0] == 0.5 and math.isnan(data["train/qf_loss"][1])
    assert data["train/qf_loss"][2] == math.inf
    assert data["name"].dtype.kind == "U" and list(data["name"]) == ["a", "", "c"]


def test_logger_extra_keys_raise(tmp_path: Path) -> None:
    with RunLogger(tmp_path, tensorboard=False) as lg:
        lg.log({"a": 1, "b": 2}, step=0)
        with pytest.raises(ValueError, match="surprise"):
            lg.log({"a": 1, "surprise": 3}, step=1)
        lg.log({"b": 5}, step=2)
    assert (tmp_path / "progress.csv").read_text() == "a,b\n1,2\n,5\n"


def test_read_progress_roundtrip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    vals = rng.normal(size=(20, 3))
    with RunLogger(tmp_path, tensorboard=False) as lg:
        for i, (u, v, w) in enumerate(vals):
            lg.log({"i": i, "u": u, "v": np.float64(v), "w": float(w)}, step=i)
    data = read_progress(tmp_path / "progress.csv")
    np.testing.assert_array_equal(data["i"], np.arange(20))
    np.testing.assert_array_equal(np.stack([data["u"], data["v"], data["w"]], axis=1), vals)  # exact


def test_logger_resume_and_truncate(tmp_path: Path) -> None:
    with RunLogger(tmp_path, tensorboard=False) as lg:
        for i in range(5):
            lg.log({"x": i, "y": 10 * i}, step=i)
    # Simulate a crash that left a partial line.
    with open(tmp_path / "progress.csv", "ab") as f:
        f.write(b"5,5")
    with RunLogger(tmp_path, tensorboard=False, resume=True) as lg:
        assert lg.columns == ["x", "y"]
        assert lg.n_rows == 5  # partial line dropped on resume
        lg.log({"y": 60, "x": 6}, step=6)  # columns follow the header, not this dict's order
        with pytest.raises(ValueError, match="z"):
            lg.log({"x": 7, "z": 1}, step=7)
    assert (tmp_path / "progress.csv").read_text().splitlines()[-2:] == ["4,40", "6,60"]

    with open(tmp_path / "progress.csv", "ab") as f:
        f.write(b"7,")  # another partial line
    with RunLogger(tmp_path, tensorboard=False, resume=True) as lg:
        lg.truncate_after(3)
        assert lg.n_rows == 3
        assert (tmp_path / "progress.csv").read_text() == "x,y\n0,0\n1,10\n2,20\n"
        lg.log({"x": 3, "y": 30}, step=3)
        with pytest.raises(ValueError):
            lg.truncate_after(99)
    assert (tmp_path / "progress.csv").read_text() == "x,y\n0,0\n1,10\n2,20\n3,30\n"
    assert _leftovers(tmp_path, {"progress.csv"}) == []


def test_truncate_after_drops_partial_line_without_resume(tmp_path: Path) -> None:
    lg = RunLogger(tmp_path, tensorboard=False)
    lg.log({"a": 1}, step=0)
    lg.log({"a": 2}, step=1)
    with open(tmp_path / "progress.csv", "ab") as f:
        f.write(b"3")
    lg.truncate_after(2)
    lg.log({"a": 4}, step=2)
    lg.close()
    assert (tmp_path / "progress.csv").read_text() == "a\n1\n2\n4\n"
    with pytest.raises(RuntimeError):
        lg.log({"a": 5}, step=3)


def test_fresh_logger_overwrites_existing(tmp_path: Path) -> None:
    (tmp_path / "progress.csv").write_text("old,cols\n1,2\n")
    with RunLogger(tmp_path, tensorboard=False) as lg:
        lg.log({"new": 1}, step=0)
    assert (tmp_path / "progress.csv").read_text() == "new\n1\n"


def test_tensorboard_event_file(tmp_path: Path) -> None:
    with RunLogger(tmp_path, tensorboard=True) as lg:
        lg.log({"train/qf_loss": 1.0, "n": np.int64(3), "label": "s", "t": torch.tensor(2.0)}, step=10)
        lg.log({"train/qf_loss": float("nan")}, step=20)
    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert events and all(e.stat().st_size > 0 for e in events)
    assert sum(e.stat().st_size for e in events) > 100  # more than just the file-version header
    assert (tmp_path / "progress.csv").read_text().splitlines()[1] == "1.0,3,s,2.0"


# ------------------------------------------------------------------------------------------------ plot


def _make_run(root: Path, algo: str, seed: int, n_rows: int) -> Path:
    run = root / f"{algo}_cheetah" / f"seed_{seed}"
    run.mkdir(parents=True)
    atomic_write_json(run / "config.json", {"algo": algo, "env": {"family": "cheetah-vel"}, "seed": seed})
    rng = np.random.default_rng(seed)
    offset = 3.0 if algo == "htr" else 0.0
    with RunLogger(run, tensorboard=False) as lg:
        for i in range(n_rows):
            steps = 1000 * (i + 1) + 17 * seed  # seeds log at slightly different x
            row = {
                "Number of env steps total": steps,
                "AverageReturn_all_test_tasks": i + offset + rng.normal(),
            }
            lg.log(row, step=i)
    return run


def test_plot_runs_png_and_errors(tmp_path: Path) -> None:
    runs = [_make_run(tmp_path, algo, s, 10 + s) for algo in ("pearl", "htr") for s in range(3)]
    out = tmp_path / "figs" / "curve.png"
    plot_runs(runs, out, title="test")
    assert out.is_file() and out.stat().st_size > 1000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    pdf = tmp_path / "curve.pdf"
    plot_runs(runs, pdf, label_by=lambda d, cfg: cfg["algo"].upper())
    assert pdf.read_bytes()[:4] == b"%PDF"

    with pytest.raises(ValueError, match="AverageReturn_all_test_tasks"):  # available columns listed
        plot_runs(runs, tmp_path / "bad.png", y="missing_column")
    empty = tmp_path / "empty_run"
    empty.mkdir()
    with pytest.raises(ValueError, match="progress.csv"):
        plot_runs([*runs, empty], tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()


def test_plot_runs_grouping(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Seeds of one config form one group; groups without config.json use the parent dir name."""
    import metarelabel.experiments.plot as mplot

    runs = [_make_run(tmp_path, "pearl", s, 5) for s in range(3)]
    for s in range(2):
        d = tmp_path / "noconfig" / f"s{s}"
        with RunLogger(d, tensorboard=False) as lg:
            for i in range(4):
                row = {"Number of env steps total": 100 * i, "AverageReturn_all_test_tasks": float(i)}
                lg.log(row, step=i)
        runs.append(d)

    seen: list[tuple[int, int]] = []
    real = mplot.curve_band

    def spy(samples: np.ndarray, **kw):
        seen.append(np.asarray(samples).shape)
        return real(samples, **kw)

    monkeypatch.setattr(mplot, "curve_band", spy)
    plot_runs(runs, tmp_path / "g.png")
    # pearl: 3 seeds; grid truncated to the shortest run's max x (5000) -> union of x values <= 5000.
    assert sorted(seen) == [(2, 4), (3, 13)]
    assert os.path.getsize(tmp_path / "g.png") > 0


def _run_with_config(root: Path, name: str, cfg: dict, seed: int = 0) -> Path:
    run = root / name / f"s{seed}"
    run.mkdir(parents=True)
    atomic_write_json(run / "config.json", {**cfg, "seed": seed})
    with RunLogger(run, tensorboard=False) as lg:
        for i in range(3):
            lg.log({"Number of env steps total": 100 * (i + 1), "AverageReturn_all_test_tasks": float(i)}, step=i)
    return run


def test_groups_differing_in_many_keys_get_distinct_labels_and_the_legend_stays_inside(tmp_path: Path) -> None:
    """Four groups differ in five keys; the alphabetically first three (a.k1..a.k3) are equal for groups 0 and 1,
    which only a later key (b.k5) tells apart: naming the first three differing keys gave them one label."""
    from metarelabel.experiments.plot import distinguishing_labels

    base = {"algo": "pearl", "env": {"family": "point-robot"}}
    variants = [
        {"a": {"k1": 1, "k2": 1, "k3": 1}, "b": {"k4": 0, "k5": 0}},
        {"a": {"k1": 1, "k2": 1, "k3": 1}, "b": {"k4": 0, "k5": 1}},
        {"a": {"k1": 2, "k2": 2, "k3": 2}, "b": {"k4": 1, "k5": 0}},
        {"a": {"k1": 3, "k2": 1, "k3": 2}, "b": {"k4": 1, "k5": 0}},
    ]
    runs = [_run_with_config(tmp_path, f"g{i}", {**base, **v}) for i, v in enumerate(variants)]
    fig = plot_runs(runs, tmp_path / "many.png")
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert len(set(labels)) == 4 and all(lab.startswith("pearl / point-robot [") for lab in labels)
    # greedy: k1 separates three of four groups, then k5 splits the last pair; nothing else is named
    assert distinguishing_labels([{"k1": v["a"]["k1"], "k5": v["b"]["k5"]} for v in variants]) == [
        "k1=1, k5=0",
        "k1=1, k5=1",
        "k1=2, k5=0",
        "k1=3, k5=0",
    ]
    assert any("k1=1, k5=1" in lab for lab in labels) and not any("k2=" in lab for lab in labels)

    long = plot_runs(runs, tmp_path / "long.png", label_by=lambda d, _c: f"{d.parent.name} " + "x=1.0, " * 40)
    for f in (fig, long):
        f.canvas.draw()
        r = f.canvas.get_renderer()
        box, page = f.legends[0].get_window_extent(r), f.bbox
        assert page.x0 <= box.x0 and box.x1 <= page.x1 and page.y0 <= box.y0 and box.y1 <= page.y1
        axes = f.axes[0].get_tightbbox(r)  # the axes with their tick labels and axis labels
        assert box.y1 <= axes.y0  # below the axes and their labels, never over them
    assert max(len(line) for t in long.legends[0].get_texts() for line in t.get_text().split("\n")) <= 90
