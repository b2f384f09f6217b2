"""The documentation site builds in MkDocs' strict mode (a broken link, a missing page or a docstring that
mkdocstrings cannot read fails the build), with the API reference generated from the docstrings."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_docs_site_builds_in_strict_mode_with_the_api_reference(tmp_path):
    cfg = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    assert cfg["strict"] is True
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    cmd = [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(tmp_path)]
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    extend = (tmp_path / "api" / "extend" / "index.html").read_text()
    assert "register_family" in extend and "load_plugins" in extend and "ENTRY_POINT_GROUP" in extend
    assert "GymTaskFamily" in (tmp_path / "api" / "envs" / "index.html").read_text()
    pages = ("index", "pearl", "htr", "envs", "extending", "sweeps", "performance", "libraries", "changelog")
    for page in pages:
        assert (tmp_path / (f"{page}/index.html" if page != "index" else "index.html")).is_file(), page
    assert "scripts/setup.sh" in (tmp_path / "index.html").read_text()  # the README is the getting-started page
