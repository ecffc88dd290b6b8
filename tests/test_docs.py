"""The documentation: it builds without a warning, it lists every public name, its code runs.

The site is Sphinx + numpydoc + MyST (``docs/conf.py``); the README and every page's Python code
blocks are executed here, page by page, in a scratch folder, so what they show is what the code
does. A block fenced as ```` ```python ```` runs; output or sketches use ```` ```text ````.
"""
from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import koopctl

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]
PAGES = [p for p in PAGES if "generated" not in p.parts and "figures" not in p.parts]


def _python_blocks(text: str) -> list[str]:
    return [m.group(1) for m in re.finditer(r"^```python\n(.*?)^```", text, re.S | re.M)]


def _api_names() -> set[str]:
    text = (DOCS / "api.md").read_text()
    names = set()
    for block in re.findall(r"\.\. autosummary::\n(?:   :[^\n]*\n)*\n((?:   \S+\n)+)", text):
        names |= {line.strip() for line in block.splitlines()}
    return names


def test_every_public_name_has_an_api_entry():
    public = set(koopctl.__all__) - {"__version__"}
    listed = _api_names()
    assert public - listed == set(), f"public names with no entry in docs/api.md: {public - listed}"
    assert listed - public == set(), f"docs/api.md lists names koopctl does not export: {listed - public}"
    undocumented = [n for n in public if not (getattr(koopctl, n).__doc__ or "").strip()]
    assert undocumented == []


def test_api_entry_parser_reads_the_page_format():
    text = ".. autosummary::\n   :toctree: generated\n\n   Foo\n   bar\n```\n"
    got = set()
    for block in re.findall(r"\.\. autosummary::\n(?:   :[^\n]*\n)*\n((?:   \S+\n)+)", text):
        got |= {line.strip() for line in block.splitlines()}
    assert got == {"Foo", "bar"}


def test_gallery_lists_every_study_and_every_study_has_a_quick_test():
    gallery = (DOCS / "gallery.md").read_text()
    tests = [p.read_text() for p in (ROOT / "tests").glob("test_*.py") if p.name != "test_docs.py"]
    for study in sorted((ROOT / "studies").glob("*.py")):
        assert f"`{study.name}`" in gallery, f"{study.name} is not in docs/gallery.md"
        assert any(study.stem in t and "--quick" in t for t in tests), f"no test runs {study.name} --quick"


def test_readme_is_one_page():
    assert len((ROOT / "README.md").read_text()) <= 12_000


def test_docs_build_strict(tmp_path):
    """``sphinx -W``: any warning (a broken docstring, a missing page, a bad reference) fails."""
    pytest.importorskip("sphinx", reason="the docs build needs the dev extra")
    res = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
                          str(DOCS), str(tmp_path / "html")], capture_output=True, text=True,
                         cwd=ROOT, timeout=900)
    assert res.returncode == 0, res.stderr[-4000:]
    for page in ("index", "api", "architecture", "gallery", "results/index"):
        assert (tmp_path / "html" / f"{page}.html").exists()


@pytest.mark.parametrize("page", [p for p in PAGES if _python_blocks(p.read_text())],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_code_blocks_run(page, tmp_path):
    """Every Python block of a page runs, in order, as one script in a fresh interpreter, from a
    scratch folder that sees the repository's ``models/`` (nothing is written into the checkout),
    without one of koopctl's deprecation warnings."""
    blocks = _python_blocks(page.read_text())
    for code in blocks:
        ast.parse(code)
    (tmp_path / "models").symlink_to(ROOT / "models")
    script = tmp_path / "page.py"
    script.write_text("\n\n".join(blocks))
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-W", "default::DeprecationWarning", str(script)],
                         cwd=tmp_path, capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, f"{page.relative_to(ROOT)}:\n{res.stderr[-3000:]}"
    # the docs teach the current names: none of koopctl's deprecated aliases
    old = [line for line in res.stderr.splitlines() if "is deprecated and will be removed" in line]
    assert not old, f"{page.relative_to(ROOT)} uses deprecated names:\n" + "\n".join(old)
