"""scripts/module_cycles.py: finds a circle between sibling files, ignores a module's own children."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "module_cycles.py"


def crate(tmp: Path, files: dict[str, str]) -> Path:
    src = tmp / "src"
    for name, text in files.items():
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        (src / name).write_text(text)
    return src


def run(src: Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, str(SCRIPT), str(src)]
    return subprocess.run(cmd, capture_output=True, text=True, check=False)


def test_a_circle_between_siblings_is_found(tmp_path: Path) -> None:
    src = crate(
        tmp_path,
        {
            "lib.rs": "pub mod a;\npub mod b;\n",
            "a.rs": "use crate::b::Thing;\npub struct Other;\n",
            "b/mod.rs": "mod inner;\npub use inner::Thing;\n",
            "b/inner.rs": "pub struct Thing(crate::a::Other);\n",
        },
    )
    out = run(src)
    assert out.returncode == 1, out.stdout
    assert "a.rs" in out.stdout and "b/inner.rs" in out.stdout


def test_children_and_group_imports_are_not_circles(tmp_path: Path) -> None:
    src = crate(
        tmp_path,
        {
            "lib.rs": "pub mod a;\npub mod b;\n",
            "a/mod.rs": "mod child;\npub use child::X;\npub struct Y;\n",
            "a/child.rs": "use crate::a::Y;\npub struct X;\n",
            "b.rs": "use crate::a::{X, Y};\n// crate::b::z in a comment\n",
        },
    )
    out = run(src)
    assert out.returncode == 0, out.stdout
    assert "0 import circle(s)" in out.stdout


def test_the_crate_has_no_circles() -> None:
    out = run(SCRIPT.parents[1] / "src")
    assert out.returncode == 0, out.stdout
